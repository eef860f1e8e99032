name: hard_spin_3rps
description: "Hard case: a long dress of woven fabric (stretch 1500 N/m, denim-like) on a body spinning at 3 revolutions per second; at the hem that is about 18 g of centripetal acceleration."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: dress, template: dress, params: {edge_length: 0.035}, material: {density: 0.15, stretch: 1500.0, shear: 300.0, bending: 1.0e-6, damping: 0.005, friction: 0.4}}
motion: {name: spin, params: {rate: 3.0}}
simulation: {fps: 30, frames: 45, stepper: classical}
