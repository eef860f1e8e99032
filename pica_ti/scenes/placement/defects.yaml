name: placement_defects
description: "Placement hard case: a skirt mesh with 30 duplicated vertices, 12 zero-area faces, 5 duplicated faces and 4 unreferenced vertices, repaired on load."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: skirt, mesh: meshes/skirt_defects.obj, pins: top, material: {density: 0.2, stretch: 50.0, shear: 10.0, bending: 2.0e-6, damping: 0.005, friction: 0.5}}
motion: {name: walk}
simulation: {fps: 30, frames: 30, stepper: classical}
