"""Classical steppers against analytic cases, an independent static minimiser, each other,
and the expected convergence order."""


import os
import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from pica_ti import runtime
from pica_ti.cloth.model import BodyFrame, ClothModel, ClothState
from pica_ti.cloth.stepper import make_stepper
from pica_ti.cloth.energy import GRAVITY, ContactSet, StepInputs, energy_terms_torch, material_params
from pica_ti.errors import PicaError
from pica_ti.cloth.material import Material

F64 = os.environ.get("PICA_TI_TEST_PRECISION", "f32") == "f64"  # float32 unless a run forces f64
NOBODY = BodyFrame(np.zeros((3, 3)), np.zeros((0, 3), np.int64), torch.eye(4, dtype=torch.float64)[None])


def sheet(n=9, size=0.4, y=1.0, vertical=True):
    u = np.linspace(0, size, n)
    A, B = np.meshgrid(u, u, indexing="ij")
    if vertical:  # in the x-y plane, top edge at height y
        v = np.stack([A.ravel(), y - B.ravel(), np.zeros(n * n)], 1)
    else:
        v = np.stack([A.ravel(), np.full(n * n, y), B.ravel()], 1)
    idx = np.arange(n * n).reshape(n, n)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i, j + 1], idx[i + 1, j + 1]
            f += [[a, b, c], [b, d, c]]
    return v, np.array(f), idx


def model(v, f, pins, **mat):
    m = ClothModel.from_mesh("sheet", v, f, pins, skin_weights=np.ones((len(v), 1), np.float32),
                             material=Material(**{"density": 0.2, "stretch": 50.0, "shear": 10.0, "bending": 1e-5,
                                                  "damping": 0.0, "friction": 0.0, **mat}))
    m.body_proxy = np.zeros(0, np.int64)  # no body: no collider
    return m


def run(stepper, m, x0, steps, dt):
    s = ClothState(x0.copy(), np.zeros_like(x0))
    for _ in range(steps):
        s = stepper.step(m, s, NOBODY, NOBODY, dt)
    return s


@pytest.mark.parametrize("name,opts", [("classical", dict(tol=1e-9)), ("explicit", dict()),
                                       ("classical", dict(solver="twogrid", clusters=4))],
                         ids=["classical", "explicit", "twogrid"])
def test_free_fall_matches_the_integrators_closed_form(name, opts):
    v, f, _ = sheet(5)
    m = model(v, f, [])
    dt, n = 1 / 30, 12
    st = make_stepper(name, **opts)
    s = run(st, m, v, n, dt)
    # no internal forces in a uniform fall; implicit Euler and symplectic Euler (h = dt/k)
    # both give y_n = y_0 - g h^2 N (N + 1) / 2 after N steps of size h
    k = st.report.substeps
    h, N = dt / k, n * k
    expect = v[:, 1] - GRAVITY * h * h * N * (N + 1) / 2
    tol = 1e-7 if F64 else 1e-5
    assert np.abs(s.x[:, 1] - expect).max() < tol
    assert np.abs(s.x[:, [0, 2]] - v[:, [0, 2]]).max() < tol
    # and the analytic trajectory -g t^2 / 2 within the first-order error g h T / 2
    T = n * dt
    assert np.abs(s.x[:, 1] - (v[:, 1] - GRAVITY * T * T / 2)).max() == pytest.approx(GRAVITY * h * T / 2, rel=1e-3)


def static_reference(m, x0):
    """Static equilibrium by L-BFGS on the torch reference (gravity + springs + bending)."""
    free = ~m.pinned
    n = m.num_vertices
    inputs = StepInputs(m.rest, np.zeros((n, 3)), 1.0, m.rest, ContactSet.empty(n))
    params = torch.tensor(material_params(m))

    def f(z):
        x = torch.tensor(x0, dtype=torch.float64)
        zz = torch.tensor(z, requires_grad=True)
        x = x.clone()
        x[torch.from_numpy(free)] = zz.reshape(-1, 3)
        t = energy_terms_torch(m, x, inputs, params)
        E = t[1:5].sum()  # gravity, stretch, shear, bending
        E.backward()
        return E.item(), zz.grad.numpy()

    r = minimize(f, x0[free].ravel(), jac=True, method="L-BFGS-B", options=dict(maxiter=20000, gtol=1e-12,
                                                                                   ftol=1e-16, maxcor=50))
    x = x0.copy()
    x[free] = r.x.reshape(-1, 3)
    return x


@pytest.mark.f64  # a static solve converged to 1e-10 m (dt = 1e3 s) is beyond float32
def test_hanging_sheet_sags_to_the_static_solution_and_pins_stay_exact():
    v, f, idx = sheet(9)
    top = idx[:, 0]
    m = model(v, f, top, bending=2e-4, stretch=10.0)
    ref = static_reference(m, v)
    sag = v[:, 1].min() - ref[:, 1].min()
    assert sag > 0.005  # it does sag (metres)
    # one implicit step with a huge dt minimises (almost) the static energy: inertia ~ m/dt^2
    st = make_stepper("classical", newton_iters=100, tol=1e-10, cg_iters=2000, cg_tol=1e-8)
    s = run(st, m, v, 1, 1e3)
    assert np.abs(s.x - ref).max() < 1e-4  # metres
    assert np.array_equal(s.x[top], v[top])  # pinned: exactly
    # and a damped dynamic run at dt = 1/30 settles to the same shape
    m2 = model(v, f, top, bending=2e-4, stretch=10.0, damping=0.05)
    s = run(make_stepper("classical", tol=1e-8), m2, v, 90, 1 / 30)
    assert np.abs(s.x - ref).max() < 2e-3
    assert np.array_equal(s.x[top], v[top])


def swing():
    """A horizontal sheet held at two corners, released to swing down."""
    v, f, idx = sheet(6, size=0.3, vertical=False)
    m = model(v, f, [idx[0, 0], idx[-1, 0]], stretch=30.0)
    return m, v


def test_implicit_euler_is_first_order():
    m, v = swing()
    T, frame = 0.2, 0.05

    def sim(k):
        st = make_stepper("classical", substeps=k, tol=1e-10, newton_iters=50, cg_iters=2000, cg_tol=1e-9)
        return run(st, m, v, int(round(T / frame)), frame).x

    ref = sim(64)
    e = [np.linalg.norm(sim(k) - ref, axis=1).max() for k in (2, 4, 8)]
    r1, r2 = e[0] / e[1], e[1] / e[2]
    assert 1.6 < r1 < 2.6 and 1.6 < r2 < 2.6, e


def test_explicit_agrees_with_fine_implicit():
    m, v = swing()
    T, frame = 0.2, 0.05
    imp = run(make_stepper("classical", substeps=64, tol=1e-10, newton_iters=50, cg_iters=2000, cg_tol=1e-9),
              m, v, 4, frame).x
    ex_st = make_stepper("explicit")
    ex = run(ex_st, m, v, 4, frame).x
    assert ex_st.report.substeps > 10  # chosen from the stability bound
    assert np.linalg.norm(ex - imp, axis=1).max() < 3e-3  # metres after a 0.2 s swing of ~0.1 m
    assert np.isfinite(ex).all()


def test_twogrid_step_gets_most_of_the_way_to_the_converged_step():
    """One swing frame: the two-grid solver (no Newton) against Newton converged; it removes
    most of the inertial guess's error and lowers the energy below the guess's."""
    m, v = swing()
    s0 = ClothState(v.copy(), np.zeros_like(v))
    dt = 1 / 30
    conv = make_stepper("classical", substeps=1, tol=1e-10, newton_iters=50, cg_iters=2000, cg_tol=1e-9)
    x_ref = conv.step(m, s0, NOBODY, NOBODY, dt).x
    K = conv.kernels_for(m, NOBODY)
    inputs = conv.last_inputs
    tg = make_stepper("classical", substeps=1, solver="twogrid", clusters=6, smooth=3)
    x_tg = tg.step(m, s0, NOBODY, NOBODY, dt).x
    guess = v.copy()  # at rest: the inertial guess is the start
    K.set_inputs(inputs)
    e_guess = np.linalg.norm(guess - x_ref, axis=1).mean()
    e_tg = np.linalg.norm(x_tg - x_ref, axis=1).mean()
    assert e_tg < 0.25 * e_guess, (e_tg, e_guess)
    assert K.energy(x_ref) <= K.energy(x_tg) < K.energy(guess)
    assert np.array_equal(x_tg[m.pinned], v[m.pinned])


def test_bad_solver_settings_are_clear():
    v, f, _ = sheet(4)
    m = model(v, f, [])
    s = ClothState(v.copy(), np.zeros_like(v))
    for name in ("classical", "explicit"):
        st = make_stepper(name)
        for dt in (0.0, -1.0, float("nan")):
            with pytest.raises(PicaError, match="dt must be a positive finite"):
                st.step(m, s, NOBODY, NOBODY, dt)
        bad = ClothState(v.copy(), np.zeros_like(v))
        bad.x[3, 1] = np.nan
        with pytest.raises(PicaError, match=r"x\[3\] is not finite"):
            st.step(m, bad, NOBODY, NOBODY, 1 / 30)
    with pytest.raises(PicaError, match="unknown stepper 'verlet'"):
        make_stepper("verlet")
    with pytest.raises(PicaError, match="substeps"):
        make_stepper("classical", substeps=0)
    with pytest.raises(PicaError, match="substeps"):
        make_stepper("explicit", substeps=-2)
    with pytest.raises(PicaError, match="solver must be 'newton' or 'twogrid'"):
        make_stepper("classical", solver="multigrid")
    with pytest.raises(PicaError, match="clusters must be an integer >= 1"):
        make_stepper("classical", solver="twogrid", clusters=0)


def test_body_proxy_grows_where_the_cloth_reaches_uncovered_body():
    """A body part outside the precomputed proxy still collides once the cloth comes near it:
    its faces join the proxy and the contact is the exact nearest point on it."""
    from pica_ti.cloth.contacts import BodyContacts, ContactSettings

    body = np.array([[-0.1, -0.1, 0], [0.1, -0.1, 0], [0, 0.1, 0],      # face 0, in the proxy
                     [0.9, -0.1, 0], [1.1, -0.1, 0], [1.0, 0.1, 0]])    # face 1, outside it
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    v, f, _ = sheet(3, size=0.02)
    m = model(v, f, [])
    m.body_proxy = np.array([0])
    bc = BodyContacts(m, faces, len(body))
    s = ContactSettings()
    free = np.ones(len(v), bool)
    far = v + [0.5, 0, 0.5]  # 0.5 m above the gap between the faces: out of every reach
    c = bc.contacts(far, body, body, s, free)
    assert bc.grown == 0 and not c.active.any() and len(bc.faces) == 1
    near = v - v.mean(0) + [1.0, 0.0, 0.01]  # 1 cm above face 1
    c = bc.contacts(near, body, body, s, free)
    assert bc.grown == 1 and len(bc.faces) == 2
    assert c.active.all()
    # face 1 is the plane z = 0 and every point projects inside it
    np.testing.assert_allclose(c.point, near * [1, 1, 0], atol=1e-6)
    np.testing.assert_allclose(c.normal, np.tile([0, 0, 1.0], (len(v), 1)), atol=1e-6)
    m.body_proxy = np.zeros(0, np.int64)  # an empty proxy: the scene has no body contact
    bc = BodyContacts(m, faces, len(body))
    assert not bc.contacts(near, body, body, s, free).active.any() and bc.grown == 0


@pytest.mark.parametrize("env,read,value,expected", [
    ("ENV_THREADS", "cpu_threads", "", None), ("ENV_THREADS", "cpu_threads", "1", 1),
    ("ENV_THREADS", "cpu_threads", " 2 ", 2), ("ENV_THREADS", "cpu_threads", "0", "PICA_TI_THREADS must be a positive"),
    ("ENV_THREADS", "cpu_threads", "two", "PICA_TI_THREADS must be a positive"),
    ("ENV_THREADS", "cpu_threads", "-1", "PICA_TI_THREADS must be a positive"),
    ("ENV_CLOTH_LOOPS", "cloth_loops_serial", "", False), ("ENV_CLOTH_LOOPS", "cloth_loops_serial", "parallel", False),
    ("ENV_CLOTH_LOOPS", "cloth_loops_serial", " Serial ", True),
    ("ENV_CLOTH_LOOPS", "cloth_loops_serial", "threads", "PICA_TI_CLOTH_LOOPS must be 'parallel' or 'serial'"),
    ("ENV_BLAS_THREADS", "limit_blas_threads", "", 1), ("ENV_BLAS_THREADS", "limit_blas_threads", " ALL", None),
    ("ENV_BLAS_THREADS", "limit_blas_threads", "0", "PICA_TI_BLAS_THREADS must be a positive integer or 'all'")])
def test_runtime_environment_settings(monkeypatch, env, read, value, expected):
    """The CPU thread cap and the cloth loop mode read from the environment; a bad value is
    a PicaError naming the variable (``expected`` a string: the message)."""
    monkeypatch.setenv(getattr(runtime, env), value)
    if isinstance(expected, str):
        with pytest.raises(PicaError, match=expected):
            getattr(runtime, read)()
    else:
        got = getattr(runtime, read)()
        assert got == expected and type(got) is type(expected)


def test_blas_pool_cap_lowers_numpys_pool_and_leaves_torch(monkeypatch):
    """limit_blas_threads takes numpy's BLAS pool from 2 threads to the default cap of 1
    (the runtime calls it at init), and leaves torch's threads alone."""
    from threadpoolctl import threadpool_info, threadpool_limits

    monkeypatch.delenv(runtime.ENV_BLAS_THREADS, raising=False)
    torch_threads = torch.get_num_threads()
    threadpool_limits(limits=2, user_api="blas")
    assert all(p["num_threads"] == 2 for p in threadpool_info() if p["user_api"] == "blas")
    assert runtime.limit_blas_threads() == 1
    pools = [p for p in threadpool_info() if p["user_api"] == "blas"]
    assert pools and all(p["num_threads"] == 1 for p in pools), pools
    assert torch.get_num_threads() == torch_threads
