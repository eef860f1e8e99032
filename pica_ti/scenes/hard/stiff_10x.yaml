name: hard_stiff_10x
description: "Hard case: a skirt 10x stiffer than the default material (stretch, shear, bending)."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: skirt, template: skirt, material: {density: 0.2, stretch: 500.0, shear: 100.0, bending: 2.0e-5, damping: 0.005, friction: 0.5}}
motion: {name: walk}
simulation: {fps: 30, frames: 45, stepper: classical}
