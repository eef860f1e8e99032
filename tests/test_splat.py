"""Taichi splatting kernels against the dense torch reference, gradcheck, edge cases, bad input.

Tolerances (kernel vs the reference evaluated in float64 on the same, float32-representable
inputs; "scale" = max |reference| of the tensor compared):
  runtime f64: forward |d| <= 1e-10 (depth 1e-10 x scale); gradients |d| <= 1e-8 x scale + 1e-8 |ref|.
  runtime f32: forward |d| <= 2e-5 (colour, alpha, label), depth 2e-5 x scale; gradients
               |d| <= 1e-4 x scale + 1e-3 |ref|.
gradcheck (f64 runtime only): eps 1e-6, atol 1e-6, rtol 1e-5, on cases whose every
(pixel, Gaussian) pair is certified at least 1e-3 away from each threshold.
The session's precision is whatever Taichi was initialised with first; the last test runs
the parity tests again in a subprocess with the other precision, so both are covered.
"""
import os


import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pica_ti import runtime
from pica_ti.cameras import Camera, look_at
from pica_ti.errors import PicaError
from pica_ti.kernels import splat as K
from pica_ti.splat.render import render
from pica_ti.splat.reference import project_reference, quat_to_rotmat_reference, render_reference

pytestmark = pytest.mark.f64  # gradient and parity checks to 1e-10

DT = torch.float64
FIELDS = ("colour", "alpha", "label", "depth")
GRAD_NAMES = ("means", "scales", "rot", "opacity_logits", "colours", "labels")


def precision() -> str:
    return runtime.ensure().precision


def tol():
    """(forward atol, gradient atol relative to scale, gradient rtol) for the session."""
    return (1e-10, 1e-8, 1e-8) if precision() == "f64" else (2e-5, 1e-4, 1e-3)


def f32_exact(x: torch.Tensor) -> torch.Tensor:
    """Round to the nearest float32 so both precisions see the very same inputs."""
    return x.float().to(DT)


def cam_at(eye, target, W, H, f, skew=(0.0, 0.0)) -> Camera:
    R, t = look_at(np.asarray(eye, float), np.asarray(target, float))
    K_ = np.array([[f, 0, W / 2 + skew[0]], [0, f * 1.05, H / 2 + skew[1]], [0, 0, 1.0]])
    return Camera(K_.astype(np.float32).astype(np.float64), R.astype(np.float32).astype(np.float64),
                  t.astype(np.float32).astype(np.float64), W, H)


def make_case(seed=0, n=40, W=40, H=36, n_cam=1, C=3, labels=True, rot="quats", op=(0.15, 0.9),
              scale=(0.03, 0.12), box=(1.0, 1.0, 0.6), f=None, n_opaque=0):
    """Random Gaussians around the origin seen by n_cam cameras ~2.6 m away; the first
    n_opaque have opacity 1 - 1e-5 (clamped at 0.99 near their centres)."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g, dtype=DT) - 0.5) * torch.tensor(box, dtype=DT)
    lo, hi = math.log(scale[0]), math.log(scale[1])
    scales = torch.exp(torch.rand(n, 3, generator=g, dtype=DT) * (hi - lo) + lo)
    q = torch.randn(n, 4, generator=g, dtype=DT)
    o = torch.rand(n, generator=g, dtype=DT) * (op[1] - op[0]) + op[0]
    o[:n_opaque] = 1 - 1e-5
    case = dict(means=means, scales=scales, opacity_logits=torch.logit(o),
                colours=torch.rand(n, C, generator=g, dtype=DT),
                labels=(torch.rand(n, generator=g, dtype=DT) > 0.5).to(DT) if labels else None,
                background=torch.rand(C, generator=g, dtype=DT))
    if rot == "quats":
        case["quats"] = q
    else:
        case["rotmats"] = quat_to_rotmat_reference(q)
    case = {k: (f32_exact(v) if isinstance(v, torch.Tensor) else v) for k, v in case.items()}
    f = f or 1.25 * W
    cams = []
    for i in range(n_cam):
        a = 0.4 + 2.0 * math.pi * i / max(n_cam, 1)
        cams.append(cam_at([2.6 * math.sin(a), 0.3 + 0.2 * i, 2.6 * math.cos(a)], [0, 0, 0], W, H, f,
                           skew=(1.3 - i, -0.7 + 0.5 * i)))
    case["cameras"] = cams
    return case


def run(fn, case, seed=1):
    """Render, then backprop a random linear functional of every output. Returns (out, grads)."""
    case = dict(case)
    leaves = {}
    for k in ("means", "scales", "quats", "rotmats", "opacity_logits", "colours", "labels"):
        if case.get(k) is not None:
            leaves[k] = case[k].clone().requires_grad_(True)
            case[k] = leaves[k]
    cams = case.pop("cameras")
    out = fn(case.pop("means"), case.pop("scales"), case.pop("opacity_logits"), case.pop("colours"), cams, **case)
    g = torch.Generator().manual_seed(seed)
    loss = 0
    for fld in FIELDS:
        x = getattr(out, fld)
        if x is not None:
            loss = loss + (x * torch.rand(x.shape, generator=g, dtype=x.dtype)).sum()
    grads = dict(zip(leaves, torch.autograd.grad(loss, list(leaves.values()), allow_unused=True)))
    detached = {f: (None if getattr(out, f) is None else getattr(out, f).detach()) for f in FIELDS}
    return type(out)(blended=out.blended, **detached), grads


def assert_forward_close(a, b):
    atol = tol()[0]
    for fld in FIELDS:
        x, y = getattr(a, fld), getattr(b, fld)
        assert (x is None) == (y is None), fld
        if x is None:
            continue
        assert x.shape == y.shape and x.dtype == y.dtype, fld
        assert torch.isfinite(x).all(), fld
        lim = atol * (max(1.0, float(y.detach().abs().max())) if fld == "depth" else 1.0)
        err = float((x - y).detach().abs().max()) if x.numel() else 0.0
        assert err <= lim, f"{fld}: max error {err:.3g} > {lim:.3g}"
    assert torch.equal(a.blended, b.blended)


def assert_grads_close(ga, gb):
    _, arel, rtol = tol()
    assert ga.keys() == gb.keys()
    for k in ga:
        x, y = ga[k], gb[k]
        if y is None:
            y = torch.zeros_like(x)
        assert x is not None and torch.isfinite(x).all(), k
        scale = float(y.abs().max()) if y.numel() else 0.0
        bound = arel * scale + rtol * y.abs()
        bad = (x - y).abs() > bound
        assert not bad.any(), (f"d/d{k}: {int(bad.sum())} entries off, worst {float((x - y).abs().max()):.3g} "
                               f"(scale {scale:.3g})")


CASES = {
    "one_camera_rgb_labels": dict(seed=0),
    "three_cameras_features_rotmats": dict(seed=3, n=60, W=37, H=29, n_cam=3, C=8, labels=False, rot="rotmats"),
    "dense_saturating": dict(seed=5, n=160, W=32, H=32, n_cam=2, op=(0.6, 0.95), scale=(0.05, 0.2),
                             box=(0.5, 0.5, 0.5), n_opaque=12),
    "single_channel": dict(seed=7, n=25, W=20, H=44, C=1, scale=(0.01, 0.3)),
}


@pytest.mark.parametrize("name", list(CASES))
def test_forward_matches_reference(name):
    case = make_case(**CASES[name])
    with torch.no_grad():
        a = render(**{k: v for k, v in case.items() if k not in ("means", "scales", "opacity_logits", "colours",
                                                                    "cameras")},
                   means=case["means"], scales=case["scales"], opacity_logits=case["opacity_logits"],
                   colours=case["colours"], cameras=case["cameras"])
        b = render_reference(**{k: v for k, v in case.items()})
    assert_forward_close(a, b)
    assert float(a.alpha.max()) > 0.5 and int(a.blended.sum()) > 50      # something was drawn
    if name == "dense_saturating":
        # the stopping rule and the 0.99 clamp are both exercised
        stats = pair_stats(case)
        assert stats["stopped_pixels"] > 20 and stats["clamped_pairs"] >= 3, stats


def pair_stats(case) -> dict:
    """Pixels where the 1e-4 transmittance rule cut the list, pairs clamped at 0.99 (reference maths)."""
    from pica_ti.splat.render import pack_cameras

    cb = pack_cameras(case["cameras"])
    W, H = cb.width, cb.height
    R = quat_to_rotmat_reference(case["quats"]) if "quats" in case else case["rotmats"]
    ys, xs = torch.meshgrid(torch.arange(H, dtype=DT) + 0.5, torch.arange(W, dtype=DT) + 0.5, indexing="ij")
    stopped = clamped = 0
    for ci in range(len(cb)):
        p = project_reference(case["means"], case["scales"], R, case["opacity_logits"], cb.view[ci], cb.intr[ci],
                              W, H, 0.01)
        dx = p["u"][None] - xs.reshape(-1, 1)
        dy = p["v"][None] - ys.reshape(-1, 1)
        power = -0.5 * (p["A"] * dx * dx + p["C"] * dy * dy) - p["B"] * dx * dy
        raw = p["o"] * torch.exp(power)
        m = p["visible"][None] & (power >= K.POWER_MIN) & (raw >= K.ALPHA_MIN)
        a = torch.where(m, raw.clamp(max=K.ALPHA_MAX), torch.zeros_like(raw))
        stopped += int((torch.prod(1 - a, 1) < K.T_MIN).sum())
        clamped += int((m & (raw > K.ALPHA_MAX)).sum())
    return dict(stopped_pixels=stopped, clamped_pairs=clamped)


@pytest.mark.parametrize("name", list(CASES))
def test_gradients_match_reference(name):
    case = make_case(**CASES[name])
    a, ga = run(render, case)
    b, gb = run(render_reference, case)
    assert_forward_close(a, b)
    assert_grads_close(ga, gb)
    for k, v in ga.items():
        assert float(v.abs().max()) > 0, f"d/d{k} is all zero"


def test_tile_culled_reference_equals_dense():
    case = make_case(seed=11, n=50, W=48, H=40, n_cam=2)
    with torch.no_grad():
        a = render_reference(**case)
        b = render_reference(**case, tile_cull=True)
    for fld in FIELDS:
        assert torch.allclose(getattr(a, fld), getattr(b, fld), atol=1e-12, rtol=0), fld


# ----------------------------------------------------------------------------- gradcheck
def threshold_margins(case) -> dict:
    """How far every (pixel, Gaussian) pair of ``case`` is from each discontinuity."""
    cams = case["cameras"]
    R = quat_to_rotmat_reference(case["quats"])
    from pica_ti.splat.render import pack_cameras

    cb = pack_cameras(cams)
    W, H = cb.width, cb.height
    ys, xs = torch.meshgrid(torch.arange(H, dtype=DT) + 0.5, torch.arange(W, dtype=DT) + 0.5, indexing="ij")
    out = dict(power=np.inf, alpha_min=np.inf, alpha_max=np.inf, t_min=np.inf, depth=np.inf, clamp=np.inf)
    for ci in range(len(cb)):
        p = project_reference(case["means"], case["scales"], R, case["opacity_logits"], cb.view[ci], cb.intr[ci],
                              W, H, 0.01)
        assert bool(p["visible"].all())
        dx = p["u"][None] - xs.reshape(-1, 1)
        dy = p["v"][None] - ys.reshape(-1, 1)
        power = -0.5 * (p["A"] * dx * dx + p["C"] * dy * dy) - p["B"] * dx * dy
        raw = p["o"] * torch.exp(power)
        out["power"] = min(out["power"], float((power - K.POWER_MIN).abs().min()))
        out["alpha_min"] = min(out["alpha_min"], float(((raw - K.ALPHA_MIN) / K.ALPHA_MIN).abs().min()))
        out["alpha_max"] = min(out["alpha_max"], float((raw - K.ALPHA_MAX).abs().min()))
        z = torch.sort(p["z"]).values
        out["depth"] = min(out["depth"], float((z[1:] - z[:-1]).min()) if len(z) > 1 else np.inf)
        inside = (power >= K.POWER_MIN) & (raw >= K.ALPHA_MIN)
        a = torch.where(inside, raw.clamp(max=K.ALPHA_MAX), torch.zeros_like(raw))
        out["t_min"] = min(out["t_min"], float((torch.prod(1 - a, 1) / K.T_MIN).min()))
        view, intr = cb.view[ci], cb.intr[ci]
        t = case["means"] @ view[:9].view(3, 3).T + view[9:]
        rx = (t[:, 0] / t[:, 2] - (-intr[2] - K.CLAMP_MARGIN * W) / intr[0]).abs().min()
        out["clamp"] = min(out["clamp"], float(rx))
    return out


def gradcheck_case(kind):
    if kind == "smooth":
        # a few big Gaussians whose 3-sigma ellipses contain the whole image
        case = make_case(seed=2, n=4, W=12, H=10, n_cam=2, C=2, op=(0.35, 0.7), scale=(0.9, 1.6),
                         box=(0.4, 0.4, 0.4), f=12.0)
    else:
        case = make_case(seed=21, n=6, W=16, H=16, n_cam=1, C=2, op=(0.25, 0.75), scale=(0.08, 0.2),
                         box=(0.9, 0.9, 0.5), f=20.0)
    return case


@pytest.mark.parametrize("kind", ["smooth", "small"])
def test_gradcheck_f64(kind):
    if precision() != "f64":
        pytest.skip("gradcheck needs the f64 runtime (this session was initialised in f32; "
                    "the f64 run covers it)")
    case = gradcheck_case(kind)
    m = threshold_margins(case)
    if kind == "smooth":
        assert m["power"] > 0.5 and m["alpha_min"] > 1.0      # no pixel near any cut-off at all
    assert min(m["power"], m["alpha_min"], m["alpha_max"], m["depth"], m["clamp"]) > 1e-3, m
    assert m["t_min"] > 1.5, m
    names = ["means", "scales", "quats", "opacity_logits", "colours", "labels"]
    cams, bg = case["cameras"], case["background"]

    def fn(means, scales, quats, logits, colours, labels):
        o = render(means, scales, logits, colours, cams, quats=quats, labels=labels, background=bg)
        return o.colour, o.alpha, o.label, o.depth

    inputs = tuple(case[k].clone().requires_grad_(True) for k in names)
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5, nondet_tol=0.0)


# ----------------------------------------------------------------------------- edge cases
def base_edge_case():
    return make_case(seed=13, n=12, W=32, H=32, n_cam=1)


def with_extra(case, mean, scale, quat, logit, colour=(0.9, 0.1, 0.2), label=1.0):
    c = dict(case)
    c["means"] = torch.cat([case["means"], torch.tensor([mean], dtype=DT)])
    c["scales"] = torch.cat([case["scales"], torch.tensor([scale], dtype=DT)])
    c["quats"] = torch.cat([case["quats"], torch.tensor([quat], dtype=DT)])
    c["opacity_logits"] = torch.cat([case["opacity_logits"], torch.tensor([logit], dtype=DT)])
    c["colours"] = torch.cat([case["colours"], torch.tensor([colour], dtype=DT)])
    c["labels"] = torch.cat([case["labels"], torch.tensor([label], dtype=DT)])
    return c


def camera_centre(case):
    return [float(x) for x in case["cameras"][0].center]


EDGE = {
    "behind_camera": lambda c: with_extra(c, [2 * x for x in camera_centre(c)], [0.3, 0.3, 0.3], [1, 0, 0, 0], 2.0),
    "at_camera_centre": lambda c: with_extra(c, camera_centre(c), [0.2, 0.2, 0.2], [1, 0, 0, 0], 2.0),
    "edge_on_flat": lambda c: with_extra(c, [0.0, 0.0, 0.0], [1e-7, 0.3, 0.3], [1, 0, 0, 0], 1.0),
    "covers_whole_image": lambda c: with_extra(c, [0.05, -0.02, 0.1], [6.0, 5.0, 4.0], [0.9, 0.1, 0.3, 0.2], 0.5),
    "opacity_near_zero": lambda c: with_extra(c, [0.0, 0.0, 0.3], [0.2, 0.2, 0.2], [1, 0, 0, 0], -30.0),
    "opacity_near_one": lambda c: with_extra(c, [0.0, 0.0, 0.3], [0.2, 0.2, 0.2], [1, 0, 0, 0], 30.0),
}


def _edge_case(name):
    case = base_edge_case()
    if name == "edge_on_flat":
        # flat axis (local x) along the camera's view direction's perpendicular: the disk's plane
        # contains the viewing ray through its centre
        cam = case["cameras"][0]
        fwd = cam.R[2] / np.linalg.norm(cam.R[2])
        right = cam.R[0]
        # rotation whose first column (the flat axis) is `right` (perpendicular to the view ray)
        Rm = np.stack([right, fwd, np.cross(right, fwd)], 1)
        from pica_ti.splat.gaussians import rotmat_to_quat

        q = rotmat_to_quat(Rm[None])[0].tolist()
        c = EDGE[name](case)
        c["quats"][-1] = f32_exact(torch.tensor(q, dtype=DT))
        return case, c
    return case, EDGE[name](case)


@pytest.mark.parametrize("name", list(EDGE))
def test_edge_cases_finite_and_match_reference(name):
    base, case = _edge_case(name)
    a, ga = run(render, case)
    b, gb = run(render_reference, case)
    assert_forward_close(a, b)
    assert_grads_close(ga, gb)
    for k, v in ga.items():
        assert torch.isfinite(v).all(), k
    if name in ("behind_camera", "at_camera_centre", "opacity_near_zero"):
        # culled: the image is the one without it and it gets no gradient
        with torch.no_grad():
            c = render(base["means"], base["scales"], base["opacity_logits"], base["colours"], base["cameras"],
                       quats=base["quats"], labels=base["labels"], background=base["background"])
        assert torch.equal(a.colour, c.colour) and torch.equal(a.alpha, c.alpha)
        for k in ("means", "scales", "quats", "opacity_logits", "colours", "labels"):
            assert float(ga[k][-1].abs().max()) == 0.0, k
    if name == "covers_whole_image":
        assert float(a.alpha.min()) > 0.3
    if name == "opacity_near_one":
        assert float(ga["opacity_logits"][-1].abs()) < 1e-9        # clamped at 0.99 (and sigmoid' ~ 1e-13)
        assert float(a.alpha.max()) >= 0.99 - 1e-6
    if name == "edge_on_flat":
        # it draws a thin line (the 0.3 px^2 dilation), not nothing and not a blob
        with torch.no_grad():
            c = render(base["means"], base["scales"], base["opacity_logits"], base["colours"], base["cameras"],
                       quats=base["quats"], labels=base["labels"], background=base["background"])
        changed = (a.colour - c.colour).abs().amax(-1) > 1e-3
        assert 0 < int(changed.sum()) < 0.25 * changed.numel()


def test_empty_tiles_show_background():
    case = make_case(seed=17, n=10, W=64, H=48, box=(0.1, 0.1, 0.1), scale=(0.005, 0.01))
    # push everything into the top-left corner of the image
    cam = case["cameras"][0]
    cam.K = cam.K.copy()
    cam.K[0, 2], cam.K[1, 2] = 8.0, 8.0
    a, ga = run(render, case)
    b, gb = run(render_reference, case)
    assert_forward_close(a, b)
    assert_grads_close(ga, gb)
    far = (slice(None), slice(24, None), slice(32, None))
    assert float(a.alpha[far].abs().max()) == 0.0
    assert torch.equal(a.colour[far], case["background"].expand_as(a.colour[far]))
    assert float(a.depth[far].abs().max()) == 0.0 and float(a.label[far].abs().max()) == 0.0
    assert float(a.alpha.max()) > 0.3


def test_no_gaussians():
    case = make_case(seed=0, n=0, W=20, H=18, n_cam=2)
    a, ga = run(render, case)
    assert a.colour.shape == (2, 18, 20, 3)
    assert torch.equal(a.colour, case["background"].expand(2, 18, 20, 3))
    assert float(a.alpha.abs().max()) == 0.0 and float(a.depth.abs().max()) == 0.0
    for k, v in ga.items():
        assert v is None or v.numel() == 0, k


def test_all_culled_runs_kernels_with_no_pairs():
    case = make_case(seed=0, n=5, W=20, H=18)
    case["opacity_logits"] = torch.full((5,), -40.0, dtype=DT)
    a, ga = run(render, case)
    assert float(a.alpha.abs().max()) == 0.0
    assert all(float(v.abs().max()) == 0.0 for v in ga.values())


def test_quaternion_norm_does_not_matter():
    case = make_case(seed=4, n=20)
    c2 = dict(case, quats=case["quats"] * 3.7)
    with torch.no_grad():
        a = render(case["means"], case["scales"], case["opacity_logits"], case["colours"], case["cameras"],
                   quats=case["quats"], labels=case["labels"])
        b = render(c2["means"], c2["scales"], c2["opacity_logits"], c2["colours"], c2["cameras"],
                   quats=c2["quats"], labels=c2["labels"])
    assert torch.allclose(a.colour, b.colour, atol=10 * tol()[0] + 1e-6)


# ----------------------------------------------------------------------------- bad input
def _bad(case, **changes):
    c = dict(case)
    c.update(changes)
    return c


def _cam(case, **kw):
    cam = case["cameras"][0]
    d = dict(K=cam.K.copy(), R=cam.R.copy(), t=cam.t.copy(), width=cam.width, height=cam.height)
    d.update(kw)
    return [Camera(**d)]


BAD = {
    "means_shape": (lambda c: _bad(c, means=c["means"][:, :2]), r"means: expected shape \(\*, 3\)"),
    "means_not_tensor": (lambda c: _bad(c, means=c["means"].numpy()), r"means: expected a torch.Tensor"),
    "scales_count": (lambda c: _bad(c, scales=c["scales"][:-1]), r"scales: expected shape"),
    "scales_negative": (lambda c: _bad(c, scales=-c["scales"]), r"scales: must be non-negative"),
    "colours_dtype": (lambda c: _bad(c, colours=c["colours"].float()), r"colours: dtype torch.float32 differs"),
    "labels_shape": (lambda c: _bad(c, labels=c["labels"][:, None]), r"labels: expected shape"),
    "background_shape": (lambda c: _bad(c, background=torch.zeros(4, dtype=DT)), r"background: expected shape"),
    "means_nan": (lambda c: _bad(c, means=c["means"].clone().index_fill_(0, torch.tensor([3]), float("nan"))),
                  r"means: has non-finite values \(first at index \(3, 0\)\)"),
    "logits_inf": (lambda c: _bad(c, opacity_logits=c["opacity_logits"].clone().fill_(float("inf"))),
                   r"opacity_logits: has non-finite"),
    "quats_zero": (lambda c: _bad(c, quats=c["quats"].clone().index_fill_(0, torch.tensor([2]), 0.0)),
                   r"quats: quaternion 2 has zero norm"),
    "two_rotations": (lambda c: _bad(c, rotmats=quat_to_rotmat_reference(c["quats"])), r"quats / rotmats"),
    "focal_zero": (lambda c: _bad(c, cameras=_cam(c, K=np.diag([0.0, 40.0, 1.0]))), r"cameras\[0\]\.K: focal"),
    "focal_negative": (lambda c: _bad(c, cameras=_cam(c, K=np.diag([40.0, -40.0, 1.0]))), r"cameras\[0\]\.K"),
    "rotation_singular": (lambda c: _bad(c, cameras=_cam(c, R=np.diag([1.0, 1.0, 0.0]))), r"cameras\[0\]\.R"),
    "camera_skew": (lambda c: _bad(c, cameras=_cam(c, K=np.array([[40.0, 1.0, 8], [0, 40, 8], [0, 0, 1]]))),
                    r"cameras\[0\]\.K: expected a pinhole"),
    "camera_nan": (lambda c: _bad(c, cameras=_cam(c, t=np.array([0.0, np.nan, 1.0]))), r"cameras\[0\]\.t"),
    "width_zero": (lambda c: _bad(c, cameras=_cam(c, width=0)), r"cameras\[0\]\.width"),
    "height_zero": (lambda c: _bad(c, cameras=_cam(c, height=0)), r"cameras\[0\]\.height"),
    "sizes_differ": (lambda c: _bad(c, cameras=c["cameras"] + _cam(c, width=c["cameras"][0].width + 1)),
                     r"cameras\[1\]: image size"),
    "no_cameras": (lambda c: _bad(c, cameras=[]), r"cameras: expected a Camera"),
    "near_zero": (lambda c: _bad(c, near=0.0), r"near: expected a positive"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_input_raises_before_any_kernel(name, monkeypatch):
    def boom(*a, **k):
        raise AssertionError("a kernel ran before the input was rejected")

    for kname in ("project", "fill_tiles", "raster_forward", "raster_backward", "project_backward",
                  "quat_to_rotmat", "quat_to_rotmat_vjp"):
        monkeypatch.setattr(K, kname, boom)
    make, pattern = BAD[name]
    c = make(make_case(seed=1, n=12, W=16, H=16))
    with pytest.raises(PicaError, match=pattern):
        render(c.pop("means"), c.pop("scales"), c.pop("opacity_logits"), c.pop("colours"), c.pop("cameras"), **c)


# ----------------------------------------------------------------------------- other precision
def test_parity_in_the_other_precision():
    if os.environ.get("PICA_SPLAT_CHILD"):
        pytest.skip("already the other-precision run")
    other = "f32" if precision() == "f64" else "f64"
    env = dict(os.environ, PICA_TI_PRECISION=other, PICA_TI_TEST_PRECISION=other, PICA_SPLAT_CHILD="1")
    root = Path(__file__).resolve().parent.parent
    r = subprocess.run([sys.executable, "-m", "pytest", "-x", "-p", "no:cacheprovider", "-o", "addopts=",
                        str(Path(__file__)), "-k", "forward_matches or gradients_match or edge_cases or empty_tiles"],
                       cwd=root, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    n_cases = 2 * len(CASES) + len(EDGE) + 1
    assert f"{n_cases} passed" in r.stdout, r.stdout[-2000:]
