"""Reconstruction losses of PICA Eq. 10-15, torch, differentiable.

Images are (H,W,C) or (H,W) floats in [0,1]; meshes are vertices (V,3) m with faces (F,3).
The collision term (Eq. 15) is :func:`pica_ti.avatar.penalty.collision_penalty`.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import torch
import torch.nn.functional as F

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2


# ----------------------------------------------------------------------------- images
def mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over all entries (L_mse of Eq. 11; L_mask with alpha and mask)."""
    return ((pred - target) ** 2).mean()


def psnr(pred, target) -> float:
    """Peak signal-to-noise ratio in dB for images in [0,1] (inf when identical)."""
    m = float(mse(torch.as_tensor(pred, dtype=torch.float64), torch.as_tensor(target, dtype=torch.float64)))
    return math.inf if m == 0 else -10.0 * math.log10(m)


@functools.lru_cache(maxsize=8)
def _gauss_window(size: int, sigma: float) -> np.ndarray:
    x = np.arange(size) - (size - 1) / 2
    g = np.exp(-x ** 2 / (2 * sigma ** 2))
    return g / g.sum()


def ssim_map(pred: torch.Tensor, target: torch.Tensor, window: int = SSIM_WINDOW,
             sigma: float = SSIM_SIGMA) -> torch.Tensor:
    """Per-pixel SSIM (Wang et al. 2004, Gaussian window, valid region only) of (H,W,C) or
    (H,W) images in [0,1]; returns (H-window+1, W-window+1, C)."""
    if pred.dim() == 2:
        pred, target = pred[..., None], target[..., None]
    C = pred.shape[-1]
    g = torch.as_tensor(_gauss_window(window, sigma), dtype=pred.dtype, device=pred.device)
    kx = g.reshape(1, 1, 1, window).expand(C, 1, 1, window)
    ky = g.reshape(1, 1, window, 1).expand(C, 1, window, 1)
    x = pred.permute(2, 0, 1)[None]
    y = target.to(pred.dtype).permute(2, 0, 1)[None]

    def blur(a):  # the Gaussian window is separable: two 1-D passes, 2w instead of w^2 taps
        return F.conv2d(F.conv2d(a, kx, groups=C), ky, groups=C)

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    s = ((2 * mx * my + SSIM_C1) * (2 * sxy + SSIM_C2)) / ((mx * mx + my * my + SSIM_C1) * (sxx + syy + SSIM_C2))
    return s[0].permute(1, 2, 0)


def ssim(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two images (see :func:`ssim_map`); L_ssim = 1 - ssim."""
    return ssim_map(pred, target).mean()


def label_bce(label: torch.Tensor, target: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    """Binary cross-entropy of a rendered clothing label (H,W) in [0,1] (Eq. 12's L-hat)
    against the true label (H,W) in [0,1]; the prediction is clamped to [eps, 1-eps]."""
    p = label.clamp(eps, 1 - eps)
    t = target.to(p.dtype)
    return -(t * p.log() + (1 - t) * (1 - p).log()).mean()


def opacity_sparsity(logits: torch.Tensor) -> torch.Tensor:
    """Eq. 13 without lambda: mean of ln(o) + ln(1-o) with o = sigmoid(logits) (N,). Largest
    (-2 ln 2) at o = 0.5 and falling without bound towards o = 0 and 1, so minimising it pushes
    opacities to either end; computed from logits so it stays finite."""
    return -(F.softplus(-logits) + F.softplus(logits)).mean()


# ----------------------------------------------------------------------------- meshes
@functools.lru_cache(maxsize=16)
def _neighbours(faces_key: bytes, V: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    f = np.frombuffer(faces_key, np.int64).reshape(-1, 3)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, 1), axis=0)
    src = np.concatenate([e[:, 0], e[:, 1]])
    dst = np.concatenate([e[:, 1], e[:, 0]])
    deg = np.bincount(src, minlength=V).astype(np.float64)
    return torch.from_numpy(src), torch.from_numpy(dst), torch.from_numpy(deg)


def _faces_np(faces) -> np.ndarray:
    return np.ascontiguousarray(torch.as_tensor(faces).cpu().numpy().astype(np.int64))


def uniform_laplacian(vertices: torch.Tensor, faces) -> torch.Tensor:
    """(V,3): v_i - mean of v_i's edge neighbours (zero for isolated vertices)."""
    f = _faces_np(faces)
    V = vertices.shape[0]
    src, dst, deg = _neighbours(f.tobytes(), V)
    s = torch.zeros_like(vertices).index_add_(0, src, vertices[dst])
    d = deg.to(vertices.dtype)
    mean = s / d.clamp_min(1)[:, None]
    return torch.where(d[:, None] > 0, vertices - mean, torch.zeros_like(vertices))


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals, (T,V,3) or (V,3) like ``vertices``: the differentiable
    twin of :func:`pica_ti.mesh.topology.vertex_normals` (tests/test_losses.py pins the two)."""
    squeeze = vertices.dim() == 2
    v = vertices[None] if squeeze else vertices
    f = faces.long()
    fn = torch.cross(v[:, f[:, 1]] - v[:, f[:, 0]], v[:, f[:, 2]] - v[:, f[:, 0]], dim=-1)
    n = torch.zeros_like(v)
    for k in range(3):
        n = n.index_add(1, f[:, k], fn)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)
    return n[0] if squeeze else n


def laplacian_loss(vertices: torch.Tensor, faces, reference: torch.Tensor | None = None) -> torch.Tensor:
    """Laplacian smoothness (m^2), mean over vertices.

    Without ``reference``: mean of (L v . n)^2, the normal part of the uniform Laplacian
    (zero on any flat mesh, boundary included; in-plane irregularity is not penalised).
    With ``reference`` (V,3), a template: mean of |L v - L ref|^2, which penalises only the
    change of the template's local shape (zero under any translation of the template)."""
    L = uniform_laplacian(vertices, faces)
    if reference is not None:
        return ((L - uniform_laplacian(reference.to(vertices.dtype), faces)) ** 2).sum(1).mean()
    n = vertex_normals(vertices, torch.as_tensor(faces))
    return ((L * n).sum(1) ** 2).mean()


@functools.lru_cache(maxsize=16)
def _face_pairs(faces_key: bytes) -> torch.Tensor:
    f = np.frombuffer(faces_key, np.int64).reshape(-1, 3)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.sort(e, 1)
    fid = np.tile(np.arange(len(f)), 3)
    order = np.lexsort((e[:, 1], e[:, 0]))
    e, fid = e[order], fid[order]
    same = (e[1:] == e[:-1]).all(1)
    # interior edges shared by exactly two faces (non-manifold fans are skipped)
    i = np.nonzero(same)[0]
    ok = np.ones(len(i), bool)
    if len(i):
        ok &= ~np.isin(i, i + 1) & ~np.isin(i + 1, i)
    i = i[ok]
    return torch.from_numpy(np.stack([fid[i], fid[i + 1]], 1))


def normal_consistency(vertices: torch.Tensor, faces) -> torch.Tensor:
    """Mean over interior edges of 1 - cos(angle between the two faces' unit normals);
    0 for a flat (consistently oriented) mesh, 1 - cos(phi) for a hinge bent by phi."""
    f = torch.as_tensor(_faces_np(faces))
    pairs = _face_pairs(_faces_np(faces).tobytes())
    if len(pairs) == 0:
        return vertices.sum() * 0
    v = vertices
    n = torch.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]], dim=1)
    n = n / n.norm(dim=1, keepdim=True).clamp_min(1e-20)
    return (1 - (n[pairs[:, 0]] * n[pairs[:, 1]]).sum(1)).mean()


@functools.lru_cache(maxsize=8)
def _edges(faces_key: bytes) -> torch.Tensor:
    f = np.frombuffer(faces_key, np.int64).reshape(-1, 3)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return torch.from_numpy(np.unique(np.sort(e, 1), axis=0))


def edge_length_loss(vertices: torch.Tensor, faces, reference: torch.Tensor) -> torch.Tensor:
    """Mean over the mesh's edges of (|e| / |e_ref| - 1)^2: the edges' relative stretch or
    compression of ``vertices`` (V,3) against ``reference`` (V,3), a rest shape; zero under
    any rigid motion of the reference. A Laplacian against the reference sees a uniform
    shrinking only through the curvature and the border (m^2, small on a smooth garment).
    Dimensionless."""
    e = _edges(_faces_np(faces).tobytes())
    ref = reference.to(vertices.dtype)
    lr = (ref[e[:, 0]] - ref[e[:, 1]]).norm(dim=1).clamp_min(1e-12)
    lv = (vertices[e[:, 0]] - vertices[e[:, 1]]).norm(dim=1)
    return ((lv / lr - 1.0) ** 2).mean()


def distance_loss(vertices: torch.Tensor, init: torch.Tensor) -> torch.Tensor:
    """Mean squared distance (m^2) of vertices (V,3) from their initialisation (V,3)
    (L_distance of Eq. 14: keeps the body near the body model's fit)."""
    return ((vertices - init.to(vertices.dtype)) ** 2).sum(1).mean()


# ----------------------------------------------------------------------------- LPIPS (optional)
def load_perceptual(path) -> torch.nn.Module:
    """A perceptual metric (LPIPS) from a local TorchScript file: a module taking two
    (N,3,H,W) images in [-1,1] and returning (N,...) distances, e.g. the ``lpips`` package's
    model exported with ``torch.jit.trace``. Nothing is downloaded; a missing or unreadable
    file is a PicaError naming it."""
    from pathlib import Path

    from pica_ti.errors import PicaError

    p = Path(path)
    if not p.is_file():
        raise PicaError(f"--lpips-model: {str(p)!r} does not exist (LPIPS needs its weights on disk; "
                        "nothing is downloaded)")
    try:
        net = torch.jit.load(str(p), map_location="cpu")
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        raise PicaError(f"--lpips-model: {str(p)!r} is not a TorchScript module ({e})") from None
    net.eval()
    for q in net.parameters():
        q.requires_grad_(False)
    return net


def perceptual(net: torch.nn.Module, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean perceptual distance of (H,W,3) images in [0,1] under ``net`` (see load_perceptual)."""
    a = pred.permute(2, 0, 1)[None] * 2 - 1
    b = target.to(pred.dtype).permute(2, 0, 1)[None] * 2 - 1
    return net(a, b).mean()
