"""Differentiable Gaussian splatting for torch: input checks, cameras, autograd Functions.

:func:`render` is the entry point. Forward and backward run as Taichi kernels
(:mod:`pica_ti.kernels.splat`); the backward is handwritten, wrapped in
:class:`SplatFunction` (and :class:`QuatToRotmat` for quaternions). Gradients flow to means,
scales, rotations (quaternions or matrices), opacity logits, colours/features and labels.
The computation runs in the runtime precision (``PICA_TI_PRECISION``); outputs and
gradients come back in the inputs' dtype. Everything is checked before any kernel runs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from pica_ti import runtime
from pica_ti.cameras import Camera
from pica_ti.errors import PicaError

DEFAULT_NEAR = 0.01  # metres; Gaussians with camera z <= near are culled


# ----------------------------------------------------------------------------- cameras
@dataclass
class CameraBatch:
    """Cameras packed for the kernels: view (n,12) = [R row-major (9), t (3)] world-to-camera
    (OpenCV), intr (n,4) = [fx, fy, cx, cy] pixels, one image size (width, height) pixels."""

    view: torch.Tensor
    intr: torch.Tensor
    width: int
    height: int

    def __len__(self) -> int:
        return self.view.shape[0]


def pack_cameras(cameras, where: str = "cameras") -> CameraBatch:
    """Validate ``cameras`` (a Camera or a list of them, all the same image size) and pack
    them in float64 (a CameraBatch passes through as it is). Raises PicaError naming the
    camera and field at fault."""
    if isinstance(cameras, CameraBatch):
        return cameras
    if isinstance(cameras, Camera):
        cameras = [cameras]
    if not isinstance(cameras, (list, tuple)) or not cameras:
        raise PicaError(f"{where}: expected a Camera or a non-empty list of Camera, got {type(cameras).__name__}")
    views, intrs = [], []
    for i, cam in enumerate(cameras):
        w = f"{where}[{i}]"
        if not isinstance(cam, Camera):
            raise PicaError(f"{w}: expected a pica_ti.cameras.Camera, got {type(cam).__name__}")
        K, R, t = (np.asarray(a, dtype=np.float64) for a in (cam.K, cam.R, cam.t))
        Camera(K, R, t, cam.width, cam.height).validate(w)
        if K[0, 1] != 0 or K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
            raise PicaError(f"{w}.K: expected a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
        if (cam.width, cam.height) != (cameras[0].width, cameras[0].height):
            raise PicaError(f"{w}: image size {cam.width}x{cam.height} differs from {where}[0]'s "
                            f"{cameras[0].width}x{cameras[0].height}; render different sizes in separate calls")
        views.append(np.concatenate([R.reshape(9), t]))
        intrs.append([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    return CameraBatch(torch.tensor(np.array(views)), torch.tensor(np.array(intrs)),
                       int(cameras[0].width), int(cameras[0].height))


# ----------------------------------------------------------------------------- checks
def _check_tensor(name: str, x, shape: tuple, dtype=None) -> torch.Tensor:
    """shape: ints or None (any). Raises PicaError naming ``name``."""
    if not isinstance(x, torch.Tensor):
        raise PicaError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise PicaError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
    if dtype is not None and x.dtype != dtype:
        raise PicaError(f"{name}: dtype {x.dtype} differs from means' {dtype}; pass all inputs in one dtype")
    if x.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise PicaError(f"{name}: expected shape {want}, got {tuple(x.shape)}")
    with torch.no_grad():
        if x.numel() and not torch.isfinite(x.abs().amax()):      # NaN and inf both propagate
            bad = tuple(int(i) for i in (~torch.isfinite(x)).nonzero()[0])
            raise PicaError(f"{name}: has non-finite values (first at index {bad[0] if len(bad) == 1 else bad})")
    return x


@dataclass
class SplatInputs:
    """Checked inputs of :func:`render` (see there)."""

    means: torch.Tensor
    scales: torch.Tensor
    rotmats: torch.Tensor | None
    quats: torch.Tensor | None
    opacity_logits: torch.Tensor
    colours: torch.Tensor
    labels: torch.Tensor | None
    background: torch.Tensor
    cams: CameraBatch
    near: float


def check_inputs(means, scales, opacity_logits, colours, cameras, quats=None, rotmats=None, labels=None,
                 background=None, near: float = DEFAULT_NEAR) -> SplatInputs:
    """Validate every argument of :func:`render`; PicaError names the first one at fault."""
    if not isinstance(means, torch.Tensor):
        raise PicaError(f"means: expected a torch.Tensor (N,3), got {type(means).__name__}")
    _check_tensor("means", means, (None, 3))
    n, dt = means.shape[0], means.dtype
    _check_tensor("scales", scales, (n, 3), dt)
    with torch.no_grad():
        if n and (scales < 0).any():
            raise PicaError(f"scales: must be non-negative (metres), got min {float(scales.min()):.3g}")
    if (quats is None) == (rotmats is None):
        raise PicaError("quats / rotmats: give exactly one rotation form (quats (N,4) wxyz or rotmats (N,3,3))")
    if quats is not None:
        _check_tensor("quats", quats, (n, 4), dt)
        with torch.no_grad():
            nrm = quats.norm(dim=1)
            if n and (nrm < 1e-12).any():
                raise PicaError(f"quats: quaternion {int((nrm < 1e-12).nonzero()[0, 0])} has zero norm")
    else:
        _check_tensor("rotmats", rotmats, (n, 3, 3), dt)
    _check_tensor("opacity_logits", opacity_logits, (n,), dt)
    _check_tensor("colours", colours, (n, None), dt)
    if colours.shape[1] < 1:
        raise PicaError("colours: expected at least one channel, got shape (N, 0)")
    if labels is not None:
        _check_tensor("labels", labels, (n,), dt)
    C = colours.shape[1]
    if background is None:
        background = torch.zeros(C, dtype=dt)
    else:
        _check_tensor("background", background, (C,), dt)
    if isinstance(near, bool) or not isinstance(near, (int, float)) or not math.isfinite(near) or near <= 0:
        raise PicaError(f"near: expected a positive finite distance in metres, got {near!r}")
    cams = pack_cameras(cameras)
    return SplatInputs(means, scales, rotmats, quats, opacity_logits, colours, labels, background, cams, float(near))


# ----------------------------------------------------------------------------- autograd
def _k():
    from pica_ti.kernels import splat as K

    return K


class QuatToRotmat(torch.autograd.Function):
    """q (N,4) wxyz -> R (N,9) row-major rotation of q/|q| (Taichi kernel + handwritten VJP)."""

    @staticmethod
    def forward(ctx, q):
        cfg = runtime.ensure()
        qq = _prep_dev(q, cfg.torch_dtype, _device())
        R = torch.empty(qq.shape[0], 9, dtype=qq.dtype, device=qq.device)
        if qq.shape[0]:
            _k().quat_to_rotmat(qq, R, qq.shape[0])
        ctx.save_for_backward(qq)
        ctx.in_dtype = q.dtype
        ctx.in_device = q.device
        return R.to(dtype=q.dtype, device=q.device)

    @staticmethod
    def backward(ctx, dR):
        (qq,) = ctx.saved_tensors
        dq = torch.zeros_like(qq)
        if qq.shape[0]:
            _k().quat_to_rotmat_vjp(qq, _prep_dev(dR, qq.dtype, qq.device), dq, qq.shape[0])
        return dq.to(dtype=ctx.in_dtype, device=ctx.in_device)


@dataclass
class _Geometry:
    """The per-call binning state kept for the backward."""

    ent: torch.Tensor
    ntile: torch.Tensor
    goff: torch.Tensor
    tile_start: torch.Tensor
    glist: torch.Tensor
    backptr: torch.Tensor
    tiles_x: int
    tiles_per_cam: int


def _device() -> torch.device:
    return torch.device("cuda" if runtime.ensure().arch == "cuda" else "cpu")


def _depth_order(depth: torch.Tensor, ntile: torch.Tensor):
    """Per camera, the visible Gaussians (ntile > 0) by increasing depth (stable):
    order (n_cam,N) int32 (first nvis[c] entries used), nvis (n_cam,) int32.

    On the CPU this uses numpy, which runs in the calling thread: torch's OpenMP workers
    would otherwise keep spinning and compete with Taichi's threads for the cores."""
    n_cam, n = depth.shape
    if depth.device.type == "cpu":
        d, nt = depth.numpy(), ntile.numpy()
        order = np.zeros((n_cam, n), np.int32)
        nvis = np.zeros(n_cam, np.int32)
        for c in range(n_cam):
            vis = np.flatnonzero(nt[c] > 0)
            if d.dtype == np.float32:
                # depth > near > 0, so its float32 bits sort like the value: one SIMD sort of
                # (bits << 32 | index) keys is a stable argsort, much faster than numpy's
                keys = (d[c, vis].view(np.uint32).astype(np.uint64) << np.uint64(32)) | vis.astype(np.uint64)
                keys.sort()
                order[c, :len(vis)] = (keys & np.uint64(0xFFFFFFFF)).astype(np.int32)
            else:
                order[c, :len(vis)] = vis[np.argsort(d[c, vis], kind="stable")]
            nvis[c] = len(vis)
        return torch.from_numpy(order), torch.from_numpy(nvis)
    order = torch.argsort(depth, dim=1, stable=True).to(torch.int32)   # culled: FAR_DEPTH, last
    return order.contiguous(), (ntile > 0).sum(1).to(torch.int32)


def _exclusive_cumsum(x: torch.Tensor) -> tuple[torch.Tensor, int]:
    """(exclusive prefix sum as int32 with the total appended, total) of an int32 vector."""
    if x.device.type == "cpu":
        c = np.zeros(x.numel() + 1, np.int64)
        np.cumsum(x.numpy().reshape(-1), out=c[1:])
        if c[-1] >= 2**31:
            raise PicaError(f"too many (tile, Gaussian) pairs for int32 indexing ({int(c[-1])})")
        return torch.from_numpy(c.astype(np.int32)), int(c[-1])
    c = torch.zeros(x.numel() + 1, dtype=torch.int64, device=x.device)
    torch.cumsum(x.reshape(-1), 0, out=c[1:])
    return c.to(torch.int32), int(c[-1])


def _forward_kernels(means, scales, rot, logits, feat, bg, view, intr, W, H, near, C, has_label):
    """Run projection, binning and blending. Float inputs contiguous in the runtime dtype on
    the runtime device. Returns (out_col, out_lab, out_depth, out_alpha, out_T, out_last,
    out_count, geometry)."""
    K = _k()
    n, n_cam = means.shape[0], view.shape[0]
    dt, dev = means.dtype, means.device
    tiles_x, tiles_y = (W + K.TILE - 1) // K.TILE, (H + K.TILE - 1) // K.TILE
    tpc = tiles_x * tiles_y
    i32 = dict(dtype=torch.int32, device=dev)
    f = dict(dtype=dt, device=dev)
    proj = torch.empty(n_cam, n, K.NPROJ, **f)
    depth = torch.empty(n_cam, n, **f)
    rect = torch.empty(n_cam, n, 4, **i32)
    ntile = torch.empty(n_cam, n, **i32)
    tile_count = torch.zeros(n_cam * tpc, **i32)
    K.project(means, scales, rot, logits, view, intr, proj, depth, rect, ntile, tile_count, W, H, near, n, n_cam)
    order, nvis = _depth_order(depth, ntile)
    goff, M = _exclusive_cumsum(ntile)
    goff = goff[:-1].view(n_cam, n)
    tile_start, _ = _exclusive_cumsum(tile_count)
    glist = torch.empty(max(M, 1), **i32)
    backptr = torch.empty(max(M, 1), **i32)
    if M:
        cursor = tile_start[:-1].clone()
        K.fill_tiles(order, nvis, ntile, rect, goff, cursor, glist, backptr, n_cam, tiles_x, tpc)
    out_col = torch.empty(n_cam, H, W, C, **f)
    out_lab = torch.empty((n_cam, H, W) if has_label else (1, 1, 1), **f)
    out_depth, out_alpha, out_T = (torch.empty(n_cam, H, W, **f) for _ in range(3))
    out_last, out_count = (torch.empty(n_cam, H, W, **i32) for _ in range(2))
    ent = torch.empty(max(M, 1), K.NPROJ, **f)
    K.raster_forward(proj, feat, bg, tile_start, glist, ent, out_col, out_lab, out_depth, out_alpha, out_T,
                     out_last, out_count, W, H, tiles_x, tpc, n_cam, C, has_label)
    geo = _Geometry(ent, ntile, goff, tile_start, glist, backptr, tiles_x, tpc)
    return out_col, out_lab, out_depth, out_alpha, out_T, out_last, out_count, geo


def _prep_dev(x: torch.Tensor, dtype: torch.dtype, dev: torch.device) -> torch.Tensor:
    x = x.detach()
    if x.dtype != dtype or x.device != dev:
        x = x.to(device=dev, dtype=dtype)
    return x.contiguous()


class SplatFunction(torch.autograd.Function):
    """(means (N,3), scales (N,3), rot (N,9), opacity logits (N,), feat (N, C + has_label),
    bg (C,), view (n,12), intr (n,4), W, H, near, C, has_label) -> (colour (n,H,W,C),
    label (n,H,W) (or an empty placeholder), expected depth (n,H,W), alpha (n,H,W),
    blended count (n,H,W) int32, no gradient)."""

    @staticmethod
    def forward(ctx, means, scales, rot, logits, feat, bg, view, intr, W, H, near, C, has_label):
        cfg = runtime.ensure()
        dt, dev = cfg.torch_dtype, _device()
        args = [_prep_dev(x, dt, dev) for x in (means, scales, rot, logits, feat, bg, view, intr)]
        out_col, out_lab, out_depth, out_alpha, out_T, out_last, out_count, geo = _forward_kernels(
            *args, W, H, near, C, has_label)
        ctx.save_for_backward(*args, out_T, out_last, out_depth)
        ctx.geo, ctx.W, ctx.H, ctx.C, ctx.has_label = geo, W, H, C, has_label
        ctx.in_dtype, ctx.in_device = means.dtype, means.device
        ctx.mark_non_differentiable(out_count)
        back = dict(dtype=means.dtype, device=means.device)
        if not has_label:
            out_lab = torch.empty(0, **back)
        return out_col.to(**back), out_lab.to(**back), out_depth.to(**back), out_alpha.to(**back), out_count

    @staticmethod
    def backward(ctx, g_col, g_lab, g_depth, g_alpha, _g_count):
        K = _k()
        saved = [x.detach() for x in ctx.saved_tensors]     # out_depth is also an output (has a grad_fn)
        means, scales, rot, logits, feat, bg, view, intr, out_T, out_last, out_depth = saved
        geo, W, H, C, has_label = ctx.geo, ctx.W, ctx.H, ctx.C, ctx.has_label
        dt, dev = means.dtype, means.device
        n, n_cam, CF = means.shape[0], view.shape[0], feat.shape[1]
        f = dict(dtype=dt, device=dev)

        def grad_or_zero(g, shape):
            return torch.zeros(shape, **f) if g is None else _prep_dev(g, dt, dev)

        g_col = grad_or_zero(g_col, (n_cam, H, W, C))
        g_lab = grad_or_zero(g_lab, (n_cam, H, W)) if has_label else torch.zeros(1, 1, 1, **f)
        g_depth = grad_or_zero(g_depth, (n_cam, H, W))
        g_alpha = grad_or_zero(g_alpha, (n_cam, H, W))
        gbuf = torch.empty(geo.glist.shape[0], CF + K.N_GEOM, **f)
        scratch = [torch.empty(n_cam, H, W, **f) for _ in range(4)]
        K.raster_backward(feat, bg, geo.tile_start, geo.glist, geo.ent, out_T, out_last, out_depth,
                          g_col, g_lab, g_depth, g_alpha, *scratch, gbuf,
                          W, H, geo.tiles_x, geo.tiles_per_cam, n_cam, C, has_label)
        d_means, d_scales = torch.empty(n, 3, **f), torch.empty(n, 3, **f)
        d_rot, d_logits, d_feat = torch.empty(n, 9, **f), torch.empty(n, **f), torch.empty(n, CF, **f)
        K.project_backward(means, scales, rot, logits, view, intr, geo.ntile, geo.goff, geo.backptr, gbuf,
                           d_means, d_scales, d_rot, d_logits, d_feat, W, H, n, n_cam, CF)
        back = dict(dtype=ctx.in_dtype, device=ctx.in_device)
        return (d_means.to(**back), d_scales.to(**back), d_rot.to(**back), d_logits.to(**back),
                d_feat.to(**back), None, None, None, None, None, None, None, None)


# ----------------------------------------------------------------------------- public API
@dataclass
class RenderOutput:
    """Images of one :func:`render` call, n = number of cameras.

    colour (n,H,W,C): blended colours/features plus T * background; alpha (n,H,W) = 1 - T;
    label (n,H,W) = sum_i w_i l_i (Eq. 12; None without labels); depth (n,H,W) expected
    camera z in metres, sum_i w_i z_i / alpha (0 where alpha == 0); blended (n,H,W) int32
    number of Gaussians blended into each pixel (no gradient)."""

    colour: torch.Tensor
    alpha: torch.Tensor
    label: torch.Tensor | None
    depth: torch.Tensor
    blended: torch.Tensor


def render(means: torch.Tensor, scales: torch.Tensor, opacity_logits: torch.Tensor, colours: torch.Tensor,
           cameras, *, quats: torch.Tensor | None = None, rotmats: torch.Tensor | None = None,
           labels: torch.Tensor | None = None, background: torch.Tensor | None = None,
           near: float = DEFAULT_NEAR) -> RenderOutput:
    """Splat N Gaussians into every camera's image (Taichi kernels, differentiable).

    means (N,3) m world; scales (N,3) m, standard deviations along the rotation's columns;
    exactly one of quats (N,4) wxyz (any non-zero norm) or rotmats (N,3,3) (columns = axes);
    opacity_logits (N,) (opacity = sigmoid); colours (N,C) colours or features, C >= 1;
    labels (N,) e.g. 1 for clothing, 0 for body (Eq. 12); background (C,) (default zeros);
    cameras: a Camera or list of Cameras of one image size; near (m) culling distance.
    All tensors in one float dtype. See :class:`RenderOutput` for the outputs.
    """
    inp = check_inputs(means, scales, opacity_logits, colours, cameras, quats, rotmats, labels, background, near)
    cams = inp.cams
    n_cam, W, H, C = len(cams), cams.width, cams.height, colours.shape[1]
    feat = colours if labels is None else torch.cat([colours, labels[:, None]], 1)
    if means.shape[0] == 0:
        z = means.new_zeros(n_cam, H, W)
        img = (inp.background.reshape(1, 1, 1, C) + colours.sum() * 0).expand(n_cam, H, W, C).clone()
        return RenderOutput(img, z.clone(), None if labels is None else z.clone(), z.clone(),
                            torch.zeros(n_cam, H, W, dtype=torch.int32))
    rot = QuatToRotmat.apply(quats) if quats is not None else rotmats.reshape(-1, 9)
    col, lab, depth, alpha, count = SplatFunction.apply(
        means, scales, rot, opacity_logits, feat, inp.background, cams.view, cams.intr, W, H, inp.near, C,
        labels is not None)
    return RenderOutput(col, alpha, lab if labels is not None else None, depth, count)
