name: placement_units_cm
description: "Placement hard case: a skirt mesh in centimetres with z up (units: cm, up: z)."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: skirt, mesh: meshes/skirt_cm_zup.obj, units: cm, up: z, pins: top, material: {density: 0.2, stretch: 50.0, shear: 10.0, bending: 2.0e-6, damping: 0.005, friction: 0.5}}
motion: {name: walk}
simulation: {fps: 30, frames: 30, stepper: classical}
