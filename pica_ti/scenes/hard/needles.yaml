name: hard_needles
description: "Hard case: a skirt mesh with needle triangles (aspect ratio above 50), from meshes/needle_skirt.obj."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: skirt, mesh: meshes/needle_skirt.obj, pins: top, material: {density: 0.2, stretch: 50.0, shear: 10.0, bending: 2.0e-6, damping: 0.005, friction: 0.5}}
motion: {name: walk}
simulation: {fps: 30, frames: 45, stepper: classical}
