"""Cloth-body contacts: the collision penalty's settings, the collision proxy (the body faces
a garment can touch) and the per-garment contact tracker both steppers share.

Contacts are computed once per step and handed to the energy as a :class:`ContactSet`
(nearest body point, normal, activity, lagged normal force, body motion within the step).
The per-step work is Taichi kernels (the collider's grid and query, proxy growth, contact
tracking: :mod:`pica_ti.kernels.contact_track`); only the proxy's choice before a run uses scipy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from pica_ti.cloth.energy import ContactSet
from pica_ti.cloth.model import ClothModel
from pica_ti.kernels.contact_track import PointProximity, VertexNormals, track_contacts


@dataclass
class ContactSettings:
    """Collision penalty constants: kappa J/m^3, eps m (offset of Eq. 15), radius m (query
    reach), eps_u m (friction smoothing width)."""

    kappa: float = 1.0e6
    eps: float = 0.003
    radius: float = 0.04
    eps_u: float = 1.0e-4


PROXY_MARGIN = 0.15  # m: how far cloth may stray from its skinned position towards the body


def body_proxy_faces(model: ClothModel, G: torch.Tensor, body_x: np.ndarray, faces: np.ndarray,
                     margin: float = PROXY_MARGIN, every: int = 3) -> np.ndarray:
    """Indices of the body faces the cloth can touch: those with a vertex within ``margin``
    of the garment's skinned position at any (sampled) frame. The collider only sees these.

    G (T,J,4,4) body transforms, body_x (T,V,3) body vertices, faces (F,3)."""
    near = np.zeros(body_x.shape[1], bool)
    for t in list(range(0, len(body_x), every)) + [len(body_x) - 1]:
        cloth = model.skinned(G[t])
        d, _ = cKDTree(cloth).query(body_x[t], distance_upper_bound=margin)
        near |= np.isfinite(d)
    return np.nonzero(near[faces].any(1))[0]


class BodyContacts:
    """Per-garment body collider over the garment's body proxy faces.

    The proxy (``ClothModel.body_proxy``, chosen before the run from the skinned garment) is
    a guess of where the cloth can touch the body. Cloth driven far from its skinned place
    (a spinning dress's hem swinging onto the shins) can reach faces outside it, which the
    collider would not see at all: so at the start of every step the body vertices outside
    the proxy that lie within ``radius + PROXY_GUARD`` of the cloth have their faces added
    and the collider is rebuilt (``grown`` counts the rebuilds). An empty proxy means no
    body contact at all and never grows."""

    #: m beyond the contact radius at which uncovered body parts are added to the proxy
    PROXY_GUARD = 0.10

    def __init__(self, model: ClothModel, body_faces: np.ndarray, num_body_vertices: int):
        self.all_faces = np.asarray(body_faces).reshape(-1, 3)
        self.num_body_vertices = num_body_vertices
        self.normals = VertexNormals(self.all_faces, num_body_vertices)  # of the whole body, as before
        self._proximity: dict = {}  # reach m -> PointProximity
        self.grown = 0
        self.in_proxy = None  # None: every face (nothing to grow)
        if model.body_proxy is not None and len(model.body_proxy) < len(self.all_faces):
            self.in_proxy = np.zeros(len(self.all_faces), bool)
            self.in_proxy[np.asarray(model.body_proxy, np.int64)] = True
        self.rebuild()

    def rebuild(self) -> None:
        faces = self.all_faces if self.in_proxy is None else self.all_faces[self.in_proxy]
        self.faces = faces
        self._faces32 = np.ascontiguousarray(faces, np.int32)
        # body vertices no proxy face touches: the only candidates for growing it
        covered = np.zeros(self.num_body_vertices, bool)
        covered[faces.ravel()] = True
        self.uncovered = np.flatnonzero(~covered)
        self.collider = None
        if len(faces):  # no body within reach: no collider is allocated at all
            from pica_ti.kernels.collision import BodyCollider

            self.collider = BodyCollider(faces, self.num_body_vertices)

    def state(self) -> dict:
        """What the tracker learned during a run (the grown proxy), for a checkpoint."""
        return {"in_proxy": None if self.in_proxy is None else self.in_proxy.copy(), "grown": self.grown}

    def restore(self, state: dict) -> None:
        """Continue from :meth:`state` of an interrupted run (the collider is rebuilt on the
        same faces, so a resumed run queries exactly what the uninterrupted one does)."""
        mask = state["in_proxy"]
        if (mask is None) != (self.in_proxy is None) or (mask is not None and mask.shape != self.in_proxy.shape):
            return  # another proxy layout: keep this run's own
        self.grown = int(state["grown"])
        if mask is not None and not np.array_equal(mask, self.in_proxy):
            self.in_proxy = mask.copy()
            self.rebuild()

    def grow(self, x: np.ndarray, body: np.ndarray, radius: float) -> None:
        """Add the faces of uncovered body vertices near the cloth x (N,3) to the proxy."""
        out = self.uncovered
        if self.in_proxy is None or not self.in_proxy.any() or not len(out):
            return
        reach = radius + self.PROXY_GUARD
        prox = self._proximity.get(reach)
        if prox is None:
            prox = self._proximity[reach] = PointProximity(reach)
        hit = prox.near(x, body[out])
        if not hit.any():
            return
        near = np.zeros(len(body), bool)
        near[out[hit]] = True
        add = near[self.all_faces].any(1) & ~self.in_proxy
        if add.any():
            self.in_proxy |= add
            self.grown += 1
            self.rebuild()

    def contacts(self, x: np.ndarray, body_now: np.ndarray, body_next: np.ndarray, s: ContactSettings,
                 free: np.ndarray, track: bool = True, grow: bool = True) -> ContactSet:
        """Contacts of points x (N,3) for a step that moves the body from ``body_now`` to
        ``body_next`` (V,3).

        track=True (start of a step): the nearest body point is found on ``body_now``, where
        x is known to be outside, and carried with the body surface to ``body_next`` (same
        face and barycentric coordinates; normal of the moved surface). A fast limb then
        pushes the cloth along with it instead of passing through it between two frames
        (HOOD's supplement reports the same: correspondences from time t).
        track=False: nearest points on ``body_next`` itself (for a solution at the end of
        the step). grow (with track): first extend the proxy where the cloth nears
        uncovered body parts (see the class docstring)."""
        if track and grow:
            self.grow(x, body_now, s.radius)
        if self.collider is None:
            return ContactSet.empty(len(x))
        self.collider.update(body_now if track else body_next)
        q = self.collider.query(x, s.radius)
        vn = self.normals(body_next) if track else q["normal"]  # the latter unused: a placeholder
        point, normal, act, lam, motion = track_contacts(x, q["face"], q["bary"], q["normal"], self._faces32,
                                                         body_now, body_next, vn, free, track, s.kappa, s.eps)
        return ContactSet(point, normal, act, lam, motion)
