"""Per-frame health metrics of a cloth sequence: NaN, speed, penetration, stretch."""
from __future__ import annotations

import numpy as np

from pica_ti.mesh.query import TriangleMeshQuery


class BodySignedDistance:
    """Signed distance (m, negative inside) of points to a body mesh whose vertices move
    every frame, by the Taichi collider's grid (:class:`pica_ti.kernels.collision.BodyCollider`,
    exact nearest triangle, pseudo-normal sign): built once per body topology and refitted
    per frame, where :class:`~pica_ti.mesh.query.TriangleMeshQuery` (scipy trees over numpy)
    builds two trees and evaluates candidate triangles in numpy each call. On the default
    skirt that numpy query took 150 ms a frame, three times the neural step it measured.
    Points farther than ``REACH`` from every triangle count as outside (no body part is
    thicker than twice that)."""

    REACH = 1.0

    def __init__(self, faces: np.ndarray, num_vertices: int):
        from pica_ti.kernels.collision import BodyCollider

        self.collider = BodyCollider(np.asarray(faces), num_vertices)

    def __call__(self, body_vertices: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Signed distances (N,) float64 of points (N,3) to the body at ``body_vertices`` (V,3)."""
        self.collider.update(body_vertices)
        q = self.collider.query(np.ascontiguousarray(points), self.REACH)
        sd = q["signed"].astype(np.float64)
        return np.where(q["face"] >= 0, sd, np.inf)


def frame_metrics(x_prev: np.ndarray, x: np.ndarray, dt: float, edges: np.ndarray, rest_lengths: np.ndarray,
                  body_vertices: np.ndarray, body_faces: np.ndarray, sdf: BodySignedDistance | None = None) -> dict:
    """Metrics of one garment at one frame.

    x_prev, x (N,3) m; dt s; edges (E,2) with rest_lengths (E,) m; body mesh in the same
    frame. Returns any_nan, max_speed (m/s), penetration_fraction (share of cloth vertices
    strictly inside the body, by signed distance to its triangles), penetration_depth_max
    (m) and stretch_max (largest edge length over rest length). ``sdf``: a
    :class:`BodySignedDistance` of this body's faces (fast, the rollouts' choice); None: the
    scipy/numpy query (an independent implementation, kept as the tests' reference).
    """
    finite = np.isfinite(x).all()
    if not finite:
        return {"any_nan": True, "max_speed": float("inf"), "penetration_fraction": 1.0,
                "penetration_depth_max": float("inf"), "stretch_max": float("inf")}
    speed = float(np.linalg.norm(x - x_prev, axis=1).max() / dt)
    if sdf is None:
        sd, _ = TriangleMeshQuery(body_vertices, body_faces).signed_distance(x)
    else:
        sd = sdf(body_vertices, x)
    inside = sd < 0
    ratio = np.linalg.norm(x[edges[:, 1]] - x[edges[:, 0]], axis=1) / rest_lengths
    return {"any_nan": False, "max_speed": speed, "penetration_fraction": float(inside.mean()),
            "penetration_depth_max": float(max(0.0, -sd.min())), "stretch_max": float(ratio.max())}


def summarise(per_frame: list[dict]) -> dict:
    """Sequence summary: any_nan, max_speed, penetration_fraction_max, stretch_max."""
    if not per_frame:
        return {"any_nan": False, "max_speed": 0.0, "penetration_fraction_max": 0.0,
                "penetration_depth_max": 0.0, "stretch_max": 1.0}
    return {
        "any_nan": any(m["any_nan"] for m in per_frame),
        "max_speed": max(m["max_speed"] for m in per_frame),
        "penetration_fraction_max": max(m["penetration_fraction"] for m in per_frame),
        "penetration_depth_max": max(m["penetration_depth_max"] for m in per_frame),
        "stretch_max": max(m["stretch_max"] for m in per_frame),
    }


def worst(frames: list[dict]) -> dict:
    """Merge one frame's metrics of several garments: the worst value of each."""
    return {"any_nan": any(m["any_nan"] for m in frames),
            **{k: max(m[k] for m in frames) for k in ("max_speed", "penetration_fraction",
                                                      "penetration_depth_max", "stretch_max")}}
