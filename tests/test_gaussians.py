"""Mesh-aligned Gaussians (Eq. 4-6), K per face, the render's gradient w.r.t. vertex
positions by finite differences, and the 3DGS PLY export.

Tolerances: the finite-difference test (f64 runtime only) uses central differences with
h = 1e-6 m and requires |analytic - FD| <= 1e-5 x max|FD| + 1e-4 |FD| per coordinate; the
kernel-vs-reference vertex gradient is held to the test_splat tolerances of the session's
precision.
"""


import math

import meshio
import numpy as np
import pytest
import torch
import trimesh

from pica_ti import runtime
from pica_ti.cameras import Camera, look_at
from pica_ti.errors import PicaError
from pica_ti.splat.gaussians import (K_MAX, PLY_FIELDS, SH_C0, MeshGaussians, anchor_barycentrics, gaussians_per_face,
                               mesh_gaussians, read_3dgs_ply, rotmat_to_quat, write_3dgs_ply)
from pica_ti.splat.render import render
from pica_ti.splat.reference import quat_to_rotmat_reference, render_reference

pytestmark = pytest.mark.f64  # gradient and parity checks to 1e-10

DT = torch.float64
EQUI = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, math.sqrt(3) / 2]])


def test_anchors_spread_evenly_over_the_triangle():
    n = 120
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    m = i + j <= n
    samples = np.stack([1 - (i[m] + j[m]) / n, i[m] / n, j[m] / n], 1) @ EQUI
    for k in range(1, K_MAX + 1):
        b = anchor_barycentrics(k)
        assert b.shape == (k, 3)
        assert np.allclose(b.sum(1), 1) and (b >= -1e-12).all()
        pts = b @ EQUI
        cover = np.sqrt(((samples[:, None] - pts[None]) ** 2).sum(-1)).min(1).max()
        assert cover * math.sqrt(k) < 0.9, (k, cover)          # no large hole anywhere
        if k > 1:
            sep = min(np.linalg.norm(pts[a] - pts[c]) for a in range(k) for c in range(a + 1, k))
            assert sep * math.sqrt(k) > 0.45, (k, sep)           # no two anchors bunched up
    assert np.allclose(anchor_barycentrics(1), 1 / 3)
    with pytest.raises(PicaError, match="k: expected"):
        anchor_barycentrics(14)


def test_mesh_gaussians_follow_eq_4_to_6():
    g = torch.Generator().manual_seed(0)
    V = torch.rand(5, 3, generator=g, dtype=DT)
    F = torch.tensor([[0, 1, 2], [1, 3, 2], [2, 3, 4]])
    lay = MeshGaussians.build([3, 1, 13])
    assert lay.count == 17 and list(lay.k_per_face()) == [3, 1, 13]
    s2 = torch.rand(17, generator=g, dtype=DT) + 0.1
    s3 = torch.rand(17, generator=g, dtype=DT) + 0.1
    delta = torch.rand(17, generator=g, dtype=DT) * 0.01
    means, scales, R = mesh_gaussians(V, F, lay, s2, s3, delta, eps=1e-4)
    for i in range(17):
        f = int(lay.face[i])
        p = V[F[f]].numpy()
        p0 = p.mean(0)
        n = np.cross(p[1] - p[0], p[2] - p[0])
        n /= np.linalg.norm(n)
        b = lay.bary[i].numpy()
        assert np.allclose(means[i].numpy(), b @ p + delta[i].item() * n, atol=1e-12)          # Eq. 4
        # paper's p_i1, p_i2 are the face's first and second vertices (p[0], p[1] here)
        r2 = (p[0] - p0) / np.linalg.norm(p[0] - p0)
        assert np.allclose(R[i].numpy(), np.stack([n, r2, np.cross(n, r2)], 1), atol=1e-12)   # Eq. 5
        want = [1e-4, np.linalg.norm(p[0] - p0) * s2[i].item(), np.linalg.norm(p[1] - p0) * s3[i].item()]
        assert np.allclose(scales[i].numpy(), want, atol=1e-12)                                 # Eq. 6
        Sig = R[i].numpy() @ np.diag(scales[i].numpy() ** 2) @ R[i].numpy().T
        assert abs(n @ Sig @ n - 1e-8) < 1e-14                                                  # flat
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=DT).expand(17, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(17, dtype=DT), atol=1e-12)
    # the layout's starting parameters give every face's Gaussians spread / sqrt(K)
    p = lay.init_params(DT)
    assert torch.allclose(p["s2"][:3], torch.full((3,), 0.6 / math.sqrt(3), dtype=DT))
    with pytest.raises(PicaError, match="s2: expected a \\(17,\\) tensor"):
        mesh_gaussians(V, F, lay, s2[:3], s3)


def _camera(W=24, H=24, f=30.0, eye=(0.4, 0.5, 2.5)):
    R, t = look_at(np.array(eye), np.zeros(3))
    return Camera(np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]]), R, t, W, H)


def test_gaussians_per_face_follows_projected_area():
    cam = _camera(W=100, H=100, f=100.0, eye=(0.0, 0.0, 2.0))
    # two faces facing the camera: areas in pixels are known in closed form
    V = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0], [0.02, 0, 0], [0, 0.02, 0],
                  [0, 0, 3.0], [0.1, 0, 3.0], [0, 0.1, 3.0]], float)   # last face is behind the camera
    F = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8]])
    big = 0.5 * (0.1 * 100 / 2.0) ** 2        # 12.5 px^2
    small = 0.5 * (0.02 * 100 / 2.0) ** 2     # 0.5 px^2
    k = gaussians_per_face(V, F, cam, px_per_gaussian=2.0)
    assert list(k) == [math.ceil(big / 2.0), 1, 1]
    assert list(gaussians_per_face(V, F, cam, px_per_gaussian=0.5)) == [13, 1, 1]      # capped at 13
    # a larger target resolution (same field of view) needs more Gaussians
    cam2 = _camera(W=200, H=200, f=200.0, eye=(0.0, 0.0, 2.0))
    assert gaussians_per_face(V, F, cam2, px_per_gaussian=8.0)[0] == math.ceil(4 * big / 8.0)


def _sphere(dtype=DT):
    m = trimesh.creation.icosphere(subdivisions=0, radius=0.5)
    return torch.tensor(m.vertices, dtype=dtype), torch.tensor(m.faces, dtype=torch.int64)


def _sphere_render_loss(fn, V, F, lay, params, cams, weights):
    means, scales, rot = mesh_gaussians(V, F, lay, params["s2"], params["s3"], params["delta"], eps=1e-4)
    o = fn(means, scales, params["logits"], params["colours"], cams, rotmats=rot, labels=params["labels"],
           background=params["bg"])
    return sum((getattr(o, k) * weights[k]).sum() for k in ("colour", "alpha", "label", "depth"))


def _sphere_setup():
    V, F = _sphere()
    cams = [_camera(), _camera(eye=(-2.0, 0.8, 1.2))]
    k = gaussians_per_face(V.numpy(), F.numpy(), cams, px_per_gaussian=6.0)
    assert k.min() >= 1 and k.max() <= K_MAX and len(set(k.tolist())) > 1   # K varies between faces
    lay = MeshGaussians.build(k)
    g = torch.Generator().manual_seed(3)
    G = lay.count
    p = lay.init_params(DT, spread=0.7)
    p["s2"] = p["s2"] * (0.8 + 0.4 * torch.rand(G, generator=g, dtype=DT))
    p["s3"] = p["s3"] * (0.8 + 0.4 * torch.rand(G, generator=g, dtype=DT))
    p["delta"] = 0.01 * (torch.rand(G, generator=g, dtype=DT) - 0.5)
    p["logits"] = torch.logit(0.2 + 0.2 * torch.rand(G, generator=g, dtype=DT))
    p["colours"] = torch.rand(G, 3, generator=g, dtype=DT)
    p["labels"] = (lay.face % 2).to(DT)
    p["bg"] = torch.tensor([0.2, 0.3, 0.4], dtype=DT)
    W = H = 24
    weights = {k: torch.rand(shape, generator=g, dtype=DT) for k, shape in
               (("colour", (2, H, W, 3)), ("alpha", (2, H, W)), ("label", (2, H, W)), ("depth", (2, H, W)))}
    return V, F, lay, p, cams, weights


def test_vertex_gradient_matches_finite_differences():
    if runtime.ensure().precision != "f64":
        pytest.skip("finite differences need the f64 runtime")
    V, F, lay, p, cams, weights = _sphere_setup()
    Vg = V.clone().requires_grad_(True)
    loss = _sphere_render_loss(render, Vg, F, lay, p, cams, weights)
    (grad,) = torch.autograd.grad(loss, Vg)
    assert float(loss.detach()) > 0 and torch.isfinite(grad).all()
    h = 1e-6
    fd = torch.zeros_like(V)
    with torch.no_grad():
        for i in range(V.shape[0]):
            for d in range(3):
                Vp, Vm = V.clone(), V.clone()
                Vp[i, d] += h
                Vm[i, d] -= h
                fd[i, d] = (_sphere_render_loss(render, Vp, F, lay, p, cams, weights)
                            - _sphere_render_loss(render, Vm, F, lay, p, cams, weights)) / (2 * h)
    scale = float(fd.abs().max())
    assert scale > 1.0
    err = (grad - fd).abs()
    assert (err <= 1e-5 * scale + 1e-4 * fd.abs()).all(), (float(err.max()), scale)


def test_vertex_gradient_matches_reference():
    V, F, lay, p, cams, weights = _sphere_setup()
    grads = []
    for fn in (render, render_reference):
        Vg = V.clone().requires_grad_(True)
        grads.append(torch.autograd.grad(_sphere_render_loss(fn, Vg, F, lay, p, cams, weights), Vg)[0])
    a, b = grads
    rel = (1e-8, 1e-8) if runtime.ensure().precision == "f64" else (1e-4, 1e-3)
    scale = float(b.abs().max())
    assert scale > 1.0
    assert ((a - b).abs() <= rel[0] * scale + rel[1] * b.abs()).all(), float((a - b).abs().max())


def test_mesh_render_is_opaque_where_the_mesh_is():
    """Mesh-aligned Gaussians at the starting spread close the surface: the silhouette of the
    sphere renders nearly opaque, the outside stays empty."""
    V, F = _sphere()
    cam = _camera(W=48, H=48, f=60.0, eye=(0.0, 0.0, 2.5))
    lay = MeshGaussians.build(gaussians_per_face(V.numpy(), F.numpy(), cam, px_per_gaussian=4.0))
    p = lay.init_params(DT)
    means, scales, rot = mesh_gaussians(V, F, lay, p["s2"], p["s3"])
    with torch.no_grad():
        o = render(means, scales, torch.full((lay.count,), 4.0, dtype=DT), torch.ones(lay.count, 3, dtype=DT), cam,
                   rotmats=rot)
    ys, xs = np.mgrid[0:48, 0:48] + 0.5
    r = np.hypot(xs - 24, ys - 24)
    inner = r < 0.5 * 0.5 * 60 / 2.5 * 0.8       # well inside the icosahedron's inscribed outline
    assert float(o.alpha[0][torch.from_numpy(inner)].min()) > 0.9
    assert float(o.alpha[0][torch.from_numpy(r > 16)].max()) == 0.0          # vertices project to r = 12 px


def test_rotmat_to_quat_round_trip():
    q = torch.randn(50, 4, generator=torch.Generator().manual_seed(9), dtype=DT)
    R = quat_to_rotmat_reference(q)
    q2 = rotmat_to_quat(R.numpy())
    assert np.allclose(quat_to_rotmat_reference(torch.from_numpy(q2)).numpy(), R.numpy(), atol=1e-12)
    assert (q2[:, 0] >= 0).all() and np.allclose(np.linalg.norm(q2, axis=1), 1)


def test_3dgs_ply_export(tmp_path):
    V, F = _sphere()
    lay = MeshGaussians.build(np.full(len(F), 2))
    p = lay.init_params(DT)
    means, scales, rot = mesh_gaussians(V, F, lay, p["s2"], p["s3"])
    n = lay.count
    logits = torch.linspace(-2, 2, n, dtype=DT)
    cols = torch.rand(n, 3, generator=torch.Generator().manual_seed(1), dtype=DT)
    path = write_3dgs_ply(tmp_path / "g.ply", means, scales, rot, logits, cols)
    head = path.read_bytes()[:300].decode("ascii", "replace")
    assert head.startswith("ply\nformat binary_little_endian 1.0\nelement vertex %d\n" % n)
    d = read_3dgs_ply(path)
    assert list(d) == PLY_FIELDS
    assert np.allclose(np.stack([d["x"], d["y"], d["z"]], 1), means.numpy(), atol=1e-6)
    assert np.allclose(np.stack([d[f"scale_{i}"] for i in range(3)], 1), np.log(scales.numpy()), atol=1e-5)
    assert np.allclose(d["opacity"], logits.numpy(), atol=1e-6)
    assert np.allclose(np.stack([d[f"f_dc_{i}"] for i in range(3)], 1) * SH_C0 + 0.5, cols.numpy(), atol=1e-6)
    q = np.stack([d[f"rot_{i}"] for i in range(4)], 1).astype(np.float64)
    assert np.allclose(quat_to_rotmat_reference(torch.from_numpy(q)).numpy(), rot.numpy(), atol=1e-5)
    # an independent PLY parser reads the same vertex properties
    m = meshio.read(path)
    assert len(m.points) == n
    assert np.allclose(m.point_data["opacity"], d["opacity"]) and np.allclose(m.point_data["rot_0"], d["rot_0"])
    assert not list(tmp_path.glob(".*tmp"))           # the temporary file was moved into place
    with pytest.raises(PicaError, match="scales: must be positive"):
        write_3dgs_ply(tmp_path / "bad.ply", means, scales * 0, rot, logits, cols)
