"""Animation benchmark: frames per second of the physics-integrated avatar (LBS body, simulated
clothing, Gaussians on both meshes, splatting) at 512x512 with one camera.

The avatar is the default scene's (Anny body, skirt, Gaussians per face from their projected
size in a 512x512 view, :class:`pica_ti.avatar.model.Avatar`), or a fitted one (``run``): the
cost of a frame depends on the meshes and the Gaussian count, not on what the fit learned.
Each frame's time is split into body (LBS), cloth (the stepper), Gaussians (placement and
colour MLP) and render (splatting); the first frame (kernel compilation) is left out.
"""
from __future__ import annotations

import os
import platform
import time

import numpy as np
import torch

FLOOR_FPS = 5.0    # the floor on this project's 2-core CPU
GOAL_FPS = 12.0    # PICA's figure, on an A100


def default_avatar(size: tuple[int, int] = (512, 512), px_per_gaussian: float = 3.0):
    """An (unfitted) avatar of the default scene with Gaussians sized for a ``size`` view, and
    the scene; its colours are those of random features (speed does not depend on them)."""
    from pica_ti.avatar.model import Avatar, AvatarConfig
    from pica_ti.avatar.synth import subject_cameras
    from pica_ti.body.rig import linear_blend_skinning
    from pica_ti.sim.scene import load_scene
    from pica_ti.splat.gaussians import gaussians_per_face

    scene = load_scene("default")
    body = scene.build_body()
    g = scene.build_garments()[0]
    motion = scene.build_motion(2)
    cams = subject_cameras(scene, 8, size)[:1]
    with torch.no_grad():
        G = body.transforms(torch.as_tensor(motion.rotvec[:1]), torch.as_tensor(motion.root_translation[:1]))
        bv = linear_blend_skinning(body.rest_vertices, body.weights, G)[0].numpy()
        cv = linear_blend_skinning(torch.as_tensor(g.rest_vertices, dtype=torch.float32),
                                   torch.as_tensor(g.skin_weights), G)[0].numpy()
    cfg = AvatarConfig(px_per_gaussian=px_per_gaussian)
    kb = gaussians_per_face(bv, body.faces.numpy(), cams, cfg.px_per_gaussian, cfg.k_max)
    kc = gaussians_per_face(cv, g.faces, cams, cfg.px_per_gaussian, cfg.k_max)
    torch.manual_seed(0)
    av = Avatar(body, g.rest_vertices, g.faces, g.skin_weights, motion.rotvec[:2], motion.root_translation[:2],
                kb, kc, cfg)
    av.cloth_pinned = np.asarray(g.pinned, np.int64)
    return av, cams[0], scene


#: methods of pica_ti.bench.methods timed by default: the two steppers as tools/animate.py runs
#: them (classical; neural+cycle, the neural stepper's default), the neural one without its
#: two-grid correction (neural), and a cheap classical setting (classical-n1)
STEPPER_ROWS = ("classical", "neural+cycle", "neural", "classical-n1")


def run_animate_benchmark(quick: bool = False, run_dir=None, steppers=STEPPER_ROWS,
                          size: tuple[int, int] = (512, 512), motion: str = "run", threads: int = 1) -> dict:
    """Animate ``frames`` frames of ``motion`` with each stepper at ``size`` with one camera and
    ``threads`` torch threads (the tools' default: 1); returns {'rows': [{stepper, ms_per_frame
    split, fps, ...}], 'machine', ...}."""
    from pica_ti.avatar.animate import load_motion, render_frames, simulate_avatar
    from pica_ti.cloth.material import Material
    from pica_ti.bench.methods import make_method, method

    torch.set_num_threads(threads)
    frames = 6 if quick else 16
    if run_dir is not None:
        from pica_ti.avatar.run_dir import load_run

        r = load_run(run_dir)
        av = r.avatar
        _, cams = r.cameras()
        cam = cams[0].resized(*size)
        source = str(run_dir)
    else:
        av, cam, _ = default_avatar(size)
        source = "default scene (unfitted avatar)"
    mo = load_motion(motion, av, frames, 30.0)
    rows = []
    for name in steppers:
        m = method(name)
        sim = simulate_avatar(av, mo, Material(), m.stepper, frames, stepper=make_method(name))
        tg, tr = [], []
        for _, _, _, sg, sr in render_frames(av, sim["body_x"], sim["cloth_x"], sim["poses"], [cam]):
            tg.append(sg)
            tr.append(sr)
        ms = {"body": 1e3 * sim["body_seconds"], "cloth": 1e3 * float(np.mean(sim["cloth_seconds"][1:])),
              "gaussians": 1e3 * float(np.mean(tg[1:])), "render": 1e3 * float(np.mean(tr[1:]))}
        total = sum(ms.values())
        rows.append({"stepper": name, "label": m.label, **{f"{k}_ms": v for k, v in ms.items()}, "total_ms": total,
                     "fps": 1e3 / total, "meets_floor": 1e3 / total >= FLOOR_FPS,
                     "share": {k: v / total for k, v in ms.items()}})
    gb, gc = av.num_gaussians
    return {"avatar": source, "motion": motion, "frames": frames, "timed_frames": frames - 1,
            "width": cam.width, "height": cam.height, "cameras": 1,
            "gaussians": {"body": gb, "clothing": gc}, "clothing_vertices": int(av.cloth_rest.shape[0]),
            "floor_fps": FLOOR_FPS, "goal_fps": GOAL_FPS, "rows": rows,
            "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                        "platform": platform.platform(), "time": time.strftime("%Y-%m-%d %H:%M:%S")}}
