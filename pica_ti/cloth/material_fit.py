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

#: the fitted log-ratios, in order (each is log(parameter / density))
RATIOS = ("stretch", "shear", "bending")
#: a ratio counts as determined when its relative standard error is below this
DETERMINED_REL_STD = 0.1
#: largest change of a log-ratio per Levenberg-Marquardt step (a factor e^2 = 7.4)
MAX_LOG_STEP = 2.0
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
    "initial_rms_mm"/"final_rms_mm" its root (mm), "eq18_initial"/"eq18_final" Eq. 18's sum (m^2).
    iterations: accepted Levenberg-Marquardt steps; evaluations: trajectory simulations;
    converged / stop_reason: why it stopped ("iters" when the budget ran out). residual_step:
    the largest Newton step max |H^-1 grad| (m) left at the final steps' solutions (near 0
    for converged steps, which the derivatives assume; a warning above RESIDUAL_STEP_WARN).
    curvature: per ratio, diag of the Gauss-Newton matrix J^T J (m^2 per unit log-ratio
    squared; half the second derivative of Eq. 18). sensitivity_mm: sqrt(curvature / n) * 1e3,
    the RMS change of the one-step prediction per unit change of the log-ratio (mm).
    relative_std_error: sqrt(diag(s^2 (J^T J)^-1)) in log space, i.e. a relative error, with
    s^2 = RSS / (n - 3) (or ``noise``^2 when given); inf where J^T J is singular.
    correlation: 3x3 correlation of the log-ratio estimates. determined: the ratios whose
    relative standard error is below ``threshold``. scaling_curvature: u^T A u / max diag(A)
    for the 4x4 Gauss-Newton matrix A over (log density, log stretch, log shear, log bending)
    and u = (1, 1, 1, 1): the objective's curvature along the joint scaling of all four
    parameters relative to the stiffest single direction (0 without contacts).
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

    @property
    def undetermined(self) -> list:
        return [k for k in RATIOS if k not in self.determined]

    def to_json(self) -> dict:
        """A plain dict for a report; ``not_determined`` and ``summary`` say in words which
        ratios the trajectory does not determine."""
        def f(v):
            return None if v is None or not math.isfinite(v) else float(v)

        bad = self.undetermined
        if bad:
            words = ", ".join(f"{k}/density (relative standard error {self.relative_std_error[k]:.3g})" for k in bad)
            summary = f"NOT determined by this trajectory (threshold {self.threshold:g}): {words}"
        else:
            summary = f"all three ratios determined (relative standard error < {self.threshold:g})"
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


def _statistics(J4: np.ndarray, r: np.ndarray, loss: float, n: int, noise: float | None, threshold: float):
    A4 = J4.T @ J4
    A = A4[1:, 1:]
    s2 = noise ** 2 if noise is not None else loss / max(n - 3, 1)
    w, V = np.linalg.eigh(A)
    ok = w > 1e-12 * max(w.max(), 1e-300)
    inv = (V[:, ok] / w[ok]) @ V[:, ok].T
    var = s2 * np.diag(inv)
    # a direction in the null space of A is not determined at all
    null = (V[:, ~ok] ** 2).sum(1) > 1e-6
    rel = np.where(null, np.inf, np.sqrt(np.maximum(var, 0.0)))
    sd = np.sqrt(np.maximum(np.diag(inv), 1e-300))
    corr = inv / sd[:, None] / sd[None, :]
    u = np.ones(4)
    scaling = float(u @ A4 @ u / max(np.diag(A4).max(), 1e-300))
    curv = np.diag(A)
    return dict(curvature={k: float(v) for k, v in zip(RATIOS, curv)},
                sensitivity_mm={k: float(1e3 * math.sqrt(v / n)) for k, v in zip(RATIOS, curv)},
                relative_std_error={k: float(v) for k, v in zip(RATIOS, rel)},
                correlation=corr.tolist(), determined=[k for k, v in zip(RATIOS, rel) if v < threshold],
                scaling_curvature=scaling)


def fit_material(model: ClothModel, frames: list, trajectory, dt: float, density: float | None = None,
                 init: Material | None = None, iters: int = 20, progress: bool = False,
                 stepper: ImplicitEulerStepper | None = None, noise: float | None = None,
                 threshold: float = DETERMINED_REL_STD, lm_damping: float = 1e-3, step_tol: float = 1e-5,
                 ftol: float = 1e-4, warm_start: bool = True) -> MaterialFit:
    """Fit the stiffness-to-density ratios to a trajectory by Levenberg-Marquardt on Eq. 18.

    model: the garment; frames: T BodyFrames (the body at each trajectory frame); trajectory
    (T,N,3) m, frames dt s apart (T >= 3; steps t = 1..T-2 enter the objective, free vertices
    only). density kg/m^2 is held (default: the start material's); init: the start Material
    (default the model's), whose stiffness/density ratios start the fit and whose damping and
    friction are held. iters: at most this many accepted Gauss-Newton steps (iters=0 only
    evaluates the start). stepper: an ImplicitEulerStepper with substeps=1 (default
    :func:`fit_stepper`): simulate the truth with the same settings. noise: the trajectory's
    noise std per coordinate (m) for the standard errors (default: estimated from the
    residual). threshold: relative standard error under which a ratio counts as determined.
    Steps are accepted only when Eq. 18 decreases (the damping grows x4 on a rejection, up to
    MAX_REJECTIONS times, and shrinks /3 on an acceptance); the fit stops when a step changes
    every log-ratio by less than ``step_tol``, when an accepted step or the Gauss-Newton model's
    prediction lowers Eq. 18 by less than the fraction ``ftol``, or when no trial lowers it
    (``stop_reason`` says which). warm_start: start each step's Newton from the previous
    evaluation's solution of that step."""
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
    base = dataclasses.replace(init or model.material)
    rho = float(base.density if density is None else density)
    stiff = np.array([base.stretch, base.shear, base.bending], np.float64)
    if not (rho > 0 and math.isfinite(rho)) or not (np.isfinite(stiff).all() and (stiff > 0).all()):
        raise PicaError(f"material fit: density and the start stretch, shear, bending must be positive, got "
                        f"density {rho!r}, {dict(zip(RATIOS, stiff.tolist()))}")
    stepper = stepper or fit_stepper()
    _check_stepper(stepper)
    theta = np.log(stiff / base.density)
    base.density = rho
    prob = _Problem(model, frames, trajectory, dt, stepper, base, warm_start)
    steps, r, loss = prob.simulate(_params(rho, theta))
    prob.keep(steps)
    loss0 = loss
    J4 = prob.jacobian(steps, _params(rho, theta))
    lam = float(lm_damping)
    n = prob.n
    history = [1e3 * math.sqrt(loss / n)]
    accepted, stop = 0, "iters"
    bar = tqdm(total=iters, desc="fit_material", unit="it", disable=not progress)
    try:
        while accepted < iters:
            J = J4[:, 1:]
            A, g = J.T @ J, J.T @ r
            D = np.maximum(np.diag(A), 1e-30 * max(np.diag(A).max(), 1e-300))
            why = "no decrease"  # unless a trial below lowers the objective
            for _ in range(MAX_REJECTIONS + 1):
                d = np.linalg.solve(A + lam * np.diag(D), -g)
                big = np.abs(d).max()
                if big > MAX_LOG_STEP:
                    d *= MAX_LOG_STEP / big
                if big < step_tol:
                    why = "step below step_tol"
                    break
                if -(g @ d + 0.5 * d @ A @ d) < ftol * loss:
                    why = "predicted decrease below ftol"
                    break
                try:
                    t_steps, t_r, t_loss = prob.simulate(_params(rho, theta + d))
                except PicaError:
                    t_loss = math.inf
                if t_loss < loss:
                    why = None
                    break
                lam *= 4.0
            if why is not None:  # a minimum to the solver's precision
                stop = why
                break
            theta, steps, r, dec, loss = theta + d, t_steps, t_r, (loss - t_loss) / loss, t_loss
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
    stats = _statistics(J4, r, loss, n, noise, threshold)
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
                 "unit": "m^2 per free vertex coordinate (mean squared one-step error); rms in mm"}
    return MaterialFit(mat, {f"{k}/density": float(math.exp(v)) for k, v in zip(RATIOS, theta)}, objective,
                       accepted, prob.evaluations, stats["curvature"], stats["sensitivity_mm"],
                       stats["relative_std_error"], stats["correlation"], stats["determined"],
                       stats["scaling_curvature"], float(threshold), prob.T - 2, n, stop != "iters", stop,
                       resid, noise, history)


def trajectory_objective(model: ClothModel, frames: list, trajectory, dt: float, params,
                         stepper: ImplicitEulerStepper | None = None) -> float:
    """Eq. 18 as the fit's mean squared one-step error per free vertex coordinate (m^2) at the
    physical parameters params (4,) = (density, stretch, shear, bending), damping and friction
    the model's (steps from the inertial guess, no warm start)."""
    stepper = stepper or fit_stepper()
    _check_stepper(stepper)
    prob = _Problem(model, frames, np.asarray(trajectory, np.float64), dt, stepper, model.material, False)
    _, _, loss = prob.simulate(np.asarray(params, np.float64))
    return loss / prob.n

