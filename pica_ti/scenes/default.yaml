# The default scene: a loose skirt on a walking body.
name: default
description: A loose flared skirt on an Anny body walking forward.
body:
  model: anny
  topology: notoes_collapse10pc   # 1.2k-vertex body: enough for collision and LBS
  phenotype: {gender: 0.5, age: 0.5, weight: 0.5, height: 0.5}
garments:
  - name: skirt
    template: skirt
    params: {length: 0.45, flare: 0.16, edge_length: 0.03}
    material: {density: 0.2, stretch: 50.0, shear: 10.0, bending: 2.0e-6, damping: 0.005, friction: 0.5}
motion:
  name: walk
  speed: 1.0
simulation:
  fps: 30
  frames: 60
  stepper: classical
  substeps: auto
cameras:
  ring: {count: 8, radius: 3.0, elevation: 1.0, target: [0.0, 0.9, 0.0], width: 256, height: 256, fov: 45}
output:
  per_frame: none
