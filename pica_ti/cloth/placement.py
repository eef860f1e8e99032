"""Placing a garment on a body it was not made for: a quasi-static solve of the cloth energy
while the body grows in from a shrunken state.

A garment mesh from elsewhere (an asset library, another body's template, a try-on) can lie
centimetres inside the body. Projecting each inside vertex onto its nearest body point (the
fast path :func:`pica_ti.cloth.garment.push_out_of_body`, kept for a few millimetres) sends
neighbours to the same point and collapses their triangles. Here instead:

1. every body vertex gets a core point, its nearest point on the skeleton (the segments
   between each bone's head and its parent's);
2. the body is shrunk towards the core, ``core + s (v - core)``, to the largest scale
   ``s0`` at which every garment vertex lies outside it by the clearance;
3. the scale grows from ``s0`` to 1 in stages that move the body surface at most
   ``STAGE_MOVE``; each stage is one implicit-Euler step of the garment's own energy
   (:class:`pica_ti.cloth.classical.ImplicitEulerStepper`) from rest, so the body's
   contacts push the cloth out while its springs keep its shape. Gravity is cancelled in
   these steps (the start velocity ``g dt`` upward makes the inertia term's pull balance
   gravity exactly at the start point) and friction is off: the garment keeps the shape it
   was authored in and slides freely over the body;
4. a few steps at full size settle it; a last fast-path push clears the penalty's
   remaining millimetres.

Re-resting rule: the placed mesh becomes the garment's rest shape (a garment cut for another
body is graded to this one). :class:`PlacementReport` says how far that grading stretched
or shrank it (edge-length ratios and the smallest face-area ratio, placed over authored),
and :func:`place_on_body` refuses a placement that stretched an edge beyond
``MAX_GRADE`` or shrank a face below half its authored area, naming it.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from pica_ti.constants import GRAVITY
from pica_ti.errors import MeshError
from pica_ti.mesh import topology as mesh_ops
from pica_ti.mesh.query import TriangleMeshQuery

#: m: deepest penetration the fast path (projection onto the nearest body point) handles
FAST_PATH_DEPTH = 0.005
#: m: largest move of the body surface per growth stage (within the contact tracking reach)
STAGE_MOVE = 0.004
#: growth stages are capped (a body shrunk to 20% of a 0.3 m torso needs ~40)
MAX_STAGES = 120
#: Newton iterations per growth stage
GROW_NEWTON = 3
#: quasi-static steps at full size after the growth
SETTLE_STEPS = 2
#: largest edge stretch (placed / authored length) a placement may grade a garment by
MAX_GRADE = 1.6
#: smallest face-area ratio (placed / authored) a placement may leave
MIN_AREA_RATIO = 0.5


@dataclass
class PlacementReport:
    """What placing a garment did. method: "none" (already outside by the clearance),
    "push_out" (the fast path, at most FAST_PATH_DEPTH inside) or "grow"; depth_before m
    deepest vertex inside the body (0 if none); inside_before / inside_after vertex counts
    inside the body; clearance_min_after m smallest signed distance after; start_scale and
    stages of the growth; stretch_max / stretch_min placed-over-authored edge-length ratios;
    area_ratio_min the smallest placed-over-authored face-area ratio; inverted_faces the
    faces whose normal turned by more than 90 degrees; seconds spent."""

    method: str
    depth_before: float
    inside_before: int
    inside_after: int
    clearance_min_after: float
    start_scale: float = 1.0
    stages: int = 0
    stretch_max: float = 1.0
    stretch_min: float = 1.0
    area_ratio_min: float = 1.0
    inverted_faces: int = 0
    seconds: float = 0.0

    def to_json(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        """One line for logs and tool output."""
        if self.method == "none":
            return "placement: already outside the body"
        return (f"placement ({self.method}): {self.inside_before} vertices inside (deepest "
                f"{100 * self.depth_before:.1f} cm) -> {self.inside_after}; edge stretch "
                f"{self.stretch_min:.3f}..{self.stretch_max:.3f}, smallest face area x{self.area_ratio_min:.2f}"
                + (f", {self.stages} growth stages from scale {self.start_scale:.2f}" if self.method == "grow" else ""))


def skeleton_core(body_v: np.ndarray, bone_heads: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Each body vertex's nearest point (V,3) m on the skeleton: the segments from every
    bone's parent head to its head (bone_heads (J,3) m, parents (J,), -1 for the root).
    A body without bones (one head) shrinks towards that point."""
    heads = np.asarray(bone_heads, np.float64)
    par = np.asarray(parents, np.int64)
    kids = np.flatnonzero(par >= 0)
    a, b = heads[par[kids]], heads[kids]
    keep = np.linalg.norm(b - a, axis=1) > 1e-6
    a, b = a[keep], b[keep]
    if not len(a):
        return np.broadcast_to(heads.mean(0), body_v.shape).copy()
    best = np.full(len(body_v), np.inf)
    core = np.zeros_like(body_v)
    ab = b - a
    L2 = (ab * ab).sum(1)
    for s in range(0, len(a), 64):  # segment chunks bound the (V, chunk, 3) temporaries
        ap = body_v[:, None, :] - a[None, s:s + 64]
        t = np.clip((ap * ab[None, s:s + 64]).sum(-1) / L2[None, s:s + 64], 0.0, 1.0)
        p = a[None, s:s + 64] + t[..., None] * ab[None, s:s + 64]
        d = ((body_v[:, None, :] - p) ** 2).sum(-1)
        k = d.argmin(1)
        dk = d[np.arange(len(body_v)), k]
        better = dk < best
        best[better] = dk[better]
        core[better] = p[better, k[better]]
    return core


def _ratios(v0: np.ndarray, v1: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    e = mesh_ops.unique_edges(f)
    l0 = np.linalg.norm(v0[e[:, 1]] - v0[e[:, 0]], axis=1)
    l1 = np.linalg.norm(v1[e[:, 1]] - v1[e[:, 0]], axis=1)
    a0, a1 = mesh_ops.face_areas(v0, f), mesh_ops.face_areas(v1, f)
    return e, l1 / np.maximum(l0, 1e-12), a1 / np.maximum(a0, 1e-30)


def place_on_body(v: np.ndarray, f: np.ndarray, body_v: np.ndarray, body_f: np.ndarray,
                  bone_heads: np.ndarray, parents: np.ndarray, clearance: float, material=None,
                  where: str = "garment", fast_path_depth: float = FAST_PATH_DEPTH,
                  check: bool = True) -> tuple[np.ndarray, PlacementReport]:
    """Move garment vertices v (N,3) m (faces f (F,3)) outside the body body_v (V,3) m,
    body_f, with the body's skeleton (bone_heads (J,3) m, parents (J,)) as the module
    docstring describes. clearance m is the gap the placed garment keeps; material (a
    pica_ti.cloth.material.Material, default the default) sets the springs that hold the
    garment's shape during the solve. Returns the placed vertices (N,3) and the report.
    With ``check``, MeshError naming the edge or face when the placement had to stretch
    an edge beyond MAX_GRADE or shrink a face below MIN_AREA_RATIO of its authored area."""
    t0 = time.perf_counter()
    from pica_ti.cloth.garment import push_out_of_body

    v = np.asarray(v, np.float64)
    f = np.asarray(f, np.int64)
    body_v = np.asarray(body_v, np.float64)
    q = TriangleMeshQuery(body_v, body_f)
    sd, _ = q.signed_distance(v)
    inside = int((sd < 0).sum())
    depth = float(max(0.0, -sd.min()))
    if sd.min() >= clearance:
        return v.copy(), PlacementReport("none", 0.0, 0, 0, float(sd.min()), seconds=time.perf_counter() - t0)
    if depth <= fast_path_depth:
        out = push_out_of_body(v, q, clearance)
        rep = PlacementReport("push_out", depth, inside, 0, 0.0)
    else:
        out, rep = _grow(v, f, body_v, body_f, bone_heads, parents, clearance, material, q, where)
        rep.depth_before, rep.inside_before = depth, inside
    sd1, _ = q.signed_distance(out)
    rep.inside_after = int((sd1 < 0).sum())
    rep.clearance_min_after = float(sd1.min())
    e, stretch, area = _ratios(v, out, f)
    rep.stretch_max, rep.stretch_min = float(stretch.max()), float(stretch.min())
    rep.area_ratio_min = float(area.min())
    flipped = (mesh_ops.face_normals(v, f) * mesh_ops.face_normals(out, f)).sum(1) < 0
    rep.inverted_faces = int(flipped.sum())
    rep.seconds = time.perf_counter() - t0
    if check:
        if rep.stretch_max > MAX_GRADE:
            i = int(stretch.argmax())
            raise MeshError(f"{where}: placing it on the body stretched edge ({e[i, 0]}, {e[i, 1]}) by "
                            f"x{rep.stretch_max:.2f} (at most x{MAX_GRADE} is graded): the garment is too small for "
                            f"this body; scale it up or cut it for this body")
        if rep.inverted_faces:
            i = int(np.flatnonzero(flipped)[0])
            raise MeshError(f"{where}: placing it on the body turned face {i} {f[i].tolist()} inside out "
                            f"({rep.inverted_faces} faces in all): the garment folds into the body there; align it "
                            f"better or give a finer mesh")
        if rep.area_ratio_min < MIN_AREA_RATIO:
            i = int(area.argmin())
            raise MeshError(f"{where}: placing it on the body shrank face {i} {f[i].tolist()} to "
                            f"{rep.area_ratio_min:.2f} of its area (at least {MIN_AREA_RATIO} is kept): the garment "
                            f"folds into the body there; align it better or give a finer mesh")
    return out, rep


def _grow(v, f, body_v, body_f, bone_heads, parents, clearance, material, q, where):
    from pica_ti.cloth.classical import ImplicitEulerStepper
    from pica_ti.cloth.garment import push_out_of_body
    from pica_ti.cloth.material import Material
    from pica_ti.cloth.model import BodyFrame, ClothModel, ClothState

    core = skeleton_core(body_v, bone_heads, parents)
    # the shrink scale: a vertex near body point b (core point c, |b - c| = r) at distance
    # |p - c| from the core is outside the shrunken body by the clearance when
    # s r <= |p - c| - clearance. (Signed distances against the shrunken body would be
    # simpler, but shrinking limbs towards their own bones folds it at the joints, and the
    # pseudo-normal sign is wrong on a folded mesh.)
    sd, res = q.signed_distance(v)
    near = sd < 2 * clearance
    tri = body_f[res["face"][near]]
    bary = res["bary"][near]
    c = np.einsum("nk,nkj->nj", bary, core[tri])
    r = np.linalg.norm(res["point"][near] - c, axis=1)
    # a vertex on the far side of its core point (through the bone) cannot be grown out
    dist = np.einsum("ij,ij->i", v[near] - c, (res["point"][near] - c) / np.maximum(r, 1e-9)[:, None])
    s_need = (dist - clearance) / np.maximum(r, 1e-9)
    s0 = float(np.clip(s_need.min() if len(s_need) else 1.0, 0.0, 1.0))
    if s0 < 0.05:
        i = int(np.flatnonzero(near)[int(s_need.argmin())])
        raise MeshError(f"{where}: vertex {i} lies {-sd[i] * 100:.1f} cm inside the body, beyond the skeleton: "
                        f"the garment does not go around this body there (align it, or scale it)")
    reach = float(np.linalg.norm(body_v - core, axis=1).max())
    stages = int(min(MAX_STAGES, max(4, math.ceil((1.0 - s0) * reach / STAGE_MOVE))))
    mat = material or Material()
    mat = Material(**{**asdict(mat), "friction": 0.0})
    model = ClothModel.from_mesh("placement", v, f, (), None, mat)
    # a stage need not converge (the next one starts where it stopped); the settle steps do
    grow = ImplicitEulerStepper(newton_iters=GROW_NEWTON, tol=1e-4, substeps=1, linear_solver="pcg",
                                first_pass_iters=None)
    settle = ImplicitEulerStepper(newton_iters=20, tol=1e-5, substeps=1, linear_solver="direct",
                                  first_pass_iters=None)
    eye = torch.eye(4, dtype=torch.float64)[None]
    dt = 1.0 / 30.0
    lift = np.zeros_like(v)
    lift[:, 1] = GRAVITY * dt  # cancels gravity at the start point of each step (module docstring)
    x = v.copy()
    scales = list(np.linspace(s0, 1.0, stages + 1)) + [1.0] * SETTLE_STEPS
    frames = [BodyFrame(core + s * (body_v - core), body_f, eye) for s in scales]
    for k in range(len(frames) - 1):
        stepper = grow if k < stages else settle
        x = stepper.step(model, ClothState(x, lift), frames[k], frames[k + 1], dt).x
    x = push_out_of_body(x, q, clearance)
    return x, PlacementReport("grow", 0.0, 0, 0, 0.0, start_scale=float(s0), stages=stages)
