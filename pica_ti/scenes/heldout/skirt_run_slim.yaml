# Held-out (issue 21): never in the GNN's training pool (pica_ti/nn/split.py enforces it).
# Unseen: a slim, short, young body; a short wide skirt at 2.2 cm edges; running (a
# validation motion, never trained on); a soft, light material.
name: heldout_skirt_run_slim
description: A short flared skirt on a slim, short, young Anny body running.
body:
  model: anny
  topology: notoes_collapse10pc
  phenotype: {gender: 0.9, age: 0.25, weight: 0.2, height: 0.3}
garments:
  - name: skirt
    template: skirt
    params: {length: 0.36, flare: 0.28, edge_length: 0.022}
    material: {density: 0.08, stretch: 15.0, shear: 3.0, bending: 3.0e-7, damping: 0.005, friction: 0.35}
motion: {name: run, speed: 1.0}
simulation: {fps: 30, frames: 31, stepper: classical}
