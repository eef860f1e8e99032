# The default walk with a finer skirt (about 4.9k vertices): the size the issues' speed
# targets are stated at. Used by tools/compare.py and the README's speed-against-error tables.
name: skirt_5k
description: The default scene's skirt remeshed at 1.19 cm edges (about 4.9k vertices), walking.
body:
  model: anny
  topology: notoes_collapse10pc
  phenotype: {gender: 0.5, age: 0.5, weight: 0.5, height: 0.5}
garments:
  - name: skirt
    template: skirt
    params: {length: 0.45, flare: 0.16, edge_length: 0.0119}
    material: {density: 0.2, stretch: 50.0, shear: 10.0, bending: 2.0e-6, damping: 0.005, friction: 0.5}
motion:
  name: walk
  speed: 1.0
simulation:
  fps: 30
  frames: 60
  stepper: classical
  substeps: auto
