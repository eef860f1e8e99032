name: placement_pins_by_index
description: "Placement hard case: a skirt whose pins are given by index (its waistband, renumbered to come first in meshes/skirt_waist_first.obj)."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: skirt, mesh: meshes/skirt_waist_first.obj, pins: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28], material: {density: 0.2, stretch: 50.0, shear: 10.0, bending: 2.0e-6, damping: 0.005, friction: 0.5}}
motion: {name: walk}
simulation: {fps: 30, frames: 30, stepper: classical}
