"""Mesh-aligned Gaussians (PICA Eq. 4-6, after GaMeS) and 3DGS PLY export.

Each face i with vertices p_i1, p_i2, p_i3 and centroid p_i0 carries K_i Gaussians at fixed
barycentric anchors b (Eq. 4: x = sum_j b_j p_ij + delta n_i, delta a learnable normal offset).
The rotation's columns are the face frame (Eq. 5): r1 = n_i, r2 = (p_i1 - p_i0)/|p_i1 - p_i0|,
r3 = r1 x r2; the scales (Eq. 6) are [eps, |p_i1 - p_i0| s2, |p_i2 - p_i0| s3] with learnable
s2, s3 per Gaussian and a small constant eps along the normal. Everything is torch, so
gradients reach the vertex positions through the renderer.

K_i follows from the face's projected area at the target cameras (:func:`gaussians_per_face`),
capped at the paper's 13.
"""
from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pica_ti.errors import PicaError
from pica_ti.io import atomic_write_bytes

K_MAX = 13                  # Gaussians per face in the paper
DEFAULT_EPS = 1e-5          # m, normal-direction scale
DEFAULT_PX_PER_GAUSSIAN = 4.0
SH_C0 = 0.28209479177387814  # degree-0 spherical-harmonic constant used by 3DGS PLY files


# ----------------------------------------------------------------------------- anchors
@functools.lru_cache(maxsize=None)
def _anchors(k: int) -> np.ndarray:
    if k == 1:
        return np.full((1, 3), 1.0 / 3.0)
    # Lloyd relaxation on a dense, fixed sample of the reference triangle (deterministic)
    n = 60
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    keep = i + j <= n
    samples = np.stack([i[keep], j[keep]], 1).astype(np.float64) / n       # (S,2) = (b2, b3)
    rng = np.random.default_rng(k)
    sites = samples[rng.choice(len(samples), k, replace=False)]
    for _ in range(60):
        owner = np.argmin(((samples[:, None, :] - sites[None]) ** 2).sum(-1), 1)
        for s in range(k):
            pts = samples[owner == s]
            if len(pts):
                sites[s] = pts.mean(0)
    b = np.column_stack([1.0 - sites.sum(1), sites])
    return b[np.lexsort((b[:, 2], b[:, 1]))]


def anchor_barycentrics(k: int) -> np.ndarray:
    """(k,3) barycentric coordinates spread evenly over a triangle (centroidal Voronoi
    points of the reference triangle; k = 1 is the centroid). 1 <= k <= 13."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= K_MAX:
        raise PicaError(f"k: expected an integer number of Gaussians per face in 1..{K_MAX}, got {k!r}")
    return _anchors(int(k)).copy()


def gaussians_per_face(vertices: np.ndarray, faces: np.ndarray, cameras, px_per_gaussian: float = DEFAULT_PX_PER_GAUSSIAN,
                       k_max: int = K_MAX) -> np.ndarray:
    """K per face (F,) int: ceil(projected area / px_per_gaussian) at the largest it appears
    in any camera (pixels^2 at the cameras' resolution), clipped to [1, k_max].

    vertices (V,3) m; faces (F,3) int; cameras: Camera or list (pica_ti.cameras). Faces
    behind a camera count as zero area there (no occlusion test)."""
    from pica_ti.splat.render import pack_cameras

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
        raise PicaError(f"vertices: expected finite (V,3), got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= len(v))):
        raise PicaError(f"faces: expected (F,3) indices into {len(v)} vertices")
    if not (px_per_gaussian > 0) or not 1 <= k_max <= K_MAX:
        raise PicaError(f"px_per_gaussian must be > 0 and k_max in 1..{K_MAX}, got {px_per_gaussian}, {k_max}")
    cams = pack_cameras(cameras)
    area = np.zeros(len(f))
    for view, intr in zip(cams.view.numpy(), cams.intr.numpy()):
        R, t = view[:9].reshape(3, 3), view[9:]
        x = v @ R.T + t
        z = x[:, 2]
        zs = np.where(z > 1e-6, z, 1.0)
        uv = np.stack([intr[0] * x[:, 0] / zs + intr[2], intr[1] * x[:, 1] / zs + intr[3]], 1)
        a, b, c = uv[f[:, 0]], uv[f[:, 1]], uv[f[:, 2]]
        ar = 0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
        ar[(z[f] <= 1e-6).any(1)] = 0.0
        area = np.maximum(area, ar)
    return np.clip(np.ceil(area / px_per_gaussian), 1, k_max).astype(np.int64)


# ----------------------------------------------------------------------------- layout
@dataclass
class MeshGaussians:
    """Which face each Gaussian sits on and where. face (G,) int64, bary (G,3) float64; the
    learnable per-Gaussian parameters live with the caller (see :meth:`init_params`)."""

    face: torch.Tensor
    bary: torch.Tensor
    num_faces: int

    @staticmethod
    def build(k_per_face) -> "MeshGaussians":
        """Layout from K per face (F,) ints in 1..13: face-major, anchors of
        :func:`anchor_barycentrics`."""
        k = np.asarray(k_per_face)
        if k.ndim != 1 or not np.issubdtype(k.dtype, np.integer) or (k.size and (k.min() < 1 or k.max() > K_MAX)):
            raise PicaError(f"k_per_face: expected (F,) integers in 1..{K_MAX}")
        face = np.repeat(np.arange(len(k)), k)
        bary = np.concatenate([_anchors(int(x)) for x in k]) if len(k) else np.zeros((0, 3))
        return MeshGaussians(torch.from_numpy(face), torch.from_numpy(bary), len(k))

    @property
    def count(self) -> int:
        return int(self.face.shape[0])

    def k_per_face(self) -> np.ndarray:
        """(F,) Gaussians per face."""
        return np.bincount(self.face.numpy(), minlength=self.num_faces)

    def init_params(self, dtype=torch.float32, spread: float = 0.6) -> dict:
        """Starting values: s2 = s3 = spread / sqrt(K_face) (so a face's K Gaussians about
        cover it), delta = 0. Returns dict of (G,) tensors s2, s3, delta."""
        k = torch.from_numpy(self.k_per_face()).to(dtype)[self.face]
        s = spread / k.sqrt()
        return {"s2": s.clone(), "s3": s.clone(), "delta": torch.zeros_like(s)}


def _safe_normalize(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-20)


def mesh_gaussians(vertices: torch.Tensor, faces: torch.Tensor, layout: MeshGaussians, s2: torch.Tensor,
                   s3: torch.Tensor, delta: torch.Tensor | None = None, eps: float = DEFAULT_EPS):
    """Eq. 4-6: (means (G,3) m, scales (G,3) m, rotmats (G,3,3) columns [n, r2, r3]).

    vertices (V,3) m (differentiable); faces (F,3) int; s2, s3 (G,) dimensionless; delta (G,)
    m normal offset (default 0); eps m, the normal scale."""
    if not isinstance(vertices, torch.Tensor) or vertices.dim() != 2 or vertices.shape[1] != 3:
        raise PicaError(f"vertices: expected a (V,3) tensor, got {getattr(vertices, 'shape', type(vertices))}")
    faces = torch.as_tensor(faces, dtype=torch.int64)
    if faces.shape != (layout.num_faces, 3):
        raise PicaError(f"faces: expected shape ({layout.num_faces}, 3) for this layout, got {tuple(faces.shape)}")
    G = layout.count
    for name, x in (("s2", s2), ("s3", s3)) + ((("delta", delta),) if delta is not None else ()):
        if not isinstance(x, torch.Tensor) or x.shape != (G,):
            raise PicaError(f"{name}: expected a ({G},) tensor, got {getattr(x, 'shape', type(x))}")
    if not eps > 0:
        raise PicaError(f"eps: expected a positive normal scale in metres, got {eps!r}")
    dt = vertices.dtype
    tri = vertices[faces[layout.face]]                      # (G,3,3): vertex j in row j
    p1, p2, p3 = tri[:, 0], tri[:, 1], tri[:, 2]
    p0 = tri.mean(1)
    n = _safe_normalize(torch.cross(p2 - p1, p3 - p1, dim=1))
    e1, e2 = p1 - p0, p2 - p0
    l1, l2 = e1.norm(dim=1), e2.norm(dim=1)
    r2 = e1 / l1.clamp_min(1e-20)[:, None]
    r3 = torch.cross(n, r2, dim=1)
    means = (layout.bary.to(dt)[:, :, None] * tri).sum(1)
    if delta is not None:
        means = means + delta[:, None] * n
    scales = torch.stack([torch.full_like(l1, eps), l1 * s2, l2 * s3], 1)
    rotmats = torch.stack([n, r2, r3], 2)
    return means, scales, rotmats


# ----------------------------------------------------------------------------- PLY
PLY_FIELDS = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(45)]
              + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """(N,3,3) rotation matrices -> (N,4) unit quaternions wxyz with w >= 0."""
    R = np.asarray(R, np.float64)
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    cand = np.stack([1 + tr, 1 + 2 * R[:, 0, 0] - tr, 1 + 2 * R[:, 1, 1] - tr, 1 + 2 * R[:, 2, 2] - tr], 1)
    big = np.argmax(cand, 1)
    q = np.empty((len(R), 4))
    s = np.sqrt(np.maximum(cand[np.arange(len(R)), big], 1e-300)) * 2  # 4 * |component|
    for k in range(4):
        m = big == k
        Rm, sm = R[m], s[m]
        if k == 0:
            q[m] = np.stack([sm / 4, (Rm[:, 2, 1] - Rm[:, 1, 2]) / sm, (Rm[:, 0, 2] - Rm[:, 2, 0]) / sm,
                             (Rm[:, 1, 0] - Rm[:, 0, 1]) / sm], 1)
        elif k == 1:
            q[m] = np.stack([(Rm[:, 2, 1] - Rm[:, 1, 2]) / sm, sm / 4, (Rm[:, 0, 1] + Rm[:, 1, 0]) / sm,
                             (Rm[:, 0, 2] + Rm[:, 2, 0]) / sm], 1)
        elif k == 2:
            q[m] = np.stack([(Rm[:, 0, 2] - Rm[:, 2, 0]) / sm, (Rm[:, 0, 1] + Rm[:, 1, 0]) / sm, sm / 4,
                             (Rm[:, 1, 2] + Rm[:, 2, 1]) / sm], 1)
        else:
            q[m] = np.stack([(Rm[:, 1, 0] - Rm[:, 0, 1]) / sm, (Rm[:, 0, 2] + Rm[:, 2, 0]) / sm,
                             (Rm[:, 1, 2] + Rm[:, 2, 1]) / sm, sm / 4], 1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q


def write_3dgs_ply(path: str | os.PathLike, means, scales, rotmats, opacity_logits, colours) -> Path:
    """Write Gaussians as a binary little-endian 3DGS PLY (the field names of the reference
    implementation: x y z, nx ny nz, f_dc_0..2, f_rest_0..44 (zeros), opacity (logit),
    scale_0..2 (log metres), rot_0..3 (wxyz)), atomically.

    means (N,3) m; scales (N,3) m (> 0); rotmats (N,3,3); opacity_logits (N,); colours (N,3)
    RGB in [0,1] (stored as degree-0 SH, f_dc = (rgb - 0.5) / SH_C0)."""
    arrs = [np.asarray(torch.as_tensor(a).detach().cpu().double()) for a in (means, scales, rotmats, opacity_logits, colours)]
    means, scales, rotmats, logits, colours = arrs
    n = means.shape[0]
    for name, a, shape in (("means", means, (n, 3)), ("scales", scales, (n, 3)), ("rotmats", rotmats, (n, 3, 3)),
                           ("opacity_logits", logits, (n,)), ("colours", colours, (n, 3))):
        if a.shape != shape:
            raise PicaError(f"{name}: expected shape {shape}, got {a.shape}")
        if not np.isfinite(a).all():
            raise PicaError(f"{name}: has non-finite values")
    if (scales <= 0).any():
        raise PicaError("scales: must be positive to store their logarithm")
    data = np.zeros((n, len(PLY_FIELDS)), np.float32)
    data[:, 0:3] = means
    data[:, 6:9] = (colours - 0.5) / SH_C0
    data[:, 54] = logits
    data[:, 55:58] = np.log(scales)
    data[:, 58:62] = rotmat_to_quat(rotmats) if n else np.zeros((0, 4))
    header = "ply\nformat binary_little_endian 1.0\nelement vertex %d\n" % n
    header += "".join(f"property float {f}\n" for f in PLY_FIELDS) + "end_header\n"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, header.encode("ascii") + data.astype("<f4").tobytes())
    return path


def read_3dgs_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a binary little-endian PLY of float vertex properties: {field name: (N,) float32}."""
    raw = Path(path).read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    lines = raw[:end].decode("ascii").splitlines()
    if lines[0] != "ply" or lines[1] != "format binary_little_endian 1.0":
        raise PicaError(f"{path}: not a binary little-endian PLY")
    n = next(int(line.split()[2]) for line in lines if line.startswith("element vertex"))
    names = [line.split()[2] for line in lines if line.startswith("property float")]
    data = np.frombuffer(raw[end:end + 4 * n * len(names)], "<f4").reshape(n, len(names))
    return {k: data[:, i] for i, k in enumerate(names)}
