name: hard_light_fabric
description: "Hard case: very light fabric, 0.02 kg/m^2."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: skirt, template: skirt, material: {density: 0.02, stretch: 50.0, shear: 10.0, bending: 2.0e-6, damping: 0.005, friction: 0.5}}
motion: {name: walk}
simulation: {fps: 30, frames: 45, stepper: classical}
