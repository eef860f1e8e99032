"""Cloth-solver benchmark: speed against error for each solver setting and garment size.

For a skirt on the walking default body at ~1k, ~5k and ~20k vertices, every setting is
timed over a rollout and compared with a converged reference (the implicit solver at the same
dt with a tight tolerance): the one-frame error from identical reference states, the error
after one second of rollout, and the penetration fraction.
"""
import platform

import numpy as np
import torch
from tqdm import tqdm

from pica_ti.bench.methods import BENCH_DEFAULT, METHODS, REFERENCE, make_method
from pica_ti.cloth.material import Material
from pica_ti.errors import PicaError
from pica_ti.sim.rollout import Rollout, Setup, prepare, rollout
from pica_ti.sim.scene import GarmentSpec, Scene

#: target vertex count -> skirt edge length (m), measured: 787 vertices at 0.03 m
SIZES = {"1k": 0.027, "5k": 0.0119, "20k": 0.006}


def skirt_walk_scene(edge_length: float, frames: int, fps: float) -> Scene:
    """The benchmark scene: a default-material skirt of ``edge_length`` m edges on the default
    Anny body (1.2k-vertex topology, default phenotype) walking, ``frames`` frames at ``fps``."""
    skirt = GarmentSpec("skirt", "skirt", {"edge_length": edge_length}, None, "top", None, Material(),
                        "cloth benchmark: skirt")
    return Scene("<cloth benchmark>", "bench_skirt_walk", {"mesh": None, "phenotype": {}, "topology": "notoes_collapse10pc"},
                 [skirt], {"name": "walk", "speed": 1.0, "params": {}, "file": None}, fps, frames, "classical", "auto",
                 {}, {"per_frame": "none"})


def skirt_walk_setup(edge_length: float, frames: int, fps: float) -> Setup:
    """:func:`skirt_walk_scene`, prepared for simulation."""
    return prepare(skirt_walk_scene(edge_length, frames, fps), frames)


def chosen_methods(settings: list[str] | None) -> list[str]:
    """The benchmark's methods whose name or label starts with one of ``settings`` (all: None)."""
    return [k for k in BENCH_DEFAULT
            if not settings or any(k.startswith(p) or METHODS[k].label.startswith(p) for p in settings)]


def run_cloth_benchmark(quick: bool = False, sizes: list[str] | None = None, settings: list[str] | None = None,
                        frames: int | None = None, setups: dict | None = None) -> dict:
    """Speed against error of every benchmark method (or those whose name or label starts with
    one of ``settings``); returns a JSON-able dict. ``frames`` (>= 4, default 16 quick, else
    31) shortens or lengthens every rollout (e.g. a device check's time budget); ``setups``:
    size -> a :func:`skirt_walk_setup` of ``frames`` frames made before (e.g. saved where the
    body model is installed), used instead of building one."""
    chosen = chosen_methods(settings)
    fps = 30.0
    frames = frames if frames is not None else (16 if quick else 31)  # frame 30 is one second in
    if frames < 4:  # the one-frame errors start from reference frame 2
        raise PicaError(f"frames must be >= 4, got {frames}")
    sizes = sizes or (["1k", "5k"] if quick else list(SIZES))
    out = {"scene": "skirt on walking Anny body (notoes_collapse10pc), dt = 1/30 s", "frames": frames,
           "reference": REFERENCE, "rows": []}
    for size in sizes:
        setup = (setups or {}).get(size) or skirt_walk_setup(SIZES[size], frames, fps)
        if setup.num_frames != frames:
            raise PicaError(f"the {size} setup has {setup.num_frames} frames, the benchmark runs {frames}")
        m = setup.models[0]
        bar = tqdm(total=(frames - 1) * (len(chosen) + 1), desc=f"cloth {size} ({m.num_vertices} verts)")
        tick = lambda t, states: bar.update(1) if t else None  # noqa: E731
        ref = rollout(make_method("reference"), setup, on_frame=tick)
        out["rows"].append(_row(size, setup, METHODS["reference"].label, ref, ref, None, None))
        for name in chosen:
            st = make_method(name)
            roll = rollout(st, setup, on_frame=tick)
            # one-frame error from identical reference states
            errs = []
            for t in range(2, frames - 1, 3):
                o = st.step(m, ref.state(m.name, t), setup.frames[t], setup.frames[t + 1], setup.dt)
                errs.append(np.linalg.norm(o.x - ref.x[m.name][t + 1], axis=1))
            row = _row(size, setup, METHODS[name].label, roll, ref, np.concatenate(errs), st)
            row["method"] = name
            out["rows"].append(row)
        bar.close()
    out["machine"] = machine()
    return out


def _row(size, setup: Setup, label: str, roll: Rollout, ref: Rollout, step_errs, stepper):
    m = setup.models[0]
    times = roll.step_times
    t = np.asarray(times[1:] if len(times) > 1 else times)  # drop the first (compiling) frame
    x, xr = roll.x[m.name], ref.x[m.name]
    per_frame = roll.per_frame[m.name][1:]
    rollerr = np.linalg.norm(x[-1] - xr[-1], axis=1)
    row = {"size": size, "vertices": int(m.num_vertices), "setting": label,
           "ms_per_frame": float(1000 * t.mean()), "fps": float(1.0 / t.mean()),
           # vertices advanced by one frame (dt = 1/30 s, whatever the substeps) per second: the
           # unit other CPU solvers publish (OGC: about 1.2M on a CPU at 246k vertices)
           "vertex_steps_per_s": float(m.num_vertices / t.mean()),
           "rollout_err_mean_mm": float(1000 * rollerr.mean()), "rollout_err_max_mm": float(1000 * rollerr.max()),
           "penetration_fraction_max": float(max(f["penetration_fraction"] for f in per_frame)),
           "stretch_max": float(max(_stretch(m, xt) for xt in x)),
           "any_nan": bool(not np.isfinite(x[-1]).all())}
    if step_errs is not None:
        row["step_err_mean_mm"] = float(1000 * step_errs.mean())
        row["step_err_max_mm"] = float(1000 * step_errs.max())
    if stepper is not None and getattr(stepper, "compile_seconds", None) is not None:
        row["compile_seconds"] = float(stepper.compile_seconds)  # the first frame's, excluded above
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
