name: pants_walk
description: Pants on a walking body.
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - name: pants
    template: pants
    params: {ease: 0.015, edge_length: 0.03}
    material: {density: 0.3, stretch: 80.0, shear: 15.0, bending: 5.0e-6, damping: 0.005, friction: 0.6}
motion: {name: walk}
simulation: {fps: 30, frames: 60, stepper: classical}
