"""A physics term for the avatar fit: the reconstructed clothing should move as the stepper can.

The frame-tied deformation (Eq. 7) lets the fitted clothing take any shape each frame, so the
reconstruction can match the images with motion no simulation reproduces (docs/avatar.md: its
area shrinks by 15-25%, and the material fitted to it misses the truth by 37-371%). This term
adds, for three consecutive training frames (t-2, t-1, t), Eq. 18's one-step error linearised
at the third (:class:`pica_ti.cloth.residual.LinearisedStepError`, m^2): how far one implicit
step from the first two would put the cloth from the third, with the clothing model
:mod:`pica_ti.avatar.animate` simulates (the fitted rest shape, the template's pins, the fitted
weights) and the body of the same frames, whose pose and shape the term does not move
(:meth:`pica_ti.avatar.model.Avatar.clothing_on_held_body`). Its gradient reaches the three
frames' clothing and, with ``material="joint"``, the three stiffness-to-density ratios, which
are then fitted with the avatar (log ratios, the areal density held, as in
:mod:`pica_ti.cloth.material_fit`, clamped to its RATIO_BOX).

The rest shape follows the fitted rest offsets every :data:`REST_REFRESH` calls (detached:
physics does not move the pattern), and the contacts are the stepper's last pass at frame t,
constants of the term.

Off by default (``FitConfig.lambda_phys = 0``): on the demo's subject it made the clothing
worse at every weight tried (docs/fitting.md, "A physics term in the fit").
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch

from pica_ti.cloth.contacts import BodyContacts, ContactSettings, body_proxy_faces
from pica_ti.cloth.material import Material
from pica_ti.cloth.material_fit import RATIO_BOX, RATIOS
from pica_ti.cloth.model import ClothModel
from pica_ti.cloth.residual import LinearisedStepError, step_contacts, step_force, step_inputs
from pica_ti.errors import PicaError

#: how the physics term treats the material: fitted with the avatar, or held at the start's
MATERIAL_MODES = ("joint", "fixed")
#: calls between rebuilds of the clothing model at the current rest shape (a rebuild uploads
#: the model to new kernels; the rest offsets move by about lr_offset = 0.2 mm a step at most)
REST_REFRESH = 100


class ClothPhysicsTerm:
    """The step residual of the avatar's clothing (module docstring). ``fps`` the subject's
    frame rate; ``material`` "joint" or "fixed"; ``start`` the material whose density is held
    and whose ratios the fit starts from (default :class:`Material`)."""

    def __init__(self, av, fps: float, material: str = "joint", start: Material | None = None,
                 contact: ContactSettings | None = None):
        if material not in MATERIAL_MODES:
            raise PicaError(f"physics_material: expected one of {', '.join(MATERIAL_MODES)}, got {material!r}")
        if av.cloth_faces.numel() == 0 or av.frames < 3:
            raise PicaError("lambda_phys: the physics term needs a clothing layer and at least 3 frames "
                            f"(the avatar has {av.cloth_rest.shape[0]} clothing vertices, {av.frames} frames)")
        self.dt = 1.0 / float(fps)
        self.mode = material
        self.start = start or Material()
        self.contact = contact or ContactSettings()
        with torch.no_grad():
            rest = (av.cloth_rest_shape() + av.cloth_offset).double().numpy()
            model = ClothModel.from_mesh("clothing", rest, av.cloth_faces.numpy(), av.cloth_pinned,
                                         av.cloth_weights().double().numpy(), self.start)
            G = torch.stack([av.transforms(t).double() for t in range(av.frames)])
            body = np.stack([av.geometry(t)["body"].double().numpy() for t in range(av.frames)])
        if model.pinned.all():
            raise PicaError("lambda_phys: every clothing vertex is pinned; nothing moves by physics")
        model.body_proxy = body_proxy_faces(model, G, body, av.body_faces.numpy())
        self.model = model
        self.error = LinearisedStepError(model)
        self.calls = 0
        self.free = ~model.pinned
        self.contacts = BodyContacts(model, av.body_faces.numpy(), body.shape[1])
        theta = [math.log(getattr(self.start, k) / self.start.density) for k in RATIOS]
        self.theta = torch.nn.Parameter(torch.tensor(theta, dtype=torch.float64),
                                        requires_grad=material == "joint")
        self.lo = torch.tensor([math.log(RATIO_BOX[k][0]) for k in RATIOS], dtype=torch.float64)
        self.hi = torch.tensor([math.log(RATIO_BOX[k][1]) for k in RATIOS], dtype=torch.float64)

    def params(self, dtype=torch.float32) -> torch.Tensor:
        """(4,) = (density, stretch, shear, bending) at the current ratios (differentiable)."""
        rho = self.start.density
        return torch.cat([torch.tensor([rho], dtype=torch.float64), rho * torch.exp(self.theta)]).to(dtype)

    def material(self) -> Material:
        """The current material: the start's density, damping and friction, the fitted ratios."""
        p = self.params(torch.float64).detach().numpy()
        return replace(self.start, stretch=float(p[1]), shear=float(p[2]), bending=float(p[3]))

    def clamp(self) -> None:
        """Keep the ratios in the material fit's box (call after each optimiser step)."""
        with torch.no_grad():
            self.theta.copy_(torch.maximum(torch.minimum(self.theta, self.hi), self.lo))

    def loss(self, av, t: int) -> torch.Tensor:
        """The linearised one-step error (m^2, mass-weighted mean square) of frame t from
        frames t-2 and t-1 (t raised to 2 when smaller). The clothing comes from
        :meth:`Avatar.clothing_on_held_body`, so the gradient moves the clothing, not the body."""
        t = max(int(t), 2)
        x = [av.clothing_on_held_body(k) for k in (t - 2, t - 1, t)]
        if self.calls and self.calls % REST_REFRESH == 0:
            with torch.no_grad():
                rest = (av.cloth_rest_shape() + av.cloth_offset).double().numpy()
            self.model = self.model.with_rest(rest)
            self.error = LinearisedStepError(self.model)
        self.calls += 1
        xn = [a.detach().double().numpy() for a in x]
        with torch.no_grad():
            body = [av.posed(k)[0].double().numpy() for k in (t - 1, t)]
        cset = step_contacts(self.contacts, xn[2], body[0], body[1], self.free, self.contact)
        p = self.params(x[2].dtype)
        force = step_force(self.model, *x, self.dt, p, cset, self.contact)
        inputs = step_inputs(self.model, *xn, self.dt, cset, self.contact)
        return self.error(force, inputs, xn[2], p)

    def state(self) -> dict:
        """What a checkpoint keeps: the ratios, the call count and the rest shape in use."""
        return {"theta": self.theta.detach().clone(), "mode": self.mode, "calls": self.calls,
                "rest": self.model.rest.copy()}

    def restore(self, state: dict) -> None:
        """Continue from :meth:`state`."""
        with torch.no_grad():
            self.theta.copy_(state["theta"])
        self.calls = int(state.get("calls", 0))
        rest = state.get("rest")
        if rest is not None and not np.array_equal(rest, self.model.rest):  # the model of the last refresh
            self.model = self.model.with_rest(rest)
            self.error = LinearisedStepError(self.model)
