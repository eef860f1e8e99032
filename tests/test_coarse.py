"""The coarse-space correction (pica_ti/coarse.py) against independent answers: the
Galerkin matrix against Hessian-vector products of the Taichi kernels, a one-cluster step
against the closed-form minimiser of a free fall, energy descent with contacts, the
Jacobi smoother against a converged minimum, and the training gradient through the coarse
step (envelope theorem) against finite differences."""


import os
import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from pica_ti.mesh import topology as mesh_ops
from pica_ti.cloth.model import ClothModel
from pica_ti.cloth.energy import GRAVITY, ContactSet, StepInputs
from pica_ti.cloth.material import Material
from pica_ti.kernels.energy import ClothKernels
from pica_ti.cloth.twogrid import (GalerkinPlan, _smooth_steps, cluster_labels, coarse_correction,
                                  coarse_step_dense, jacobi_smooth, two_grid_cycle)

from test_mass_spring import sheet  # noqa: E402 - the shared grid builder

pytestmark = pytest.mark.f64  # gradient and parity checks to 1e-10

F64 = os.environ.get("PICA_TI_TEST_PRECISION", "f64") == "f64"  # the precision pytestmark gives


def wavy(n=9, size=0.3):
    """test_mass_spring's vertical sheet (top edge at y = 1), made non-flat."""
    v, f, _ = sheet(n, size)
    v[:, 2] = 0.01 * np.sin(9 * v[:, 0]) * np.cos(7 * (1.0 - v[:, 1]))
    return v, f


MAT = Material(density=0.2, stretch=60.0, shear=10.0, bending=2e-5, damping=0.01, friction=0.0)


def case(pins=(0, 1, 2), seed=0, contacts=True):
    v, f = wavy()
    m = ClothModel.from_mesh("sheet", v, f, list(pins), material=MAT)
    n = m.num_vertices
    rng = np.random.default_rng(seed)
    x = v + rng.normal(scale=0.004, size=(n, 3))
    if contacts:
        normal = np.tile([0.0, 0.0, 1.0], (n, 1))
        point = x - normal * rng.uniform(0.0, 0.005, size=(n, 1))  # 0-5 mm, inside eps = 4 mm for some
        cs = ContactSet(point, normal, rng.random(n) < 0.5, np.zeros(n), np.zeros((n, 3)))
    else:
        cs = ContactSet.empty(n)
    inputs = StepInputs(v, rng.normal(scale=0.1, size=(n, 3)), 1 / 30, v, cs, kappa=2e4, eps=0.004,
                        damping=MAT.damping)
    return m, ClothKernels(m), inputs, x


def test_cluster_labels_are_connected_patches_covering_every_free_vertex():
    v, f = wavy()
    pinned = np.zeros(len(v), bool)
    pinned[:9] = True
    lab = cluster_labels(v, f, pinned, 7)
    assert (lab[pinned] == -1).all()
    assert set(lab[~pinned].tolist()) == set(range(7))
    e = mesh_ops.unique_edges(f)
    for c in range(7):
        idx = np.flatnonzero(lab == c)
        inside = np.isin(e, idx).all(1)
        sub = e[inside]
        remap = {int(k): i for i, k in enumerate(idx)}
        r = np.array([[remap[int(a)], remap[int(b)]] for a, b in sub]).reshape(-1, 2)
        A = csr_matrix((np.ones(len(r)), (r[:, 0], r[:, 1])), shape=(len(idx), len(idx)))
        assert connected_components(A, directed=False)[0] == 1, f"cluster {c} is not connected"
    assert (cluster_labels(v, f, pinned, 1)[~pinned] == 0).all()


@pytest.mark.skipif(not F64, reason="exact comparison needs f64")
def test_galerkin_matrix_matches_hessian_vector_products():
    m, K, inputs, x = case()
    K.set_inputs(inputs)
    K.set_x(x)
    K.update_hessian()
    lab = cluster_labels(m.rest, m.faces, m.pinned, 6)
    C, n = 6, m.num_vertices
    Hc = GalerkinPlan(m, lab, C).assemble(K)
    # independent: P^T (H P) with H P column by column from the matrix-free kernel
    ref = np.zeros((3 * C, 3 * C))
    for c in range(C):
        for k in range(3):
            p = np.zeros((n, 3))
            p[lab == c, k] = 1.0
            y = K.hessian_matvec(p)
            for c2 in range(C):
                ref[3 * c2:3 * c2 + 3, 3 * c + k] = y[lab == c2].sum(0)
    np.testing.assert_allclose(Hc, ref, rtol=1e-10, atol=1e-8 * np.abs(ref).max())
    assert np.abs(Hc - Hc.T).max() <= 1e-9 * np.abs(Hc).max()


@pytest.mark.skipif(not F64, reason="exact comparison needs f64")
def test_the_one_launch_banded_step_is_the_dense_lapack_step():
    """The coarse step the cycle takes (banded Galerkin matrix in clusters renumbered by
    reverse Cuthill-McKee, Cholesky in a kernel, line search on the kernels' buffers) against
    the host path (dense matrix, LAPACK solve, energies of host points): the same point to
    1e-10 m, for few and many clusters, with and without contacts. A band whose off-diagonal
    pairs are summed instead of averaged with their transposes moves the point by 7 mm."""
    for seed, C, contacts in ((0, 6, True), (1, 20, True), (2, 20, False), (3, 0, True)):
        m, K, inputs, x = case(seed=seed, contacts=contacts)
        C = C or int((~m.pinned).sum())  # one cluster per free vertex: the full Newton step
        lab = cluster_labels(m.rest, m.faces, m.pinned, C)
        K.set_inputs(inputs)
        ref = coarse_step_dense(K, m, x, lab)
        got = coarse_correction(K, m, inputs, x, lab, iterations=1)
        assert np.abs(ref - x).max() > 1e-4  # the step moves
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-10)
        band = GalerkinPlan(m, lab, C).band()
        assert band.bw < 3 * C - 1 or C < 3  # a band narrower than the matrix where there is room


@pytest.mark.skipif(not F64, reason="exact comparison needs f64")
def test_one_cluster_step_lands_on_the_free_fall_minimiser():
    """No pins, no contacts, start at the inertial guess of a sheet at rest shape: springs and
    hinges are at rest under any translation, so the minimiser is x~ - g dt^2 y, a rigid
    translation that one Newton step in the translation space reaches exactly."""
    m, K, _, _ = case(pins=(), contacts=False)
    # a rest-shaped start: the inertial guess is the rest mesh moved by dt * v (v uniform)
    v = np.tile([0.3, -0.2, 0.1], (m.num_vertices, 1))
    inputs = StepInputs(m.rest, v, 1 / 30, m.rest, ContactSet.empty(m.num_vertices), damping=MAT.damping)
    x0 = inputs.x_tilde
    lab = cluster_labels(m.rest, m.faces, m.pinned, 1)
    x = coarse_correction(K, m, inputs, x0, lab)
    expect = x0 - np.array([0.0, GRAVITY, 0.0]) * inputs.dt ** 2
    np.testing.assert_allclose(x, expect, atol=1e-12)


def test_coarse_correction_lowers_the_energy_and_keeps_pins():
    for seed in range(3):
        m, K, inputs, x = case(seed=seed)
        lab = cluster_labels(m.rest, m.faces, m.pinned, 8)
        K.set_inputs(inputs)
        E0 = K.energy(x)
        y = coarse_correction(K, m, inputs, x, lab, iterations=2)
        K.set_inputs(inputs)
        assert K.energy(y) < E0
        np.testing.assert_array_equal(y[m.pinned], x[m.pinned])


def test_jacobi_smoothing_descends_towards_the_minimum_and_keeps_pins():
    """Each smoothing step lowers the energy; ten steps leave less of the distance to the
    minimum (Newton run to convergence, an independent solver path) than one."""
    for seed in range(2):
        m, K, inputs, x = case(seed=seed)
        K.set_inputs(inputs)
        # the minimum: many coarse steps over every vertex (one cluster per vertex is the full
        # Newton step on the PSD Hessian) until the energy stops changing
        lab_all = cluster_labels(m.rest, m.faces, m.pinned, m.num_vertices)
        x_star = coarse_correction(K, m, inputs, x, lab_all, iterations=40)
        E_star = K.energy(x_star)
        E = [K.energy(x)]
        y = x
        for _ in range(10):
            y = jacobi_smooth(K, inputs, y, 1)
            E.append(K.energy(y))
        assert all(b < a for a, b in zip(E, E[1:])), E
        assert E[10] - E_star < 0.5 * (E[1] - E_star)
        assert E_star <= E[10]
        np.testing.assert_array_equal(y[m.pinned], x[m.pinned])
        np.testing.assert_allclose(jacobi_smooth(K, inputs, x, 10), y, atol=1e-12)


def test_a_rejected_smoothing_step_leaves_the_last_accepted_point():
    """When no trial point of the line search lowers the energy, the smoother stops at the
    last accepted point, returns it, and leaves it in the kernels; at a minimiser (slope 0)
    it stops without moving."""
    m, K, inputs, x = case(seed=5)
    K.set_inputs(inputs)
    real = K.trial_energy  # the smoother's line search evaluates its trials with it
    calls = {"n": 0, "reject_after": None}

    def trial_energy(alpha):
        calls["n"] += 1
        e = real(alpha)
        after = calls["reject_after"]
        return e + 1.0 if after is not None and calls["n"] > after else e  # later trials look worse

    K.trial_energy = trial_energy
    try:
        one = _smooth_steps(K, x, 1)  # one accepted step: count the energies it took
        held = K.get_x()
        calls["reject_after"], calls["n"] = calls["n"], 0
        y = _smooth_steps(K, x, 3)  # the same step, then every trial of the second is rejected
    finally:
        K.trial_energy = real
    np.testing.assert_array_equal(y, one)
    np.testing.assert_array_equal(K.get_x(), held)  # not a rejected trial point
    assert np.abs(one - x).max() > 1e-6  # the accepted step did move
    # at the minimiser of the block-Jacobi iteration nothing moves
    K.set_inputs(inputs)
    lab_all = cluster_labels(m.rest, m.faces, m.pinned, m.num_vertices)
    x_star = coarse_correction(K, m, inputs, x, lab_all, iterations=40)
    z = jacobi_smooth(K, inputs, x_star, 3)
    assert np.abs(z - x_star).max() < 1e-6 * np.abs(one - x).max()


def test_two_grid_sweeps_compose_the_stages_and_each_sweep_gets_closer_to_the_minimum():
    """two_grid_cycle is coarse, then per sweep smooth and coarse (checked against calling
    the stages by hand); every sweep lowers the energy and two leave less of the gap to the
    converged minimum than one."""
    for seed in range(2):
        m, K, inputs, x = case(seed=seed)
        lab = cluster_labels(m.rest, m.faces, m.pinned, 6)
        y = coarse_correction(K, m, inputs, x, lab)
        by_hand = [y]
        for _ in range(2):
            y = coarse_correction(K, m, inputs, jacobi_smooth(K, inputs, y, 3), lab)
            by_hand.append(y)
        for sweeps in (1, 2):
            np.testing.assert_allclose(two_grid_cycle(K, m, inputs, x, lab, 3, sweeps), by_hand[sweeps], atol=1e-12)
        np.testing.assert_allclose(two_grid_cycle(K, m, inputs, x, lab, 0, 2), by_hand[0], atol=1e-12)
        K.set_inputs(inputs)
        lab_all = cluster_labels(m.rest, m.faces, m.pinned, m.num_vertices)
        E_star = K.energy(coarse_correction(K, m, inputs, x, lab_all, iterations=40))
        E = [K.energy(x)] + [K.energy(b) for b in by_hand]
        assert all(b < a for a, b in zip(E, E[1:])), E
        assert E[3] - E_star < 0.8 * (E[2] - E_star), E
        np.testing.assert_array_equal(by_hand[2][m.pinned], x[m.pinned])


@pytest.mark.skipif(not F64, reason="finite differences need f64")
def test_gradient_through_a_converged_coarse_step_is_the_energy_gradient_after_it():
    """f(x) = E(x + delta(x)), delta the coarse minimiser: df/dx = dE/dx at x + delta(x), since
    the energy's gradient there is orthogonal to the coarse space (the training loss through
    the correction relies on it, pica_ti/nn/train.py)."""
    m, K, inputs, x = case(seed=4)
    lab = cluster_labels(m.rest, m.faces, m.pinned, 5)

    def f(y):
        yc = coarse_correction(K, m, inputs, y, lab, iterations=30)
        K.set_inputs(inputs)
        return K.energy(yc), yc

    _, xc = f(x)
    K.set_inputs(inputs)
    g = K.gradient(xc, free_only=True)
    rng = np.random.default_rng(1)
    for _ in range(3):
        u = rng.normal(size=x.shape)
        u[m.pinned] = 0.0
        h = 1e-6
        fd = (f(x + h * u)[0] - f(x - h * u)[0]) / (2 * h)
        np.testing.assert_allclose(fd, float(np.sum(g * u)), rtol=1e-5)
        # and it is not the gradient at x itself (the test would pass trivially otherwise)
        K.set_inputs(inputs)
        assert abs(float(np.sum(K.gradient(x, free_only=True) * u)) - fd) > 1e-2 * abs(fd)
