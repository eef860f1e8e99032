"""The step residual (pica_ti/cloth/residual.py): the force vanishes where the implicit stepper
stopped and not for another material; the linearised one-step error reads a known displacement
of a simulated state as that displacement (the raw force, mass-scaled, reads it 31 times too
large); its gradient is the derivative of the value with the metric's point held and, in the
material, with the metric following it (central differences, float64); minimising it over the
stiffness/density ratios recovers a swung sheet's material; and a cloth that does not slip
keeps a finite force gradient (friction's Huber)."""
import math

import numpy as np
import pytest
import torch

from test_material_fit import DT, frames, simulate, swung_sheet

from pica_ti.cloth.energy import ContactSet, StepInputs, energy_terms_torch, material_params
from pica_ti.cloth.material_fit import fit_stepper
from pica_ti.cloth.model import ClothModel
from pica_ti.cloth.residual import LinearisedStepError, step_force, step_inputs
from pica_ti.errors import PicaError

T = 8


@pytest.fixture(scope="module")
def sheet():
    m = swung_sheet()
    return m, simulate(m, frames(T), fit_stepper())


def _error(m, traj, t, params, x2=None, metric_at=None):
    x2 = traj[t] if x2 is None else x2
    f = step_force(m, torch.tensor(traj[t - 2]), torch.tensor(traj[t - 1]), torch.tensor(x2), DT,
                   torch.tensor(params))
    inp = step_inputs(m, traj[t - 2], traj[t - 1], x2, DT)
    return LinearisedStepError(m)(f, inp, x2 if metric_at is None else metric_at, params), f


def test_the_force_vanishes_where_the_stepper_stopped(sheet):
    m, traj = sheet
    p = material_params(m)
    for t in (3, 7):
        e, f = _error(m, traj, t, p)
        e3, f3 = _error(m, traj, t, p * [1, 1, 1, 3.0])
        # measured 0.7e-3 and 1.4e-3 (the float32 stepper stops at a 1e-6 m Newton step)
        assert float(f.detach().abs().max()) < 5e-3 * float(f3.detach().abs().max())
        assert math.sqrt(float(e.detach())) < 1e-5  # m; measured 1.1e-6 and 2.0e-6
        assert math.sqrt(float(e3.detach())) > 5e-4  # bending x3: measured 3.5 and 1.1 mm
        # scaling all four parameters leaves the minimiser (no contacts): the error stays zero
        e_all, _ = _error(m, traj, t, p * 3.0)
        assert math.sqrt(float(e_all.detach())) < 1e-5
    assert np.all(f.detach().numpy()[m.pinned] == 0)


def test_the_linearised_error_reads_a_displacement_as_that_displacement(sheet):
    """The cloth at the stepper's solution plus a smooth 2 mm sag of the free edge: one Newton
    step from there goes back by the sag, so the error is the sag's mass-weighted RMS."""
    m, traj = sheet
    p = material_params(m)
    t = 6
    reach = np.linalg.norm(m.rest - m.rest[m.pinned].mean(0), axis=1)
    sag = np.zeros_like(traj[t])
    sag[:, 1] = -0.002 * (reach / reach.max()) ** 2  # bends the sheet: a soft mode
    sag[m.pinned] = 0.0
    e, f = _error(m, traj, t, p, x2=traj[t] + sag)
    mass = m.mass_unit * ~m.pinned
    want = math.sqrt((mass * (sag ** 2).sum(1)).sum() / mass.sum())
    got = math.sqrt(float(e.detach()))
    assert abs(got / want - 1) < 0.1, (got, want)  # measured 0.976
    # the raw force scaled by dt^2 / m (what inertia alone would make of it) misreads it badly
    r = f.detach().numpy()
    naive = math.sqrt((mass * ((DT * DT * r / (m.mass_unit * p[0])[:, None]) ** 2).sum(1)).sum() / mass.sum())
    assert naive > 10 * want, (naive, want)  # measured 31x


@pytest.mark.f64  # central differences
def test_the_gradient_is_the_derivative_with_the_metric_point_held(sheet):
    m, traj = sheet
    p = material_params(m) * [1, 1.5, 1, 2.0]
    t = 5
    rng = np.random.default_rng(0)
    x0, x1, x2 = (torch.tensor(traj[k], requires_grad=True) for k in (t - 2, t - 1, t))
    pt = torch.tensor(p, requires_grad=True)
    err = LinearisedStepError(m)
    inp = step_inputs(m, traj[t - 2], traj[t - 1], traj[t], DT)
    value = err(step_force(m, x0, x1, x2, DT, pt), inp, traj[t], pt)
    grads = torch.autograd.grad(value, (x0, x1, x2, pt))

    def at(y0, y1, y2, q):  # the value with the metric's x (Hessian point, inputs) held at the base point
        f = step_force(m, torch.tensor(y0), torch.tensor(y1), torch.tensor(y2), DT, torch.tensor(q))
        return float(err(f, inp, traj[t], q))

    base = [traj[t - 2], traj[t - 1], traj[t], p]
    for k in range(4):
        d = rng.normal(size=base[k].shape) * (base[k] if k == 3 else 1.0)
        if k == 3:
            d[0] = 0.0  # the density is held (the metric's mass is not differentiated)
        h = 1e-6
        up = [b + (h * d if i == k else 0) for i, b in enumerate(base)]
        dn = [b - (h * d if i == k else 0) for i, b in enumerate(base)]
        fd = (at(*up) - at(*dn)) / (2 * h)
        an = float((grads[k] * torch.tensor(d)).sum())
        # the material's without the metric's term (-2 w^T H_k z) was 10-25% off
        assert abs(an - fd) < 1e-5 * abs(fd) + 1e-14, (k, an, fd)


def test_minimising_it_over_the_ratios_recovers_the_material(sheet):
    """Start at stretch x3, shear x0.5, bending x0.3 with the density held; Adam on the log
    ratios over the trajectory's steps comes back to the truth within 5%."""
    m, traj = sheet
    p = material_params(m)
    rho = p[0]
    truth = np.log(p[1:] / rho)
    theta = torch.tensor(truth + np.log([3.0, 0.5, 0.3]), requires_grad=True)
    opt = torch.optim.Adam([theta], lr=0.05)
    steps = [(t, step_inputs(m, traj[t - 2], traj[t - 1], traj[t], DT)) for t in range(2, T)]
    errs = {t: LinearisedStepError(m) for t, _ in steps}
    xs = [torch.tensor(x) for x in traj]
    for _ in range(200):
        opt.zero_grad()
        q = torch.cat([torch.tensor([rho], dtype=torch.float64), rho * torch.exp(theta)])
        loss = sum(errs[t](step_force(m, xs[t - 2], xs[t - 1], xs[t], DT, q), inp, traj[t],
                           q.detach().numpy()) for t, inp in steps)
        loss.backward()
        opt.step()
    rel = np.exp(theta.detach().numpy() - truth) - 1
    assert np.all(np.abs(rel) < 0.05), rel


def test_a_contact_that_does_not_slip_keeps_a_finite_force_gradient():
    """x2 = x1 at an active, friction-loaded contact: the force's own gradient (what a fit
    through the force needs) is finite; torch's norm of a zero slip gave NaN there."""
    m = swung_sheet(friction=0.5)
    n = m.num_vertices
    x = torch.tensor(m.rest, requires_grad=True)
    c = ContactSet(m.rest - [0, 0.001, 0], np.tile([0, 1.0, 0], (n, 1)), np.ones(n, bool), np.full(n, 0.1),
                   np.zeros((n, 3)))
    inp = StepInputs(m.rest, np.zeros((n, 3)), DT, m.rest, c, 1e6, 0.003, 1e-4, 0.0, 0.5)
    e = energy_terms_torch(m, x, inp, torch.tensor(material_params(m))).sum()
    (g,) = torch.autograd.grad(e, x, create_graph=True)
    (gg,) = torch.autograd.grad((g ** 2).sum(), x)
    assert torch.isfinite(g).all() and torch.isfinite(gg).all()


def test_with_rest_is_from_mesh_at_that_rest():
    m = swung_sheet()
    rest = m.rest * [1.1, 1.0, 0.9] + [0, 0.2, 0]
    a = m.with_rest(rest)
    b = ClothModel.from_mesh("sheet", rest, m.faces, np.flatnonzero(m.pinned), m.skin_weights, m.material)
    for k in ("rest", "rest_lengths", "k_edge", "shear_lengths", "k_shear", "rest_angles", "k_hinge", "mass_unit"):
        assert np.allclose(getattr(a, k), getattr(b, k), rtol=1e-12, atol=1e-15), k
    with pytest.raises(PicaError, match="rest shape"):
        m.with_rest(rest[:-1])
    with pytest.raises(PicaError, match="x2 must be"):
        step_force(m, *(torch.tensor(rest),) * 2, torch.tensor(rest[:-1]), DT, torch.tensor(material_params(m)))
