"""The stepper seam: ``step(model, state, body_now, body_next, dt) -> state`` for every stepper.

:class:`Stepper` does what every stepper shares: it checks dt and the input state, skins the
pin targets at both ends of the frame, splits the frame into substeps (the body and the pin
targets interpolated linearly within it), checks the result, and keeps per-garment data in
one :class:`GarmentCache`. A stepper implements :meth:`Stepper.substep` (one substep from
x, v) and, if it splits frames, :meth:`Stepper.substeps_for`.

The registry :data:`STEPPERS` maps a stepper name to its class; :func:`make_stepper` builds
one by name.
"""
from __future__ import annotations

import importlib
import math
from dataclasses import dataclass

import numpy as np
import torch

from pica_ti.cloth.model import BodyFrame, ClothModel, ClothState
from pica_ti.errors import PicaError


def check_dt(name: str, dt) -> float:
    """dt as a float, or PicaError naming stepper ``name`` if it is not a positive finite number (s)."""
    if not isinstance(dt, (int, float)) or isinstance(dt, bool) or not math.isfinite(dt) or dt <= 0:
        raise PicaError(f"stepper '{name}': dt must be a positive finite number of seconds, got {dt!r}")
    return float(dt)


def check_substeps(name: str, substeps) -> int | str:
    """``substeps`` if it is "auto" or an integer >= 1, else PicaError naming stepper ``name``."""
    if substeps != "auto" and (isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1):
        raise PicaError(f"stepper '{name}': substeps must be an integer >= 1 or 'auto', got {substeps!r}")
    return substeps


@dataclass
class Substep:
    """One substep of a frame: ``index`` of ``count``, length ``h`` s, body vertices at its start
    and end ``body0``, ``body1`` (V,3) m, skinned cloth positions at its start ``skin0`` and end
    ``pin`` (N,3) m (the pinned rows of ``pin`` are the pin targets)."""

    index: int
    count: int
    h: float
    body0: np.ndarray
    body1: np.ndarray
    skin0: np.ndarray
    pin: np.ndarray


class FrameMotion:
    """The body and the skinned pin targets at both ends of one frame, and its substeps
    (body vertices and targets interpolated linearly within the frame). ``previous``: the
    frame before it, whose end targets are reused when its end transforms equal this
    frame's start ones."""

    def __init__(self, model: ClothModel, body_now: BodyFrame, body_next: BodyFrame, dt: float,
                 previous: "FrameMotion | None" = None):
        self.body_now, self.body_next, self.dt = body_now, body_next, dt
        if previous is not None and torch.equal(previous.next_transforms, body_now.transforms):
            self.target_now = previous.target_next  # a rollout's frames chain: skinned once
        else:
            self.target_now = model.skinned(body_now.transforms)
        self.target_next = model.skinned(body_next.transforms)
        #: the transforms target_next was skinned with (a copy: a caller may edit its own)
        self.next_transforms = body_next.transforms.clone()

    def substep(self, k: int, n: int) -> Substep:
        """Substep k of n."""
        a0, a1 = k / n, (k + 1) / n
        b_now, b_next = self.body_now.vertices, self.body_next.vertices
        return Substep(k, n, self.dt / n, (1 - a0) * b_now + a0 * b_next, (1 - a1) * b_now + a1 * b_next,
                       (1 - a0) * self.target_now + a0 * self.target_next,
                       (1 - a1) * self.target_now + a1 * self.target_next)


class GarmentCache:
    """Per-garment data a stepper derives once (kernels, colliders, graphs), built on first use
    by ``build(model, body)`` and kept for the model object. The model is held with its entry,
    so a freed model's id can never be mistaken for a new one's."""

    def __init__(self, build):
        self._build = build
        self._items: dict[int, tuple] = {}

    def get(self, model: ClothModel, body: BodyFrame):
        """The data of ``model`` (built against ``body``'s faces on first use)."""
        hit = self._items.get(id(model))
        if hit is None or hit[0] is not model:
            hit = (model, self._build(model, body))
            self._items[id(model)] = hit
        return hit[1]


class Stepper:
    """Advances one garment by one frame; subclasses implement :meth:`substep`.

    ``takes_substeps``: whether the stepper accepts a ``substeps`` option (the scene's
    ``simulation.substeps`` is passed only to those)."""

    name = "base"
    takes_substeps = True

    def substeps_for(self, model: ClothModel, frame: FrameMotion) -> int:
        """Substeps for this frame (default 1)."""
        return 1

    def begin_frame(self, model: ClothModel, frame: FrameMotion, n: int) -> None:
        """Called once per frame before its ``n`` substeps (per-frame bookkeeping)."""

    def substep(self, model: ClothModel, x: np.ndarray, v: np.ndarray, sub: Substep,
                frame: FrameMotion) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities (N,3) after one substep from x (m), v (m/s)."""
        raise NotImplementedError

    def contacts_for(self, model: ClothModel, body: BodyFrame):
        """The garment's body contact tracker, or None for a stepper without one."""
        return None

    def run_state(self, model: ClothModel, body: BodyFrame) -> dict:
        """What this stepper learned about ``model`` during a run and must carry across a
        checkpoint for a resumed run to equal an uninterrupted one (the grown collision proxy)."""
        c = self.contacts_for(model, body)
        return {} if c is None else {"contacts": c.state()}

    def restore_run_state(self, model: ClothModel, body: BodyFrame, state: dict) -> None:
        """Continue from :meth:`run_state` of an interrupted run."""
        c = self.contacts_for(model, body)
        if c is not None and "contacts" in state:
            c.restore(state["contacts"])

    def step(self, model: ClothModel, state: ClothState, body_now: BodyFrame, body_next: BodyFrame,
             dt: float) -> ClothState:
        """The state after one frame of ``dt`` seconds, the body moving from ``body_now`` to
        ``body_next``; PicaError on a bad dt or a non-finite state in or out."""
        dt = check_dt(self.name, dt)
        state.check(f"stepper '{self.name}': input state of '{model.name}'")
        # the last frame of this model: its end is usually this frame's start
        last = self.__dict__.setdefault("_last_frames", {})
        hit = last.get(id(model))
        frame = FrameMotion(model, body_now, body_next, dt, hit[1] if hit is not None and hit[0] is model else None)
        last[id(model)] = (model, frame)
        n = self.substeps_for(model, frame)
        self.begin_frame(model, frame, n)
        x, v = state.x.copy(), state.v.copy()
        for k in range(n):
            x, v = self.substep(model, x, v, frame.substep(k, n), frame)
        out = ClothState(x, v)
        out.check(f"stepper '{self.name}': result for '{model.name}'")
        return out


class SkinnedStepper(Stepper):
    """No physics: the cloth follows the body by linear blend skinning (LBS-only baseline)."""

    name = "skinned"
    takes_substeps = False

    def substep(self, model, x, v, sub, frame):
        return sub.pin, (sub.pin - x) / sub.h


#: stepper name -> class, or "module:Class" imported on first use (keeps Taichi out of
#: programs that only skin)
STEPPERS = {
    "skinned": SkinnedStepper,
    "classical": "pica_ti.cloth.classical:ImplicitEulerStepper",
    "explicit": "pica_ti.cloth.classical:SymplecticEulerStepper",
    "neural": "pica_ti.nn.stepper:NeuralStepper",
}


def stepper_class(name: str) -> type:
    """The class registered as ``name``; PicaError listing the known ones otherwise."""
    if name not in STEPPERS:
        raise PicaError(f"unknown stepper {name!r} (expected one of {', '.join(sorted(STEPPERS))})")
    cls = STEPPERS[name]
    if isinstance(cls, str):
        mod, attr = cls.split(":")
        cls = getattr(importlib.import_module(mod), attr)
    return cls


def make_stepper(name: str, substeps: int | str | None = None, **options) -> Stepper:
    """The stepper registered as ``name`` with ``options``; ``substeps`` is passed only to the
    steppers that take it (the skinned stepper has none)."""
    cls = stepper_class(name)
    if substeps is not None and cls.takes_substeps:
        options["substeps"] = substeps
    return cls(**options)
