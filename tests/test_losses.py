"""Reconstruction losses (Eq. 10-15) against known answers and brute-force references."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pica_ti.avatar.penalty import collision_penalty

from pica_ti.avatar.losses import (distance_loss, edge_length_loss, label_bce, laplacian_loss, mse, normal_consistency, opacity_sparsity,
                            psnr, ssim, ssim_map, uniform_laplacian)


def T(x):
    return torch.tensor(x, dtype=torch.float64)



def grid(n=6, jitter=0.0, seed=0):
    """A flat n x n vertex grid in the z = 0 plane, optionally jittered in-plane."""
    rng = np.random.default_rng(seed)
    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], 1)
    v[:, :2] += jitter * rng.uniform(-1, 1, (n * n, 2)) / n
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            f += [[a, b, c], [a, c, d]]
    return T(v), torch.tensor(f)


def brute_neighbours(f, V):
    nb = [set() for _ in range(V)]
    for tri in f.tolist():
        for a in tri:
            for b in tri:
                if a != b:
                    nb[a].add(b)
    return nb


# ----------------------------------------------------------------------------- geometry
def test_flat_mesh_has_zero_laplacian_and_normal_loss():
    v, f = grid(7, jitter=0.3)
    assert float(laplacian_loss(v, f)) < 1e-28
    assert float(normal_consistency(v, f)) < 1e-14
    # the same mesh tilted and moved stays flat
    R = T([[0.6, 0.0, -0.8], [0.0, 1.0, 0.0], [0.8, 0.0, 0.6]])
    w = v @ R.T + T([0.3, -1.0, 2.0])
    assert float(laplacian_loss(w, f)) < 1e-28
    assert float(normal_consistency(w, f)) < 1e-14


def test_laplacian_matches_brute_force_on_a_bumpy_mesh():
    v, f = grid(6, jitter=0.2, seed=1)
    rng = np.random.default_rng(2)
    v = v.clone()
    v[:, 2] = T(rng.normal(0, 0.05, len(v)))
    nb = brute_neighbours(f, len(v))
    L = uniform_laplacian(v, f)
    for i in range(len(v)):
        ref = v[i] - v[sorted(nb[i])].mean(0)
        assert torch.allclose(L[i], ref, atol=1e-14)
    # the normal part, with area-weighted vertex normals computed face by face
    n = torch.zeros_like(v)
    for a, b, c in f.tolist():
        n[a] += torch.linalg.cross(v[b] - v[a], v[c] - v[a])
        n[b] += torch.linalg.cross(v[b] - v[a], v[c] - v[a])
        n[c] += torch.linalg.cross(v[b] - v[a], v[c] - v[a])
    n = n / n.norm(dim=1, keepdim=True)
    expected = np.mean([float((L[i] @ n[i]) ** 2) for i in range(len(v))])
    assert float(laplacian_loss(v, f)) == pytest.approx(expected, rel=1e-10)
    assert expected > 1e-5


def test_laplacian_against_a_template_sees_only_the_change():
    v, f = grid(5)
    assert float(laplacian_loss(v + T([0.2, 0.1, -0.4]), f, reference=v)) < 1e-28
    # one interior vertex moved by d: it contributes |d|^2, each neighbour j |d/deg_j|^2
    k = 2 * 5 + 2
    d = T([0.01, -0.02, 0.03])
    w = v.clone()
    w[k] += d
    nb = brute_neighbours(f, len(v))
    expected = (float(d @ d) + sum(float(d @ d) / len(nb[j]) ** 2 for j in nb[k])) / len(v)
    assert float(laplacian_loss(w, f, reference=v)) == pytest.approx(expected, rel=1e-12)


def test_edge_length_loss_sees_shrinking_not_rigid_motion():
    """A rotated and shifted copy costs nothing; a uniform scaling by s costs (s - 1)^2; a
    lifted corner costs its edges' share, against a brute-force count of the grid's edges."""
    v, f = grid(5, jitter=0.2)
    c, s_ = math.cos(0.7), math.sin(0.7)
    R = T([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
    assert float(edge_length_loss(v @ R.T + T([1.0, -2.0, 0.5]), f, v)) < 1e-28
    assert float(edge_length_loss(0.9 * v, f, v)) == pytest.approx(0.01, rel=1e-12)
    edges = {tuple(sorted((a, b))) for tri in f.tolist() for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0]))}
    w = v.clone()
    w[0, 2] += 0.05  # the corner vertex 0 lifts: only its edges change
    want = sum((float((w[a] - w[b]).norm() / (v[a] - v[b]).norm()) - 1) ** 2 for a, b in edges) / len(edges)
    assert float(edge_length_loss(w, f, v)) == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("phi", [0.0, 0.3, 1.2, 2.5])
def test_normal_consistency_of_a_hinge(phi):
    v = T([[0.0, 0, 0], [1.0, 0, 0], [0.5, 1.0, 0], [0.5, -math.cos(phi), -math.sin(phi)]])
    f = torch.tensor([[0, 1, 2], [1, 0, 3]])
    assert float(normal_consistency(v, f)) == pytest.approx(1 - math.cos(phi), abs=1e-14)


def test_distance_loss():
    a = torch.zeros(4, 3, dtype=torch.float64)
    b = a.clone()
    b[1] = T([0.0, 0.03, 0.04])
    assert float(distance_loss(b, a)) == pytest.approx(0.05 ** 2 / 4, rel=1e-12)


# ----------------------------------------------------------------------------- collision (Eq. 15)
def cube(h=0.2):
    """A 2h box, each face split into 4 x 4 squares, so that the middle of a face is flat
    with flat neighbours (the penalty uses interpolated vertex normals)."""
    import trimesh

    m = trimesh.creation.box(extents=(2 * h, 2 * h, 2 * h))
    v, f = m.vertices, m.faces
    for _ in range(2):
        v, f = trimesh.remesh.subdivide(v, f)
    v, f = torch.tensor(v, dtype=torch.float64), torch.tensor(f, dtype=torch.int64)
    n = torch.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]], dim=1)
    assert ((n * v[f].mean(1)).sum(1) > 0).all()  # the test's own mesh is outward
    return v, f


def test_collision_inside_is_penalised_outside_is_not():
    bv, bf = cube()
    eps = 0.002
    inside = torch.tensor([[0.01, 0.19, 0.03]], dtype=torch.float64, requires_grad=True)       # 1 cm under the top face
    e = collision_penalty(inside, bv, bf, eps=eps, kappa=1.0, radius=0.05)
    assert float(e.detach()) == pytest.approx((eps + 0.01) ** 3, rel=1e-9)
    e.backward()
    assert torch.allclose(inside.grad, torch.tensor([[0.0, -3 * (eps + 0.01) ** 2, 0.0]], dtype=torch.float64), atol=1e-12)
    outside = torch.tensor([[0.0, 0.23, 0.0], [0.25, 0.0, 0.05]], dtype=torch.float64)
    assert float(collision_penalty(outside, bv, bf, eps=eps, kappa=1.0, radius=0.05)) == 0.0
    # within eps outside the surface still costs (eps - distance)^3
    near = torch.tensor([[0.0, 0.2005, 0.0]], dtype=torch.float64)
    assert float(collision_penalty(near, bv, bf, eps=eps, kappa=1.0, radius=0.05)) == pytest.approx(0.0015 ** 3, rel=1e-6)


# ----------------------------------------------------------------------------- images
def test_opacity_term_peaks_at_one_half():
    z = torch.linspace(-8, 8, 161, dtype=torch.float64)
    vals = torch.stack([opacity_sparsity(x[None]) for x in z])
    o = torch.sigmoid(z)
    assert torch.allclose(vals, torch.log(o) + torch.log(1 - o), atol=1e-9)
    i = int(torch.argmax(vals))
    assert float(z[i]) == pytest.approx(0.0, abs=1e-12)
    assert float(vals[i]) == pytest.approx(-2 * math.log(2), rel=1e-12)
    assert (torch.diff(vals[i:]) < 0).all() and (torch.diff(vals[:i + 1]) > 0).all()
    assert float(opacity_sparsity(T([60.0]))) < -50   # finite far out, still falling


def test_mse_psnr_and_bce():
    a = torch.full((8, 8, 3), 0.5, dtype=torch.float64)
    assert float(mse(a, a + 0.1)) == pytest.approx(0.01, rel=1e-10)
    assert psnr(a, a + 0.1) == pytest.approx(20.0, rel=1e-10)
    assert psnr(a, a) == math.inf
    rng = np.random.default_rng(3)
    p, t = torch.tensor(rng.uniform(0.01, 0.99, (9, 7))), torch.tensor(rng.uniform(0, 1, (9, 7)))
    ref = torch.nn.functional.binary_cross_entropy(p, t)
    assert float(label_bce(p, t)) == pytest.approx(float(ref), rel=1e-10)


def ssim_brute(x: np.ndarray, y: np.ndarray, win=11, sigma=1.5) -> np.ndarray:
    """Textbook SSIM, one window at a time (valid region), per channel."""
    g = np.exp(-((np.arange(win) - (win - 1) / 2) ** 2) / (2 * sigma ** 2))
    w = np.outer(g, g)
    w /= w.sum()
    H, W, C = x.shape
    out = np.zeros((H - win + 1, W - win + 1, C))
    for c in range(C):
        for i in range(H - win + 1):
            for j in range(W - win + 1):
                a, b = x[i:i + win, j:j + win, c], y[i:i + win, j:j + win, c]
                ma, mb = (w * a).sum(), (w * b).sum()
                va, vb = (w * (a - ma) ** 2).sum(), (w * (b - mb) ** 2).sum()
                cov = (w * (a - ma) * (b - mb)).sum()
                out[i, j, c] = ((2 * ma * mb + 1e-4) * (2 * cov + 9e-4)) / ((ma ** 2 + mb ** 2 + 1e-4) * (va + vb + 9e-4))
    return out


def test_ssim_against_brute_force_and_analytic_cases():
    rng = np.random.default_rng(4)
    x = rng.uniform(0, 1, (18, 20, 3))
    y = np.clip(x + rng.normal(0, 0.1, x.shape), 0, 1)
    ours = ssim_map(torch.tensor(x), torch.tensor(y)).numpy()
    assert np.allclose(ours, ssim_brute(x, y), atol=1e-10)
    assert float(ssim(torch.tensor(x), torch.tensor(x))) == pytest.approx(1.0, abs=1e-12)
    # constant images: only the luminance term is left
    a, b = 0.3, 0.6
    s = float(ssim(torch.full((16, 16), a, dtype=torch.float64), torch.full((16, 16), b, dtype=torch.float64)))
    assert s == pytest.approx((2 * a * b + 1e-4) / (a * a + b * b + 1e-4), rel=1e-10)


def test_optional_perceptual_term_loads_a_local_torchscript_file(tmp_path):
    from pica_ti.errors import PicaError
    from pica_ti.avatar.losses import load_perceptual, perceptual

    class SquaredError(torch.nn.Module):   # stands in for an exported LPIPS network
        def forward(self, a, b):
            return ((a - b) ** 2).mean(dim=(1, 2, 3))

    path = tmp_path / "metric.pt"
    torch.jit.script(SquaredError()).save(str(path))
    net = load_perceptual(path)
    rng = np.random.default_rng(5)
    x, y = T(rng.uniform(0, 1, (6, 5, 3))), T(rng.uniform(0, 1, (6, 5, 3)))
    # the images are mapped from [0,1] to [-1,1], so the squared error is 4x larger
    assert float(perceptual(net, x, y)) == pytest.approx(4 * float(mse(x, y)), rel=1e-6)
    with pytest.raises(PicaError, match="does not exist.*nothing is downloaded"):
        load_perceptual(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_text("not a model")
    with pytest.raises(PicaError, match="is not a TorchScript module"):
        load_perceptual(tmp_path / "junk.pt")


def test_torch_vertex_normals_match_the_mesh_modules_and_backprop():
    """The differentiable normals of the Laplacian loss are the numpy mesh normals (one
    definition, two implementations pinned here), batched, with a finite-difference gradient."""
    from pica_ti.avatar.losses import vertex_normals as torch_normals
    from pica_ti.mesh.topology import vertex_normals as numpy_normals

    rng = np.random.default_rng(3)
    u, v = np.meshgrid(np.linspace(0, 1, 6), np.linspace(0, 1, 5))
    x = np.stack([u.ravel(), v.ravel(), 0.2 * np.sin(3 * u.ravel()) * np.cos(2 * v.ravel())], 1)
    idx = np.arange(30).reshape(5, 6)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
    X = np.stack([x, x + rng.normal(scale=0.01, size=x.shape)])
    got = torch_normals(torch.from_numpy(X), torch.from_numpy(f)).numpy()
    for t in range(2):
        np.testing.assert_allclose(got[t], numpy_normals(X[t], f), atol=1e-12)
    xt = torch.from_numpy(X[1]).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda y: torch_normals(y, torch.from_numpy(f)), (xt,), eps=1e-6, atol=1e-6)
