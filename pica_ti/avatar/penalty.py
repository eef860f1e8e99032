"""The body-collision loss of the fit (paper Eq. 15) as a differentiable torch function over the
Taichi body collider (:class:`pica_ti.kernels.collision.BodyCollider`)."""
from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np
import torch

from pica_ti.errors import MeshError, PicaError
from pica_ti.kernels.collision import BodyCollider, checked_points, checked_scalar, to_numpy_array


def _as_tensor(name: str, a) -> torch.Tensor:
    if isinstance(a, torch.Tensor):
        t = a
    else:
        t = torch.as_tensor(to_numpy_array(name, a))
    if t.ndim != 2 or t.shape[1] != 3:
        raise PicaError(f"{name}: expected an (N,3) tensor of coordinates in metres, got shape {tuple(t.shape)}")
    if not t.is_floating_point():
        raise PicaError(f"{name}: expected a floating-point tensor, got dtype {t.dtype}")
    return t


class CollisionPenalty(torch.autograd.Function):
    """Differentiable cubic body-collision penalty (paper Eq. 15 form).

    ``forward(ctx, cloth_x (N,3), body_v (V,3), collider, eps, kappa, radius, mean)``: updates
    ``collider`` with ``body_v``, queries the nearest body points of ``cloth_x`` within
    ``radius`` (m) and returns the scalar
    ``E = kappa * sum_i max(eps - (x_i - p_i).n_i, 0)^3`` (divided by N when ``mean``), where
    ``p_i = sum_k bary_ik * body_v[face_ik]`` and ``n_i`` is the query's interpolated normal.
    The query itself (face, barycentrics, normal) is not differentiated: ``backward`` holds
    ``face``, ``bary`` and ``n_i`` fixed and returns
    ``dE/dx_i = -3 kappa gap_i^2 n_i`` and ``dE/dbody_v[face_ik] += 3 kappa gap_i^2 bary_ik n_i``
    (scaled by 1/N when ``mean``); None for the other arguments. Energy and gradients are
    evaluated in torch in ``cloth_x``'s dtype.
    """

    @staticmethod
    def forward(ctx, cloth_x, body_v, collider, eps, kappa, radius, mean):
        if not isinstance(collider, BodyCollider):
            raise PicaError(f"collider: expected a BodyCollider, got {type(collider).__name__}")
        x = _as_tensor("cloth_x", cloth_x)
        bv = _as_tensor("body_v", body_v)
        e = checked_scalar("eps", eps, nonneg=True)
        k = checked_scalar("kappa", kappa, nonneg=True)
        r = checked_scalar("radius", radius, positive=True)
        if bv.shape[0] != collider.num_vertices:
            raise PicaError(f"body_v: expected {collider.num_vertices} rows (the collider's vertices), "
                            f"got {bv.shape[0]}")
        xd = x.detach()
        bd = bv.detach().to(x.dtype)
        pts = checked_points("cloth_x", xd)
        collider.update(checked_points("body_v", bv.detach(), rows=collider.num_vertices))
        res = collider.query(pts, r)
        face = torch.from_numpy(res["face"])
        idx = torch.nonzero(face >= 0).squeeze(1)
        tri = torch.from_numpy(collider.faces.astype(np.int64))[face[idx]]
        bary = torch.from_numpy(res["bary"]).to(x.dtype)[idx].to(x.device)
        bary = bary / bary.sum(dim=1, keepdim=True)  # exact partition of unity in x's dtype
        nrm = torch.from_numpy(res["normal"]).to(x.dtype)[idx].to(x.device)
        tri = tri.to(x.device)
        idx = idx.to(x.device)
        p = (bary[:, :, None] * bd[tri]).sum(dim=1)
        gap = e - ((xd[idx] - p) * nrm).sum(dim=1)
        pos = gap > 0
        idx, tri, bary, nrm, gap = idx[pos], tri[pos], bary[pos], nrm[pos], gap[pos]
        scale = 1.0 / max(x.shape[0], 1) if mean else 1.0
        energy = (k * scale) * (gap ** 3).sum()
        ctx.save_for_backward(idx, tri, bary, nrm, gap)
        ctx.kappa_scale = k * scale
        ctx.x_meta = (x.shape, x.dtype)
        ctx.v_meta = (bv.shape, bv.dtype)
        return energy

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        idx, tri, bary, nrm, gap = ctx.saved_tensors
        w = (3.0 * ctx.kappa_scale) * grad_out.to(gap.dtype) * gap ** 2  # dE/dgap
        gx = gv = None
        if ctx.needs_input_grad[0]:
            shape, dtype = ctx.x_meta
            gx = torch.zeros(shape, dtype=gap.dtype, device=gap.device)
            gx[idx] = -w[:, None] * nrm
            gx = gx.to(dtype)
        if ctx.needs_input_grad[1]:
            shape, dtype = ctx.v_meta
            gv = torch.zeros(shape, dtype=gap.dtype, device=gap.device)
            contrib = bary[:, :, None] * (w[:, None] * nrm)[:, None, :]
            gv.index_add_(0, tri.reshape(-1), contrib.reshape(-1, 3))
            gv = gv.to(dtype)
        return gx, gv, None, None, None, None, None


#: body colliders of the last few face arrays, keyed by vertex count and a hash of the faces
COLLIDER_CACHE: OrderedDict = OrderedDict()
COLLIDER_CACHE_SIZE = 4


def _collider_for(body_faces, num_vertices: int) -> BodyCollider:
    f = to_numpy_array("body_faces", body_faces)
    if f.ndim != 2 or f.shape[1] != 3 or f.dtype.kind not in "iu":
        raise MeshError(f"body_faces: expected an (F,3) integer array, got shape {tuple(f.shape)} dtype {f.dtype}")
    f = np.ascontiguousarray(f, dtype=np.int64)
    key = (num_vertices, f.shape, hashlib.blake2b(f.tobytes(), digest_size=16).digest())
    col = COLLIDER_CACHE.get(key)
    if col is None:
        col = BodyCollider(f, num_vertices)
        COLLIDER_CACHE[key] = col
        while len(COLLIDER_CACHE) > COLLIDER_CACHE_SIZE:
            COLLIDER_CACHE.popitem(last=False)
    else:
        COLLIDER_CACHE.move_to_end(key)
    return col


def collision_penalty(cloth_x, body_v, body_faces, eps=0.002, kappa=1.0, radius=0.05, mean=True) -> torch.Tensor:
    """Body-collision loss ``kappa/n * sum_i max(eps - (x_i - p_i).n_i, 0)^3`` (paper Eq. 15).

    ``cloth_x`` (N,3) and ``body_v`` (V,3) tensors (m), ``body_faces`` (F,3) integer; ``eps``
    (m) the contact offset, ``kappa`` the weight, ``radius`` (m) the contact search radius,
    ``mean`` divides by N (else the plain sum). Differentiable w.r.t. ``cloth_x`` and
    ``body_v`` as described in :class:`CollisionPenalty`. A :class:`BodyCollider` per face
    array is built once and cached (the last few topologies).
    """
    x = _as_tensor("cloth_x", cloth_x)
    bv = _as_tensor("body_v", body_v)
    checked_scalar("eps", eps, nonneg=True)
    checked_scalar("kappa", kappa, nonneg=True)
    checked_scalar("radius", radius, positive=True)
    col = _collider_for(body_faces, int(bv.shape[0]))
    return CollisionPenalty.apply(x, bv, col, eps, kappa, radius, bool(mean))
