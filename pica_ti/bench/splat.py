"""Splatting benchmark: Taichi kernels vs the torch reference on mesh-aligned Gaussians.

:func:`run_splat_benchmark` renders the default scene's body and skirt (rest pose) covered
with mesh-aligned Gaussians (Eq. 4-6) from its front camera, for 10k, 50k and 200k Gaussians
(K per face spread evenly; the mesh is subdivided once for 200k) at 256x256 and 512x512,
and reports forward and forward+backward times, (pixel, Gaussian) pairs blended per second,
and the speed-up over :func:`pica_ti.splat.reference.render_reference` (``tile_cull=True``,
the fastest form of the reference; same result) on the same input in the same run.
"""
from __future__ import annotations

import os
import platform
import statistics
import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

TARGET_FWDBWD_MS = 100.0   # 256x256, 50k mesh-aligned Gaussians, forward + backward
TARGET_SPEEDUP = 20.0
#: the target row: image width = height (pixels) and Gaussian count
TARGET_SIZE, TARGET_GAUSSIANS = 256, 50_000


def _scene_mesh():
    """Rest-pose vertices (V,3), faces (F,3), face part (F,) (0 body, 1.. garments) of the
    default scene, and its first camera."""
    from pica_ti.sim.scene import load_scene

    scene = load_scene("default")
    body = scene.build_body()
    verts = [np.asarray(body.rest_vertices, np.float64).reshape(-1, 3)]
    faces = [np.asarray(body.faces, np.int64)]
    part = [np.zeros(len(faces[0]), np.int64)]
    off = len(verts[0])
    for i, g in enumerate(scene.build_garments()):
        verts.append(np.asarray(g.rest_vertices, np.float64).reshape(-1, 3))
        faces.append(np.asarray(g.faces, np.int64) + off)
        part.append(np.full(len(g.faces), i + 1))
        off += len(verts[-1])
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(part), scene.build_cameras()[0]


def _subdivide(v, f, part):
    """Midpoint subdivision (each face -> 4), keeping the face parts."""
    import trimesh

    v2, f2 = trimesh.remesh.subdivide(v, f)
    return v2, f2, np.repeat(part, 4)


def _k_per_face(n_faces: int, n: int, seed: int = 0) -> np.ndarray:
    """K per face summing to n, as even as possible (the extra ones on random faces), <= 13."""
    from pica_ti.splat.gaussians import K_MAX

    base, extra = divmod(n, n_faces)
    if base > K_MAX or (base == K_MAX and extra):
        raise ValueError(f"{n} Gaussians do not fit {n_faces} faces at <= {K_MAX} per face")
    k = np.full(n_faces, base, np.int64)
    k[np.random.default_rng(seed).permutation(n_faces)[:extra]] += 1
    if (k < 1).any():
        raise ValueError(f"{n} Gaussians are fewer than the {n_faces} faces")
    return k


def _resized(cam, size):
    from pica_ti.cameras import Camera

    K = cam.K.copy()
    K[0] *= size / cam.width
    K[1] *= size / cam.height
    return Camera(K, cam.R, cam.t, size, size)


def _load():
    return [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None


def _times(fn, reps: int) -> list[tuple[float, float]]:
    """[(wall ms, process CPU ms over all threads)] of ``reps`` calls."""
    out = []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        out.append((1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)))
    return out


def _stat(ts: list[tuple[float, float]]) -> dict:
    wall = [t[0] for t in ts]
    best = min(ts)
    return {"min": round(best[0], 3), "median": round(statistics.median(wall), 3), "reps": len(ts),
            "cpu_ms_of_min": round(best[1], 3)}


def _best(ts) -> float:
    return min(t[0] for t in ts)


@dataclass
class SplatCase:
    """One benchmark case: the default scene's mesh-aligned Gaussians seen by its front camera
    resized to ``size`` x ``size`` pixels, in the runtime precision.

    leaves: the render inputs as leaf tensors (gradients collect there), in
    :data:`LEAF_NAMES` order: means (N,3) m, scales (N,3) m, rotmats (N,3,3), opacity logits
    (N,), colours (N,3), labels (N,) (1 clothing, 0 body); weights: the fixed random loss
    weights per output (colour (1,H,W,3), alpha, label, depth (1,H,W)); V (V,3) m, F (F,3),
    layout and params: the mesh the Gaussians sit on, for the mesh-to-image timing."""

    gaussians: int
    size: int
    cam: object
    leaves: list
    weights: dict
    V: torch.Tensor
    F: torch.Tensor
    layout: object
    params: dict

    def forward(self, fn=None, **kw):
        """Render the leaves (``fn``: :func:`pica_ti.splat.render.render` unless given, e.g.
        the reference); a RenderOutput with (1,H,W[,3]) images."""
        from pica_ti.splat.render import render

        x = self.leaves
        return (fn or render)(x[0], x[1], x[3], x[4], self.cam, rotmats=x[2], labels=x[5], **kw)

    def loss(self, out) -> torch.Tensor:
        """The scalar the backward differentiates: the weighted sum of every output image."""
        return sum((getattr(out, k) * w).sum() for k, w in self.weights.items())

    def forward_backward(self, fn=None, **kw) -> None:
        """Forward, then backward into the leaves' ``.grad`` (cleared first)."""
        for x in self.leaves:
            x.grad = None
        self.loss(self.forward(fn, **kw)).backward()

    def mesh_forward_backward(self) -> None:
        """Mesh vertices -> Gaussians -> image -> loss -> gradient of the vertices (torch CPU
        for the mesh part, the kernels for the splatting)."""
        from pica_ti.splat.gaussians import mesh_gaussians
        from pica_ti.splat.render import render

        Vl = self.V.clone().requires_grad_(True)
        mm, ss, rr = mesh_gaussians(Vl, self.F, self.layout, self.params["s2"], self.params["s3"])
        x = self.leaves
        self.loss(render(mm, ss, x[3].detach(), x[4].detach(), self.cam, rotmats=rr, labels=x[5].detach())).backward()


#: the names of :attr:`SplatCase.leaves`, in order
LEAF_NAMES = ("means", "scales", "rotmats", "opacity_logits", "colours", "labels")


@lru_cache(maxsize=2)
def _mesh(fine: bool):
    if not fine:
        return _scene_mesh()
    v, f, p, cam = _mesh(False)
    return (*_subdivide(v, f, p), cam)


def case_mesh(gaussians: int):
    """The mesh a case of ``gaussians`` Gaussians sits on: the default scene's rest pose
    (vertices (V,3) m, faces (F,3), face part (F,): 0 body, 1.. garments) and front camera,
    subdivided once (each face -> 4) where more than 13 Gaussians a face would be needed."""
    return _mesh(gaussians > 13 * len(_mesh(False)[1]))


def splat_case(gaussians: int, size: int, mesh=None) -> SplatCase:
    """The benchmark's case of ``gaussians`` Gaussians at ``size`` x ``size`` pixels on
    ``mesh`` (default :func:`case_mesh`; e.g. a saved copy where the body model is not
    installed); the same numbers in every process (fixed seeds, made by torch on the CPU)."""
    from pica_ti import runtime
    from pica_ti.splat.gaussians import MeshGaussians, mesh_gaussians

    dt = runtime.ensure().torch_dtype
    v, f, part, cam0 = mesh if mesh is not None else case_mesh(gaussians)
    lay = MeshGaussians.build(_k_per_face(len(f), gaussians))
    prm = {k: x.to(dt) for k, x in lay.init_params(torch.float64).items()}
    V = torch.as_tensor(v, dtype=dt)
    F = torch.as_tensor(f)
    with torch.no_grad():
        means, scales, rot = mesh_gaussians(V, F, lay, prm["s2"], prm["s3"])
    g = torch.Generator().manual_seed(0)
    colours = torch.rand(gaussians, 3, generator=g, dtype=dt)
    logits = torch.full((gaussians,), 2.0, dtype=dt)
    labels = torch.as_tensor((part[lay.face.numpy()] > 0).astype(np.float64), dtype=dt)
    w = {k: torch.rand(s, generator=g, dtype=dt) for k, s in
         (("colour", (1, size, size, 3)), ("alpha", (1, size, size)), ("label", (1, size, size)),
          ("depth", (1, size, size)))}
    leaves = [x.clone().requires_grad_(True) for x in (means, scales, rot, logits, colours, labels)]
    return SplatCase(gaussians, size, _resized(cam0, size), leaves, w, V, F, lay, prm)


def time_splat_case(case: SplatCase, reps: int, reference: bool = True) -> dict:
    """The benchmark's row of ``case`` (see :func:`run_splat_benchmark` for the fields; times
    in ms); ``reference``: also time the torch reference and the speed-ups over it."""
    from pica_ti.splat.reference import render_reference

    out = case.forward()
    case.forward_backward()
    case.mesh_forward_backward()                                        # warm-up: compile
    t_f = _times(case.forward, reps)
    t_fb = _times(case.forward_backward, reps)
    t_mesh = _times(case.mesh_forward_backward, reps)
    blended = int(out.blended.sum())
    row = {
        "width": case.size, "height": case.size, "gaussians": case.gaussians, "faces": int(len(case.F)),
        "visible_pixels": int((out.alpha > 0).sum()),
        "pairs_blended": blended,
        "forward_ms": _stat(t_f), "forward_backward_ms": _stat(t_fb),
        "mesh_forward_backward_ms": _stat(t_mesh),
        "pairs_blended_per_s": round(blended / (_best(t_f) * 1e-3), 1),
    }
    if reference:
        case.forward_backward(render_reference, tile_cull=True)  # warm-up (the first call is much slower)
        ref_f = _best(_times(lambda: case.forward(render_reference, tile_cull=True), 1))
        ref_fb = _best(_times(lambda: case.forward_backward(render_reference, tile_cull=True), 1))
        row.update({
            "reference_forward_ms": round(ref_f, 1),
            "reference_forward_backward_ms": round(ref_fb, 1),
            "speedup_forward": round(ref_f / _best(t_f), 1),
            "speedup_forward_backward": round(ref_fb / _best(t_fb), 1),
        })
    return row


def target_summary(row: dict) -> dict:
    """The target verdict of the target row (:data:`TARGET_SIZE`, :data:`TARGET_GAUSSIANS`):
    its forward+backward ms against :data:`TARGET_FWDBWD_MS`, and its speed-up against
    :data:`TARGET_SPEEDUP` where the row timed the reference."""
    out = {
        "case": f"{TARGET_SIZE}x{TARGET_SIZE}, {TARGET_GAUSSIANS // 1000}k mesh-aligned Gaussians, forward+backward",
        "forward_backward_ms": row["forward_backward_ms"]["min"],
        "limit_ms": TARGET_FWDBWD_MS,
        "met_time": row["forward_backward_ms"]["min"] <= TARGET_FWDBWD_MS,
    }
    if "speedup_forward_backward" in row:
        out.update(speedup_forward_backward=row["speedup_forward_backward"], min_speedup=TARGET_SPEEDUP,
                   met_speedup=row["speedup_forward_backward"] >= TARGET_SPEEDUP)
    return out


def run_splat_benchmark(quick: bool) -> dict:
    """Benchmark the splatting kernels; returns a JSON-serialisable dict.

    quick: 256x256 only, 10k and 50k Gaussians, 3 timed repetitions; otherwise 256x256 and
    512x512, 10k / 50k / 200k, 7 repetitions. The reference is timed once per case after one
    warm-up call (it is slow).
    Times are wall-clock milliseconds after one warm-up call (kernels compiled); "min" is
    the figure to compare (the machine may be shared), "median" shows the spread, and
    "cpu_ms_of_min" the process CPU time (all threads) of the fastest call. The load average
    at the start and end is recorded, since other work on the machine slows every number."""
    from pica_ti import runtime

    cfg = runtime.ensure()
    load0 = _load()
    sizes = [256] if quick else [256, 512]
    counts = [10_000, 50_000] if quick else [10_000, 50_000, 200_000]
    reps = 3 if quick else 7
    cases = [time_splat_case(splat_case(n, size), reps) for n in counts for size in sizes]
    tgt = next(c for c in cases if c["width"] == TARGET_SIZE and c["gaussians"] == TARGET_GAUSSIANS)
    return {
        "machine": {"cpu_count": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                    "torch_threads": torch.get_num_threads(), "taichi_arch": cfg.arch,
                    "load_average_start": load0, "load_average_end": _load()},
        "precision": cfg.precision,
        "quick": quick,
        "reference": "pica_ti.splat.reference.render_reference(tile_cull=True), torch autograd backward",
        "scene": "default scene body + skirt, rest pose, front camera (3 m, 45 deg)",
        "cases": cases,
        "target": target_summary(tgt),
    }


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run_splat_benchmark("--full" not in sys.argv), indent=2))
