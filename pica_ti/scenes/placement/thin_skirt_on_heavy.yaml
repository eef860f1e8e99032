name: placement_thin_skirt_on_heavy
description: "Placement hard case: a skirt cut for an Anny body of weight 0.2 worn by one of weight 0.9."
body: {model: anny, topology: notoes_collapse10pc, phenotype: {weight: 0.9}}
garments:
  - {name: skirt, mesh: meshes/skirt_w02.obj, pins: top, material: {density: 0.2, stretch: 50.0, shear: 10.0, bending: 2.0e-6, damping: 0.005, friction: 0.5}}
motion: {name: walk}
simulation: {fps: 30, frames: 30, stepper: classical}
