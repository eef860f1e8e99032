"""The material fit of PICA Eq. 18 (pica_ti/cloth/material_fit.py): the implicit-function
Jacobian against central differences of the stepper, the recovery of the stiffness/density
ratios from a swung sheet with the density held at a wrong value, the joint scaling of all
four parameters, which the objective cannot see without contacts, and the MAP fit: a ratio
the motion does not determine stays at the prior, and the prior's gradient and curvature are
those of the objective the fit minimises."""
import functools
import math

import numpy as np
import pytest
import torch

from pica_ti.cloth.energy import material_params
from pica_ti.cloth.material import Material
from pica_ti.cloth.material_fit import (PRIOR_STD, RATIO_BOX, exact_hessian, fit_material, fit_stepper,
                                        map_objective, step_jacobian, trajectory_objective)
from pica_ti.errors import PicaError
from pica_ti.cloth.model import BodyFrame, ClothModel, ClothState

DT = 1 / 30
TRUTH = dict(density=0.2, stretch=30.0, shear=5.0, bending=5e-5, damping=0.0, friction=0.0)


def swung_sheet(n=8, size=0.3, **mat):
    """A horizontal n x n sheet at y = 1 m pinned along one edge (z = 0), one bone, no body."""
    u = np.linspace(0, size, n)
    A, B = np.meshgrid(u, u, indexing="ij")
    v = np.stack([A.ravel(), np.full(n * n, 1.0), B.ravel()], 1)
    idx = np.arange(n * n).reshape(n, n)
    f = [[idx[i, j], idx[i + 1, j], idx[i, j + 1]] for i in range(n - 1) for j in range(n - 1)]
    f += [[idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]] for i in range(n - 1) for j in range(n - 1)]
    m = ClothModel.from_mesh("sheet", v, np.array(f), idx[:, 0], skin_weights=np.ones((n * n, 1)),
                             material=Material(**{**TRUTH, **mat}))
    m.body_proxy = np.zeros(0, np.int64)  # no body: no collider, no contacts
    return m


def frames(T):
    """The pinned edge swings like a pendulum (0.5 rad at 1.5 Hz) about a pivot 0.3 m above it."""
    out = []
    for t in range(T):
        a = 0.5 * math.sin(2 * math.pi * 1.5 * t * DT)
        R = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]],
                         dtype=torch.float64)
        piv = torch.tensor([0.15, 1.3, 0.0], dtype=torch.float64)
        G = torch.eye(4, dtype=torch.float64)
        G[:3, :3], G[:3, 3] = R, piv - R @ piv
        out.append(BodyFrame(np.zeros((3, 3)), np.zeros((0, 3), np.int64), G[None]))
    return out


def simulate(m, fr, stepper):
    s = ClothState(m.skinned(fr[0].transforms), np.zeros((m.num_vertices, 3)))
    xs = [s.x]
    for t in range(len(fr) - 1):
        s = stepper.step(m, s, fr[t], fr[t + 1], DT)
        xs.append(s.x)
    return np.stack(xs)


@functools.lru_cache(maxsize=None)
def truth_trajectory(T: int, precision: str) -> np.ndarray:
    """The ground truth (T,N,3) of the swung sheet, by the fit's own stepper (float32 tests)."""
    return simulate(swung_sheet(), frames(T), fit_stepper())


@pytest.mark.f64  # central differences of a Newton solve need float64
def test_ift_jacobian_matches_central_differences_of_the_stepper():
    m = swung_sheet()
    fr = frames(7)
    st = fit_stepper(tol=1e-10, newton_iters=60)
    traj = simulate(m, fr, st)
    t = 5  # a moving state: v = (x_t - x_{t-1}) / dt
    state = ClothState(traj[t], (traj[t] - traj[t - 1]) / DT)
    sj = step_jacobian(m, state, fr[t], fr[t + 1], DT, stepper=st)
    assert sj.residual_step < 1e-9  # converged (m): the theorem applies
    assert np.abs(sj.x - traj[t]).max() > 0.02  # the step moves the cloth (m)
    assert np.all(sj.jac[:, m.pinned] == 0)
    p = material_params(m)
    h = 1e-2  # log-space step: O(h^2) truncation ~1e-5 relative; at h = 1e-3 solver noise reaches 2e-4
    for k in range(4):
        up, dn = p.copy(), p.copy()
        up[k] *= math.exp(h)
        dn[k] *= math.exp(-h)
        fd = (step_jacobian(m, state, fr[t], fr[t + 1], DT, stepper=st, params=up).x
              - step_jacobian(m, state, fr[t], fr[t + 1], DT, stepper=st, params=dn).x) / (2 * h)
        assert np.linalg.norm(fd) > 1e-3  # each parameter moves the step by > 1 mm per e-fold
        err = np.linalg.norm(sj.jac[k] - fd) / np.linalg.norm(fd)
        assert err < 2e-4, (k, err)  # measured 5e-6..1.3e-5 (the truncation); the kernels' PSD Hessian: 1.2-2.1%
    # no contacts: scaling all four parameters together leaves the minimiser where it is
    scale = np.linalg.norm(sj.jac.sum(0)) / np.linalg.norm(sj.jac, axis=(1, 2)).max()
    assert scale < 1e-6, scale  # measured 7e-10
    # the exact Hessian is the derivative of the kernels' gradient (central differences)
    K = st.kernels_for(m, fr[t])
    K.set_inputs(sj.inputs)
    H = exact_hessian(m, sj.x, sj.inputs, p)
    rng = np.random.default_rng(0)
    for _ in range(2):
        d = rng.normal(size=sj.x.shape)
        e = 1e-6
        fdh = (K.gradient(sj.x + e * d) - K.gradient(sj.x - e * d)) / (2 * e)
        hv = (H @ d.ravel()).reshape(-1, 3)
        assert np.linalg.norm(hv - fdh) < 1e-6 * np.linalg.norm(fdh)


def test_fit_recovers_the_ratios_with_the_density_held_at_a_wrong_value():
    T = 8
    traj = truth_trajectory(T, "f32")
    m = swung_sheet()
    # density held at 3x the truth with the truth's stiffnesses: every ratio starts 3x low,
    # bending (also x0.2) 15x low
    init = Material(**{**TRUTH, "density": 3 * TRUTH["density"], "bending": 0.2 * TRUTH["bending"]})
    r = fit_material(m, frames(T), traj, DT, init=init, iters=20)
    truth = {k: TRUTH[k] / TRUTH["density"] for k in ("stretch", "shear", "bending")}
    err = {k: r.ratios[f"{k}/density"] / truth[k] - 1 for k in truth}
    assert abs(err["bending"]) < 0.1, err  # measured -2.0e-3 (iters=0: -0.93)
    assert r.material.density == 3 * TRUTH["density"]  # held
    assert r.material.bending == pytest.approx(3 * TRUTH["bending"], rel=0.1)
    assert set(r.determined) == {"stretch", "shear", "bending"}, r.relative_std_error
    for k in r.determined:
        assert abs(err[k]) < 0.1, err  # measured stretch -3.5e-4, shear +3.8e-4
    assert r.objective["final"] < 1e-4 * r.objective["initial"], r.objective  # 4.3 mm -> 4 um rms
    assert r.residual_step < 1e-4  # m: the steps converged (measured 9e-6; float32 line searches)
    # without contacts the joint scaling direction has no curvature (measured 1.5e-7)
    assert r.scaling_curvature < 1e-5, r.scaling_curvature
    js = r.to_json()
    assert js["not_determined"] == [] and js["ratios"]["bending/density"] == r.ratios["bending/density"]
    # iters=0 only evaluates the start (and says it stopped for the budget)
    r0 = fit_material(m, frames(T), traj, DT, init=init, iters=0, progress=True)
    assert r0.iterations == 0 and r0.stop_reason == "iters" and r0.objective["final"] == r0.objective["initial"]
    assert r0.ratios["bending/density"] == pytest.approx(truth["bending"] / 15, rel=1e-9)


def test_objective_is_flat_along_the_joint_scaling_and_not_along_bending():
    T = 6
    traj = truth_trajectory(T, "f32")
    m = swung_sheet()
    fr = frames(T)
    p = material_params(m)
    bend = p.copy()
    bend[3] *= 1.2
    f0 = trajectory_objective(m, fr, traj, DT, p)
    f_scaled = trajectory_objective(m, fr, traj, DT, 1.2 * p)  # density, stretch, shear, bending x1.2
    f_bend = trajectory_objective(m, fr, traj, DT, bend)
    assert f0 < 1e-12  # the truth is reproduced (m^2; f32 solver noise)
    assert f_bend > 1e-9, f_bend  # bending alone +20%: measured 8.2e-8 m^2 (0.29 mm rms)
    # joint scaling: measured 7e-12 m^2 (2.6 um rms, the f32 solver's noise), 8.6e-5 of f_bend;
    # the three stiffnesses x1.2 with the density held give 4.5e-7 m^2 (5.5 f_bend)
    assert f_scaled < 1e-3 * f_bend, (f_scaled, f_bend)


def noisy_sheet_trajectory(T: int, bending: float, noise: float, seed: int = 0) -> np.ndarray:
    """The swung sheet with ``bending`` N*m, simulated by the fit's stepper, plus i.i.d. Gaussian
    noise of ``noise`` m per coordinate (a reconstruction's error)."""
    traj = simulate(swung_sheet(bending=bending), frames(T), fit_stepper())
    return traj + noise * np.random.default_rng(seed).normal(size=traj.shape)


def test_a_ratio_the_motion_does_not_determine_stays_at_the_prior():
    """Two steps of the swung sheet with a bending stiffness (5e-8 N*m) too small to matter,
    1 mm of noise per coordinate, the fit started with stretch x2 and the rest at the truth.
    At the prior, bending's data curvature (3.6e-8 m^2) is 1/40 of the prior's (1.4e-6 m^2 =
    s^2 / log(3)^2, s the 1.3 mm residual), so the data has no say; the unregularised fit
    fits the noise with it and takes bending x11 (relative standard error 1.2). With the
    prior it stays within 6% of the prior, and stretch, which the motion determines, comes back
    within 1.1% either way."""
    T, bend = 4, 5e-8
    traj = noisy_sheet_trajectory(T, bend, 1e-3)
    init = Material(**{**TRUTH, "stretch": 2 * TRUTH["stretch"], "bending": bend})
    truth_stretch = TRUTH["stretch"] / TRUTH["density"]
    free = fit_material(swung_sheet(bending=bend), frames(T), traj, DT, init=init, iters=20, prior_std=None)
    mapf = fit_material(swung_sheet(bending=bend), frames(T), traj, DT, init=init, iters=20)
    prior = bend / TRUTH["density"]
    assert mapf.prior_mean["bending"] == pytest.approx(prior) and mapf.prior_std["bending"] == PRIOR_STD
    assert free.prior_std == {"stretch": None, "shear": None, "bending": None} and free.prior_curvature["bending"] == 0
    # unregularised: bending wanders off (measured x11.2; seeds 1, 2: x33, x26) ...
    assert free.ratios["bending/density"] > 4 * prior, free.ratios
    assert "bending" not in free.determined and free.status["bending"] == "not determined"
    # ... and with the prior it is held there (measured x1.06; seeds 1, 2: x1.24, x1.11)
    assert abs(math.log(mapf.ratios["bending/density"] / prior)) < math.log(1.3), mapf.ratios
    assert mapf.curvature["bending"] < 0.1 * mapf.prior_curvature["bending"], (mapf.curvature, mapf.prior_curvature)
    assert mapf.status["bending"] == "held at the prior" and mapf.held_at_prior == ["bending"]
    assert mapf.data_weight["bending"] < 0.1  # measured 0.0074
    assert mapf.posterior_std_error["bending"] == pytest.approx(PRIOR_STD, rel=0.05)  # the prior's, nearly
    for r in (free, mapf):  # the determined ratio is recovered with the prior on or off (measured -1.0%, -1.0%)
        assert "stretch" in r.determined and r.status["stretch"] == "determined", r.relative_std_error
        assert abs(r.ratios["stretch/density"] / truth_stretch - 1) < 0.1, r.ratios
        assert r.data_weight["stretch"] > 0.99
    js = mapf.to_json()
    assert js["held_at_prior"] == ["bending"] and "held at the prior" in js["summary"]
    assert js["prior"]["std_log"]["bending"] == PRIOR_STD and js["prior"]["weighting"] == "marginal"
    # the box: a ratio that would leave it ends on its bound (a box x1.5 around the start)
    box = {**RATIO_BOX, "bending": (0.5 * prior, 1.5 * prior)}
    boxed = fit_material(swung_sheet(bending=bend), frames(T), traj, DT, init=init, iters=20, prior_std=None,
                         box=box)
    assert boxed.ratios["bending/density"] == pytest.approx(1.5 * prior, rel=1e-9) and boxed.at_bound == ["bending"]
    assert abs(boxed.ratios["stretch/density"] / truth_stretch - 1) < 0.1, boxed.ratios


def test_bad_prior_and_box_arguments_are_refused_naming_the_field():
    m, fr = swung_sheet(), frames(3)
    traj = np.zeros((3, m.num_vertices, 3))
    for kw, words in ((dict(prior_std=0.0), "prior_std[stretch]"), (dict(prior_std=float("nan")), "prior_std[stretch]"),
                      (dict(prior_std={"bend": 1.0}), "unknown ratio"), (dict(prior_std=[1.0, 2.0]), "3"),
                      (dict(prior_std={"shear": -1.0}), "prior_std[shear]"),
                      (dict(box={**RATIO_BOX, "shear": (2.0, 1.0)}), "box[shear]"),
                      (dict(init=Material(bending=1.0)), "bending/density"),
                      (dict(prior_mean=Material(stretch=1e6)), "prior_mean"),
                      (dict(noise=-1.0), "noise")):
        with pytest.raises(PicaError, match=words.replace("[", r"\[").replace("]", r"\]")):
            fit_material(m, fr, traj, DT, iters=0, **kw)


@pytest.mark.f64  # central differences of the simulated objective need converged float64 steps
def test_the_prior_gradient_and_curvature_are_those_of_the_objective():
    """fit_material's reported gradient of the negative log posterior (data through the
    implicit-function Jacobian, J^T r / s^2 with s^2 = RSS / n, plus the prior's
    (theta - theta0) / sigma^2) against central differences of map_objective, away from the
    prior's mean and with a narrow prior (std 0.1) so that the prior is a large part of it;
    the prior's curvature against second differences of the objective with and without it."""
    T, bend, sigma = 5, 5e-5, 0.1
    traj = noisy_sheet_trajectory(T, bend, 1e-3)
    m, fr = swung_sheet(), frames(T)
    st = fit_stepper(tol=1e-10, newton_iters=60)
    at = Material(**TRUTH)  # the data's gradient there is noise: 87, 6.6, -7.6 nats per unit log-ratio
    mean = Material(**{**TRUTH, "stretch": 0.5 * TRUTH["stretch"], "shear": 1.5 * TRUTH["shear"],
                       "bending": 0.7 * TRUTH["bending"]})
    r = fit_material(m, fr, traj, DT, init=at, iters=0, stepper=st, prior_std=sigma, prior_mean=mean)
    r0 = fit_material(m, fr, traj, DT, init=at, iters=0, stepper=st, prior_std=None)
    p = np.array([at.density, at.stretch, at.shear, at.bending])
    h = 3e-3  # measured errors 6e-5, 1.8e-4, 6e-5; at h = 1e-3 and 3e-4 the steps' noise reaches 6.5e-4, 2.4e-4

    def F(k, e, prior=sigma):
        q = p.copy()
        q[1 + k] *= math.exp(e)
        return map_objective(m, fr, traj, DT, q, mean, prior_std=prior, stepper=st)

    theta = np.log(p[1:] / p[0])
    theta0 = np.log(np.array([mean.stretch, mean.shear, mean.bending]) / mean.density)
    f_on, f_off = F(0, 0.0), F(0, 0.0, None)
    for k, name in enumerate(("stretch", "shear", "bending")):
        up, dn = F(k, h), F(k, -h)
        fd = (up - dn) / (2 * h)
        prior_grad = (theta[k] - theta0[k]) / sigma ** 2
        assert abs(prior_grad) > 0.2 * abs(fd), (name, prior_grad, fd)  # the prior is a large part of it
        assert abs(r.gradient[name] - fd) < 1e-3 * abs(fd), (name, r.gradient[name], fd)
        assert abs(r0.gradient[name] - fd) > 100 * 1e-3 * abs(fd)  # without the prior it does not match
        assert r.gradient[name] - r0.gradient[name] == pytest.approx(prior_grad, rel=1e-9)
        # curvature: the prior adds 1/sigma^2 to the second derivative of the objective (nats)
        up0, dn0 = F(k, h, None), F(k, -h, None)
        d2 = ((up - up0) - 2 * (f_on - f_off) + (dn - dn0)) / h ** 2
        assert d2 == pytest.approx(1 / sigma ** 2, rel=1e-5), (name, d2)
        # in the data term's units (m^2) the prior's curvature is s^2 / sigma^2, and with the
        # data's Gauss-Newton curvature it makes the objective's (the Gauss-Newton matrix
        # leaves out the residuals' own curvature)
        s2 = r.objective["eq18_final"] / (r.residuals - 3)
        assert r.prior_curvature[name] == pytest.approx(s2 / sigma ** 2, rel=1e-12)
        full = (up - 2 * f_on + dn) / h ** 2
        gn = (r.curvature[name] + r.prior_curvature[name]) / s2
        assert gn == pytest.approx(full, rel=0.02), (name, gn, full)  # measured 0.28%, 0.86%, 0.44%
