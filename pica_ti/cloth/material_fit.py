"""Fitting the cloth material to a clothing trajectory (PICA Eq. 18).

``L(rho) = sum_t || p^s_{t+1}(rho; p^r_t, p^r_{t-1}) - p^r_{t+1} ||^2``: p^r (T,N,3) m is the
given (reconstructed) trajectory and p^s_{t+1} one implicit-Euler step of the classical
stepper (:class:`pica_ti.cloth.classical.ImplicitEulerStepper`, one substep) from the state
x = p^r_t, v = (p^r_t - p^r_{t-1}) / dt. The sum runs over the steps t = 1..T-2 and over the
free (unpinned) vertices: pinned rows follow their skinned targets whatever the material.

Derivatives by the implicit function theorem (:func:`step_jacobian`, :func:`ift_jacobian`):
at the converged step grad_x E(x*; p) = 0, so dx*/dp_k = -H^-1 g_k with
g_k = d(grad_x E)/dp_k (the energy is linear in each parameter p_k, so g_k is the gradient at
p_k = 1 minus the gradient at p_k = 0, every other parameter zero), pinned rows zero and the
contacts held at the step's final inputs. H is the exact Hessian of the free coordinates
(:func:`exact_hessian`, assembled here in float64: the kernels' Hessian is a PSD
approximation, with compressed springs' geometric term dropped and Gauss-Newton hinges, and
the derivative it gives is off by 1-3% on a swinging 8x8 sheet; ``hessian="kernel"`` uses
it anyway, through ``ClothKernels.direct``).

Identifiability: scaling density, stretch, shear and bending together scales the whole
potential except the contact terms (penalty kappa and lagged friction force), so without
contacts it leaves every step's minimiser unchanged. :func:`fit_material` therefore holds the
areal density and fits theta = log(stretch/density), log(shear/density), log(bending/density)
by Levenberg-Marquardt (damping and friction held at the start material's values), and
reports how well each ratio is determined (:class:`MaterialFit`).

A motion need not determine all three ratios (a short one, or one whose errors exceed what a
ratio changes), and least squares then wanders along the directions the data does not see.
The fit is therefore a MAP estimate: a Gaussian prior on theta around the start material
(PRIOR_STD = log 3 per ratio by default), the data term weighted by the residual variance at
the solution (the noise marginalised; derivation in :func:`fit_material`), and theta clamped
to RATIO_BOX. A ratio the data does not determine stays near the prior; ``prior_std=None``
and ``box=None`` give the unregularised fit.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from tqdm import tqdm

from pica_ti import runtime
from pica_ti.cloth.classical import ImplicitEulerStepper
from pica_ti.cloth.energy import StepInputs, material_params
from pica_ti.cloth.material import Material
from pica_ti.cloth.model import BodyFrame, ClothModel, ClothState
from pica_ti.errors import PicaError
from pica_ti.kernels.energy import ClothKernels
from pica_ti.nn.features import PARAM_RANGES

#: the fitted log-ratios, in order (each is log(parameter / density))
RATIOS = ("stretch", "shear", "bending")
#: a ratio counts as determined when its relative standard error is below this
DETERMINED_REL_STD = 0.1
#: largest change of a log-ratio per Levenberg-Marquardt step (a factor e^2 = 7.4)
MAX_LOG_STEP = 2.0
#: default std of the prior on each log-ratio: one std is a factor of 3 either way, so the
#: prior alone puts a ratio within x9 of the start with 95% probability
PRIOR_STD = math.log(3.0)
#: the box the fitted ratios are clamped to ({ratio: (lo, hi)}, m^2/s^2, m^2/s^2, m^4/s^2): the
#: span of the documented material ranges (pica_ti.nn.features.PARAM_RANGES, docs/neural.md:
#: density 0.02-1 kg/m^2, stretch 5-1500 N/m, shear 1-300 N/m, bending 1e-7-2e-5 N*m), lowest
#: stiffness over highest density to highest over lowest, so every material in those ranges is
#: inside. Around the default material (250, 50, 1e-5) it allows x50-x100 down and x100-x300 up
RATIO_BOX = {k: (PARAM_RANGES[k][0] / PARAM_RANGES["density"][1], PARAM_RANGES[k][1] / PARAM_RANGES["density"][0])
             for k in RATIOS}
#: rejected trial steps (damping x4 each) per iteration before the fit stops: at the solver's
#: noise floor every trial fails, and each costs a simulation of the whole trajectory
MAX_REJECTIONS = 4
#: residual Newton step (m) above which the fit warns that its steps are unconverged (float32
#: line searches stop short in the softest directions, where the energy decrease drops below
#: its rounding: ~0.1 mm on a free sheet, up to ~3 mm on the default skirt against the body)
RESIDUAL_STEP_WARN = 1e-4


def fit_stepper(tol: float | None = None, newton_iters: int = 40) -> ImplicitEulerStepper:
    """The stepper the fit simulates with unless given one: implicit Euler, one substep,
    sparse Cholesky inner solve, Newton to ``tol`` m (default 1e-6 in float32, where smaller
    steps are rounding noise and only end in failed line searches, 1e-9 in float64; at most
    ``newton_iters`` iterations in every contact pass). ``first_pass_iters=None`` matters:
    the stepper's default (2) gives the first contact pass 2 Newton iterations, and without
    friction or new contacts that pass is the last, so the step would end unconverged and the
    implicit-function derivative would not be its derivative."""
    if tol is None:
        tol = 1e-9 if runtime.ensure().precision == "f64" else 1e-6
    return ImplicitEulerStepper(newton_iters=newton_iters, tol=tol, substeps=1, linear_solver="direct",
                                first_pass_iters=None)


# ---------------------------------------------------------------------------------- Hessian
def _hinge_energy(X: torch.Tensor, c: torch.Tensor, th0: torch.Tensor) -> torch.Tensor:
    """0.5 c (theta - theta0)^2 of one hinge X (4,3) = (a, b, c, d), the kernels' angle."""
    a, b, cc, d = X[0], X[1], X[2], X[3]
    e = b - a
    n1 = torch.linalg.cross(e, cc - a)
    n2 = torch.linalg.cross(a - b, d - b)
    n1 = n1 / n1.norm()
    n2 = n2 / n2.norm()
    th = torch.atan2((torch.linalg.cross(n1, n2) * (e / e.norm())).sum(), (n1 * n2).sum())
    return 0.5 * c * (th - th0) ** 2


_HINGE_HESSIAN = torch.func.vmap(torch.func.hessian(_hinge_energy))


def _spring_blocks(x, pairs, k, rest) -> np.ndarray:
    """Exact 3x3 blocks (M,3,3) of 0.5 k (|x_i - x_j| - L)^2 (unprojected)."""
    d = x[pairs[:, 0]] - x[pairs[:, 1]]
    ln = np.linalg.norm(d, axis=1)
    u = d / ln[:, None]
    uu = u[:, :, None] * u[:, None, :]
    return k[:, None, None] * (uu + (1.0 - rest / ln)[:, None, None] * (np.eye(3) - uu))


def exact_hessian(model: ClothModel, x: np.ndarray, inputs: StepInputs, params) -> sp.csr_matrix:
    """The exact Hessian (3N,3N) of the step's incremental potential at x (N,3) m, in float64.

    params (4,) = (density, stretch, shear, bending); the terms as in
    :func:`pica_ti.cloth.energy.energy_terms_torch`, none projected: springs with their
    geometric term (negative under compression), hinges with the angle's second derivative,
    the cubic penalty and the smoothed friction of the active contacts. Pinned rows are not
    removed (see :func:`ift_jacobian`). Units J/m^2."""
    x = np.asarray(x, np.float64)
    p = np.asarray(params, np.float64)
    n = len(x)
    dt = float(inputs.dt)
    rows, cols, vals = [], [], []

    def add(idx: np.ndarray, B: np.ndarray) -> None:
        m, k = idx.shape
        dof = (3 * idx[:, :, None] + np.arange(3)).reshape(m, 3 * k)
        rows.append(np.repeat(dof[:, :, None], 3 * k, axis=2).ravel())
        cols.append(np.repeat(dof[:, None, :], 3 * k, axis=1).ravel())
        vals.append(B.reshape(m, 3 * k, 3 * k).ravel())

    def pair(idx: np.ndarray, K: np.ndarray) -> None:
        B = np.zeros((len(K), 2, 3, 2, 3))
        B[:, 0, :, 0, :] = K
        B[:, 1, :, 1, :] = K
        B[:, 0, :, 1, :] = -K
        B[:, 1, :, 0, :] = -K
        add(idx, B)

    I3 = np.eye(3)
    diag = np.repeat(p[0] * model.mass_unit / (dt * dt), 3)
    rows.append(np.arange(3 * n))
    cols.append(np.arange(3 * n))
    vals.append(diag)
    ke = p[1] * model.k_edge
    if len(model.edges):
        K = _spring_blocks(x, model.edges, ke, model.rest_lengths)
        if inputs.damping:
            d0 = inputs.x_prev[model.edges[:, 0]] - inputs.x_prev[model.edges[:, 1]]
            u = d0 / np.linalg.norm(d0, axis=1, keepdims=True)
            K = K + (inputs.damping / dt * ke)[:, None, None] * u[:, :, None] * u[:, None, :]
        pair(model.edges, K)
    if len(model.shear):
        pair(model.shear, _spring_blocks(x, model.shear, p[2] * model.k_shear, model.shear_lengths))
    if len(model.hinges):
        X = torch.as_tensor(x[model.hinges], dtype=torch.float64)
        Hh = _HINGE_HESSIAN(X, torch.as_tensor(p[3] * model.k_hinge, dtype=torch.float64),
                            torch.as_tensor(model.rest_angles, dtype=torch.float64)).numpy()
        add(model.hinges, Hh)
    c = inputs.contacts
    act = np.nonzero(np.asarray(c.active, bool))[0]
    if len(act):
        nv = c.normal[act]
        nn = nv[:, :, None] * nv[:, None, :]
        gap = np.einsum("ij,ij->i", x[act] - c.point[act], nv)
        viol = np.maximum(inputs.eps - gap, 0.0)
        B = 6.0 * inputs.kappa * viol[:, None, None] * nn
        if inputs.friction:
            slip = (x[act] - inputs.x_prev[act]) - c.motion[act]
            st = slip - np.einsum("ij,ij->i", slip, nv)[:, None] * nv
            s = np.linalg.norm(st, axis=1)
            T = I3 - nn
            w = inputs.friction * c.lam[act]
            smooth = s < inputs.eps_u
            t = st / np.maximum(s, 1e-300)[:, None]
            Hf = np.where(smooth[:, None, None], T / inputs.eps_u,
                          (T - t[:, :, None] * t[:, None, :]) / np.maximum(s, inputs.eps_u)[:, None, None])
            B = B + w[:, None, None] * Hf
        add(act[:, None], B[:, None, :, None, :])
    H = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * n, 3 * n))
    return H.tocsr()


# ---------------------------------------------------------------------------------- Jacobian
def parameter_gradients(kernels: ClothKernels, x: np.ndarray, inputs: StepInputs) -> np.ndarray:
    """g_k = d(grad_x E)/dp_k (4,N,3) at x (N,3) for the four parameters (order pica_ti.cloth.energy.PARAMS), pinned
    rows zero: the kernels' gradient at p = e_k minus that at p = 0 (the energy is linear in
    each p_k; the contact terms do not depend on p and cancel). Leaves the kernels' params at
    zero: the caller restores them."""
    kernels.set_inputs(inputs)
    kernels.set_x(x)
    kernels.set_params(np.zeros(4))
    g0 = kernels.gradient(free_only=True)
    out = np.empty((4,) + g0.shape)
    for k in range(4):
        kernels.set_params(np.eye(4)[k])
        out[k] = kernels.gradient(free_only=True) - g0
    return out


def ift_jacobian(model: ClothModel, kernels: ClothKernels, x: np.ndarray, inputs: StepInputs, params,
                 hessian: str = "exact") -> np.ndarray:
    """dx*/d(log p_k) (4,N,3) m per unit log-parameter at a converged step x* (N,3), by the
    implicit function theorem: -p_k H^-1 g_k over the free coordinates, pinned rows zero,
    contacts held at ``inputs`` (the stepper's ``last_inputs``). params (4,) the physical
    parameters the step was taken with (order pica_ti.cloth.energy.PARAMS). hessian: "exact" (:func:`exact_hessian`,
    sparse LU) or "kernel" (the kernels' PSD approximation, sparse Cholesky through
    ``ClothKernels.direct``). The kernels' parameters are left at ``params``."""
    return _ift(model, kernels, x, inputs, params, hessian)[0]


def _ift(model, kernels, x, inputs, params, hessian="exact"):
    """(the Jacobian of :func:`ift_jacobian`, the residual Newton step max |H^-1 grad| m at x:
    how far x is from the stationary point the theorem assumes)."""
    p = np.asarray(params, np.float64)
    free = ~model.pinned
    try:
        g = parameter_gradients(kernels, x, inputs)
        kernels.set_params(p)
        rhs = np.concatenate([-p[:, None, None] * g, kernels.gradient(free_only=True)[None]])  # (5,N,3)
        out = np.zeros_like(rhs)
        if hessian == "exact":
            fd = np.repeat(free, 3)
            H = exact_hessian(model, x, inputs, p)[fd][:, fd].tocsc()
            sol = spla.splu(H).solve(np.ascontiguousarray(rhs.reshape(5, -1)[:, fd].T))
            out.reshape(5, -1)[:, fd] = sol.T
        elif hessian == "kernel":
            kernels.set_x(x)
            kernels.update_hessian()
            for k in range(5):  # direct() solves H dx = -grad
                kernels.grad.from_numpy(np.ascontiguousarray((-rhs[k]).astype(kernels.np_real)))
                if not kernels.direct():
                    raise PicaError(f"cloth '{model.name}': the kernels' Hessian factorisation failed")
                out[k] = kernels.dx.to_numpy().astype(np.float64)
            out[:, ~free] = 0.0
        else:
            raise PicaError(f"hessian must be 'exact' or 'kernel', got {hessian!r}")
    finally:
        kernels.set_params(p)
    if not np.isfinite(out).all():
        raise PicaError(f"cloth '{model.name}': the step's Hessian is singular (non-finite Jacobian)")
    return out[:4], float(np.abs(out[4]).max())


@dataclass
class StepJacobian:
    """One converged step: x (N,3) m, jac (4,N,3) = dx/d(log density, log stretch, log shear,
    log bending) m per unit log-parameter, inputs the StepInputs the final Newton pass
    minimised (contacts held there), params (4,) the physical parameters used, residual_step
    the Newton step max |H^-1 grad| (m) still left at x (near 0 when the step converged)."""

    x: np.ndarray
    jac: np.ndarray
    inputs: StepInputs
    params: np.ndarray
    residual_step: float


def _check_stepper(stepper: ImplicitEulerStepper) -> None:
    if not isinstance(stepper, ImplicitEulerStepper) or stepper.substeps != 1 or stepper.solver != "newton":
        raise PicaError("material fit: the stepper must be an ImplicitEulerStepper with substeps=1 and "
                        "solver='newton' (the derivative is that of one converged implicit step)")


def _step(stepper, model, state, body_now, body_next, dt, params, guess=None):
    """One step with the kernels at ``params``; returns (x*, a copy of last_inputs)."""
    K = stepper.kernels_for(model, body_now)
    K.set_params(params)
    if guess is None:
        x = stepper.step(model, state, body_now, body_next, dt).x
    else:
        pin = model.skinned(body_next.transforms)
        x = stepper.refine(model, state, body_now, body_next, dt, pin, guess)
        if not np.isfinite(x).all():
            raise PicaError(f"stepper '{stepper.name}': non-finite result for '{model.name}'")
    return x, copy.deepcopy(stepper.last_inputs)


def step_jacobian(model: ClothModel, state: ClothState, body_now: BodyFrame, body_next: BodyFrame, dt: float,
                  stepper: ImplicitEulerStepper | None = None, params=None, hessian: str = "exact") -> StepJacobian:
    """One implicit step from ``state`` (x (N,3) m, v (N,3) m/s) over ``dt`` s and its Jacobian
    with respect to the four log-parameters (see :func:`ift_jacobian`).

    stepper: an ImplicitEulerStepper with substeps=1 (default :func:`fit_stepper`); params (4,)
    (density kg/m^2, stretch N/m, shear N/m, bending N*m) to step with (default the model's
    material; damping and friction are always the material's). The stepper's kernels for
    ``model`` are set back to the model's material afterwards."""
    stepper = stepper or fit_stepper()
    _check_stepper(stepper)
    p = material_params(model) if params is None else np.asarray(params, np.float64)
    K = stepper.kernels_for(model, body_now)
    try:
        x, inputs = _step(stepper, model, state, body_now, body_next, dt, p)
        jac, res = _ift(model, K, x, inputs, p, hessian)
    finally:
        K.set_params(material_params(model))
    return StepJacobian(x, jac, inputs, p, res)


# ---------------------------------------------------------------------------------- the fit
@dataclass
class MaterialFit:
    """Result of :func:`fit_material`.

    material: the start material with density held and the fitted stretch, shear, bending.
    ratios: {"stretch/density" m^2/s^2, "shear/density" m^2/s^2, "bending/density" m^4/s^2}.
    objective: "initial"/"final" mean squared one-step error per free vertex coordinate (m^2),
    "initial_rms_mm"/"final_rms_mm" its root (mm), "eq18_initial"/"eq18_final" Eq. 18's sum (m^2),
    "map_initial"/"map_final" the minimised negative log posterior (nats, up to a constant;
    :func:`map_objective`), "prior_initial"/"prior_final" its prior part 0.5 sum z_k^2 (nats).
    iterations: accepted Levenberg-Marquardt steps; evaluations: trajectory simulations;
    converged / stop_reason: why it stopped ("iters" when the budget ran out). residual_step:
    the largest Newton step max |H^-1 grad| (m) left at the final steps' solutions (near 0
    for converged steps, which the derivatives assume; a warning above RESIDUAL_STEP_WARN).
    curvature: per ratio, the data's curvature diag(J^T J) (m^2 per unit log-ratio squared;
    half the second derivative of Eq. 18). sensitivity_mm: sqrt(curvature / n) * 1e3,
    the RMS change of the one-step prediction per unit change of the log-ratio (mm).
    relative_std_error: the data alone, sqrt(diag(s^2 (J^T J)^-1)) in log space, i.e. a relative
    error, with s^2 = RSS / (n - 3) (or ``noise``^2 when given); inf where J^T J is singular.
    correlation: 3x3 correlation of the data-only log-ratio estimates. determined: the ratios
    whose data-only relative standard error is below ``threshold`` (with or without the prior).
    scaling_curvature: u^T A u / max diag(A) for the 4x4 Gauss-Newton matrix A over (log
    density, log stretch, log shear, log bending) and u = (1, 1, 1, 1): the objective's
    curvature along the joint scaling of all four parameters relative to the stiffest single
    direction (0 without contacts).

    The prior (see :func:`fit_material`): prior_std the std of each log-ratio (None: no prior on
    it), prior_mean the ratios it is centred on, weighting how the data term is scaled against
    it ("noise" when ``noise`` was given, "marginal" otherwise). prior_curvature: s^2 / prior_std^2
    (m^2, the units of ``curvature``: the data dominates a ratio where its curvature is larger).
    posterior_std_error: sqrt(diag((J^T J / s^2 + diag(1 / prior_std^2))^-1)) (log units).
    data_weight: 1 - posterior variance / prior variance per ratio (0: the prior alone, 1: the
    data alone; 1 without a prior). status per ratio: "determined"; "held at the prior" (not
    determined, data_weight < 0.5: the posterior is mostly the prior); "partly determined" (not
    determined, but the data outweighs the prior, so the ratio moves off it); "not determined"
    (no prior). gradient: d(map objective)/d(log-ratio) at the end (nats). box: the (lo, hi)
    bounds of each ratio the fit was clamped to (None: unclamped); at_bound the ratios that
    end on one.
    """

    material: Material
    ratios: dict
    objective: dict
    iterations: int
    evaluations: int
    curvature: dict
    sensitivity_mm: dict
    relative_std_error: dict
    correlation: list
    determined: list
    scaling_curvature: float
    threshold: float
    steps: int
    residuals: int
    converged: bool
    stop_reason: str
    residual_step: float
    noise: float | None = None
    history: list = field(default_factory=list)
    prior_std: dict = field(default_factory=dict)
    prior_mean: dict = field(default_factory=dict)
    weighting: str = "marginal"
    prior_curvature: dict = field(default_factory=dict)
    posterior_std_error: dict = field(default_factory=dict)
    data_weight: dict = field(default_factory=dict)
    status: dict = field(default_factory=dict)
    gradient: dict = field(default_factory=dict)
    box: dict | None = None
    at_bound: list = field(default_factory=list)

    @property
    def undetermined(self) -> list:
        return [k for k in RATIOS if k not in self.determined]

    @property
    def held_at_prior(self) -> list:
        """The ratios the data leaves at the prior (status "held at the prior")."""
        return [k for k in RATIOS if self.status.get(k) == "held at the prior"]

    def to_json(self) -> dict:
        """A plain dict for a report; ``not_determined``, ``held_at_prior`` and ``summary`` say
        in words which ratios the trajectory does not determine and where they ended."""
        def f(v):
            return None if v is None or not math.isfinite(v) else float(v)

        bad = self.undetermined
        if bad:
            words = []
            for k in bad:
                w = f"{k}/density (relative standard error {self.relative_std_error[k]:.3g}"
                st = self.status.get(k, "not determined")
                if st == "held at the prior":
                    w += f"; held at the prior, data weight {self.data_weight[k]:.2f}"
                elif st == "partly determined":
                    w += f"; pulled towards the prior, data weight {self.data_weight[k]:.2f}"
                words.append(w + ")")
            summary = f"NOT determined by this trajectory (threshold {self.threshold:g}): {', '.join(words)}"
        else:
            summary = f"all three ratios determined (relative standard error < {self.threshold:g})"
        if self.at_bound:
            summary += f"; at the box bound: {', '.join(self.at_bound)}"
        return {
            "material": dataclasses.asdict(self.material),
            "ratios": {k: float(v) for k, v in self.ratios.items()},
            "objective": {k: (f(v) if not isinstance(v, str) else v) for k, v in self.objective.items()},
            "iterations": self.iterations, "evaluations": self.evaluations, "converged": self.converged,
            "stop_reason": self.stop_reason, "residual_step_m": f(self.residual_step),
            "steps": self.steps, "residuals": self.residuals,
            "curvature": {k: f(v) for k, v in self.curvature.items()},
            "sensitivity_mm": {k: f(v) for k, v in self.sensitivity_mm.items()},
            "relative_std_error": {k: f(v) for k, v in self.relative_std_error.items()},
            "correlation": [[f(v) for v in row] for row in self.correlation],
            "noise_m": self.noise,
            "determined": list(self.determined), "not_determined": bad, "threshold": self.threshold,
            "scaling_curvature": f(self.scaling_curvature),
            "prior": {"std_log": {k: (None if v is None else float(v)) for k, v in self.prior_std.items()},
                      "mean_ratios": {k: float(v) for k, v in self.prior_mean.items()},
                      "weighting": self.weighting,
                      "box": None if self.box is None else {k: [f(a), f(b)] for k, (a, b) in self.box.items()}},
            "prior_curvature": {k: f(v) for k, v in self.prior_curvature.items()},
            "posterior_std_error": {k: f(v) for k, v in self.posterior_std_error.items()},
            "data_weight": {k: f(v) for k, v in self.data_weight.items()},
            "status": dict(self.status), "held_at_prior": self.held_at_prior, "at_bound": list(self.at_bound),
            "gradient_nats": {k: f(v) for k, v in self.gradient.items()},
            "history_rms_mm": [float(v) for v in self.history],
            "summary": summary,
        }


class _Problem:
    """Eq. 18 over one trajectory: simulate every step at given parameters, and the Jacobian."""

    def __init__(self, model: ClothModel, frames, trajectory, dt, stepper, base: Material, warm_start: bool):
        self.model = dataclasses.replace(model, material=dataclasses.replace(base))
        self.frames, self.p, self.dt, self.stepper = frames, trajectory, float(dt), stepper
        self.free = ~model.pinned
        self.T = len(trajectory)
        self.n = 3 * int(self.free.sum()) * (self.T - 2)
        self.warm = warm_start
        self.guess = [None] * self.T
        self.evaluations = 0

    def simulate(self, params: np.ndarray):
        """[(x*, inputs)] for steps t = 1..T-2, the residual vector (n,) m and Eq. 18 (m^2)."""
        m = self.model
        m.material.density, m.material.stretch, m.material.shear, m.material.bending = (float(v) for v in params)
        out, res = [], []
        for t in range(1, self.T - 1):
            st = ClothState(self.p[t].copy(), (self.p[t] - self.p[t - 1]) / self.dt)
            x, inputs = _step(self.stepper, m, st, self.frames[t], self.frames[t + 1], self.dt, params,
                              self.guess[t] if self.warm else None)
            out.append((x, inputs))
            res.append((x - self.p[t + 1])[self.free].ravel())
        self.evaluations += 1
        r = np.concatenate(res)
        return out, r, float(r @ r)

    def keep(self, steps) -> None:
        self.guess = [None] + [x for x, _ in steps] + [None]

    def jacobian(self, steps, params: np.ndarray) -> np.ndarray:
        """(n, 4): d residual / d(log density, log stretch, log shear, log bending)."""
        K = self.stepper.kernels_for(self.model, self.frames[0])
        cols = []
        self.residual_step = 0.0
        for x, inputs in steps:
            j, res = _ift(self.model, K, x, inputs, params)
            self.residual_step = max(self.residual_step, res)
            cols.append(j[:, self.free].reshape(4, -1))
        return np.concatenate(cols, axis=1).T


def _params(density: float, theta: np.ndarray) -> np.ndarray:
    return np.concatenate([[density], density * np.exp(theta)])



# ---------------------------------------------------------------------------------- the prior
def _prior_std(prior_std) -> np.ndarray:
    """(3,) std of each log-ratio's prior, inf where there is none (``prior_std`` None, inf, a
    number for all three, a dict by ratio name (missing names get PRIOR_STD) or 3 numbers)."""
    if prior_std is None:
        return np.full(3, np.inf)
    if isinstance(prior_std, dict):
        unknown = sorted(set(prior_std) - set(RATIOS))
        if unknown:
            raise PicaError(f"prior_std: unknown ratio(s) {unknown} (expected a dict over {', '.join(RATIOS)})")
        vals = [prior_std.get(k, PRIOR_STD) for k in RATIOS]
    elif isinstance(prior_std, (list, tuple, np.ndarray)):
        if len(prior_std) != 3:
            raise PicaError(f"prior_std: expected one number or 3 (for {', '.join(RATIOS)}), got {len(prior_std)}")
        vals = list(prior_std)
    else:
        vals = [prior_std] * 3
    out = np.empty(3)
    for i, (k, v) in enumerate(zip(RATIOS, vals)):
        v = math.inf if v is None else v
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not v > 0:
            raise PicaError(f"prior_std[{k}]: expected a positive standard deviation of log({k}/density) "
                            f"(inf or None: no prior), got {v!r}")
        out[i] = float(v)
    return out


def _log_box(box) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (3,) log-ratio bounds from ``box`` ({ratio: (lo, hi)} in the ratios' units;
    None: unbounded)."""
    if box is None:
        return np.full(3, -np.inf), np.full(3, np.inf)
    if not isinstance(box, dict) or set(box) != set(RATIOS):
        raise PicaError(f"box: expected a dict {{ratio: (lo, hi)}} over exactly {', '.join(RATIOS)}, got {box!r}")
    lo, hi = np.empty(3), np.empty(3)
    for i, k in enumerate(RATIOS):
        try:
            a, b = (float(v) for v in box[k])
        except (TypeError, ValueError):
            raise PicaError(f"box[{k}]: expected (lo, hi), got {box[k]!r}") from None
        if not (0 < a < b) or math.isnan(b):
            raise PicaError(f"box[{k}]: expected 0 < lo < hi, got ({a!r}, {b!r})")
        lo[i], hi[i] = math.log(a), math.log(b)
    return lo, hi


def _penalised(loss: float, theta, theta0, w, n: int, noise: float | None) -> tuple[float, float]:
    """(Phi m^2, F nats) at the Eq. 18 sum ``loss`` m^2 and log-ratios theta (3,): F the negative
    log posterior up to a constant (see :func:`fit_material`), Phi = Eq. 18 penalised by the
    prior, a monotone function of F in m^2 (= loss without a prior) that the steps are
    accepted and stopped on."""
    z2 = float(np.sum(np.where(w > 0, w * (np.asarray(theta) - theta0) ** 2, 0.0)))
    if noise is not None:
        return loss + noise ** 2 * z2, 0.5 * loss / noise ** 2 + 0.5 * z2
    s = max(loss, 1e-300)  # an exactly reproduced trajectory: the prior is irrelevant
    return s * math.exp(z2 / n), 0.5 * n * math.log(s) + 0.5 * z2


def _statistics(J4: np.ndarray, r: np.ndarray, loss: float, n: int, noise: float | None, threshold: float,
                w: np.ndarray):
    A4 = J4.T @ J4
    A = A4[1:, 1:]
    s2 = noise ** 2 if noise is not None else loss / max(n - 3, 1)
    w_, V = np.linalg.eigh(A)
    ok = w_ > 1e-12 * max(w_.max(), 1e-300)
    inv = (V[:, ok] / w_[ok]) @ V[:, ok].T
    var = s2 * np.diag(inv)
    # a direction in the null space of A is not determined at all
    null = (V[:, ~ok] ** 2).sum(1) > 1e-6
    rel = np.where(null, np.inf, np.sqrt(np.maximum(var, 0.0)))
    sd = np.sqrt(np.maximum(np.diag(inv), 1e-300))
    corr = inv / sd[:, None] / sd[None, :]
    u = np.ones(4)
    scaling = float(u @ A4 @ u / max(np.diag(A4).max(), 1e-300))
    curv = np.diag(A)
    # the posterior precision (per unit log-ratio squared): data / s^2 plus the prior's
    P = A / max(s2, 1e-300) + np.diag(w)
    pw, PV = np.linalg.eigh(P)
    pok = pw > 1e-12 * max(pw.max(), 1e-300)
    pvar = np.diag((PV[:, pok] / pw[pok]) @ PV[:, pok].T)
    pnull = (PV[:, ~pok] ** 2).sum(1) > 1e-6
    post = np.where(pnull, np.inf, np.sqrt(np.maximum(pvar, 0.0)))
    dweight = np.where(w > 0, np.clip(1.0 - pvar * w, 0.0, 1.0), np.where(null, 0.0, 1.0))
    status = {}
    for k, rk, wk, dk in zip(RATIOS, rel, w, dweight):
        status[k] = ("determined" if rk < threshold else "not determined" if wk == 0
                     else "held at the prior" if dk < 0.5 else "partly determined")
    return dict(curvature={k: float(v) for k, v in zip(RATIOS, curv)},
                sensitivity_mm={k: float(1e3 * math.sqrt(v / n)) for k, v in zip(RATIOS, curv)},
                relative_std_error={k: float(v) for k, v in zip(RATIOS, rel)},
                correlation=corr.tolist(), determined=[k for k, v in zip(RATIOS, rel) if v < threshold],
                scaling_curvature=scaling,
                prior_curvature={k: float(s2 * v) for k, v in zip(RATIOS, w)},
                posterior_std_error={k: float(v) for k, v in zip(RATIOS, post)},
                data_weight={k: float(v) for k, v in zip(RATIOS, dweight)}, status=status)


def _ratios_of(mat: Material, where: str) -> np.ndarray:
    """(3,) log(stiffness / density) of a Material, refusing non-positive values."""
    stiff = np.array([mat.stretch, mat.shear, mat.bending], np.float64)
    rho = float(mat.density)
    if not (rho > 0 and math.isfinite(rho)) or not (np.isfinite(stiff).all() and (stiff > 0).all()):
        raise PicaError(f"material fit: {where}: density and stretch, shear, bending must be positive, got "
                        f"density {rho!r}, {dict(zip(RATIOS, stiff.tolist()))}")
    return np.log(stiff / rho)


def _check_in_box(theta, lo, hi, where: str) -> None:
    for k, t, a, b in zip(RATIOS, theta, lo, hi):
        if not a - 1e-12 <= t <= b + 1e-12:
            raise PicaError(f"material fit: {where}: {k}/density = {math.exp(t):.4g} is outside the fit's box "
                            f"[{math.exp(a):.4g}, {math.exp(b):.4g}] (RATIO_BOX, from the documented material "
                            f"ranges); pass box=None to fit without it")


def fit_material(model: ClothModel, frames: list, trajectory, dt: float, density: float | None = None,
                 init: Material | None = None, iters: int = 20, progress: bool = False,
                 stepper: ImplicitEulerStepper | None = None, noise: float | None = None,
                 threshold: float = DETERMINED_REL_STD, lm_damping: float = 1e-3, step_tol: float = 1e-5,
                 ftol: float = 1e-4, warm_start: bool = True, prior_std=PRIOR_STD,
                 prior_mean: Material | None = None, box: dict | None = RATIO_BOX) -> MaterialFit:
    """Fit the stiffness-to-density ratios to a trajectory: the MAP estimate of Eq. 18 under a
    Gaussian prior on the log-ratios, by Levenberg-Marquardt.

    model: the garment; frames: T BodyFrames (the body at each trajectory frame); trajectory
    (T,N,3) m, frames dt s apart (T >= 3; steps t = 1..T-2 enter the objective, free vertices
    only). density kg/m^2 is held (default: the start material's); init: the start Material
    (default the model's), whose stiffness/density ratios start the fit and whose damping and
    friction are held. iters: at most this many accepted Gauss-Newton steps (iters=0 only
    evaluates the start). stepper: an ImplicitEulerStepper with substeps=1 (default
    :func:`fit_stepper`): simulate the truth with the same settings. noise: the trajectory's
    noise std per coordinate (m), for the prior's weight and the standard errors (default:
    estimated from the residual). threshold: data-only relative standard error under which a
    ratio counts as determined.

    The prior: theta_k = log(ratio_k) ~ N(theta0_k, prior_std_k^2), theta0 the ratios of
    ``prior_mean`` (default ``init``), prior_std in log units (default PRIOR_STD = log 3: a
    factor of 3 either way at one std; a number, 3 numbers or a dict by ratio; None or inf: no
    prior, the unregularised least squares). With residuals r (n,) m i.i.d. N(0, s^2) the
    fit minimises the negative log posterior F = RSS / (2 s^2) + 0.5 sum_k z_k^2,
    z = (theta - theta0) / prior_std, when ``noise`` = s is given. Otherwise s is
    marginalised out (Jeffreys prior 1/s): F = (n/2) log RSS + 0.5 sum_k z_k^2, whose
    stationary point is the MAP estimate with s^2 = RSS / n at the solution. Each step solves
    (J^T J + s^2 W + lambda D) d = -(J^T r + s^2 W (theta - theta0)), W = diag(1 /
    prior_std^2), s^2 = RSS / n at the current point. box: {ratio: (lo, hi)} the ratios are
    clamped to (default RATIO_BOX; None: unbounded); the start and the prior mean must lie
    in it. Steps at a bound drop the coordinates that would leave it.

    Steps are accepted only when F decreases (the damping grows x4 on a rejection, up to
    MAX_REJECTIONS times, and shrinks /3 on an acceptance); the fit stops when a step changes
    every log-ratio by less than ``step_tol``, when an accepted step or the Gauss-Newton model's
    prediction lowers the penalised Eq. 18 (Eq. 18 without a prior) by less than the fraction
    ``ftol``, or when no trial lowers it (``stop_reason`` says which). warm_start: start each
    step's Newton from the previous evaluation's solution of that step."""
    trajectory = np.asarray(trajectory, np.float64)
    N = model.num_vertices
    if trajectory.ndim != 3 or trajectory.shape[1:] != (N, 3) or len(trajectory) < 3:
        raise PicaError(f"cloth '{model.name}': trajectory must be (T>=3, {N}, 3), got {trajectory.shape}")
    if len(frames) != len(trajectory):
        raise PicaError(f"cloth '{model.name}': {len(frames)} body frames for {len(trajectory)} trajectory frames")
    if not np.isfinite(trajectory).all():
        raise PicaError(f"cloth '{model.name}': the trajectory is not finite")
    if isinstance(iters, bool) or not isinstance(iters, int) or iters < 0:
        raise PicaError(f"iters must be an integer >= 0, got {iters!r}")
    if noise is not None and not (isinstance(noise, (int, float)) and math.isfinite(noise) and noise > 0):
        raise PicaError(f"noise: expected a positive noise std per coordinate in m, got {noise!r}")
    base = dataclasses.replace(init or model.material)
    rho = float(base.density if density is None else density)
    if not (rho > 0 and math.isfinite(rho)):
        raise PicaError(f"material fit: density must be positive, got density {rho!r}")
    theta = _ratios_of(base, "init")
    theta0 = theta.copy() if prior_mean is None else _ratios_of(prior_mean, "prior_mean")
    sig = _prior_std(prior_std)
    w = np.where(np.isfinite(sig), 1.0 / sig ** 2, 0.0)  # the prior's precision per unit log-ratio^2
    lo, hi = _log_box(box)
    _check_in_box(theta, lo, hi, "init")
    if (w > 0).any():
        _check_in_box(theta0, lo, hi, "prior_mean")
    stepper = stepper or fit_stepper()
    _check_stepper(stepper)
    base.density = rho
    prob = _Problem(model, frames, trajectory, dt, stepper, base, warm_start)
    n = prob.n
    steps, r, loss = prob.simulate(_params(rho, theta))
    prob.keep(steps)
    loss0 = loss
    phi, F = _penalised(loss, theta, theta0, w, n, noise)
    F0, prior0 = F, 0.5 * float(np.sum(w * (theta - theta0) ** 2))
    J4 = prob.jacobian(steps, _params(rho, theta))
    lam = float(lm_damping)
    history = [1e3 * math.sqrt(loss / n)]
    accepted, stop = 0, "iters"
    bar = tqdm(total=iters, desc="fit_material", unit="it", disable=not progress)
    try:
        while accepted < iters:
            J = J4[:, 1:]
            s2 = noise ** 2 if noise is not None else loss / n  # the prior's weight in Eq. 18's units
            A = J.T @ J + s2 * np.diag(w)
            g = J.T @ r + s2 * w * (theta - theta0)
            D = np.maximum(np.diag(A), 1e-30 * max(np.diag(A).max(), 1e-300))
            lin = loss + s2 * float(np.sum(w * (theta - theta0) ** 2))  # the quadratic model's value at d = 0
            why = "no decrease"  # unless a trial below lowers the objective
            for _ in range(MAX_REJECTIONS + 1):
                d = _box_step(A + lam * np.diag(D), g, theta, lo, hi)
                big = np.abs(d).max()
                if big < step_tol:
                    why = "step below step_tol"
                    break
                if -(g @ d + 0.5 * d @ A @ d) < ftol * lin:
                    why = "predicted decrease below ftol"
                    break
                try:
                    t_steps, t_r, t_loss = prob.simulate(_params(rho, theta + d))
                    t_phi, t_F = _penalised(t_loss, theta + d, theta0, w, n, noise)
                except PicaError:
                    t_phi = math.inf
                if t_phi < phi:
                    why = None
                    break
                lam *= 4.0
            if why is not None:  # a minimum to the solver's precision
                stop = why
                break
            dec = (phi - t_phi) / phi
            theta, steps, r, loss, phi, F = np.clip(theta + d, lo, hi), t_steps, t_r, t_loss, t_phi, t_F
            prob.keep(steps)
            J4 = prob.jacobian(steps, _params(rho, theta))
            lam = max(lam / 3.0, 1e-9)
            accepted += 1
            history.append(1e3 * math.sqrt(loss / n))
            bar.update(1)
            bar.set_postfix(rms_mm=f"{history[-1]:.4g}", damping=f"{lam:.1e}")
            if np.abs(d).max() < step_tol or dec < ftol:
                stop = "step below step_tol" if np.abs(d).max() < step_tol else "decrease below ftol"
                break
    finally:
        bar.close()
    stats = _statistics(J4, r, loss, n, noise, threshold, w)
    p = _params(rho, theta)
    resid = prob.residual_step
    if resid > RESIDUAL_STEP_WARN:
        warnings.warn(f"material fit of '{model.name}': a step ends {1e3 * resid:.3g} mm (one Newton step, the "
                      f"largest over vertices and steps) from its stationary point: the derivatives assume "
                      f"converged steps, and one-step errors below this scale are solver noise. Use "
                      f"fit_stepper() (first_pass_iters=None); in float32 this is rounding in the softest "
                      f"directions, float64 converges further", RuntimeWarning, stacklevel=2)
    mat = dataclasses.replace(base, density=float(p[0]), stretch=float(p[1]), shear=float(p[2]),
                              bending=float(p[3]))
    objective = {"initial": loss0 / n, "final": loss / n, "initial_rms_mm": 1e3 * math.sqrt(loss0 / n),
                 "final_rms_mm": 1e3 * math.sqrt(loss / n), "eq18_initial": loss0, "eq18_final": loss,
                 "map_initial": F0, "map_final": F, "prior_initial": prior0,
                 "prior_final": 0.5 * float(np.sum(w * (theta - theta0) ** 2)),
                 "unit": "m^2 per free vertex coordinate (mean squared one-step error); rms in mm; map and prior "
                         "in nats (negative log posterior up to a constant)"}
    # d F / d theta: the data part is J^T r / s^2 with s^2 = noise^2, or RSS / n (marginal)
    grad = J4[:, 1:].T @ r / (noise ** 2 if noise is not None else max(loss, 1e-300) / n) + w * (theta - theta0)
    at_bound = [k for k, t, a, b in zip(RATIOS, theta, lo, hi) if t <= a + 1e-9 or t >= b - 1e-9]
    return MaterialFit(mat, {f"{k}/density": float(math.exp(v)) for k, v in zip(RATIOS, theta)}, objective,
                       accepted, prob.evaluations, stats["curvature"], stats["sensitivity_mm"],
                       stats["relative_std_error"], stats["correlation"], stats["determined"],
                       stats["scaling_curvature"], float(threshold), prob.T - 2, n, stop != "iters", stop,
                       resid, noise, history,
                       prior_std={k: (float(v) if math.isfinite(v) else None) for k, v in zip(RATIOS, sig)},
                       prior_mean={k: float(math.exp(v)) for k, v in zip(RATIOS, theta0)},
                       weighting="noise" if noise is not None else "marginal",
                       prior_curvature=stats["prior_curvature"], posterior_std_error=stats["posterior_std_error"],
                       data_weight=stats["data_weight"], status=stats["status"],
                       gradient={k: float(v) for k, v in zip(RATIOS, grad)},
                       box=None if box is None else {k: (float(box[k][0]), float(box[k][1])) for k in RATIOS},
                       at_bound=at_bound)


def _box_step(M: np.ndarray, g: np.ndarray, theta, lo, hi) -> np.ndarray:
    """The damped Gauss-Newton step d (3,) solving M d = -g, with the coordinates that sit on a
    bound and would leave the box held (re-solved without them), at most MAX_LOG_STEP in
    every coordinate, and clipped into the box."""
    free = np.ones(3, bool)
    for _ in range(3):
        d = np.zeros(3)
        i = np.nonzero(free)[0]
        if len(i):
            d[i] = np.linalg.solve(M[np.ix_(i, i)], -g[i])
        out = free & (((theta <= lo + 1e-12) & (d < 0)) | ((theta >= hi - 1e-12) & (d > 0)))
        if not out.any():
            break
        free &= ~out
    big = np.abs(d).max()
    if big > MAX_LOG_STEP:
        d = d * (MAX_LOG_STEP / big)
    return np.clip(theta + d, lo, hi) - theta


def trajectory_objective(model: ClothModel, frames: list, trajectory, dt: float, params,
                         stepper: ImplicitEulerStepper | None = None) -> float:
    """Eq. 18 as the fit's mean squared one-step error per free vertex coordinate (m^2) at the
    physical parameters params (4,) = (density, stretch, shear, bending), damping and friction
    the model's (steps from the inertial guess, no warm start)."""
    return _objective(model, frames, trajectory, dt, params, stepper)[0]


def map_objective(model: ClothModel, frames: list, trajectory, dt: float, params, prior_mean: Material,
                  prior_std=PRIOR_STD, noise: float | None = None,
                  stepper: ImplicitEulerStepper | None = None) -> float:
    """The objective :func:`fit_material` minimises, F (nats, the negative log posterior up to a
    constant), at params (4,) = (density kg/m^2, stretch N/m, shear N/m, bending N*m) with the
    prior centred on ``prior_mean``'s ratios and ``prior_std`` (log units; None: no prior) and
    the noise std ``noise`` m (None: marginalised). Steps as in :func:`trajectory_objective`."""
    mse, n = _objective(model, frames, trajectory, dt, params, stepper)
    p = np.asarray(params, np.float64)
    sig = _prior_std(prior_std)
    w = np.where(np.isfinite(sig), 1.0 / sig ** 2, 0.0)
    theta = np.log(p[1:] / p[0])
    return _penalised(mse * n, theta, _ratios_of(prior_mean, "prior_mean"), w, n, noise)[1]


def _objective(model, frames, trajectory, dt, params, stepper):
    stepper = stepper or fit_stepper()
    _check_stepper(stepper)
    prob = _Problem(model, frames, np.asarray(trajectory, np.float64), dt, stepper, model.material, False)
    _, _, loss = prob.simulate(np.asarray(params, np.float64))
    return loss / prob.n, prob.n
