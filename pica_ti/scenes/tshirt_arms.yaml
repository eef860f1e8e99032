name: tshirt_arms
description: A t-shirt on a body swinging its arms.
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - name: tshirt
    template: tshirt
    params: {sleeve: 0.18, ease: 0.015, edge_length: 0.03}
    material: {density: 0.18, stretch: 60.0, shear: 12.0, bending: 3.0e-6, damping: 0.005, friction: 0.5}
motion: {name: arm_swing}
simulation: {fps: 30, frames: 60, stepper: classical}
