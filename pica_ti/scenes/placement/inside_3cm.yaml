name: placement_inside_3cm
description: "Placement hard case: the default skirt with its girth scaled by 0.7, over 3 cm inside the body (meshes/skirt_squeezed.obj)."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: skirt, mesh: meshes/skirt_squeezed.obj, pins: top, material: {density: 0.2, stretch: 50.0, shear: 10.0, bending: 2.0e-6, damping: 0.005, friction: 0.5}}
motion: {name: walk}
simulation: {fps: 30, frames: 30, stepper: classical}
