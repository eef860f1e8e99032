"""The one cloth energy: the incremental potential of one implicit-Euler step.

``E(x) = inertia + gravity + stretch + shear + bending + damping + collision + friction``

* inertia   sum_v m_v / (2 dt^2) |x_v - (x_v^t + dt v_v^t)|^2
* gravity   sum_v m_v g y_v                                    (g = 9.81 m/s^2, y up)
* stretch   sum_e k_e/2 (|x_i - x_j| - L_e)^2                  (mesh edges)
* shear     sum_s k_s/2 (|x_c - x_d| - L_s)^2                  (across adjacent triangles)
* bending   sum_h k_h/2 (theta_h - theta_h^rest)^2             (dihedral hinge per interior edge)
* damping   sum_e beta k_e / (2 dt) ((dx_i - dx_j) . u_e^t)^2, dx = x - x^t (Rayleigh, along edges)
* collision sum_v kappa max(eps - (x_v - p_v) . n_v, 0)^3     (paper Eq. 15 form; p, n: nearest body
            point and normal, fixed during the step)
* friction  sum_v mu lambda_v f0(|T_v (dx_v - w_v)|)            (lagged normal force lambda_v, body point
            motion w_v, tangent projector T_v = I - n n^T, f0 the C1 Huber of IPC with width eps_u)

Unit coefficients and the material mapping live in :class:`pica_ti.cloth.model.ClothModel`; the
four physical parameters (density, stretch, shear, bending) multiply them, so the energy is
linear in each. This module holds the step inputs and a dense torch implementation (the
reference the Taichi kernels in :mod:`pica_ti.kernels.energy` are held to).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pica_ti.constants import GRAVITY

TERMS = ("inertia", "gravity", "stretch", "shear", "bending", "damping", "collision", "friction")
PARAMS = ("density", "stretch", "shear", "bending")


@dataclass
class ContactSet:
    """Body contacts of one step, per cloth vertex (N rows; inactive rows are ignored).

    point (N,3) m nearest body point; normal (N,3) unit; active (N,) bool; lam (N,) N lagged
    normal force; motion (N,3) m displacement of the body point over the step.
    """

    point: np.ndarray
    normal: np.ndarray
    active: np.ndarray
    lam: np.ndarray
    motion: np.ndarray

    @staticmethod
    def empty(n: int) -> "ContactSet":
        z = np.zeros((n, 3))
        return ContactSet(z, z.copy(), np.zeros(n, bool), np.zeros(n), z.copy())


@dataclass
class StepInputs:
    """Everything but the unknown x that one step's energy needs.

    x_prev, v_prev (N,3) at the start of the step (m, m/s); dt s; pin_target (N,3) where the
    pinned vertices must be at the end of the step; contact constants kappa (J/m^3), eps (m),
    eps_u (m, friction smoothing); damping beta (s); friction mu.
    """

    x_prev: np.ndarray
    v_prev: np.ndarray
    dt: float
    pin_target: np.ndarray
    contacts: ContactSet
    kappa: float = 1.0e6
    eps: float = 0.003
    eps_u: float = 1.0e-4
    damping: float = 0.0
    friction: float = 0.0

    @property
    def x_tilde(self) -> np.ndarray:
        return self.x_prev + self.dt * self.v_prev


def material_params(model) -> np.ndarray:
    """The four physical parameters (density kg/m^2, stretch N/m, shear N/m, bending N*m)."""
    m = model.material
    return np.array([m.density, m.stretch, m.shear, m.bending], np.float64)


def _dihedral(x, hinges):
    a, b, c, d = (x[hinges[:, k]] for k in range(4))
    e = b - a
    n1 = torch.cross(e, c - a, dim=-1)
    n2 = torch.cross(a - b, d - b, dim=-1)
    n1 = n1 / n1.norm(dim=-1, keepdim=True)
    n2 = n2 / n2.norm(dim=-1, keepdim=True)
    e = e / e.norm(dim=-1, keepdim=True)
    return torch.atan2((torch.cross(n1, n2, dim=-1) * e).sum(-1), (n1 * n2).sum(-1))


def _huber_sq(s2, eps_u):
    """IPC's C1 Huber f0 of s = sqrt(s2), from the squared norm: the same function, but with finite
    first and second derivatives at s = 0 (torch's norm has none there, and a cloth vertex that
    does not slip would poison a gradient of the force with NaN)."""
    return torch.where(s2 < eps_u * eps_u, s2 / (2 * eps_u), torch.sqrt(torch.clamp(s2, min=eps_u * eps_u)) - eps_u / 2)


def energy_terms_torch(model, x: torch.Tensor, inputs: StepInputs, params: torch.Tensor) -> torch.Tensor:
    """The eight energy terms (8,) J at positions x (N,3), dense torch, differentiable in x and
    params (4,) = (density, stretch, shear, bending). Order: :data:`TERMS`."""
    dt = inputs.dt
    dev = dict(dtype=x.dtype)
    T = lambda a: torch.as_tensor(a, **dev)  # noqa: E731
    I = lambda a: torch.as_tensor(a, dtype=torch.long)  # noqa: E731
    m = T(model.mass_unit) * params[0]
    xt, xtil = T(inputs.x_prev), T(inputs.x_tilde)
    inertia = (m * ((x - xtil) ** 2).sum(-1)).sum() / (2 * dt * dt)
    gravity = GRAVITY * (m * x[:, 1]).sum()
    e = I(model.edges)
    d = x[e[:, 0]] - x[e[:, 1]]
    ke = T(model.k_edge) * params[1]
    stretch = 0.5 * (ke * (d.norm(dim=-1) - T(model.rest_lengths)) ** 2).sum()
    s = I(model.shear)
    ds = (x[s[:, 0]] - x[s[:, 1]]).norm(dim=-1)
    shear = 0.5 * (T(model.k_shear) * params[2] * (ds - T(model.shear_lengths)) ** 2).sum()
    h = I(model.hinges)
    if len(h):
        th = _dihedral(x, h)
        bending = 0.5 * (T(model.k_hinge) * params[3] * (th - T(model.rest_angles)) ** 2).sum()
    else:
        bending = x.sum() * 0
    dt_ = xt[e[:, 0]] - xt[e[:, 1]]
    u = dt_ / dt_.norm(dim=-1, keepdim=True)
    rel = (x[e[:, 0]] - xt[e[:, 0]]) - (x[e[:, 1]] - xt[e[:, 1]])
    damping = (inputs.damping / (2 * dt)) * (ke * ((rel * u).sum(-1)) ** 2).sum()
    c = inputs.contacts
    act = T(c.active.astype(np.float64))
    n = T(c.normal)
    gap = ((x - T(c.point)) * n).sum(-1)
    collision = inputs.kappa * (act * torch.clamp(inputs.eps - gap, min=0) ** 3).sum()
    slip = (x - xt) - T(c.motion)
    slip_t = slip - (slip * n).sum(-1, keepdim=True) * n
    friction = inputs.friction * (act * T(c.lam) * _huber_sq((slip_t * slip_t).sum(-1), inputs.eps_u)).sum()
    return torch.stack([inertia, gravity, stretch, shear, bending, damping, collision, friction])


def energy_torch(model, x: torch.Tensor, inputs: StepInputs, params: torch.Tensor | None = None) -> torch.Tensor:
    """Total incremental potential (scalar, J), dense torch reference."""
    if params is None:
        params = torch.as_tensor(material_params(model), dtype=x.dtype)
    return energy_terms_torch(model, x, inputs, params).sum()
