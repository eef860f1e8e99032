"""Dense pure-torch reference of the splatting maths in :mod:`pica_ti.kernels.splat`.

Same formulas, thresholds and masks as the kernels, but every (pixel, Gaussian) pair is
evaluated with plain tensor ops and the gradients come from torch autograd, so it serves as
the independent check of the kernels' forward and handwritten backward. Memory grows as
pixels x Gaussians: keep it to small images, or pass ``tile_cull=True`` to evaluate each
16x16 tile against only the Gaussians whose tile rectangle covers it (same result; used by
the benchmark for larger inputs).
"""
from __future__ import annotations

import torch

from pica_ti.kernels.splat import (ALPHA_MAX, ALPHA_MIN, CLAMP_MARGIN, DILATION, POWER_MIN, SIGMA_CUT, T_MIN, TILE)
from pica_ti.splat.render import DEFAULT_NEAR, RenderOutput, check_inputs


def quat_to_rotmat_reference(q: torch.Tensor) -> torch.Tensor:
    """q (N,4) wxyz, any non-zero norm -> rotation matrices (N,3,3) of q/|q|."""
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1).view(-1, 3, 3)


def expected_depth(depth_acc: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """sum w z / alpha where alpha > 0, else 0 (a pixel that blends anything has alpha >= 1/255)."""
    pos = alpha > 0
    return torch.where(pos, depth_acc / torch.where(pos, alpha, torch.ones_like(alpha)), torch.zeros_like(alpha))


def project_reference(means, scales, R, logits, view, intr, W: int, H: int, near: float) -> dict:
    """One camera. means, scales (N,3), R (N,3,3), logits (N,), view (12,), intr (4,).
    Returns u, v (px), A, B, C (conic, px^-2), o, z (m), visible (bool), rect (N,4) tiles."""
    Rc, tc = view[:9].view(3, 3), view[9:]
    fx, fy, cx, cy = intr.unbind(0)
    t = means @ Rc.T + tc
    z = t[:, 2]
    in_front = z > near
    zs = torch.where(in_front, z, torch.ones_like(z))
    iz = 1.0 / zs
    rx, ry = t[:, 0] * iz, t[:, 1] * iz
    lox, hix = float((-cx - CLAMP_MARGIN * W) / fx), float((W - cx + CLAMP_MARGIN * W) / fx)
    loy, hiy = float((-cy - CLAMP_MARGIN * H) / fy), float((H - cy + CLAMP_MARGIN * H) / fy)
    ux, uy = rx.clamp(lox, hix), ry.clamp(loy, hiy)
    zero = torch.zeros_like(z)
    J = torch.stack([torch.stack([fx * iz, zero, -fx * ux * iz], 1),
                     torch.stack([zero, fy * iz, -fy * uy * iz], 1)], 1)      # (N,2,3)
    M = R * scales[:, None, :]
    T2 = J @ (Rc @ M)
    S2 = T2 @ T2.transpose(1, 2)
    a, b, c = S2[:, 0, 0] + DILATION, S2[:, 0, 1], S2[:, 1, 1] + DILATION
    det = a * c - b * b
    o = torch.sigmoid(logits)
    u, v = fx * t[:, 0] * iz + cx, fy * t[:, 1] * iz + cy
    ok = in_front & (det > 0) & (o >= ALPHA_MIN)
    dets = torch.where(ok, det, torch.ones_like(det))
    with torch.no_grad():
        k = torch.sqrt(2.0 * torch.log((o / ALPHA_MIN).clamp_min(1.0))).clamp_max(SIGMA_CUT)
        ex, ey = k * a.clamp_min(0).sqrt() + 0.5, k * c.clamp_min(0).sqrt() + 0.5
        tx_n, ty_n = (W + TILE - 1) // TILE, (H + TILE - 1) // TILE
        x0 = torch.floor((u - ex - 0.5) / TILE).clamp(0, tx_n)
        x1 = (torch.floor((u + ex - 0.5) / TILE) + 1).clamp(0, tx_n)
        y0 = torch.floor((v - ey - 0.5) / TILE).clamp(0, ty_n)
        y1 = (torch.floor((v + ey - 0.5) / TILE) + 1).clamp(0, ty_n)
        ok = ok & (x1 > x0) & (y1 > y0)
        rect = torch.stack([x0, y0, x1, y1], 1).long()
    return dict(u=u, v=v, A=c / dets, B=-b / dets, C=a / dets, o=o, z=z, visible=ok, rect=rect)


def _blend(p: dict, order: torch.Tensor, feat, bg, pxf, pyf):
    """Blend the Gaussians ``order`` (front to back) into the pixels at (pxf, pyf) (P,).
    Returns feat (P,CF), depth_acc (P,), T_final (P,), count (P,)."""
    u, v, A, B, C, o, z = (p[k][order] for k in ("u", "v", "A", "B", "C", "o", "z"))
    vis = p["visible"][order]
    dx = u[None, :] - pxf[:, None]
    dy = v[None, :] - pyf[:, None]
    power = -0.5 * (A * dx * dx + C * dy * dy) - B * dx * dy
    alpha = (o * torch.exp(power)).clamp(max=ALPHA_MAX)
    m = vis[None, :] & (power <= 0) & (power >= POWER_MIN) & (alpha >= ALPHA_MIN)
    a_m = torch.where(m, alpha, torch.zeros_like(alpha))
    with torch.no_grad():
        keep = m & (torch.cumprod(1 - a_m, 1) >= T_MIN)
    a_k = torch.where(keep, alpha, torch.zeros_like(alpha))
    one = torch.ones(a_k.shape[0], 1, dtype=a_k.dtype)
    Tc = torch.cumprod(1 - a_k, 1)
    T_excl = torch.cat([one, Tc[:, :-1]], 1)
    w = a_k * T_excl
    T_final = Tc[:, -1] if Tc.shape[1] else one[:, 0]
    out = w @ feat[order] + T_final[:, None] * bg[None, :]
    return out, w @ z, T_final, keep.sum(1).to(torch.int32)


def render_reference(means, scales, opacity_logits, colours, cameras, *, quats=None, rotmats=None, labels=None,
                     background=None, near: float = DEFAULT_NEAR, tile_cull: bool = False) -> RenderOutput:
    """Same arguments and outputs as :func:`pica_ti.splat.render.render`, computed densely in torch
    (in the inputs' dtype). ``tile_cull`` evaluates tile by tile (same result, less memory)."""
    inp = check_inputs(means, scales, opacity_logits, colours, cameras, quats, rotmats, labels, background, near)
    cams, dt = inp.cams, means.dtype
    W, H, C = cams.width, cams.height, colours.shape[1]
    feat = colours if labels is None else torch.cat([colours, labels[:, None]], 1)
    bg = inp.background if labels is None else torch.cat([inp.background, inp.background.new_zeros(1)])
    R = quat_to_rotmat_reference(quats) if quats is not None else rotmats
    ys, xs = torch.meshgrid(torch.arange(H, dtype=dt), torch.arange(W, dtype=dt), indexing="ij")
    pxf, pyf = xs.reshape(-1) + 0.5, ys.reshape(-1) + 0.5
    feats, depths, alphas, counts = [], [], [], []
    for ci in range(len(cams)):
        p = project_reference(means, scales, R, opacity_logits, cams.view[ci].to(dt), cams.intr[ci].to(dt),
                              W, H, inp.near)
        key = torch.where(p["visible"], p["z"].detach(), torch.full_like(p["z"], float("inf")))
        order = torch.argsort(key, stable=True)
        if not tile_cull:
            f, d, T, n = _blend(p, order, feat, bg, pxf, pyf)
        else:
            f, d, T, n = _blend_tiles(p, order, feat, bg, pxf, pyf, W, H)
        feats.append(f.view(H, W, -1))
        depths.append(d.view(H, W))
        alphas.append(1 - T.view(H, W))
        counts.append(n.view(H, W))
    out_feat, depth_acc, alpha = torch.stack(feats), torch.stack(depths), torch.stack(alphas)
    return RenderOutput(out_feat[..., :C], alpha, None if labels is None else out_feat[..., C],
                        expected_depth(depth_acc, alpha), torch.stack(counts))


def _blend_tiles(p, order, feat, bg, pxf, pyf, W, H):
    """:func:`_blend` per 16x16 tile, each against the Gaussians whose rect covers it."""
    rect = p["rect"][order]
    vis = p["visible"][order]
    tiles_x = (W + TILE - 1) // TILE
    tile_of = (pyf.long() // TILE) * tiles_x + pxf.long() // TILE
    P, CF = pxf.shape[0], feat.shape[1]
    parts, index = [], []
    for tid in torch.unique(tile_of).tolist():
        ty, tx = divmod(tid, tiles_x)
        sel = vis & (rect[:, 0] <= tx) & (rect[:, 2] > tx) & (rect[:, 1] <= ty) & (rect[:, 3] > ty)
        pix = (tile_of == tid).nonzero()[:, 0]
        parts.append(_blend(p, order[sel], feat, bg, pxf[pix], pyf[pix]))
        index.append(pix)
    idx = torch.cat(index)
    inv = torch.empty_like(idx)
    inv[idx] = torch.arange(P)
    f, d, T, n = (torch.cat([x[i] for x in parts])[inv] for i in range(4))
    return f, d, T, n
