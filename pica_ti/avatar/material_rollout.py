"""The clothing material of a fitted avatar from whole rollouts, not single steps.

Eq. 18 (:func:`pica_ti.avatar.material.fit_run_material`) scores a material by one-step
predictions from the reconstructed states p^r_t. A reconstruction's states are noisy (the
demo's: 15 mm a step from the true material's physics), and a step from a noisy state is
best predicted by a soft material, whose springs do not react to the noise: on the demo the
one-step fit gave stretch 13 N/m against the truth's 50. Here the clothing is simulated from
the reconstruction of the window's first frame through the avatar's own fitted poses, exactly
as :mod:`pica_ti.avatar.animate` will simulate it, and the material is scored by the mean
squared distance of the rollout to the reconstruction over the window. The noise then enters
only as a target, not as a state the springs push against.

The search is Nelder-Mead over the three log stiffness/density ratios (the density is held,
as in Eq. 18: the motion barely determines it), clamped to
:data:`pica_ti.cloth.material_fit.RATIO_BOX`. There is no gradient: a rollout of the default
skirt costs about 1.5 s, and forty of them are cheaper than one Eq. 18 fit of 6 steps.

The search's data term counts each frame as one observation with the starting material's mean
squared error as its variance, D = T/2 * MSE / MSE_start (nats; MSE_start at least
:data:`MSE_FLOOR`). That is a modelling choice, not a derived likelihood; it makes a change of
the error by 1/T of itself worth half a nat, against the prior's 1/2 ((theta - theta0)/sigma)^2
(:data:`pica_ti.cloth.material_fit.PRIOR_STD`, a factor 3 per std).

A rollout's errors are correlated in time, and what the report says of the fit is corrected for
it: the frames count as :func:`effective_frames` of the residual at the optimum (T for errors
independent from frame to frame, 1 for one error carried through the rollout), and each ratio's
data curvature (central differences of D at the optimum, steps of log 1.5) is scaled by
n_eff / T. The report gives that curvature, the prior's, the data weight c / (c + 1/sigma^2)
and the posterior's relative standard error; a ratio whose data weight is below 1/2 is reported
as not determined by the motion. Why: on the demo's reconstructions the residual's correlation
from one frame to the next is 0.99 and n_eff is 1.5-1.6 of 24 frames; counted as 24, every
ratio read as determined (data weight 0.8) while the three-subject study
(tools/material_study.py) found them 2-13x off. The search itself keeps the weight T (the point
estimate is unchanged; a fit that trusted n_eff would stay nearer the prior's centre).
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, replace

import numpy as np
from tqdm import tqdm

from pica_ti.avatar.animate import avatar_layers
from pica_ti.avatar.material import material_window, reconstructed_trajectory
from pica_ti.body.motion import Motion
from pica_ti.cloth.model import ClothState
from pica_ti.sim.rollout import Setup, rollout
from pica_ti.cloth.material import Material
from pica_ti.cloth.material_fit import PRIOR_STD, RATIO_BOX, RATIOS
from pica_ti.errors import PicaError

#: Nelder-Mead evaluations (rollouts) at most, by default
ROLLOUT_EVALS = 40
#: the central-difference step of the reported curvature, log units (a factor 1.5)
CURVATURE_STEP = math.log(1.5)
#: a ratio is reported as determined when the data carries at least this share of its
#: posterior curvature
DETERMINED_WEIGHT = 0.5
#: m^2: the least variance the data term assumes, (0.1 mm)^2. A rollout from the true material
#: of a subject's true garment reproduces its motion exactly (MSE 0), and a variance of zero
#: would make every other material infinitely unlikely
MSE_FLOOR = 1e-8


def effective_frames(residual: np.ndarray) -> float:
    """The number of independent frames that a rollout's residual (T,N,3) m, rollout minus
    target, is worth: T / (1 + 2 sum_k rho_k), rho_k the lag-k correlation of the frames'
    residual vectors (mean over frame pairs of the dot product over vertices, over the mean
    squared residual), summed up to the first lag that is not positive (a truncation after
    Geyer's). T for errors independent from frame to frame, 1 for the same error in every
    frame; clipped to [1, T]. PicaError for a residual that is not finite."""
    r = np.asarray(residual, np.float64).reshape(len(residual), -1)
    if not np.isfinite(r).all():
        raise PicaError("effective_frames: the rollout's residual is not finite")
    n = len(r)
    c0 = float((r * r).sum(1).mean())
    if n < 2 or c0 == 0.0:
        return float(max(n, 1))
    rho = 0.0
    for k in range(1, n):
        rk = float((r[:-k] * r[k:]).sum(1).mean()) / c0
        if rk <= 0.0:
            break
        rho += rk
    return float(min(n, max(1.0, n / (1.0 + 2.0 * rho))))


def training_motion(av, first: int, frames: int, fps: float) -> Motion:
    """The avatar's fitted (corrected) poses of training frames first..first+frames-1 as a Motion."""
    rv, tr = (x.detach().double().numpy() for x in av.corrected_poses())
    return Motion(list(av.body.bone_names), rv[first:first + frames], tr[first:first + frames], fps, "training")


def fit_ratios_by_rollout(simulate, target: np.ndarray, base: Material, density: float | None = None,
                          evals: int = ROLLOUT_EVALS, prior_std: float | None = PRIOR_STD, progress: bool = False,
                          where: str = "material fit") -> dict:
    """Nelder-Mead over the three log stiffness/density ratios (module docstring) with the
    areal ``density`` kg/m^2 held (default ``base``'s), starting from and with a prior centred
    on ``base`` (std ``prior_std`` per log-ratio; None: no prior). ``simulate(material)``
    returns the rollout (T,N,3) m that ``target`` (T,N,3) m scores. Returns the report: the
    fitted material, the ratios, rms before and after (mm), each ratio's data and prior
    curvature, data weight, relative standard error and status, the ratios at the box."""
    from scipy.optimize import minimize

    if evals < 1:
        raise PicaError(f"{where}: --evals: expected at least 1 rollout, got {evals}")
    sigma = math.inf if prior_std is None else float(prior_std)
    if not sigma > 0:
        raise PicaError(f"{where}: --prior-std: expected a positive std of log(stiffness/density), got {prior_std!r}")
    rho = float(density) if density is not None else float(base.density)
    theta0 = np.log(np.array([base.stretch, base.shear, base.bending]) / base.density)
    lo = np.log([RATIO_BOX[k][0] for k in RATIOS])
    hi = np.log([RATIO_BOX[k][1] for k in RATIOS])
    target = np.asarray(target, np.float64)
    n = len(target)

    def material(theta) -> Material:
        s = rho * np.exp(theta)
        return replace(base, density=rho, stretch=float(s[0]), shear=float(s[1]), bending=float(s[2]))

    cache: dict = {}
    last: dict = {"key": None, "x": None, "runs": 0}  # the latest new rollout, and how many were run
    best: dict = {"objective": math.inf, "key": None, "x": None}  # the rollout of the best objective so far
    bar = tqdm(total=evals + 7, desc="material fit [rollout]", disable=not progress, leave=False)

    def key_of(theta) -> tuple:
        return tuple(np.round(np.clip(theta, lo, hi), 12))

    def mse(theta) -> float:
        key = key_of(theta)
        if key not in cache:
            x = np.asarray(simulate(material(np.array(key))), np.float64)
            cache[key] = float(((x - target) ** 2).sum(-1).mean()) if np.isfinite(x).all() else math.inf
            last.update(key=key, x=x, runs=last["runs"] + 1)
            bar.update(1)
        return cache[key]

    t0 = time.perf_counter()
    start = np.clip(theta0, lo, hi)
    mse0 = mse(start)
    if not math.isfinite(mse0):
        raise PicaError(f"{where}: the rollout from the start material is not finite (MSE {mse0}); nothing to fit from")
    scale = max(mse0, MSE_FLOOR)

    def data(theta) -> float:
        return 0.5 * n * mse(theta) / scale

    def objective(theta) -> float:
        prior = 0.0 if math.isinf(sigma) else 0.5 * float((((np.clip(theta, lo, hi) - theta0) / sigma) ** 2).sum())
        value = data(theta) + prior
        if value < best["objective"] and last["key"] == key_of(theta):  # keep its residual (effective_frames)
            best.update(objective=value, key=last["key"], x=last["x"])
        return value

    simplex = start + np.vstack([np.zeros(3), np.eye(3) * math.log(2.0)])
    res = minimize(objective, start, method="Nelder-Mead",
                   options={"maxfev": evals, "xatol": 0.02, "fatol": 1e-3, "initial_simplex": simplex})
    theta = np.clip(res.x, lo, hi)
    if best["key"] != key_of(theta):  # Nelder-Mead returns its best point, so this is rare: simulate it again
        cache.pop(key_of(theta), None)
        mse(theta)
        best.update(key=last["key"], x=last["x"])
    n_eff = effective_frames(best["x"] - target)
    h = CURVATURE_STEP
    curv = np.array([max(0.0, (data(theta + h * e) + data(theta - h * e) - 2.0 * data(theta)) / h ** 2)
                     for e in np.eye(3)]) * (n_eff / n)
    bar.close()
    prior_curv = 0.0 if math.isinf(sigma) else 1.0 / sigma ** 2
    post = curv + prior_curv
    weight = np.divide(curv, post, out=np.zeros(3), where=post > 0)
    rel = np.divide(1.0, np.sqrt(post), out=np.full(3, math.inf), where=post > 0)
    status = {k: ("determined" if w >= DETERMINED_WEIGHT else "held at the prior" if w < 0.1 else
                  "partly determined") for k, w in zip(RATIOS, weight)}
    bad = [k for k in RATIOS if status[k] != "determined"]
    summary = ("all three ratios determined (data weight >= 0.5)" if not bad else
               "NOT determined by this trajectory (data weight < 0.5): " +
               ", ".join(f"{k}/density (data weight {weight[RATIOS.index(k)]:.2f}; {status[k]})" for k in bad))
    mat = material(theta)
    return {
        "objective_kind": "rollout",
        "material": asdict(mat),
        "ratios": {f"{k}/density": float(math.exp(t)) for k, t in zip(RATIOS, theta)},
        "objective": {"initial_rms_mm": 1e3 * math.sqrt(mse0), "final_rms_mm": 1e3 * math.sqrt(mse(theta)),
                      "initial": float(objective(start)), "final": float(objective(theta)),
                      "unit": "rms: the rollout's root mean squared vertex distance to the target, mm; "
                              "initial/final: data + prior terms in nats (module docstring)"},
        "iterations": int(res.nit), "evaluations": last["runs"], "steps": n - 1, "frames": n,
        "converged": bool(res.success), "stop_reason": str(res.message), "seconds": time.perf_counter() - t0,
        "curvature": dict(zip(RATIOS, curv.tolist())),
        "curvature_unit": "nats per (log unit)^2, the frames counted as effective_frames",
        "effective_frames": n_eff,
        "prior_curvature": dict(zip(RATIOS, [prior_curv] * 3)),
        "data_weight": dict(zip(RATIOS, weight.tolist())),
        "relative_std_error": dict(zip(RATIOS, rel.tolist())),
        "status": status,
        "at_bound": [k for k, t, a, b in zip(RATIOS, theta, lo, hi) if t <= a + 1e-9 or t >= b - 1e-9],
        "summary": summary,
        "prior": {"std_log": {k: (None if math.isinf(sigma) else sigma) for k in RATIOS},
                  "centre": dict(zip(RATIOS, theta0.tolist()))},
    }


def fit_run_material_rollout(run, density: float | None = None, evals: int = ROLLOUT_EVALS,
                             frames: int | None = None, first: int = 0, progress: bool = False,
                             init: Material | None = None, prior_std: float | None = PRIOR_STD,
                             source: str = "fit", horizon: int | None = None) -> dict:
    """Fit the clothing material of the finished fit ``run`` (a FittedRun) by rollouts over
    training frames first..first+frames-1 (default all), the areal ``density`` kg/m^2 held
    (default the default material's), starting from and with a prior centred on ``init``
    (default the default Material), std ``prior_std`` per log-ratio (None: no prior).
    ``source`` "fit": the avatar's clothing simulated through its fitted poses against the
    reconstruction; "truth": the synthetic subject's true garment
    (:func:`pica_ti.avatar.material.true_garment_model`) simulated from its true state through
    the true body against its true motion, which says what the objective recovers from perfect
    data. ``horizon`` K: multiple shooting, each rollout restarted from the target's state (its
    velocity the backward difference) every K steps, so a material is scored by K-step
    predictions (None: one rollout over the window). Returns the material.json contents, in the
    layout of
    :func:`pica_ti.avatar.material.fit_run_material` ('objective': 'rollout')."""
    from pica_ti.avatar.material import TRAJECTORIES

    if source not in TRAJECTORIES:
        raise PicaError(f"--trajectory: expected one of {', '.join(TRAJECTORIES)}, got {source!r}")
    if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1):
        raise PicaError(f"--horizon: expected an integer >= 1 (steps per shooting window), got {horizon!r}")
    av = run.avatar
    ck = run.root / "avatar.pt"
    n = material_window(run, frames, first)
    base = init or Material()
    fps = float(run.subject_meta().get("fps", 30.0)) if run.subject_root is not None else 30.0
    if source == "fit":
        if len(np.unique(av.cloth_pinned)) == av.cloth_rest.shape[0]:
            raise PicaError(f"{ck}: every clothing vertex is pinned; nothing moves by physics, so no material to fit")
        target = reconstructed_trajectory(av, n, first)[0]
        window = _windows(lambda s, e: _avatar_window(av, base, first + s, e - s + 1, fps, target, s))
    else:
        window, target = _true_windows(run, av, n, first, fps, base)
    simulate = (lambda mat: window(mat, 0, n - 1)) if horizon is None else multiple_shooting(window, n, horizon)
    fit = fit_ratios_by_rollout(simulate, target, base, density, evals, prior_std, progress, where=str(ck))
    fit["horizon"] = horizon
    return {"material": fit["material"], "fit": fit, "trajectory": source, "objective": "rollout", "frames": n,
            "first_frame": first, "density_held": fit["material"]["density"], "fps": fps,
            "prior": {**fit["prior"], "note": "Gaussian prior on log(stiffness/density) per ratio, centred on the "
                                              "start material; std_log null: no prior"},
            "note": "the areal density is held, not fitted: scaling density and stiffness together leaves the "
                    "motion unchanged except through contact"}


def multiple_shooting(window, n: int, horizon: int):
    """simulate(material) -> (n,N,3) of multiple shooting: frame 0 is the target's own (no
    prediction), and the windows [s, s+horizon] for s = 0, horizon, ... each roll out from the
    target's frame s; ``window(material, s, e)`` returns the rollout of frames s..e."""

    def simulate(mat: Material) -> np.ndarray:
        parts = []
        for s in range(0, n - 1, horizon):
            e = min(s + horizon, n - 1)
            x = window(mat, s, e)
            parts.append(x[:1] if s == 0 else x[:0])
            parts.append(x[1:])
        return np.concatenate(parts)

    return simulate


def _windows(setup_of):
    """window(material, s, e) -> the rollout (e-s+1,N,3) of the Setup ``setup_of(s, e)`` with
    its garment's material replaced; each window's Setup (body frames, collision proxy, start
    state: none of them depend on the material) is built once, on first use."""
    cache: dict = {}

    def window(mat: Material, s: int, e: int) -> np.ndarray:
        if (s, e) not in cache:
            cache[(s, e)] = setup_of(s, e)
        setup = cache[(s, e)]
        m = replace(setup.models[0], material=mat)
        st = setup.initial[0]
        return rollout(None, replace(setup, models=[m], initial=[ClothState(st.x.copy(), st.v.copy())])).x[m.name]

    return window


def _avatar_window(av, mat: Material, frame: int, frames: int, fps: float, target: np.ndarray, s: int) -> Setup:
    """The Setup of the avatar's clothing for ``frames`` frames from training frame ``frame``
    through its fitted poses, the start the reconstruction (as
    :func:`pica_ti.avatar.animate.avatar_setup` takes it) with the reconstruction's
    backward-difference velocity (zero at the window's first frame, as a whole rollout starts)."""
    from pica_ti.avatar.animate import avatar_setup

    motion = training_motion(av, frame, frames, fps)
    layers = avatar_layers(av, "reconstruction", start_frame=frame)
    setup = avatar_setup(av, motion, mat, "classical", frames, fps, layers=layers)
    x0 = setup.initial[0].x
    v0 = (target[s] - target[s - 1]) * fps if s > 0 else np.zeros_like(x0)
    setup.initial[0] = ClothState(x0, v0)
    return setup


def _true_windows(run, av, n: int, first: int, fps: float, base: Material):
    """(window, target) of the true garment (:func:`_windows`): the true model rolled out from
    the true state (its velocity from the frame before, zero at frame 0) through the true body
    with the classical stepper (auto substeps, as subjects are made); target the true motion
    (n,Nc,3) m of frames first..first+n-1."""
    from pica_ti.avatar.material import true_garment_model, true_trajectory
    from pica_ti.cloth.contacts import body_proxy_faces
    from pica_ti.cloth.model import BodyFrame

    model = true_garment_model(run, av, base)
    if model.pinned.all():
        raise PicaError(f"{run.root / 'avatar.pt'}: every vertex of the true garment is pinned; no material to fit")
    k = 1 if first > 0 else 0  # one frame before the window gives the start velocity
    cloth, body, G = true_trajectory(run, av, n + k, first - k, garment_vertices=model.num_vertices)
    faces = av.body_faces.numpy().copy()
    model.body_proxy = body_proxy_faces(model, G[k:], body[k:], faces)
    dt = 1.0 / fps

    def setup_of(s: int, e: int) -> Setup:  # frames s..e of the target
        a, b = s + k, e + k
        v0 = (cloth[a] - cloth[a - 1]) / dt if a > 0 else np.zeros_like(cloth[a])
        frames_ = [BodyFrame(body[t], faces, G[t]) for t in range(a, b + 1)]
        return Setup("truth", dt, G[a:b + 1], body[a:b + 1], faces, frames_, [model], ["classical"],
                     [ClothState(cloth[a].copy(), v0)], "auto")

    return _windows(setup_of), cloth[k:]
