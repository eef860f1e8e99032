"""The cloth model (static data), its state (what changes per step) and the body at one instant.

Steppers (:mod:`pica_ti.cloth.stepper`) map ``(model, state, body_now, body_next, dt)`` to
the next state.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from pica_ti.errors import PicaError
from pica_ti.cloth.material import Material
from pica_ti.mesh import topology as mesh_ops

if TYPE_CHECKING:
    from pica_ti.cloth.garment import Garment


def hinges_of(faces: np.ndarray) -> np.ndarray:
    """Interior-edge hinges (H,4) ``(a, b, c, d)``: faces (a,b,c) and (b,a,d) share edge a-b.

    ``faces`` (F,3) consistently oriented. c and d are the opposite vertices.
    """
    f = np.asarray(faces, np.int64)
    he_from = f.reshape(-1)
    he_to = f[:, [1, 2, 0]].reshape(-1)
    opp = f[:, [2, 0, 1]].reshape(-1)
    key = {(int(a), int(b)): int(c) for a, b, c in zip(he_from, he_to, opp)}
    out = []
    for (a, b), c in key.items():
        d = key.get((b, a))
        if d is not None and a < b:
            out.append((a, b, c, d))
    return np.asarray(out, np.int64).reshape(-1, 4)


def dihedral_angles(x: np.ndarray, hinges: np.ndarray) -> np.ndarray:
    """Signed dihedral angles (H,) radians of hinges (H,4) at positions x (N,3); 0 when flat."""
    a, b, c, d = (x[hinges[:, k]] for k in range(4))
    e = b - a
    n1 = np.cross(e, c - a)
    n2 = np.cross(a - b, d - b)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 /= np.linalg.norm(n2, axis=1, keepdims=True)
    e = e / np.linalg.norm(e, axis=1, keepdims=True)
    return np.arctan2(np.einsum("ij,ij->i", np.cross(n1, n2), e), np.einsum("ij,ij->i", n1, n2))


def _rest_arrays(rest: np.ndarray, faces: np.ndarray, edges: np.ndarray, hinges: np.ndarray) -> dict:
    """The rest-dependent fields of :class:`ClothModel` (the material mapping of its docstring)."""
    n = len(rest)
    area = mesh_ops.face_areas(rest, faces)
    rl = np.linalg.norm(rest[edges[:, 1]] - rest[edges[:, 0]], axis=1)
    # sum of adjacent face areas per undirected edge
    fe = np.sort(np.stack([faces, np.roll(faces, -1, axis=1)], -1).reshape(-1, 2), axis=1)
    idx = np.searchsorted(edges[:, 0] * n + edges[:, 1], fe[:, 0] * n + fe[:, 1])
    edge_area = np.bincount(idx, weights=np.repeat(area, 3), minlength=len(edges))
    # the two faces of each hinge: (a,b,c) and (b,a,d)
    a, b, c, d = (rest[hinges[:, k]] for k in range(4))
    A1 = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    A2 = 0.5 * np.linalg.norm(np.cross(a - b, d - b), axis=1)
    sl = np.linalg.norm(c - d, axis=1)
    he = np.linalg.norm(b - a, axis=1)
    m = np.zeros(n)
    np.add.at(m, faces.ravel(), np.repeat(area / 3.0, 3))
    return dict(rest=rest, rest_lengths=rl, k_edge=edge_area / rl ** 2, shear_lengths=sl,
                k_shear=(A1 + A2) / (2 * sl ** 2), rest_angles=dihedral_angles(rest, hinges),
                k_hinge=3 * he ** 2 / (A1 + A2), mass_unit=m)


@dataclass
class ClothModel:
    """Static cloth data (the mass-spring model, defined once for both steppers).

    Topology: faces (F,3); stretch springs on the mesh edges ``edges`` (E,2); shear springs
    ``shear`` (S,2) joining the two opposite vertices of each interior edge; bending hinges
    ``hinges`` (H,4) on the interior edges (see :func:`hinges_of`).

    Material mapping (documented in docs/cloth.md): with rest areas A_t,

    * stretch spring e:  k_e = stretch * sum_{t adjacent e} A_t / L_e^2          (N/m)
    * shear spring s:    k_s = shear * (A_1 + A_2) / (2 L_s^2)                   (N/m)
    * hinge h:           k_h = bending * 3 L_e^2 / (A_1 + A_2)                   (N*m)
    * vertex mass:       m_v = density * sum_{t adjacent v} A_t / 3              (kg)

    so the unit coefficients ``k_edge``, ``k_shear``, ``k_hinge``, ``mass_unit`` below are
    multiplied by the four physical parameters. For equilateral triangles of a sheet the
    stretch springs give the lattice stiffness (sqrt(3)/2) * Y with Y = ``stretch``.
    """

    name: str
    rest: np.ndarray
    faces: np.ndarray
    edges: np.ndarray
    rest_lengths: np.ndarray
    k_edge: np.ndarray
    shear: np.ndarray
    shear_lengths: np.ndarray
    k_shear: np.ndarray
    hinges: np.ndarray
    rest_angles: np.ndarray
    k_hinge: np.ndarray
    mass_unit: np.ndarray
    pinned: np.ndarray
    skin_weights: np.ndarray
    material: Material
    #: indices of the body faces the cloth can touch (None: all); set by the scene runner
    body_proxy: np.ndarray | None = None

    @staticmethod
    def from_garment(g: Garment) -> "ClothModel":
        """Build the model from a garment's rest mesh, pins, weights and material; an elastic
        waistband (``g.band``: loop vertex indices (L,) and a factor < 1) gets its edges' rest
        lengths shortened by that factor, so it grips the body it was placed around."""
        m = ClothModel.from_mesh(g.name, g.rest_vertices, g.faces, g.pinned, g.skin_weights, g.material)
        band = getattr(g, "band", None)
        if band is not None:
            loop, factor = band
            m.rest_lengths = m.rest_lengths.copy()
            m.rest_lengths[m.edge_index(loop, np.roll(loop, -1))] *= factor
        return m

    def edge_index(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Indices into ``edges`` (E,2) of the mesh edges (a_i, b_i) (either order); PicaError
        when one is not an edge."""
        n = self.num_vertices
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        keys = self.edges[:, 0] * n + self.edges[:, 1]
        want = lo * n + hi
        i = np.searchsorted(keys, want)
        ok = (i < len(keys)) & (keys[np.minimum(i, len(keys) - 1)] == want)
        if not ok.all():
            j = int(np.flatnonzero(~ok)[0])
            raise PicaError(f"{self.name}: ({a[j]}, {b[j]}) is not an edge of the mesh")
        return i

    @staticmethod
    def from_mesh(name: str, rest: np.ndarray, faces: np.ndarray, pinned_idx=(), skin_weights=None,
                  material: Material | None = None) -> "ClothModel":
        """Build the model from a rest mesh (N,3) m, faces (F,3), pinned vertex indices."""
        rest = np.asarray(rest, np.float64)
        faces = np.asarray(faces, np.int64)
        n = len(rest)
        edges = mesh_ops.unique_edges(faces)
        hinges = hinges_of(faces)
        pinned = np.zeros(n, bool)
        pinned[np.asarray(pinned_idx, np.int64)] = True
        if skin_weights is None:
            skin_weights = np.zeros((n, 1), np.float32)
        return ClothModel(name=name, faces=faces, edges=edges, shear=hinges[:, 2:4].copy(), hinges=hinges,
                          pinned=pinned, skin_weights=np.asarray(skin_weights, np.float64),
                          material=material or Material(), **_rest_arrays(rest, faces, edges, hinges))

    def with_rest(self, rest: np.ndarray) -> "ClothModel":
        """A copy at another rest shape (N,3) m: the same topology, pins, weights and material,
        with every rest-dependent array (lengths, angles, unit coefficients, masses) recomputed
        as :meth:`from_mesh` computes them. A waistband's shortened rest lengths
        (:meth:`from_garment`) are not carried over."""
        rest = np.asarray(rest, np.float64)
        if rest.shape != self.rest.shape:
            raise PicaError(f"{self.name}: rest shape {rest.shape} does not match the model's {self.rest.shape}")
        return dataclasses.replace(self, **_rest_arrays(rest, self.faces, self.edges, self.hinges))

    @property
    def num_vertices(self) -> int:
        return len(self.rest)

    def masses(self, density: float | None = None) -> np.ndarray:
        """Vertex masses (N,) kg at ``density`` kg/m^2 (default: the material's)."""
        return self.mass_unit * (self.material.density if density is None else density)

    def skinned(self, transforms: torch.Tensor) -> np.ndarray:
        """Cloth positions (N,3) that skinning alone gives for body transforms (J,4,4)."""
        A = (self.skin_weights @ transforms[:, :3, :].double().reshape(len(transforms), 12).numpy()).reshape(-1, 3, 4)
        return np.einsum("nab,nb->na", A[:, :, :3], self.rest) + A[:, :, 3]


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
