"""How far a clothing trajectory is from one the implicit stepper could have produced.

One implicit-Euler step from (x_{t-2}, x_{t-1}) ends where the incremental potential E of
:mod:`pica_ti.cloth.energy` is stationary, so at a state x_t the stepper reaches, the force
residual r = dE/dx (N,3) N vanishes on every free vertex. :func:`step_force` returns r at a
given x_t (torch, differentiable in the three states and the material through
:func:`pica_ti.cloth.energy.energy_terms_torch`, the energy defined once).

A force is no error measure by itself: the springs are about 10^3 times stiffer than the
inertia m/dt^2 of the default skirt's vertices, so a 0.1 mm stretch error reads as the force
that would swing the hem by 7 cm. :class:`LinearisedStepError` therefore measures r as the
displacement it causes: one Newton step from x_t, z = H^-1 r, goes to where the stepper would
have put the cloth (to first order), and the error is its mass-weighted mean square
``z^T M z / sum m`` (m^2) over the free vertices: Eq. 18's one-step prediction error, linearised
at x_t. H is the kernels' PSD Hessian (:class:`pica_ti.kernels.energy.ClothKernels`, factored
by sparse Cholesky), held fixed as the metric: the gradient is ``2 (dr/d.)^T H^-1 M z / sum m``,
which does not differentiate H itself.

The contacts are the stepper's last pass (:meth:`pica_ti.cloth.contacts.BodyContacts.contacts`
with ``track=False`` at x_t: nearest points on the body at t, the normal force lagged from x_t)
and, like the stepper's, constants of the step.
"""
from __future__ import annotations

import numpy as np
import torch

from pica_ti.cloth.contacts import BodyContacts, ContactSettings
from pica_ti.cloth.energy import ContactSet, StepInputs, energy_terms_torch
from pica_ti.cloth.model import ClothModel
from pica_ti.errors import PicaError
from pica_ti.kernels.energy import ClothKernels


def step_contacts(contacts: BodyContacts | None, x: np.ndarray, body_prev: np.ndarray, body: np.ndarray,
                  free: np.ndarray, settings: ContactSettings) -> ContactSet:
    """The contacts of the step that ends at x (N,3) m with the body moving from ``body_prev``
    to ``body`` (V,3) m: the stepper's final-pass contacts (nearest points on ``body``, the
    normal force lagged from x). ``contacts`` None: no body."""
    if contacts is None:
        return ContactSet.empty(len(x))
    return contacts.contacts(np.asarray(x, np.float64), np.asarray(body_prev, np.float64),
                             np.asarray(body, np.float64), settings, free, track=False, grow=False)


def step_inputs(model: ClothModel, x0: np.ndarray, x1: np.ndarray, x2: np.ndarray, dt: float,
                contacts: ContactSet | None = None, settings: ContactSettings | None = None) -> StepInputs:
    """The :class:`StepInputs` (numpy, float64) of the step from x1 with velocity (x1 - x0) / dt
    whose pinned rows end at x2's; damping and friction are the model material's."""
    s = settings or ContactSettings()
    c = contacts if contacts is not None else ContactSet.empty(model.num_vertices)
    x0, x1, x2 = (np.asarray(a, np.float64) for a in (x0, x1, x2))
    return StepInputs(x1, (x1 - x0) / dt, dt, x2, c, s.kappa, s.eps, s.eps_u, model.material.damping,
                      model.material.friction)


def step_force(model: ClothModel, x0: torch.Tensor, x1: torch.Tensor, x2: torch.Tensor, dt: float,
               params: torch.Tensor, contacts: ContactSet | None = None,
               settings: ContactSettings | None = None) -> torch.Tensor:
    """dE/dx (N,3) N at x2 of the implicit step from x1 with velocity (x1 - x0) / dt (x0, x1, x2
    (N,3) m, consecutive frames dt s apart), zero at pinned rows. ``params`` (4,) = (density
    kg/m^2, stretch N/m, shear N/m, bending N*m); damping and friction are the model material's;
    ``contacts`` a :class:`ContactSet` of the step (None: no body), constant. Differentiable in
    x0, x1, x2 and params (the graph is kept, so a function of the force can be minimised)."""
    n = model.num_vertices
    for name, a in (("x0", x0), ("x1", x1), ("x2", x2)):
        if tuple(a.shape) != (n, 3):
            raise PicaError(f"step_force: {name} must be ({n}, 3) (the model {model.name!r}'s vertices), "
                            f"got {tuple(a.shape)}")
    if tuple(params.shape) != (4,):
        raise PicaError(f"step_force: params must be (4,) = (density, stretch, shear, bending), got "
                        f"{tuple(params.shape)}")
    s = settings or ContactSettings()
    mat = model.material
    c = contacts if contacts is not None else ContactSet.empty(n)
    keep = torch.is_grad_enabled()  # under no_grad the force is evaluated without a graph
    with torch.enable_grad():  # the force is a gradient, also when the caller only evaluates it
        x2 = x2 if x2.requires_grad else x2.detach().requires_grad_(True)
        inputs = StepInputs(x1, (x1 - x0) / dt, dt, x2, c, s.kappa, s.eps, s.eps_u, mat.damping, mat.friction)
        energy = energy_terms_torch(model, x2, inputs, params).sum()
        (grad,) = torch.autograd.grad(energy, x2, create_graph=keep)
    return grad * torch.as_tensor(~model.pinned, dtype=x2.dtype)[:, None]


class LinearisedStepError:
    """Eq. 18's one-step error linearised at the end state (module docstring), for one model.

    ``__call__(force, inputs, x2, params)``: force (N,3) from :func:`step_force` (graph kept),
    the step's numpy ``inputs`` (:func:`step_inputs`), x2 (N,3) the end state and params (4,)
    the material the force was computed with; returns the scalar ``z^T M z / sum m`` (m^2).
    Its gradient through ``force`` is ``2 (dforce/d.)^T w / sum m`` with w = H^-1 M z, the
    metric H held. When ``params`` is a tensor that requires grad, the metric's own dependence
    on the stiffnesses is added: H is linear in each (``H = H_c + sum_k p_k H_k``), so
    dz/dp_k = H^-1 (dr/dp_k - H_k z) and the extra ``-2 w^T H_k z / sum m`` is what keeps a
    fitted material from drifting soft (with the metric held, softer springs always shrink
    the force of a noisy stretch, while the step they cause, ``H^-1 r``, stays the same).
    ``last_step`` holds z (N,3) m afterwards."""

    def __init__(self, model: ClothModel):
        self.model = model
        self.kernels = ClothKernels(model)
        self.free = ~model.pinned
        self.last_step = None

    def __call__(self, force: torch.Tensor, inputs: StepInputs, x2, params) -> torch.Tensor:
        K, m = self.kernels, self.model
        pt = params if isinstance(params, torch.Tensor) else None
        p = (pt.detach().double().numpy() if pt is not None else np.asarray(params, np.float64)).copy()
        K.set_params(p)
        K.set_inputs(inputs)
        K.set_x(np.asarray(x2, np.float64))
        K.update_hessian()
        K.factor_hessian()
        r = force.detach().double().numpy() * self.free[:, None]
        z = K.solve_factored(r)
        z[~self.free] = 0.0
        mass = m.mass_unit * p[0] * self.free
        w = K.solve_factored(mass[:, None] * z)
        w[~self.free] = 0.0
        if not (np.isfinite(z).all() and np.isfinite(w).all()):
            raise PicaError(f"{m.name}: the step's Hessian could not be factored (non-finite solve)")
        self.last_step = z
        total = float(mass.sum())
        if total <= 0:
            return force.sum() * 0.0
        wt = torch.as_tensor(w / total, dtype=force.dtype)
        # value r.w / sum m = z^T M z / sum m; gradient 2 (dr)^T w / sum m (the metric held fixed)
        out = 2.0 * (force * wt).sum() - (force.detach() * wt).sum()
        if pt is not None and pt.requires_grad:
            Hz = K.hessian_matvec(z)
            c = np.zeros(4)
            for k in (1, 2, 3):  # stretch, shear, bending (the density is held by every caller)
                q = p.copy()
                q[k] += max(p[k], 1e-30)
                K.set_params(q)
                Hk_z = (K.hessian_matvec(z) - Hz) / (q[k] - p[k])
                c[k] = -2.0 * float((w * Hk_z).sum()) / total
            K.set_params(p)
            ct = torch.as_tensor(c, dtype=pt.dtype)
            out = out + (pt * ct).sum() - (pt.detach() * ct).sum()
        return out
