name: hard_inside_5mm
description: "Hard case: pants cut 5 mm inside the body (ease -0.005 m); pushed out before the first step."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: pants, template: pants, params: {ease: -0.005}, material: {density: 0.3, stretch: 80.0, shear: 15.0, bending: 5.0e-6, damping: 0.005, friction: 0.6}}
motion: {name: walk}
simulation: {fps: 30, frames: 45, stepper: classical}
