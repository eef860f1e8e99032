name: hard_jump_3g
description: "Hard case: a skirt on a body jumping with 3 g peak vertical acceleration."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: skirt, template: skirt, material: {density: 0.2, stretch: 50.0, shear: 10.0, bending: 2.0e-6, damping: 0.005, friction: 0.5}}
motion: {name: jump, params: {peak_accel_g: 3.0}}
simulation: {fps: 30, frames: 45, stepper: classical}
