name: hard_dt_15
description: "Hard case: the default skirt walk at 15 frames per second (dt = 1/15 s)."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: skirt, template: skirt, material: {density: 0.2, stretch: 50.0, shear: 10.0, bending: 2.0e-6, damping: 0.005, friction: 0.5}}
motion: {name: walk}
simulation: {fps: 15, frames: 23, stepper: classical}
