"""Cloth-solver benchmark: speed against error for each solver setting and garment size.

For a skirt on the walking default body at ~1k, ~5k and ~20k vertices, every setting is
timed over a rollout and compared with a converged reference (the implicit solver at the same
dt with a tight tolerance): the one-frame error from identical reference states, the error
after one second of rollout, and the penetration fraction.
"""
import platform
import time

import numpy as np
import torch
from tqdm import tqdm

from pica_ti.body.rig import linear_blend_skinning, load_anny
from pica_ti.cloth.model import BodyFrame, ClothModel, ClothState, make_stepper
from pica_ti.cloth.garment import make_template
from pica_ti.sim.metrics import frame_metrics
from pica_ti.body.motion import make_motion
from pica_ti.sim.rollout import body_proxy_faces

#: target vertex count -> skirt edge length (m), measured: 787 vertices at 0.03 m
SIZES = {"1k": 0.027, "5k": 0.0119, "20k": 0.006}
REFERENCE = dict(newton_iters=60, tol=1e-6, cg_iters=2000, cg_tol=1e-5)
SETTINGS = {
    "implicit n1 cg30": ("classical", dict(newton_iters=1, cg_iters=32, contact_passes=1)),
    "implicit n2 cg50": ("classical", dict(newton_iters=2, cg_iters=48)),
    "implicit n3 cg100": ("classical", dict(newton_iters=3, cg_iters=96)),
    "implicit n8 cg128 (default)": ("classical", dict()),
    "implicit direct n8": ("classical", dict(linear_solver="direct")),
    "explicit auto": ("explicit", dict()),
    "implicit two-grid c128 s3 (no Newton)": ("classical", dict(solver="twogrid")),
    "neural (GNN + two-grid cycle, the stepper's default)": ("neural", dict()),
    "neural + one frictionless coarse step": ("neural", dict(smooth=0)),
    "neural without the coarse step": ("neural", dict(coarse=0)),
    "neural raw (no projection, no strain limit, no coarse step)": ("neural", dict(project_collisions=False,
                                                                               strain_limit=None, coarse=0)),
    "neural+n1 (GNN guess, then implicit n1 cg30)": ("neural", dict(refine=1, refine_cg=32, coarse=0)),
}


def _scene(edge_length: float, frames: int, fps: float):
    body = load_anny({}, "notoes_collapse10pc")
    g = make_template("skirt", body, {"edge_length": edge_length})
    mo = make_motion("walk", frames=frames, fps=fps, bone_names=body.bone_names)
    G = body.transforms(torch.from_numpy(mo.rotvec).double(), torch.from_numpy(mo.root_translation).double())
    bx = linear_blend_skinning(body.rest_vertices.double(), body.weights.double(), G).numpy()
    faces = body.faces.numpy()
    m = ClothModel.from_garment(g)
    m.body_proxy = body_proxy_faces(m, G, bx, faces)
    frames_b = [BodyFrame(bx[t], faces, G[t]) for t in range(frames)]
    return m, frames_b


def _rollout(stepper, m, frames_b, dt, progress=None):
    x0 = m.skinned(frames_b[0].transforms)
    s = ClothState(x0, np.zeros_like(x0))
    states, times, pen = [s], [], []
    for t in range(1, len(frames_b)):
        t0 = time.perf_counter()
        s = stepper.step(m, s, frames_b[t - 1], frames_b[t], dt)
        times.append(time.perf_counter() - t0)
        fm = frame_metrics(states[-1].x, s.x, dt, m.edges, m.rest_lengths, frames_b[t].vertices, frames_b[t].faces)
        pen.append(fm["penetration_fraction"])
        states.append(s)
        if progress is not None:
            progress.update(1)
    return states, times, pen


def run_cloth_benchmark(quick: bool = False, sizes: list[str] | None = None, settings: list[str] | None = None) -> dict:
    """Speed against error of every setting in SETTINGS (or those whose name starts with one
    of ``settings``); returns a JSON-able dict."""
    chosen = {k: v for k, v in SETTINGS.items() if not settings or any(k.startswith(p) for p in settings)}
    fps = 30.0
    dt = 1.0 / fps
    frames = 16 if quick else 31  # frame 30 is one second in
    sizes = sizes or (["1k", "5k"] if quick else list(SIZES))
    out = {"scene": "skirt on walking Anny body (notoes_collapse10pc), dt = 1/30 s", "frames": frames,
           "reference": REFERENCE, "rows": []}
    for size in sizes:
        m, fb = _scene(SIZES[size], frames, fps)
        bar = tqdm(total=(frames - 1) * (len(chosen) + 1), desc=f"cloth {size} ({m.num_vertices} verts)")
        ref_stepper = make_stepper("classical", **REFERENCE)
        ref, ref_t, ref_pen = _rollout(ref_stepper, m, fb, dt, bar)
        out["rows"].append(_row(size, m, "reference (tight tolerance)", ref_t, ref_pen, ref, ref, None, None))
        for name, (kind, opts) in chosen.items():
            st = make_stepper(kind, **opts)
            states, times, pen = _rollout(st, m, fb, dt, bar)
            # one-frame error from identical reference states
            errs = []
            for t in range(2, frames - 1, 3):
                o = st.step(m, ref[t], fb[t], fb[t + 1], dt)
                errs.append(np.linalg.norm(o.x - ref[t + 1].x, axis=1))
            errs = np.concatenate(errs)
            row = _row(size, m, name, times, pen, states, ref, errs, st)
            out["rows"].append(row)
        bar.close()
    out["machine"] = machine()
    return out


def _row(size, m, name, times, pen, states, ref, step_errs, stepper):
    t = np.asarray(times[1:] if len(times) > 1 else times)  # drop the first (compiling) frame
    roll = np.linalg.norm(states[-1].x - ref[-1].x, axis=1)
    row = {"size": size, "vertices": int(m.num_vertices), "setting": name,
           "ms_per_frame": float(1000 * t.mean()), "fps": float(1.0 / t.mean()),
           "rollout_err_mean_mm": float(1000 * roll.mean()), "rollout_err_max_mm": float(1000 * roll.max()),
           "penetration_fraction_max": float(max(pen)),
           "stretch_max": float(max(_stretch(m, s.x) for s in states)),
           "any_nan": bool(not np.isfinite(states[-1].x).all())}
    if step_errs is not None:
        row["step_err_mean_mm"] = float(1000 * step_errs.mean())
        row["step_err_max_mm"] = float(1000 * step_errs.max())
    if stepper is not None and getattr(stepper, "report", None) is not None:
        row["substeps"] = int(stepper.report.substeps)
    return row


def _stretch(m, x: np.ndarray) -> float:
    """Largest edge length over rest length."""
    return float((np.linalg.norm(x[m.edges[:, 0]] - x[m.edges[:, 1]], axis=1) / m.rest_lengths).max())


def machine() -> dict:
    """Where the benchmark ran."""
    import os

    import taichi

    from pica_ti import runtime

    cfg = runtime.ensure()
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
            "taichi": taichi.__version__, "taichi_arch": cfg.arch, "precision": cfg.precision}
