# Held-out (issue 21): never in the GNN's training pool (pica_ti/nn/split.py enforces it).
# Unseen: a muscular body with long proportions; a looser t-shirt with longer sleeves at
# 3.5 cm edges; jumping (a validation motion, never trained on); a stiff material.
name: heldout_tshirt_jump_muscular
description: A loose t-shirt on a muscular Anny body jumping.
body:
  model: anny
  topology: notoes_collapse10pc
  phenotype: {gender: 0.1, muscle: 0.85, weight: 0.6, proportions: 0.7}
garments:
  - name: tshirt
    template: tshirt
    params: {sleeve: 0.24, ease: 0.03, edge_length: 0.035}
    material: {density: 0.25, stretch: 300.0, shear: 60.0, bending: 1.0e-5, damping: 0.005, friction: 0.5}
motion: {name: jump, speed: 1.0}
simulation: {fps: 30, frames: 31, stepper: classical}
