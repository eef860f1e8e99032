name: hard_heavy_fabric
description: "Hard case: heavy fabric, 1 kg/m^2."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: skirt, template: skirt, material: {density: 1.0, stretch: 50.0, shear: 10.0, bending: 2.0e-6, damping: 0.005, friction: 0.5}}
motion: {name: walk}
simulation: {fps: 30, frames: 45, stepper: classical}
