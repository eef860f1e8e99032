"""The cloth model (static data), its state (what changes per step) and the stepper interface.

A stepper obeys ``step(model, state, body_now, body_next, dt) -> state``; the comparison
runner, the tests and the animation code never care which stepper runs.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .body import linear_blend_skinning
from .errors import PicaError
from .garment import Garment, Material
from . import mesh_ops


@dataclass
class ClothModel:
    """Static cloth data. rest (N,3) m; faces (F,3); edges (E,2); rest_lengths (E,) m;
    masses (N,) kg lumped from areal density (a third of each face's mass per corner);
    pinned (N,) bool; skin_weights (N,J)."""

    name: str
    rest: np.ndarray
    faces: np.ndarray
    edges: np.ndarray
    rest_lengths: np.ndarray
    masses: np.ndarray
    pinned: np.ndarray
    skin_weights: np.ndarray
    material: Material

    @staticmethod
    def from_garment(g: Garment) -> "ClothModel":
        """Build the model from a garment (areal density -> lumped vertex masses)."""
        edges = mesh_ops.unique_edges(g.faces)
        rl = np.linalg.norm(g.rest_vertices[edges[:, 1]] - g.rest_vertices[edges[:, 0]], axis=1)
        area = mesh_ops.face_areas(g.rest_vertices, g.faces)
        m = np.zeros(len(g.rest_vertices))
        np.add.at(m, g.faces.ravel(), np.repeat(area * g.material.density / 3.0, 3))
        pinned = np.zeros(len(g.rest_vertices), bool)
        pinned[g.pinned] = True
        return ClothModel(g.name, g.rest_vertices, g.faces, edges, rl, m, pinned, g.skin_weights, g.material)

    @property
    def num_vertices(self) -> int:
        return len(self.rest)

    def skinned(self, transforms: torch.Tensor) -> np.ndarray:
        """Cloth positions (N,3) that skinning alone gives for body transforms (J,4,4)."""
        G = transforms[None].double()
        x = linear_blend_skinning(torch.from_numpy(self.rest), torch.from_numpy(self.skin_weights).double(), G)
        return x[0].numpy()


@dataclass
class ClothState:
    """Positions x (N,3) m and velocities v (N,3) m/s of one garment."""

    x: np.ndarray
    v: np.ndarray

    def check(self, where: str = "state") -> None:
        """Raise PicaError naming the first non-finite vertex."""
        for name, a in (("x", self.x), ("v", self.v)):
            bad = np.nonzero(~np.isfinite(a).all(1))[0]
            if len(bad):
                raise PicaError(f"{where}: {name}[{bad[0]}] is not finite ({a[bad[0]]})")


@dataclass
class BodyFrame:
    """The body at one instant: vertices (V,3) m, faces (F,3), skinning transforms (J,4,4)."""

    vertices: np.ndarray
    faces: np.ndarray
    transforms: torch.Tensor


class Stepper:
    """Advances one garment by one time step; subclasses implement :meth:`step`."""

    name = "base"

    def step(self, model: ClothModel, state: ClothState, body_now: BodyFrame, body_next: BodyFrame,
             dt: float) -> ClothState:
        raise NotImplementedError


class SkinnedStepper(Stepper):
    """No physics: the cloth follows the body by linear blend skinning (LBS-only baseline)."""

    name = "skinned"

    def step(self, model, state, body_now, body_next, dt):
        if not (dt > 0 and np.isfinite(dt)):
            raise PicaError(f"stepper 'skinned': dt must be a positive finite number of seconds, got {dt!r}")
        x = model.skinned(body_next.transforms)
        return ClothState(x, (x - state.x) / dt)


STEPPERS = {"skinned": SkinnedStepper}


def make_stepper(name: str, **options) -> Stepper:
    """The stepper registered as ``name``; PicaError listing the known ones otherwise."""
    if name not in STEPPERS:
        raise PicaError(f"unknown stepper {name!r} (expected one of {', '.join(sorted(STEPPERS))})")
    return STEPPERS[name](**options)
