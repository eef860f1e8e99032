name: placement_no_pins
description: "Placement hard case: a t-shirt with no pins, held on the shoulders by contact and friction alone."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: tshirt, template: tshirt, pins: none, material: {density: 0.18, stretch: 60.0, shear: 12.0, bending: 3.0e-6, damping: 0.005, friction: 0.5}}
motion: {name: walk}
simulation: {fps: 30, frames: 30, stepper: classical}
