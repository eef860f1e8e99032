name: placement_tshirt_tpose
description: "Placement hard case: a t-shirt authored in the T-pose (upper arms horizontal), worn on Anny's rest pose (pose: tpose)."
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: tshirt, mesh: meshes/tshirt_tpose.obj, pose: tpose, pins: top, material: {density: 0.18, stretch: 60.0, shear: 12.0, bending: 3.0e-6, damping: 0.005, friction: 0.5}}
motion: {name: walk}
simulation: {fps: 30, frames: 30, stepper: classical}
