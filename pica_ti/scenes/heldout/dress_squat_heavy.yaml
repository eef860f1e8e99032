# Held-out (issue 21): never in the GNN's training pool (pica_ti/nn/split.py enforces it).
# Unseen: a heavier, taller, older body; a shorter, wider dress at 2.5 cm edges; squats at
# 2.4x (the training pool reaches 2.0x: speed 1.4 times a period jittered down 30%); a stiffer, denser material.
name: heldout_dress_squat_heavy
description: A knee-length flared dress on a heavy, tall, older Anny body doing squats at 2.4x speed.
body:
  model: anny
  topology: notoes_collapse10pc
  phenotype: {gender: 0.2, age: 0.8, weight: 0.85, height: 0.75}
garments:
  - name: dress
    template: dress
    params: {length: 0.62, flare: 0.42, edge_length: 0.025}
    material: {density: 0.35, stretch: 120.0, shear: 25.0, bending: 4.0e-6, damping: 0.005, friction: 0.45}
motion: {name: squat, speed: 2.4}
simulation: {fps: 30, frames: 31, stepper: classical}
