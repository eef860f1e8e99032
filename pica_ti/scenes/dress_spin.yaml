name: dress_spin
description: A long flared dress on a body spinning in place at 1 revolution per second.
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - name: dress
    template: dress
    params: {length: 0.8, flare: 0.3, edge_length: 0.035}
    material: {density: 0.15, stretch: 40.0, shear: 8.0, bending: 1.0e-6, damping: 0.005, friction: 0.4}
motion: {name: spin, params: {rate: 1.0}}
simulation: {fps: 30, frames: 90, stepper: classical}
cameras:
  ring: {count: 8, radius: 3.5, elevation: 1.0, target: [0.0, 0.8, 0.0], width: 256, height: 256, fov: 45}
