# The held-out subject of issue 18's fitting target: never used to tune the fit.
# Another body (heavier, taller, more masculine), another skirt, a faster walk.
name: fit_heldout
description: A knee-length skirt on a taller, heavier Anny body walking briskly (fit evaluation only).
body:
  model: anny
  topology: notoes_collapse10pc
  phenotype: {gender: 0.8, age: 0.4, weight: 0.6, height: 0.6}
garments:
  - name: skirt
    template: skirt
    params: {length: 0.50, flare: 0.20, edge_length: 0.03}
    material: {density: 0.2, stretch: 50.0, shear: 10.0, bending: 2.0e-6, damping: 0.005, friction: 0.5}
motion:
  name: walk
  speed: 1.2
simulation:
  fps: 30
  frames: 30
  stepper: classical
  substeps: auto
cameras:
  ring: {count: 12, radius: 3.0, elevation: 1.0, target: [0.0, 0.9, 0.0], width: 256, height: 256, fov: 45}
output:
  per_frame: none
