"""The fused launches: the solve (one serial launch per PCG solve and per Newton direction)
against the blocked parallel PCG it replaces on small garments, and both against the sparse
Cholesky solve of the same Hessian; the line search's and the smoother's one-launch steps
against the launches they replace. In the precision users run (f32 by default)."""
import numpy as np
import pytest

from pica_ti import runtime
from pica_ti.cloth.classical import ImplicitEulerStepper
from pica_ti.cloth.model import ClothState
from pica_ti.errors import PicaError
from pica_ti.kernels.energy import ClothKernels


@pytest.fixture(scope="module")
def step_case(tiny_setup):
    """The tiny skirt one frame into a walk, with the inputs of its first contact pass."""
    model, frames = tiny_setup
    st = ImplicitEulerStepper(substeps=1)
    x0 = model.skinned(frames[0].transforms)
    st.step(model, ClothState(x0, np.zeros_like(x0)), frames[0], frames[1], 1 / 30)
    inputs = st.last_inputs
    # a point away from the solution, so the direction is large
    x = st.step(model, ClothState(x0, np.zeros_like(x0)), frames[0], frames[1], 1 / 30).x
    x = x + np.random.default_rng(0).normal(scale=2e-3, size=x.shape) * ~model.pinned[:, None]
    return model, inputs, x


def _kernels(model, inputs, x, fused):
    K = ClothKernels(model, fused=fused)
    K.set_inputs(inputs)
    K.set_x(x)
    return K


def _direction(K, iters, tol):
    K.update_gradient(free_only=True)
    K.update_hessian()
    its = K.pcg(iters, tol)
    return its, K.dx.to_numpy().astype(np.float64)


def test_the_fused_pcg_solves_what_the_blocked_pcg_and_cholesky_solve(step_case):
    model, inputs, x = step_case
    F, B = _kernels(model, inputs, x, True), _kernels(model, inputs, x, False)
    its_f, dx_f = _direction(F, 800, 1e-5)
    its_b, dx_b = _direction(B, 800, 1e-5)
    B.direct()  # the same PSD Hessian, factorised
    dx_c = B.dx.to_numpy().astype(np.float64)
    scale = np.abs(dx_c).max()
    assert scale > 1e-4  # a real step, metres
    assert np.abs(dx_f - dx_c).max() < 2e-3 * scale
    assert np.abs(dx_b - dx_c).max() < 2e-3 * scale
    # the same recurrences: the iteration counts agree up to rounding at the stopping test
    assert abs(its_f - its_b) <= max(2, its_b // 20)
    assert np.all(dx_f[model.pinned] == 0)


def test_a_truncated_fused_solve_stops_where_the_blocked_one_does(step_case):
    # 16 iterations (a multiple of the block size) are far from converged: both stop there
    # with the same partial answer, so the fused path keeps the steppers' cg_iters meaning
    model, inputs, x = step_case
    F, B = _kernels(model, inputs, x, True), _kernels(model, inputs, x, False)
    its_f, dx_f = _direction(F, 16, 1e-9)
    its_b, dx_b = _direction(B, 16, 1e-9)
    assert its_f == its_b == 16
    np.testing.assert_allclose(dx_f, dx_b, atol=1e-3 * np.abs(dx_b).max())
    _, dx_full = _direction(B, 800, 1e-6)
    assert np.abs(dx_b - dx_full).max() > 0.05 * np.abs(dx_full).max()  # truncation matters here


def test_newton_direction_is_gradient_hessian_pcg_stats_and_x0_in_one(step_case):
    model, inputs, x = step_case
    F, B = _kernels(model, inputs, x, True), _kernels(model, inputs, x, False)
    its_f, gdx_f, max_f = F.newton_direction(128, 1e-3)
    its_b, gdx_b, max_b = B.newton_direction(128, 1e-3)
    assert gdx_f < 0 and gdx_b < 0  # descent directions
    assert abs(gdx_f - gdx_b) < 1e-3 * abs(gdx_b)
    assert abs(max_f - max_b) < 1e-3 * max_b
    np.testing.assert_allclose(F.grad.to_numpy(), B.grad.to_numpy(), atol=1e-5 * np.abs(B.grad.to_numpy()).max())
    assert np.array_equal(F.x0.to_numpy(), F.x.to_numpy())
    # the stats are those of the direction left in dx
    dx, g = F.dx.to_numpy().astype(np.float64), F.grad.to_numpy().astype(np.float64)
    assert abs(float((g * dx).sum()) - gdx_f) < 1e-4 * abs(gdx_f)
    assert abs(np.linalg.norm(dx, axis=1).max() - max_f) < 1e-6 * max_f


def test_trial_energy_is_trial_then_energy(step_case):
    model, inputs, x = step_case
    for fused in (True, False):
        K = _kernels(model, inputs, x, fused)
        K.newton_direction(64, 1e-3)
        e = K.trial_energy(0.5)
        x_half = K.x.to_numpy()
        K.trial(0.5)
        assert np.array_equal(K.x.to_numpy(), x_half)
        assert e == K.energy()


def test_jacobi_direction_is_gradient_jacobi_dir_and_x0_in_one(step_case):
    # the two-grid smoother's step: the same arithmetic as the three launches it replaces
    model, inputs, x = step_case
    A, B = _kernels(model, inputs, x, True), _kernels(model, inputs, x, True)
    slope = A.jacobi_direction()
    B.update_gradient(True)
    slope_b = B.update_jacobi_dir()
    B.save_x0()
    assert slope < 0 and slope == slope_b
    for name in ("grad", "dx", "x0"):
        assert np.array_equal(getattr(A, name).to_numpy(), getattr(B, name).to_numpy()), name
    assert np.abs(A.dx.to_numpy()).max() > 0


def test_a_fused_classical_step_lands_where_the_blocked_one_does(tiny_setup, monkeypatch):
    model, frames = tiny_setup
    x0 = model.skinned(frames[0].transforms)
    out = {}
    for limit in ("0", "100000"):
        monkeypatch.setenv(runtime.ENV_FUSED_SOLVE_MAX, limit)
        st = ImplicitEulerStepper(substeps=1)
        assert st.kernels_for(model, frames[0]).fused == (limit != "0")
        s = ClothState(x0.copy(), np.zeros_like(x0))
        for t in range(2):
            s = st.step(model, s, frames[t], frames[t + 1], 1 / 30)
        out[limit] = s.x
    moved = np.linalg.norm(out["0"] - x0, axis=1).max()
    assert moved > 1e-3  # the cloth moved by millimetres
    assert np.linalg.norm(out["0"] - out["100000"], axis=1).max() < 1e-3 * moved


def test_fused_solve_setting(monkeypatch):
    monkeypatch.setenv(runtime.ENV_FUSED_SOLVE_MAX, "0")
    assert not runtime.fused_solve(10)
    monkeypatch.setenv(runtime.ENV_FUSED_SOLVE_MAX, "500")
    assert runtime.fused_solve(500) and not runtime.fused_solve(501)
    monkeypatch.delenv(runtime.ENV_FUSED_SOLVE_MAX)
    assert runtime.fused_solve(runtime.FUSED_SOLVE_MAX_VERTICES)
    assert not runtime.fused_solve(runtime.FUSED_SOLVE_MAX_VERTICES + 1)
    monkeypatch.setenv(runtime.ENV_FUSED_SOLVE_MAX, "lots")
    with pytest.raises(PicaError, match="PICA_TI_FUSED_SOLVE_MAX.*vertex count"):
        runtime.fused_solve(10)
