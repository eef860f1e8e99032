"""The two-level preconditioner of the classical solver's PCG (block Jacobi plus a Galerkin
solve over vertex clusters; ``linear_solver="pcg2"``) against the sparse Cholesky solution
of the same Newton system, in the users' precision (f32)."""
import numpy as np
import pytest

from pica_ti.cloth.energy import ContactSet, StepInputs
from pica_ti.cloth.twogrid import cluster_labels, two_level_preconditioner
from pica_ti.kernels.energy import ClothKernels

from test_mass_spring import NOBODY, model, sheet  # noqa: E402 - the shared grid builder


def newton_system(n=24, seed=0):
    """Kernels holding the gradient and Hessian of a hanging sheet's step, top row pinned, at
    a perturbed state: the system the first Newton iteration solves."""
    v, f, idx = sheet(n, 0.6)
    m = model(v, f, list(idx[:, 0]))
    K = ClothKernels(m)
    rng = np.random.default_rng(seed)
    N = len(v)
    inputs = StepInputs(v, rng.normal(scale=0.2, size=(N, 3)), 1 / 30, v, ContactSet.empty(N), kappa=2e4,
                        eps=0.004, damping=0.0)
    K.set_inputs(inputs)
    x = v + rng.normal(scale=0.003, size=(N, 3))
    x[m.pinned] = v[m.pinned]
    K.set_x(x)
    K.update_gradient(True)
    K.update_hessian()
    return m, K


def test_two_level_pcg_solves_the_newton_system_in_fewer_iterations():
    m, K = newton_system()
    assert K.direct() == 1
    exact = K.dx.to_numpy().astype(np.float64)
    scale = np.linalg.norm(exact)

    def solve(coarse=None):
        its = K.pcg(4000, 1e-5, coarse)
        return its, K.dx.to_numpy().astype(np.float64)

    n_jacobi, x_jacobi = solve()
    labels = cluster_labels(m.rest, m.faces, m.pinned, 32)
    space = two_level_preconditioner(K, m, labels)
    assert space is not None and space.factored
    n_two, x_two = solve(space)
    for x in (x_jacobi, x_two):
        assert np.linalg.norm(x - exact) / scale < 2e-3  # both solve the same system
    print("pcg iterations: block Jacobi", n_jacobi, "two-level", n_two)
    assert n_two < 0.5 * n_jacobi, (n_two, n_jacobi)
    # the bound can fail: with the coarse solve switched off (a factor of 1e30 I, whose
    # correction is nil) the two-level kernels are block Jacobi again and take its iterations
    nil = np.zeros(space.slots)
    nil[::space.bw + 1] = 1e15
    space.band.from_numpy(nil)
    n_off, x_off = solve(space)
    assert n_off >= 0.9 * n_jacobi, (n_off, n_jacobi)
    assert np.linalg.norm(x_off - exact) / scale < 2e-3


def test_the_pcg2_stepper_matches_the_direct_solver_on_a_falling_sheet():
    """Three frames of the sheet under gravity: the pcg2 and direct-Cholesky steppers, both
    converged, agree; a bad coarse_clusters is named."""
    from pica_ti.cloth.classical import ImplicitEulerStepper
    from pica_ti.cloth.model import ClothState
    from pica_ti.errors import PicaError

    v, f, idx = sheet(16, 0.45)
    m = model(v, f, list(idx[:, 0]))
    out = {}
    for solver in ("direct", "pcg2"):
        st = ImplicitEulerStepper(linear_solver=solver, coarse_clusters=16, tol=1e-6, newton_iters=30,
                                  cg_iters=2000, cg_tol=1e-5, first_pass_iters=None, substeps=1)
        s = ClothState(v.copy(), np.zeros_like(v))
        for _ in range(3):
            s = st.step(m, s, NOBODY, NOBODY, 1 / 30)
        out[solver] = s.x
    drop = np.abs(out["direct"][:, 1] - v[:, 1]).max()
    assert drop > 0.002  # it sagged
    print("drop", drop, "pcg2 - direct", np.abs(out["pcg2"] - out["direct"]).max())
    assert np.abs(out["pcg2"] - out["direct"]).max() < 2e-3 * drop
    with pytest.raises(PicaError, match="coarse_clusters must be an integer >= 1"):
        ImplicitEulerStepper(linear_solver="pcg2", coarse_clusters=0)
    with pytest.raises(PicaError, match="'direct', 'pcg' or 'pcg2'"):
        ImplicitEulerStepper(linear_solver="pcg3")
