"""A plain z-buffer triangle rasterizer (numpy), independent of the Gaussian splatter.

Synthetic subjects are rendered with it so that fitting is never graded by its own renderer.
Pixel (px, py) has its centre at (px + 0.5, py + 0.5) in the coordinates of K, as in the
splatter. :func:`rasterize` finds, per pixel, the nearest triangle and its perspective-correct
barycentrics; :func:`shade_meshes` turns that into an anti-aliased (supersampled) RGB image,
a coverage mask and a clothing-label mask with a solid texture and Lambertian light.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pica_ti.cameras import Camera
from pica_ti.errors import PicaError
from pica_ti.mesh.topology import vertex_normals

LIGHT = np.array([0.35, 0.8, 0.5]) / np.linalg.norm([0.35, 0.8, 0.5])
AMBIENT = 0.45
DIFFUSE = 0.55
_CHUNK = 3_000_000  # candidate (face, pixel) pairs per pass; bounds memory at about 300 MB


@dataclass
class Fragments:
    """Per pixel of an (H, W) image: face (H,W) int64 (-1 = empty), bary (H,W,3) float64
    perspective-correct barycentrics of that face's vertices, depth (H,W) camera z in metres
    (inf where empty)."""

    face: np.ndarray
    bary: np.ndarray
    depth: np.ndarray


def project(vertices: np.ndarray, camera: Camera, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (V,2) and camera z (V,) m of world points (V,3) m; ``scale``
    multiplies the image resolution (for supersampling)."""
    x = np.asarray(vertices, np.float64) @ np.asarray(camera.R, np.float64).T + np.asarray(camera.t, np.float64)
    z = x[:, 2]
    zs = np.where(np.abs(z) > 1e-12, z, 1e-12)
    K = np.asarray(camera.K, np.float64)
    u = (K[0, 0] * x[:, 0] / zs + K[0, 2]) * scale
    v = (K[1, 1] * x[:, 1] / zs + K[1, 2]) * scale
    return np.stack([u, v], 1), z


def rasterize(vertices: np.ndarray, faces: np.ndarray, camera: Camera, scale: int = 1,
              near: float = 0.01) -> Fragments:
    """Nearest triangle per pixel of ``camera`` at ``scale`` x its resolution.

    vertices (V,3) m world; faces (F,3) int; triangles with any vertex at camera z <= near
    (m) are dropped (no clipping). Both windings are drawn. A pixel belongs to a triangle when
    its centre lies inside or on an edge (ties go to the nearer depth)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
        raise PicaError(f"rasterize: vertices must be finite (V,3), got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= len(v))):
        raise PicaError(f"rasterize: faces must be (F,3) indices into {len(v)} vertices")
    W, H = int(camera.width) * scale, int(camera.height) * scale
    uv, z = project(v, camera, scale)
    zbuf = np.full(H * W, np.inf)
    fbuf = np.full(H * W, -1, np.int64)
    bbuf = np.zeros((H * W, 3))
    keep = (z[f] > near).all(1)
    fid = np.nonzero(keep)[0]
    if len(fid) == 0:
        return Fragments(fbuf.reshape(H, W), bbuf.reshape(H, W, 3), zbuf.reshape(H, W))
    tri = uv[f[fid]]                                   # (F',3,2)
    x0 = np.clip(np.ceil(tri[..., 0].min(1) - 0.5), 0, W).astype(np.int64)
    x1 = np.clip(np.floor(tri[..., 0].max(1) - 0.5), -1, W - 1).astype(np.int64)
    y0 = np.clip(np.ceil(tri[..., 1].min(1) - 0.5), 0, H).astype(np.int64)
    y1 = np.clip(np.floor(tri[..., 1].max(1) - 0.5), -1, H - 1).astype(np.int64)
    bw, bh = np.maximum(x1 - x0 + 1, 0), np.maximum(y1 - y0 + 1, 0)
    count = bw * bh
    csum = np.cumsum(count)
    start = 0
    while start < len(fid):
        # faces [start, stop) whose candidate pixels fit one chunk (at least one face)
        base = csum[start - 1] if start else 0
        stop = max(int(np.searchsorted(csum, base + _CHUNK, side="right")), start + 1)
        _raster_chunk(slice(start, stop), fid, f, tri, uv, z, x0, y0, bw, count, W, zbuf, fbuf, bbuf)
        start = stop
    return Fragments(fbuf.reshape(H, W), bbuf.reshape(H, W, 3), zbuf.reshape(H, W))


def _raster_chunk(sl, fid, f, tri, uv, z, x0, y0, bw, count, W, zbuf, fbuf, bbuf):
    cnt = count[sl]
    n = int(cnt.sum())
    if n == 0:
        return
    loc = np.repeat(np.arange(sl.start, sl.stop), cnt)          # index into fid
    off = np.arange(n) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    px = x0[loc] + off % bw[loc]
    py = y0[loc] + off // bw[loc]
    cx, cy = px + 0.5, py + 0.5
    a, b, c = tri[loc, 0], tri[loc, 1], tri[loc, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    w0 = (b[:, 0] - cx) * (c[:, 1] - cy) - (b[:, 1] - cy) * (c[:, 0] - cx)
    w1 = (c[:, 0] - cx) * (a[:, 1] - cy) - (c[:, 1] - cy) * (a[:, 0] - cx)
    ok = np.abs(area) > 1e-12
    sa = np.where(ok, area, 1.0)
    l0, l1 = w0 / sa, w1 / sa
    l2 = 1.0 - l0 - l1
    tol = -1e-9
    inside = ok & (l0 >= tol) & (l1 >= tol) & (l2 >= tol)
    if not inside.any():
        return
    loc, l0, l1, l2 = loc[inside], l0[inside], l1[inside], l2[inside]
    pix = py[inside] * W + px[inside]
    zf = z[f[fid[loc]]]                                        # (n,3)
    # perspective-correct: screen barycentrics weight 1/z
    q = np.stack([l0 / zf[:, 0], l1 / zf[:, 1], l2 / zf[:, 2]], 1)
    s = q.sum(1)
    depth = 1.0 / s
    bary = q / s[:, None]
    order = np.lexsort((depth, pix))
    pix, depth, bary, loc = pix[order], depth[order], bary[order], loc[order]
    first = np.ones(len(pix), bool)
    first[1:] = pix[1:] != pix[:-1]
    pix, depth, bary, loc = pix[first], depth[first], bary[first], loc[first]
    better = depth < zbuf[pix]
    pix = pix[better]
    zbuf[pix] = depth[better]
    fbuf[pix] = fid[loc[better]]
    bbuf[pix] = bary[better]


# ----------------------------------------------------------------------------- textures
def solid_texture(points: np.ndarray, part: np.ndarray) -> np.ndarray:
    """Albedo (N,3) in [0,1] at canonical (rest-pose) points (N,3) m of mesh part (N,) int
    (0 body, 1.. garments). Smooth on purpose (no hard edges): skin with a soft 3D cosine
    variation of 20 cm period on the body, soft 12 cm stripes and a 24 cm check on garments."""
    p = np.asarray(points, np.float64)
    part = np.asarray(part)
    out = np.empty((len(p), 3))
    body = part == 0
    if body.any():
        q = p[body]
        wave = np.cos(2 * np.pi * q[:, 0] / 0.2) * np.cos(2 * np.pi * q[:, 1] / 0.2) * np.cos(2 * np.pi * q[:, 2] / 0.2)
        out[body] = np.array([0.86, 0.66, 0.54]) * (0.9 + 0.1 * wave[:, None])
        feet = q[:, 1] < 0.08                     # dark shoes
        out[np.nonzero(body)[0][feet]] = np.array([0.18, 0.16, 0.15])
    hues = [np.array([0.20, 0.36, 0.80]), np.array([0.78, 0.22, 0.22]), np.array([0.22, 0.62, 0.32])]
    for k in np.unique(part[~body]):
        m = part == k
        q = p[m]
        stripe = 0.5 + 0.5 * np.cos(2 * np.pi * q[:, 1] / 0.12)
        ang = np.arctan2(q[:, 0], q[:, 2])
        check = 0.5 + 0.5 * np.cos(ang * 8)
        hue = hues[(int(k) - 1) % len(hues)]
        out[m] = hue * (0.55 + 0.3 * stripe[:, None]) + 0.15 * check[:, None]
    return np.clip(out, 0.0, 1.0)


@dataclass
class ShadedMesh:
    """One mesh to shade: posed vertices (V,3) m, faces (F,3), canonical vertices (V,3) m
    (where the solid texture is evaluated), part id (0 body, 1.. garment) and label (0 body,
    1 clothing)."""

    vertices: np.ndarray
    faces: np.ndarray
    canonical: np.ndarray
    part: int
    label: int


def shade_meshes(meshes: list[ShadedMesh], camera: Camera, supersample: int = 2,
                 background=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render ``meshes`` into ``camera``: (rgb (H,W,3), mask (H,W), label (H,W)) floats in
    [0,1], each the box average of supersample^2 samples per pixel. Colour is the solid
    texture times (AMBIENT + DIFFUSE |n . LIGHT|) (two-sided, so cloth insides are lit);
    mask is the covered fraction, label the fraction covered by clothing."""
    vs, fs, cs, parts, labels, ns = [], [], [], [], [], []
    off = 0
    for m in meshes:
        v = np.asarray(m.vertices, np.float64)
        vs.append(v)
        ns.append(vertex_normals(v, np.asarray(m.faces, np.int64)))
        fs.append(np.asarray(m.faces, np.int64) + off)
        cs.append(np.asarray(m.canonical, np.float64))
        parts.append(np.full(len(v), m.part))
        labels.append(np.full(len(v), float(m.label)))
        off += len(v)
    V, F, C = np.concatenate(vs), np.concatenate(fs), np.concatenate(cs)
    part, lab = np.concatenate(parts), np.concatenate(labels)
    normals = np.concatenate(ns)
    S = int(supersample)
    fr = rasterize(V, F, camera, scale=S)
    H, W = fr.face.shape
    hit = fr.face >= 0
    fi = fr.face[hit]
    b = fr.bary[hit]
    tri = F[fi]
    pc = (b[:, :, None] * C[tri]).sum(1)
    n = (b[:, :, None] * normals[tri]).sum(1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    albedo = solid_texture(pc, part[tri[:, 0]])
    light = AMBIENT + DIFFUSE * np.abs(n @ LIGHT)
    rgb = np.tile(np.asarray(background, np.float64), (H, W, 1))
    rgb[hit] = np.clip(albedo * light[:, None], 0, 1)
    mask = hit.astype(np.float64)
    label = np.zeros((H, W))
    label[hit] = lab[tri[:, 0]]

    def down(a):
        h, w = H // S, W // S
        return a.reshape(h, S, w, S, *a.shape[2:]).mean((1, 3))

    return down(rgb), down(mask), down(label)
