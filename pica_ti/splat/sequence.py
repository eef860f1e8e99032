"""Rendering a simulated sequence with mesh-aligned Gaussians: PNG frames, one MP4 per camera,
a 3DGS PLY of one frame, and a summary (what tools/render.py writes).

Gaussians sit on the body (part 0, label 0) and garments (label 1) with K per face from the
faces' projected size in the first frame (at most 13), coloured by a procedural texture fixed
to the surface and shaded by one directional light.
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from pica_ti import runtime
from pica_ti.cameras import ring_cameras
from pica_ti.io import atomic_write_json, write_png
from pica_ti.mesh.topology import face_normals
from pica_ti.splat.gaussians import MeshGaussians, gaussians_per_face, mesh_gaussians, write_3dgs_ply
from pica_ti.splat.render import render

LIGHT = np.array([0.35, 0.8, 0.5]) / np.linalg.norm([0.35, 0.8, 0.5])
GARMENT_HUES = [(0.20, 0.36, 0.80), (0.78, 0.22, 0.22), (0.22, 0.62, 0.32), (0.85, 0.65, 0.15)]
OPACITY_LOGIT = 4.0


def procedural_albedo(points: np.ndarray, label_part: np.ndarray) -> np.ndarray:
    """RGB albedo in [0,1] (G,3) at rest positions points (G,3) m of Gaussians on part
    label_part (G,) (0 body, 1.. garments): skin with a 10 cm 3D checker on the body,
    horizontal 5 cm stripes in a per-garment hue on garments."""
    p = np.asarray(points, np.float64)
    part = np.asarray(label_part)
    out = np.empty((len(p), 3))
    body = part == 0
    cell = np.floor(p[body] / 0.10).astype(np.int64).sum(1) % 2
    out[body] = np.array([0.86, 0.68, 0.56]) * (0.88 + 0.24 * cell[:, None])
    for k in np.unique(part[~body]):
        m = part == k
        stripe = (np.floor(p[m, 1] / 0.05).astype(np.int64) % 2)[:, None]
        out[m] = np.array(GARMENT_HUES[(int(k) - 1) % len(GARMENT_HUES)]) * (0.6 + 0.4 * stripe)
    return np.clip(out, 0, 1)


def sequence_cameras(scene, rest: np.ndarray, size: tuple[int, int] | None = None) -> list:
    """The scene's cameras (or a ring of 4 around the mesh rest (N,3) m), resized to ``size``
    (W, H) pixels when given, each validated."""
    cams = scene.build_cameras()
    if not cams:
        lo, hi = rest.min(0), rest.max(0)
        c = 0.5 * (lo + hi)
        extent = float((hi - lo).max())
        cams = ring_cameras(4, 1.6 * extent + 1.0, float(c[1]), tuple(float(x) for x in c), 256, 256, 45.0)
    if size is not None:
        cams = [cam.resized(*size) for cam in cams]
    for i, cam in enumerate(cams):
        cam.validate(f"camera {i}")
    return cams


def render_sequence(X, faces, part, names, cams, frames, ply_frame, out: Path, fps, px_per_gaussian,
                    progress=True) -> dict:
    """Render ``frames`` of positions X (T,N,3) with faces (F,3), face part ids (F,) from
    every camera (``cams``, one image size) with the part ``names``; write
    ``out/frames/camCC_TTTT.png``, one ``camCC.mp4`` per camera at ``fps``, the 3DGS PLY of
    ``ply_frame`` (None: none) and ``render.json``; returns the render.json summary."""
    import cv2

    cfg = runtime.ensure()
    dt = cfg.torch_dtype
    lay = MeshGaussians.build(gaussians_per_face(X[0], faces, cams, px_per_gaussian))
    gpart = part[lay.face.numpy()]
    F = torch.as_tensor(np.asarray(faces, np.int64))
    params = {k: v.to(dt) for k, v in lay.init_params(torch.float64).items()}
    rest_means, _, _ = mesh_gaussians(torch.as_tensor(X[0], dtype=torch.float64), F, lay,
                                      params["s2"].double(), params["s3"].double())
    albedo = procedural_albedo(rest_means.numpy(), gpart)
    labels = torch.as_tensor((gpart > 0).astype(np.float64), dtype=dt)
    logits = torch.full((lay.count,), OPACITY_LOGIT, dtype=dt)
    bg = torch.full((3,), 1.0, dtype=dt)
    W, H = cams[0].width, cams[0].height

    out.mkdir(parents=True, exist_ok=True)
    (out / "frames").mkdir(exist_ok=True)
    writers, tmp_videos = [], []
    for c in range(len(cams)):
        fd, tmp = tempfile.mkstemp(dir=out, prefix=f".cam{c:02d}.", suffix=".mp4")
        os.close(fd)
        w = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (W, H))
        if not w.isOpened():
            raise RuntimeError("OpenCV could not open an MP4 writer (mp4v)")
        writers.append(w)
        tmp_videos.append(tmp)
    t_render = []
    try:
        for t in tqdm(frames, desc="render", unit="frame", disable=not progress):
            V = torch.as_tensor(X[t], dtype=dt)
            with torch.no_grad():
                means, scales, rot = mesh_gaussians(V, F, lay, params["s2"], params["s3"])
                n = face_normals(X[t], faces)[lay.face.numpy()]
                shade = 0.35 + 0.65 * np.abs(n @ LIGHT)
                colours = torch.as_tensor(albedo * shade[:, None], dtype=dt)
                t0 = time.perf_counter()
                img = render(means, scales, logits, colours, cams, rotmats=rot, labels=labels, background=bg)
                t_render.append(time.perf_counter() - t0)
            rgb = (img.colour.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
            for c in range(len(cams)):
                write_png(out / "frames" / f"cam{c:02d}_{t:04d}.png", rgb[c])
                writers[c].write(np.ascontiguousarray(rgb[c][..., ::-1]))
            if t == ply_frame:
                write_3dgs_ply(out / f"gaussians_{t:04d}.ply", means, scales, rot, logits, albedo)
        for c, w in enumerate(writers):
            w.release()
            os.replace(tmp_videos[c], out / f"cam{c:02d}.mp4")
    finally:
        for w, tmp in zip(writers, tmp_videos):
            w.release()
            if os.path.exists(tmp):
                os.remove(tmp)
    if ply_frame is not None and ply_frame not in frames:
        V = torch.as_tensor(X[ply_frame], dtype=dt)
        with torch.no_grad():
            means, scales, rot = mesh_gaussians(V, F, lay, params["s2"], params["s3"])
        write_3dgs_ply(out / f"gaussians_{ply_frame:04d}.ply", means, scales, rot, logits, albedo)
    summary = {"frames": [frames.start, frames.stop], "cameras": len(cams), "width": W, "height": H,
               "gaussians": lay.count, "gaussians_per_part": {names[k]: int((gpart == k).sum()) for k in
                                                              range(len(names))},
               # all cameras of one frame; the first frame also compiles the kernels, so it is left out
               "ms_per_frame_render": 1e3 * float(np.mean(t_render[1:] if len(t_render) > 1 else t_render)),
               "fps": fps,
               "ply": None if ply_frame is None else f"gaussians_{ply_frame:04d}.ply", "precision": cfg.precision}
    atomic_write_json(out / "render.json", summary)
    print(f"rendered {len(frames)} frames x {len(cams)} cameras at {W}x{H}, {lay.count} Gaussians, "
          f"{summary['ms_per_frame_render']:.1f} ms/frame -> {out}")
    return summary
