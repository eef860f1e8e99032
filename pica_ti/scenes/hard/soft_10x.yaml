name: hard_soft_10x
description: "Hard case: a skirt 10x softer than the default material."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: skirt, template: skirt, material: {density: 0.2, stretch: 5.0, shear: 1.0, bending: 2.0e-7, damping: 0.005, friction: 0.5}}
motion: {name: walk}
simulation: {fps: 30, frames: 45, stepper: classical}
