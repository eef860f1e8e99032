"""Inputs of the neural stepper: node, edge and body-edge features, in per-frame units.

Everything is made dimensionless by fixed physical scales (no running statistics, so a
checkpoint carries no normaliser state and a feature means the same at any step):

* velocities, body motion and accelerations in units of :data:`VEL_SCALE` metres per frame;
* mesh-edge offsets divided by the edge's rest length (strain is the length ratio minus 1);
* body offsets divided by the body-edge radius;
* the four physical parameters log-mapped to [-1, 1] over :data:`PARAM_RANGES`.

Besides HOOD's geometric inputs, each node gets (a) the block-Jacobi step of the one energy
at the inertial guess, ``-P^-1 dE/dx (x_t + dt v_t)`` with P the 3x3 diagonal Hessian blocks
(the classical solver's preconditioned first residual, one Taichi gradient and Hessian
evaluation), which the network's output is added to, and (b) how skinning would move the
vertex over the step beyond its inertial motion, which at a pin is the pull that drives the
whole garment. The network then corrects a physical first step, mostly in the long-range
modes a local step cannot reach, instead of re-deriving springs from geometry; see NOTES.md.

The layout is versioned: :data:`FEATURE_LAYOUT` is stored in a checkpoint and checked on load.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from pica_ti.cloth.energy import PARAMS

VEL_SCALE = 0.01  # m per frame
BODY_RADIUS = 0.04  # m: body edges reach this far (the classical collider's query radius)

#: trained range of the physical parameters (density kg/m^2, stretch N/m, shear N/m, bending N*m)
PARAM_RANGES = {"density": (0.02, 1.0), "stretch": (5.0, 1500.0), "shear": (1.0, 300.0),
                "bending": (1.0e-7, 2.0e-5)}

NODE_FEATURES = ("vel_x", "vel_y", "vel_z", "normal_x", "normal_y", "normal_z", "pinned",
                 *(f"param_{p}" for p in PARAMS), "jacobi_x", "jacobi_y", "jacobi_z", "lbs_x", "lbs_y", "lbs_z")
EDGE_FEATURES = ("off_x", "off_y", "off_z", "strain", "strain_pred", "rest_x", "rest_y", "rest_z",
                 "log_rest_len")
BODY_FEATURES = ("d_x", "d_y", "d_z", "gap", "n_x", "n_y", "n_z", "w_x", "w_y", "w_z", "gap_pred", "active")
#: named groups of inputs an ablation can drop (``TrainConfig.drop_features``): the network is
#: trained and run with those columns zeroed. Grouped by what each tests: the two physical
#: hints (jacobi, lbs), the material, the garment's absolute scale and rest shape (the
#: suspected cause of the held-out gap: "rest_shape"), the one-step predictions, the body's
#: motion, and the body edges as a whole.
FEATURE_GROUPS = {
    "velocity": {"node": ("vel_x", "vel_y", "vel_z")},
    "normals": {"node": ("normal_x", "normal_y", "normal_z")},
    "params": {"node": tuple(f"param_{p}" for p in PARAMS)},
    "jacobi": {"node": ("jacobi_x", "jacobi_y", "jacobi_z")},
    "lbs": {"node": ("lbs_x", "lbs_y", "lbs_z")},
    "rest_shape": {"edge": ("rest_x", "rest_y", "rest_z", "log_rest_len")},
    "predictions": {"edge": ("strain_pred",), "body": ("gap_pred",)},
    "body_motion": {"body": ("w_x", "w_y", "w_z")},
    "body": {"body": BODY_FEATURES},
}


def feature_keep(drop) -> dict:
    """Per kind ("node", "edge", "body") a float32 (F,) tensor of ones with the columns of the
    dropped groups zeroed. PicaError naming an unknown group."""
    from pica_ti.errors import PicaError

    names = {"node": NODE_FEATURES, "edge": EDGE_FEATURES, "body": BODY_FEATURES}
    keep = {k: torch.ones(len(v)) for k, v in names.items()}
    for g in drop:
        if g not in FEATURE_GROUPS:
            raise PicaError(f"feature ablation: unknown feature group {g!r} (groups: {', '.join(FEATURE_GROUPS)})")
        for kind, cols in FEATURE_GROUPS[g].items():
            for c in cols:
                keep[kind][names[kind].index(c)] = 0.0
    return keep


FEATURE_LAYOUT = {"version": 2, "node": list(NODE_FEATURES), "edge": list(EDGE_FEATURES),
                  "body": list(BODY_FEATURES), "vel_scale": VEL_SCALE, "body_radius": BODY_RADIUS,
                  "param_ranges": {k: list(v) for k, v in PARAM_RANGES.items()}}


def normalise_params(params) -> np.ndarray:
    """(4,) physical parameters -> (4,) in [-1, 1] (log scale over PARAM_RANGES)."""
    out = np.empty(4)
    for i, name in enumerate(PARAMS):
        lo, hi = PARAM_RANGES[name]
        out[i] = 2.0 * (math.log(params[i]) - math.log(lo)) / (math.log(hi) - math.log(lo)) - 1.0
    return out


def out_of_range(params) -> list[str]:
    """Human-readable notes for each parameter outside its trained range (empty if none)."""
    notes = []
    for i, name in enumerate(PARAMS):
        lo, hi = PARAM_RANGES[name]
        if not lo <= params[i] <= hi:
            notes.append(f"{name} = {params[i]:g} is outside the trained range [{lo:g}, {hi:g}]")
    return notes


def symlog(a: np.ndarray) -> np.ndarray:
    """sign(a) log(1 + |a|): keeps stiff-spring forces (up to 1e3 x the scale) in range."""
    return np.sign(a) * np.log1p(np.abs(a))


@dataclass
class StaticEdges:
    """Per-level edge ends of a graph (torch long tensors, the network's senders and
    receivers) and the :class:`~pica_ti.kernels.graph_features.EdgeFeatures` that builds the
    edge features from them and the rest positions."""

    senders: list
    receivers: list
    features: object

    @staticmethod
    def of(graph, rest: np.ndarray) -> "StaticEdges":
        """The static edge data of ``graph`` at rest positions (N,3) m."""
        from pica_ti.kernels.graph_features import EdgeFeatures

        return StaticEdges([torch.as_tensor(s) for s in graph.senders],
                           [torch.as_tensor(r) for r in graph.receivers],
                           EdgeFeatures(graph.senders, graph.receivers, rest))


def node_features(v_frame: np.ndarray, normals: np.ndarray, pinned: np.ndarray, params_norm: np.ndarray,
                  jacobi: np.ndarray, lbs: np.ndarray) -> np.ndarray:
    """(N, len(NODE_FEATURES)) float32. v_frame m/frame; jacobi (N,3) m the block-Jacobi step
    of the energy at the inertial guess; lbs (N,3) m how skinning would move each vertex over
    the step beyond its inertial motion (at a pin: where the pin pulls)."""
    n = len(v_frame)
    return np.concatenate([v_frame / VEL_SCALE, normals, pinned[:, None].astype(np.float64),
                           np.broadcast_to(params_norm, (n, 4)), symlog(jacobi / VEL_SCALE),
                           symlog(lbs / VEL_SCALE)], 1).astype(np.float32)


def edge_features(static: StaticEdges, x: np.ndarray, x_pred: np.ndarray) -> list:
    """Per level (E_l, len(EDGE_FEATURES)) float32 at positions x (N,3), inertial guess x_pred
    (N,3) m: offset over rest length (3), strain at x and at x_pred, rest offset over rest
    length (3), log(rest length / 3 cm); see :mod:`pica_ti.kernels.graph_features`."""
    return static.features(x, x_pred)


def body_features(x: np.ndarray, x_pred: np.ndarray, contacts, p0: np.ndarray) -> np.ndarray:
    """(N, len(BODY_FEATURES)) float32 body-edge features: one edge from each cloth vertex to
    its nearest body point within BODY_RADIUS (``contacts``: a tracked ContactSet whose point
    and normal are at the end of the step; p0 (N,3) the same body point at the start)."""
    act = contacts.active.astype(np.float64)[:, None]
    n1 = contacts.normal
    d0 = (x - p0) / BODY_RADIUS
    gap = np.einsum("ij,ij->i", x - p0, n1)[:, None] / BODY_RADIUS
    gap_pred = np.einsum("ij,ij->i", x_pred - contacts.point, n1)[:, None] / BODY_RADIUS
    f = np.concatenate([d0, gap, n1, contacts.motion / VEL_SCALE, gap_pred, np.ones_like(gap)], 1) * act
    return f.astype(np.float32)
