"""The one energy: Taichi kernels against the dense torch reference, finite differences and
an analytic spring; the torch Function's gradients by gradcheck."""


import os
import numpy as np
import pytest
import torch

from pica_ti.cloth.model import ClothModel, dihedral_angles, hinges_of
from pica_ti.cloth.energy import ContactSet, StepInputs, TERMS, energy_terms_torch, material_params
from pica_ti.cloth.material import Material
from pica_ti.kernels.energy import ClothKernels, IncrementalPotential

pytestmark = pytest.mark.f64  # gradient and parity checks to 1e-10

F64 = os.environ.get("PICA_TI_TEST_PRECISION", "f64") == "f64"  # the precision pytestmark gives
RTOL = 1e-10 if F64 else 2e-4


def wavy_sheet(n=7, size=0.3, seed=0):
    """A curved, irregular open sheet (so hinges have non-zero rest angles)."""
    rng = np.random.default_rng(seed)
    u = np.linspace(0, size, n)
    X, Z = np.meshgrid(u, u, indexing="ij")
    Y = 1.0 + 0.03 * np.sin(8 * X) * np.cos(6 * Z)
    v = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1) + rng.normal(scale=0.002, size=(n * n, 3))
    idx = np.arange(n * n).reshape(n, n)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i, j + 1], idx[i + 1, j + 1]
            f += [[a, c, b], [b, c, d]] if (i + j) % 2 else [[a, c, d], [a, d, b]]
    return v, np.array(f)


@pytest.fixture(scope="module")
def case():
    v, f = wavy_sheet()
    mat = Material(density=0.25, stretch=40.0, shear=8.0, bending=3e-5, damping=0.02, friction=0.4)
    m = ClothModel.from_mesh("sheet", v, f, [0, 1, 2], material=mat)
    n = m.num_vertices
    rng = np.random.default_rng(3)
    normal = rng.normal(size=(n, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    x = v + rng.normal(scale=0.004, size=(n, 3))
    # contact points 0-6 mm "below" x along the normal: every active contact violates eps
    point = x - normal * rng.uniform(0.0, 0.006, size=(n, 1))
    cs = ContactSet(point, normal, rng.random(n) < 0.6, rng.uniform(0.0, 2.0, n), rng.normal(scale=2e-3, size=(n, 3)))
    inputs = StepInputs(v, rng.normal(scale=0.2, size=(n, 3)), 1 / 30, v, cs, kappa=2e4, eps=0.004, eps_u=1e-3,
                        damping=mat.damping, friction=mat.friction)
    K = ClothKernels(m)
    K.set_inputs(inputs)
    return m, K, inputs, x


def test_hinges_and_dihedral_on_a_folded_pair():
    # two triangles sharing edge a-b, folded by a known angle about it
    a, b = np.zeros(3), np.array([1.0, 0, 0])
    ang = 0.7
    c = np.array([0.5, 1.0, 0.0])
    d = np.array([0.5, -np.cos(ang), np.sin(ang)])
    v = np.stack([a, b, c, d])
    f = np.array([[0, 1, 2], [1, 0, 3]])
    h = hinges_of(f)
    assert h.tolist() == [[0, 1, 2, 3]]
    assert abs(abs(dihedral_angles(v, h)[0]) - ang) < 1e-12


def test_kernel_terms_match_torch_reference(case):
    m, K, inputs, x = case
    tk = K.energy_terms(x)
    tr = energy_terms_torch(m, torch.tensor(x), inputs, torch.tensor(material_params(m))).numpy()
    for name, a, b in zip(TERMS, tk, tr):
        assert a == pytest.approx(b, rel=RTOL, abs=1e-12), name
    assert (tr[[2, 3, 4, 5, 6, 7]] > 0).all()  # every term is exercised


def test_kernel_gradient_matches_autograd(case):
    m, K, inputs, x = case
    xt = torch.tensor(x, requires_grad=True)
    energy_terms_torch(m, xt, inputs, torch.tensor(material_params(m))).sum().backward()
    g = K.gradient(x)
    assert np.abs(g - xt.grad.numpy()).max() <= RTOL * 10 * np.abs(g).max()


def test_kernel_gradient_matches_finite_differences(case):
    if not F64:
        pytest.skip("finite differences of the energy need f64")
    m, K, inputs, x = case
    g = K.gradient(x)
    rng = np.random.default_rng(5)
    for _ in range(6):
        d = rng.normal(size=x.shape)
        h = 1e-6
        fd = (K.energy(x + h * d) - K.energy(x - h * d)) / (2 * h)
        assert fd == pytest.approx((g * d).sum(), rel=1e-6)


def test_hessian_product_is_exact_where_nothing_is_projected(case):
    if not F64:
        pytest.skip("needs f64")
    m, K, inputs, _ = case
    # all springs stretched, no bending or friction: the PSD approximation is the Hessian
    K.set_params([0.25, 40.0, 8.0, 0.0])
    inp = StepInputs(inputs.x_prev, inputs.v_prev, inputs.dt, inputs.pin_target, inputs.contacts, inputs.kappa,
                     inputs.eps, inputs.eps_u, inputs.damping, 0.0)
    K.set_inputs(inp)
    x = m.rest * 1.04
    p = np.random.default_rng(1).normal(size=x.shape)
    p[m.pinned] = 0
    Hp = K.hessian_matvec(p, x)
    h = 1e-6
    fd = (K.gradient(x + h * p, free_only=True) - K.gradient(x - h * p, free_only=True)) / (2 * h)
    assert np.abs(Hp - fd).max() < 1e-6 * np.abs(Hp).max()
    K.set_params(material_params(m))
    K.set_inputs(inputs)


def test_jacobi_step_is_the_block_diagonal_newton_step_of_the_hessian(case):
    """The fused Jacobi kernel (diagonal blocks only) against the 3x3 diagonal blocks of the
    full PSD Hessian read column by column through its matrix-free product: -B_v^-1 g_v per
    free vertex, zero at pins."""
    m, K, inputs, x = case
    K.set_inputs(inputs)
    d = K.jacobi_step(x)
    g = K.gradient(x, free_only=True)
    n = m.num_vertices
    ref = np.zeros((n, 3))
    blocks = np.zeros((n, 3, 3))
    for v in range(n):
        for k in range(3):
            e = np.zeros((n, 3))
            e[v, k] = 1.0
            blocks[v, :, k] = K.hessian_matvec(e, x)[v]
    K.gradient(x, free_only=True)  # hessian_matvec left its own buffers: reload the gradient
    for v in np.flatnonzero(~m.pinned):
        B = blocks[v] + 1e-9 * (np.trace(blocks[v]) / 3 + 1e-12) * np.eye(3)
        ref[v] = -np.linalg.solve(B, g[v])
    tol = 1e-9 if F64 else 1e-3
    np.testing.assert_allclose(d, ref, rtol=tol, atol=tol * np.abs(ref).max())
    assert np.abs(d[~m.pinned]).min() > 0 and (d[m.pinned] == 0).all()
    # the slope it reports is g . d
    np.testing.assert_allclose(K.update_jacobi_dir(), float(np.sum(g * d)), rtol=tol)


def test_single_spring_analytic():
    v = np.array([[0.0, 1.0, 0.0], [0.1, 1.0, 0.0], [0.0, 1.0, 0.1]])
    m = ClothModel.from_mesh("tri", v, np.array([[0, 2, 1]]), [], material=Material(density=1.0, stretch=10.0,
                                                                                     shear=0.0, bending=0.0))
    K = ClothKernels(m)
    K.set_inputs(StepInputs(v, np.zeros((3, 3)), 1.0, v, ContactSet.empty(3)))
    x = v.copy()
    x[1, 0] = 0.13  # stretch edge 0-1 from 0.1 m to 0.13 m
    t = K.energy_terms(x)
    # exact: edges (0,1): L 0.1 -> 0.13; (1,2): L sqrt(0.02) -> sqrt(0.13^2+0.1^2); (0,2) unchanged
    A = 0.005
    L12, l12 = np.sqrt(0.02), np.hypot(0.13, 0.1)
    expect = 0.5 * 10 * A / 0.01 * 0.03 ** 2 + 0.5 * 10 * A / L12 ** 2 * (l12 - L12) ** 2
    assert t[2] == pytest.approx(expect, rel=RTOL)
    assert t[1] == pytest.approx(9.81 * (A / 3) * 3 * 1.0, rel=RTOL)  # m g y with y = 1 m
    assert t[0] == pytest.approx(0.5 * (A / 3) * 0.03 ** 2, rel=RTOL)  # inertia, dt = 1 s, x_tilde = rest


def test_incremental_potential_gradcheck(case):
    if not F64:
        pytest.skip("gradcheck needs f64")
    m, K, inputs, x = case
    xt = torch.tensor(x, requires_grad=True)
    params = torch.tensor(material_params(m), requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: IncrementalPotential.apply(a, b, K, inputs), (xt, params),
                                    eps=1e-7, atol=1e-5, rtol=1e-4)
    # and parity with the torch reference's parameter gradient
    E = energy_terms_torch(m, xt, inputs, params).sum()
    gx, gp = torch.autograd.grad(E, (xt, params))
    E2 = IncrementalPotential.apply(xt, params, K, inputs)
    gx2, gp2 = torch.autograd.grad(E2, (xt, params))
    assert torch.allclose(gp, gp2, rtol=1e-9) and torch.allclose(gx, gx2, rtol=1e-9, atol=1e-9)


def test_serial_loops_give_the_parallel_results(case):
    """PICA_TI_CLOTH_LOOPS=serial compiles the same kernels with one-thread loops: energy
    terms, gradient, Hessian products and a PCG solve agree with the parallel build (only
    the order of the float reductions differs)."""
    m, K, inputs, x = case
    S = ClothKernels(m, serial=True)
    assert S.k is not K.k  # a separate build
    S.set_inputs(inputs)
    K.set_inputs(inputs)
    tol = dict(rtol=1e-9, atol=1e-12) if F64 else dict(rtol=2e-4, atol=1e-7)
    np.testing.assert_allclose(S.energy_terms(x), K.energy_terms(x), **tol)
    np.testing.assert_allclose(S.gradient(x, free_only=True), K.gradient(x, free_only=True), **tol)
    p = np.random.default_rng(5).normal(size=x.shape)
    hp = K.hessian_matvec(p, x)
    np.testing.assert_allclose(S.hessian_matvec(p, x), hp, rtol=tol["rtol"], atol=tol["rtol"] * np.abs(hp).max())
    for k in (K, S):
        k.set_x(x)
        k.update_gradient(True)
        k.update_hessian()
        k.pcg(40, 1e-8)
    dk = K.dx.to_numpy()
    np.testing.assert_allclose(S.dx.to_numpy(), dk, rtol=1e-6 if F64 else 1e-2, atol=1e-6 * np.abs(dk).max())
    assert np.abs(dk).max() > 0
