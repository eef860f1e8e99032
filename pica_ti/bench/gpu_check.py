"""A ready GPU check: Taichi's cuda backend side by side with the CPU backend.

Taichi takes one backend per process, so each backend runs in a process of its own, a
*probe* (``python -m pica_ti.bench.gpu_check probe --arch cuda --inputs IN --out DIR/cuda.npz``),
which renders the splatting benchmark's case and differentiates it, takes one classical cloth
step from the cloth benchmark's initial state, times the splatting benchmark's target row and
the cloth benchmark's rows (the benchmarks' own code: :mod:`pica_ti.bench.splat`,
:mod:`pica_ti.bench.cloth`), and writes the arrays and timings to one ``.npz``. Both probes
read one *inputs file* (:func:`write_inputs`: the scene mesh and the prepared cloth setup),
so they start from the same numbers by construction, and a GPU machine without the Anny body
model (it needs ``anny`` and ``warp-lang``, hundreds of MB) can run the check from a file made
elsewhere. :func:`run_check` starts the two probes, :func:`compare` holds the results side by
side, and the report is written as one JSON, atomically, or not at all. ``tools/gpu_check.py``
is the command line; docs/gpu.md says how to run it on a GPU machine.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import lzma
import os
import pickle
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pica_ti.errors import PicaError
from pica_ti.io import atomic_path

#: the largest relative difference (max |a - b| / max |b| over an array) of the rendered images
#: and of each gradient (the task's criterion). Rounding in another summation order is ~1e-7
#: of the largest value in float32, so 1e-5 leaves room for per-pixel blending and per-Gaussian
#: atomic sums, while a wrong kernel (a missed tile, a wrong term) shows as 1e-3 or more. But
#: the renderer has thresholds (a Gaussian blends into a pixel only at alpha >= 1/255, within
#: its 3-sigma rectangle): one rounding difference that flips one of them changes a pixel by
#: ~4e-3 and the gradients of the Gaussians there by as much (moving every mean by 1e-7 of
#: itself on the CPU flipped 2 of 65k pixels at 50k Gaussians and gave 5e-3 in the image, 6e-3
#: in the means' gradient). So the report also counts the elements over the tolerance, the
#: pixels whose blended count differs, and the image error over the other pixels: a failure
#: from a flip or two reads differently from a failure everywhere.
SPLAT_RTOL = 1e-5

#: the cloth step's tolerance (mm): at most this far at any vertex, and this far on average.
#: Bit-level agreement is not expected. The step is Newton's method on the incremental
#: potential, stopped when the largest update is under 0.1 mm, over a block-Jacobi PCG solve
#: stopped at a relative residual of 1e-3 or 128 iterations (at 5k vertices it runs to the cap),
#: in float32. Another backend sums the same forces in another order (GPU atomics, tree
#: reductions in the dot products), so every residual differs in its last bits, CG carries that
#: through its iterations, and the stopping tests (CG cap, Newton tolerance, line-search
#: halvings) can end one iteration apart, each moving vertices by up to about the Newton
#: tolerance, more where a contact switches. Measured on the CPU: moving the 5k skirt's start
#: by 1e-7 (1e-6) of itself moved the step's result by at most 0.006 (0.011) mm, mean 0.0002
#: (0.0005) mm, with the same iteration counts. 1 mm (10x the Newton tolerance, a fifth of this
#: setting's own 5.4 mm one-frame error against the converged reference at 5k, docs/cloth.md)
#: and 0.1 mm on average (a third of its 0.29 mm mean error) leave room for an iteration more or
#: less and still tell rounding from a wrong kernel, which moves vertices by a good part of the
#: frame's motion (centimetres).
CLOTH_MAX_MM = 1.0
CLOTH_MEAN_MM = 0.1

#: the probe's exit status when its backend cannot start (the reason is in its --error-file)
EXIT_UNAVAILABLE = 3

#: quick: a small splatting case and the 1k skirt (the tests' plumbing run); full: the
#: splatting benchmark's target row and the 5k skirt
QUICK = {"splat": (10_000, 64), "cloth": "1k", "reps": 3, "cloth_methods": ("classical-n1",), "cloth_frames": 4}
FULL = {"splat": None, "cloth": "5k", "reps": 7,
        # the implicit PCG rows of the cloth benchmark (the two-level one included); the
        # direct solve is scipy on the CPU, the explicit stepper takes hundreds of substeps a
        # frame (minutes at 5k), and the neural rows are --cloth-settings all
        "cloth_methods": ("classical-n1", "classical-n2-cg48", "classical-n3-cg96", "classical", "classical-pcg2"),
        "cloth_frames": 16}

#: the step the cloth check takes: the default classical stepper (implicit n8 cg128)
CLOTH_METHOD = "classical"


class BackendUnavailable(PicaError):
    """A Taichi backend cannot start here; the message names it and what Taichi reported."""


class ProbeFailed(PicaError):
    """A probe's child process failed for another reason (its traceback is on stderr)."""


# ----------------------------------------------------------------------------- the probe
def start_backend(arch: str):
    """Initialise Taichi on ``arch`` in float32 and return the RuntimeConfig; BackendUnavailable
    naming the backend and Taichi's own warnings when it falls back or fails. Taichi's banner
    (stdout) and C++ logger (file descriptor 2) are captured while it starts, to put what it
    said into the one error line instead of scattering it over the terminal; a backend that
    starts gets them written out as usual."""
    from pica_ti import runtime

    captured = {}
    error = cfg = None
    sys.stdout.flush()
    sys.stderr.flush()
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    logs = {fd: tempfile.TemporaryFile(mode="w+b") for fd in (1, 2)}
    try:
        for fd, log in logs.items():
            os.dup2(log.fileno(), fd)
        try:
            cfg = runtime.init(arch=arch, precision="f32")
        except Exception as exc:  # noqa: BLE001 - whatever Taichi raises is the report
            error = str(exc) if isinstance(exc, PicaError) else f"{type(exc).__name__}: {exc}"
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        for fd, log in logs.items():
            os.dup2(saved[fd], fd)
            os.close(saved[fd])
            log.seek(0)
            captured[fd] = log.read().decode(errors="replace")
            log.close()
    if error is not None:
        lines = [re.sub(r"^\[[A-Z] [^\]]*\] (\[[^\]]*\] )?", "", ln).strip() for ln in captured[2].splitlines()]
        lines = [ln for ln in lines if ln]
        raise BackendUnavailable(error + (f"; Taichi reported: {'; '.join(lines)}" if lines else ""))
    sys.stdout.write(captured[1])
    sys.stderr.write(captured[2])
    return cfg


def digest(arrays) -> str:
    """sha256 (hex) of the bytes, dtypes and shapes of ``arrays`` (numpy or torch), in order:
    two probes compare only when they started from the same numbers."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a.detach().cpu().numpy() if hasattr(a, "detach") else np.asarray(a))
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def splat_probe(gaussians: int, size: int, mesh=None) -> tuple[dict, object]:
    """Render the splatting benchmark's case of ``gaussians`` Gaussians at ``size`` x ``size``
    pixels on ``mesh`` (see :func:`pica_ti.bench.splat.splat_case`) and differentiate its
    loss. Returns (arrays, case): arrays ``splat.colour`` (1,H,W,3), ``splat.alpha``,
    ``splat.label``, ``splat.depth`` (1,H,W) float32 (depth in m), ``splat.blended`` (1,H,W)
    int32, ``grad.NAME`` (the leaves' shapes) for each of
    :data:`pica_ti.bench.splat.LEAF_NAMES`, ``hash.splat`` (the inputs' digest); case: the
    :class:`pica_ti.bench.splat.SplatCase`, for the timings."""
    import torch

    from pica_ti.bench.splat import LEAF_NAMES, splat_case

    case = splat_case(gaussians, size, mesh)
    for x in case.leaves:
        x.grad = None
    out = case.forward()
    case.loss(out).backward()
    arrays = {f"splat.{k}": getattr(out, k).detach().numpy().copy() for k in ("colour", "alpha", "label", "depth")}
    arrays["splat.blended"] = out.blended.numpy().copy()
    for name, x in zip(LEAF_NAMES, case.leaves):
        arrays[f"grad.{name}"] = (x.grad if x.grad is not None else torch.zeros_like(x)).numpy().copy()
    cam = case.cam
    arrays["hash.splat"] = np.array(digest([*case.leaves, *case.weights.values(), cam.K, cam.R, cam.t]))
    return arrays, case


def cloth_probe(setup, size: str) -> tuple[dict, dict]:
    """One step of the classical stepper (:data:`CLOTH_METHOD`) on the cloth benchmark's skirt
    (``setup``, a :func:`pica_ti.bench.cloth.skirt_walk_setup` of the ``size`` skirt), frame 0
    to 1 of the walk (dt 1/30 s), from the initial state. Returns (arrays, info):
    ``cloth.x0``, ``cloth.x`` (N,3) m before and after, ``hash.cloth`` (the inputs' digest);
    info: vertices, stepper settings, the StepReport (Newton and CG iterations) and the step's
    wall time (s; the first step compiles)."""
    from dataclasses import asdict

    from pica_ti.bench.methods import METHODS, make_method

    m, s0 = setup.models[0], setup.initial[0]
    f0, f1 = setup.frames[0], setup.frames[1]
    st = make_method(CLOTH_METHOD)
    t0 = time.perf_counter()
    new = st.step(m, s0, f0, f1, setup.dt)
    seconds = time.perf_counter() - t0
    arrays = {"cloth.x0": s0.x.copy(), "cloth.x": new.x.copy(),
              "hash.cloth": np.array(digest([s0.x, s0.v, m.rest, m.faces, m.pinned, m.skin_weights, f0.vertices,
                                             f1.vertices, f0.transforms, f1.transforms, np.float64(setup.dt)]))}
    info = {"size": size, "vertices": int(m.num_vertices), "stepper": CLOTH_METHOD,
            "setting": METHODS[CLOTH_METHOD].label, "report": asdict(st.report), "first_step_s": round(seconds, 3)}
    return arrays, info


#: what an inputs file holds (see :func:`build_inputs`); bumped when that changes
INPUTS_VERSION = 1


def build_inputs(quick: bool = False, cloth_frames: int | None = None) -> dict:
    """Everything the probes take from the scene, made here (needs the Anny body model, no
    Taichi): ``splat`` (Gaussians, image size), ``mesh`` (:func:`pica_ti.bench.splat.case_mesh`:
    vertices (V,3) m, faces, face parts, camera), ``cloth_size``, ``frames`` (the timed cloth
    rollouts' length, >= 4) and ``setup`` (the cloth benchmark's prepared scene of that
    length: models, body frames, initial state)."""
    from pica_ti.bench.cloth import SIZES, skirt_walk_setup
    from pica_ti.bench.splat import TARGET_GAUSSIANS, TARGET_SIZE, case_mesh

    plan = QUICK if quick else FULL
    frames = cloth_frames if cloth_frames is not None else plan["cloth_frames"]
    if frames < 4:
        raise PicaError(f"--cloth-frames must be >= 4 (the one-frame errors start at frame 2), got {frames}")
    gaussians, size = plan["splat"] or (TARGET_GAUSSIANS, TARGET_SIZE)
    return {"version": INPUTS_VERSION, "quick": quick, "splat": (gaussians, size), "mesh": case_mesh(gaussians),
            "cloth_size": plan["cloth"], "frames": frames,
            "setup": skirt_walk_setup(SIZES[plan["cloth"]], frames, 30.0)}


def write_inputs(path: str | os.PathLike, quick: bool = False, cloth_frames: int | None = None) -> Path:
    """:func:`build_inputs`, written to ``path`` atomically (an xz-compressed pickle: about 1.4
    MB full, the 5k skirt's skinning weights being mostly zeros). Returns the path."""
    data = build_inputs(quick, cloth_frames)
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(lzma.compress(pickle.dumps(data, protocol=pickle.HIGHEST_PROTOCOL)))
    return path


def read_inputs(path: str | os.PathLike) -> dict:
    """An inputs file of :func:`write_inputs` (a pickle: read only files you made);
    PicaError naming the file when it is missing or not one."""
    path = Path(path)
    try:
        data = pickle.loads(lzma.decompress(path.read_bytes()))
    except (OSError, lzma.LZMAError, pickle.UnpicklingError, EOFError, AttributeError, ImportError) as exc:
        why = f"{type(exc).__name__}: {exc}"
        raise PicaError(f"--inputs: {str(path)!r} is not a gpu_check inputs file ({why})") from None
    if not isinstance(data, dict) or data.get("version") != INPUTS_VERSION:
        raise PicaError(f"--inputs: {str(path)!r} is not a gpu_check inputs file of version {INPUTS_VERSION}; "
                        f"write it again with --write-inputs")
    return data


def probe(arch: str, inputs: str | os.PathLike, out: str | os.PathLike, timings: bool = True,
          cloth_settings: list[str] | None = None) -> None:
    """Run every check on Taichi's ``arch`` backend in this process (Taichi not started yet)
    from the inputs file ``inputs`` and write ``out`` (.npz, atomically): the arrays of
    :func:`splat_probe` and :func:`cloth_probe` and ``meta``, a JSON string (backend,
    versions, machine, the cloth step's report and, with ``timings``, the splatting row and
    the cloth benchmark's rows, ms). cloth_settings: the cloth benchmark's settings (name or
    label prefixes; [] all of them; None the plan's). BackendUnavailable before anything else
    when ``arch`` cannot start."""
    cfg = start_backend(arch)  # first: Taichi's banner is part of what it captures

    import taichi

    from pica_ti import runtime
    from pica_ti.bench.cloth import machine, run_cloth_benchmark
    from pica_ti.bench.methods import METHODS
    from pica_ti.bench.splat import target_summary, time_splat_case

    data = read_inputs(inputs)
    quick = data["quick"]
    plan = QUICK if quick else FULL
    gaussians, size = data["splat"]
    arrays, case = splat_probe(gaussians, size, data["mesh"])
    cloth_arrays, cloth_info = cloth_probe(data["setup"], data["cloth_size"])
    arrays.update(cloth_arrays)
    version = taichi.__version__  # a tuple in Taichi 1.7
    meta = {"arch": cfg.arch, "precision": cfg.precision,
            "taichi": ".".join(map(str, version)) if isinstance(version, tuple) else str(version),
            "threads": runtime.cpu_threads(), "machine": machine(), "quick": quick,
            "splat": {"gaussians": gaussians, "width": size, "height": size, "faces": int(len(case.F))},
            "cloth_step": cloth_info, "timings": None}
    if timings:
        row = time_splat_case(case, plan["reps"], reference=False)
        # the benchmark picks settings by prefix, and "classical" starts every classical name:
        # the plan's methods go by their full labels
        settings = cloth_settings if cloth_settings is not None else [METHODS[k].label for k in plan["cloth_methods"]]
        bench = run_cloth_benchmark(sizes=[data["cloth_size"]], settings=settings or None, frames=data["frames"],
                                    setups={data["cloth_size"]: data["setup"]})
        meta["timings"] = {
            "splat_row": row,
            # quick mode times a smaller case: no verdict against the target row's limits
            "splat_target": None if quick else target_summary(row),
            "cloth": bench,
        }
    arrays["meta"] = np.array(json.dumps(meta))
    with atomic_path(Path(out), suffix=".npz") as tmp:
        np.savez(tmp, **arrays)


def load_probe(path: str | os.PathLike) -> tuple[dict, dict]:
    """(meta, arrays) of a probe's .npz (see :func:`probe`)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays.pop("meta")))
    return meta, arrays


# ----------------------------------------------------------------------------- comparing
def rel_err(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(max |a - b| / max |b|, max |a - b|) over two arrays of one shape, b the baseline;
    inf for a shape mismatch or a non-finite value, and the absolute error alone where b is
    all zeros."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or not (np.isfinite(a).all() and np.isfinite(b).all()):
        return float("inf"), float("inf")
    if a.size == 0:
        return 0.0, 0.0
    diff = float(np.abs(a - b).max())
    scale = float(np.abs(b).max())
    return (diff / scale if scale > 0 else diff), diff


def finite_or_none(x: float):
    """x, or None where it is not finite (JSON has no infinity)."""
    return x if np.isfinite(x) else None


def compare(dev: dict, base: dict, rtol: float = SPLAT_RTOL, cloth_max_mm: float = CLOTH_MAX_MM,
            cloth_mean_mm: float = CLOTH_MEAN_MM) -> dict:
    """Hold two probes' arrays (see :func:`probe`) side by side, ``base`` the baseline.

    splat: per output image and per gradient the max relative error (max |a - b| / max |b|),
    the max absolute error and the number of elements over ``rtol`` (of max |b|), passing at
    max relative error <= ``rtol``; the number of pixels whose blended count differs, and per
    image the max relative error over the pixels whose count agrees (information, not tests:
    see :data:`SPLAT_RTOL`). cloth_step: the vertex distance after the step, max and mean in
    mm, passing at <= ``cloth_max_mm`` and <= ``cloth_mean_mm``. Both fail when the probes
    started from different inputs (their digests differ). "pass": all of them."""
    inputs = {k: bool(str(dev[f"hash.{k}"]) == str(base[f"hash.{k}"])) for k in ("splat", "cloth")}
    bl_a, bl_b = dev["splat.blended"], base["splat.blended"]
    same_count = bl_a == bl_b if bl_a.shape == bl_b.shape else None

    def entry(key, mask=None):
        a, b = dev[key], base[key]
        r, d = rel_err(a, b)
        scale = float(np.abs(b).max()) if b.size else 0.0
        # NaN counts as over: not (diff <= tolerance)
        over = int((~(np.abs(a.astype(np.float64) - b) <= rtol * scale)).sum()) if a.shape == b.shape else None
        e = {"max_rel_err": finite_or_none(r), "max_abs_err": finite_or_none(d), "max_abs": scale,
             "over_tolerance": over, "pass": bool(r <= rtol)}
        if mask is not None and a.shape[:mask.ndim] == mask.shape:
            m = mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim)) & np.ones(a.shape, bool)
            r_same = rel_err(np.where(m, a, b), b)[0]  # the differing pixels set equal
            e["max_rel_err_same_count"] = finite_or_none(r_same)
        return e

    outputs = {k.split(".", 1)[1]: entry(k, same_count) for k in sorted(base)
               if k.startswith("splat.") and k != "splat.blended"}
    grads = {k.split(".", 1)[1]: entry(k) for k in sorted(base) if k.startswith("grad.")}
    splat = {"tolerance_rel": rtol, "inputs_identical": inputs["splat"], "outputs": outputs, "gradients": grads,
             "blended_pixels_differing": None if same_count is None else int((~same_count).sum())}
    splat["pass"] = inputs["splat"] and all(e["pass"] for e in (*outputs.values(), *grads.values()))

    x, xb, x0 = dev["cloth.x"], base["cloth.x"], base["cloth.x0"]
    if x.shape == xb.shape and np.isfinite(x).all() and np.isfinite(xb).all():
        d = 1000.0 * np.linalg.norm(x - xb, axis=1)
        max_mm, mean_mm = float(d.max()), float(d.mean())
    else:
        max_mm = mean_mm = float("inf")
    cloth = {"tolerance_mm": {"max": cloth_max_mm, "mean": cloth_mean_mm}, "inputs_identical": inputs["cloth"],
             "max_mm": finite_or_none(max_mm), "mean_mm": finite_or_none(mean_mm),
             # the size of the step itself, for scale
             "step_displacement_max_mm": float(1000.0 * np.linalg.norm(xb - x0, axis=1).max())}
    cloth["pass"] = bool(inputs["cloth"] and max_mm <= cloth_max_mm and mean_mm <= cloth_mean_mm)
    return {"splat": splat, "cloth_step": cloth, "pass": bool(splat["pass"] and cloth["pass"])}


# ----------------------------------------------------------------------------- the parent
def card_name() -> dict:
    """The GPU's name and driver from nvidia-smi, else its name from torch.cuda, else None
    for both: {"card": str | None, "driver": str | None}."""
    try:
        r = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version", "--format=csv,noheader"],
                           capture_output=True, text=True, timeout=30)
        if r.returncode == 0 and r.stdout.strip():
            name, _, driver = r.stdout.strip().splitlines()[0].partition(",")
            return {"card": name.strip(), "driver": driver.strip() or None}
    except (OSError, subprocess.SubprocessError):
        pass  # no nvidia-smi here: ask torch
    try:
        import torch

        if torch.cuda.is_available():
            return {"card": torch.cuda.get_device_name(0), "driver": None}
    except Exception:  # noqa: BLE001 - a broken CUDA install means no card to name
        pass
    return {"card": None, "driver": None}


def child_env() -> dict:
    """This process's environment with this checkout's pica_ti first on the path (an editable
    install may point elsewhere) and no backend or precision setting (the probe sets both)."""
    import pica_ti

    env = dict(os.environ)
    root = str(Path(pica_ti.__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join([root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env.pop("PICA_TI_ARCH", None)
    env.pop("PICA_TI_PRECISION", None)
    return env


def run_probe(arch: str, inputs: Path, out: Path, timings: bool = True,
              cloth_settings: list[str] | None = None) -> Path:
    """Run :func:`probe` for ``arch`` on ``inputs`` in a child process (this interpreter)
    writing ``out``; BackendUnavailable when the backend cannot start, ProbeFailed when the
    child fails otherwise (its traceback is on stderr)."""
    err = out.with_suffix(".error.txt")
    cmd = [sys.executable, "-m", "pica_ti.bench.gpu_check", "probe", "--arch", arch, "--inputs", str(inputs),
           "--out", str(out), "--error-file", str(err)]
    if not timings:
        cmd.append("--no-timings")
    if cloth_settings is not None:
        cmd += ["--cloth-settings", ",".join(cloth_settings) or "all"]
    r = subprocess.run(cmd, env=child_env(), stdin=subprocess.DEVNULL)
    if r.returncode == EXIT_UNAVAILABLE and err.is_file():
        raise BackendUnavailable(err.read_text().strip())
    if r.returncode != 0 or not out.is_file():
        raise ProbeFailed(f"the {arch} probe failed (exit status {r.returncode}; its output is above)")
    return out


def run_check(out: str | os.PathLike, device: str = "cuda", baseline: str = "cpu", quick: bool = False,
              timings: bool = True, cloth_settings: list[str] | None = None, cloth_frames: int | None = None,
              keep: str | os.PathLike | None = None, inputs: str | os.PathLike | None = None) -> dict:
    """Probe ``device`` (first: where it cannot start, nothing else runs), then ``baseline``,
    compare them and write the report to ``out`` (.json, atomically); returns the report.
    inputs: an inputs file (:func:`write_inputs`; it fixes quick and cloth_frames), else one
    is made here (needs the Anny body model); keep: a folder to keep the probes' .npz files
    and the inputs in (default: a temporary one, removed). Nothing is written when a probe
    cannot run: BackendUnavailable, ProbeFailed, or PicaError for a bad argument (checked
    before any probe starts)."""
    import platform

    from pica_ti import runtime
    from pica_ti.io import atomic_write_json

    for arch in (device, baseline):
        if arch not in runtime.ARCHS:
            raise PicaError(f"unknown Taichi backend {arch!r} (expected one of {', '.join(runtime.ARCHS)})")
    out = Path(out)
    if out.is_dir():
        raise PicaError(f"--out: {str(out)!r} is a folder, expected a .json file")
    if not out.parent.is_dir():
        raise PicaError(f"--out: the folder {str(out.parent)!r} does not exist")
    if inputs is not None and (quick or cloth_frames is not None):
        raise PicaError("--quick and --cloth-frames come from the inputs file; give them to --write-inputs")
    if inputs is not None and not Path(inputs).is_file():
        raise PicaError(f"--inputs: {str(inputs)!r} is not a file")
    if cloth_frames is not None and cloth_frames < 4:
        raise PicaError(f"--cloth-frames must be >= 4 (the one-frame errors start at frame 2), got {cloth_frames}")
    if cloth_settings:
        from pica_ti.bench.cloth import chosen_methods

        if not chosen_methods(cloth_settings):
            raise PicaError(f"--cloth-settings: no cloth benchmark setting starts with {', '.join(cloth_settings)}")
    work = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="gpu_check."))
    work.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.perf_counter()
        if inputs is None:
            inputs = write_inputs(work / "inputs.pkl.xz", quick, cloth_frames)
        kw = dict(timings=timings, cloth_settings=cloth_settings)
        # two names even for cpu against cpu: each probe its own file
        paths = {"device": run_probe(device, Path(inputs), work / f"device_{device}.npz", **kw),
                 "baseline": run_probe(baseline, Path(inputs), work / f"baseline_{baseline}.npz", **kw)}
        metas, arrays = {}, {}
        for role, p in paths.items():
            metas[role], arrays[role] = load_probe(p)
        result = compare(arrays["device"], arrays["baseline"])
        dm, bm = metas["device"], metas["baseline"]
        report = {
            "device": device, "baseline": baseline, "quick": dm["quick"], "pass": result["pass"],
            **card_name(),
            "taichi": dm["taichi"], "precision": dm["precision"],
            # one host for both probes; which backend each ran is in "device" / "baseline"
            "machine": {k: v for k, v in bm["machine"].items() if k not in ("taichi", "taichi_arch", "precision")},
            "parent_python": platform.python_version(),
            "threads": {"device": dm["threads"], "baseline": bm["threads"]},
            "splat": {"case": dm["splat"], **result["splat"]},
            "cloth_step": {**{k: dm["cloth_step"][k] for k in ("size", "vertices", "stepper", "setting")},
                           **result["cloth_step"],
                           "reports": {"device": dm["cloth_step"]["report"], "baseline": bm["cloth_step"]["report"]},
                           "first_step_s": {"device": dm["cloth_step"]["first_step_s"],
                                            "baseline": bm["cloth_step"]["first_step_s"]}},
            "timings": {"device": dm["timings"], "baseline": bm["timings"]},
            "seconds": round(time.perf_counter() - t0, 1),
        }
        atomic_write_json(out, report)
        return report
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)


def summary_lines(report: dict) -> list[str]:
    """A few lines for the terminal: each check's worst error and verdict, and the timings."""
    s, c = report["splat"], report["cloth_step"]

    def fmt(x):
        return "n/a" if x is None else f"{x:.2e}"

    worst = max((e["max_rel_err"] if e["max_rel_err"] is not None else float("inf"))
                for e in (*s["outputs"].values(), *s["gradients"].values()))
    over = sum(e["over_tolerance"] or 0 for e in (*s["outputs"].values(), *s["gradients"].values()))
    lines = [f"{report['device']} vs {report['baseline']} ({report['card'] or 'no GPU named'}, "
             f"Taichi {report['taichi']}, {report['precision']})",
             f"splat {s['case']['width']}x{s['case']['height']}, {s['case']['gaussians']} Gaussians: worst relative "
             f"error {fmt(finite_or_none(worst))} (tolerance {s['tolerance_rel']:.0e}; {over} values over it, "
             f"{s['blended_pixels_differing']} pixels blending another count) {'pass' if s['pass'] else 'FAIL'}"]
    lines.append(f"cloth step {c['size']} ({c['vertices']} verts, {c['setting']}): max {fmt(c['max_mm'])} mm, "
                 f"mean {fmt(c['mean_mm'])} mm (tolerance {c['tolerance_mm']['max']} / {c['tolerance_mm']['mean']} mm) "
                 f"{'pass' if c['pass'] else 'FAIL'}")
    for role in ("device", "baseline"):
        t = report["timings"][role]
        if t is None:
            continue
        row = t["splat_row"]
        rows = ", ".join(f"{r['setting']} {r['ms_per_frame']:.0f}" for r in t["cloth"]["rows"])
        lines.append(f"{role} ({report[role]}): splat fwd {row['forward_ms']['min']:.1f} ms, fwd+bwd "
                     f"{row['forward_backward_ms']['min']:.1f} ms; cloth ms/frame: {rows}")
    return lines


def main(argv=None) -> int:
    """The child processes' entry: ``probe`` (see :func:`probe`; exit 0, or
    :data:`EXIT_UNAVAILABLE` with the reason in ``--error-file``, else on stderr)."""
    ap = argparse.ArgumentParser(prog="python -m pica_ti.bench.gpu_check")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("probe", help="run the checks on one backend, write an .npz")
    p.add_argument("--arch", required=True)
    p.add_argument("--inputs", required=True, help="an inputs file (tools/gpu_check.py --write-inputs)")
    p.add_argument("--out", required=True)
    p.add_argument("--no-timings", action="store_true")
    p.add_argument("--cloth-settings", help="comma-separated name or label prefixes, or 'all'")
    p.add_argument("--error-file")
    args = ap.parse_args(argv)
    settings = None
    if args.cloth_settings is not None:
        settings = [] if args.cloth_settings == "all" else args.cloth_settings.split(",")
    try:
        probe(args.arch, args.inputs, args.out, timings=not args.no_timings, cloth_settings=settings)
    except BackendUnavailable as e:
        if args.error_file:
            Path(args.error_file).write_text(str(e) + "\n")
        else:
            print(f"error: {e}", file=sys.stderr)
        return EXIT_UNAVAILABLE
    return 0


if __name__ == "__main__":
    sys.exit(main())
