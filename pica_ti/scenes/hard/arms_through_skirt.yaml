name: hard_arms_through_skirt
description: "Hard case: arms swinging down and across the front, through the volume the skirt occupies."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: skirt, template: skirt, material: {density: 0.2, stretch: 50.0, shear: 10.0, bending: 2.0e-6, damping: 0.005, friction: 0.5}}
motion: {name: arm_swing, params: {amplitude: 1.0, inward: 1.0}}
simulation: {fps: 30, frames: 45, stepper: classical}
