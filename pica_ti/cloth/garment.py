"""Garments: templates generated or cut around a body, or loaded from a mesh file.

Every garment comes out remeshed to a target edge length, manifold with boundary, free of
degenerate triangles, outside the body by at least ``MIN_CLEARANCE`` in the rest pose,
with pinned vertices (where the body holds it) and skinning weights transferred from the
nearest point on the body surface (barycentric blend of that triangle's vertex weights).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pica_ti.body.rig import BodyModel, load_anny
from pica_ti.errors import MeshError, SceneError
from pica_ti.mesh.query import TriangleMeshQuery
from pica_ti.mesh import topology as mesh_ops
from pica_ti.mesh.remesh import remesh_isotropic
from pica_ti.cloth.material import Material  # noqa: F401  (garments carry one; re-exported)

MIN_CLEARANCE = 0.004  # m: rest-pose gap kept between cloth and body skin

TEMPLATES = ("skirt", "dress", "tshirt", "pants")


@dataclass
class Garment:
    """A garment in the body's rest pose.

    rest_vertices (N,3) float64 metres; faces (F,3) int64 outward-oriented; pinned (P,)
    int64 vertex indices that follow the body by skinning; skin_weights (N,J) float32.
    """

    name: str
    template: str
    rest_vertices: np.ndarray
    faces: np.ndarray
    pinned: np.ndarray
    skin_weights: np.ndarray
    material: Material = field(default_factory=Material)
    edge_length: float = 0.0
    #: what placing it on the body did (pica_ti.cloth.placement.PlacementReport), or None
    placement: object = None
    #: what reading its mesh file repaired (pica_ti.mesh.repair.RepairReport), or None
    repair: object = None
    #: an elastic waistband: (its loop's vertex indices (L,), rest-length factor < 1), or None
    band: tuple | None = None

    @property
    def num_vertices(self) -> int:
        return len(self.rest_vertices)


# ---------------------------------------------------------------- body sampling helpers
def _body_outline(v: np.ndarray, y: float, cx: float, cz: float, bins: int, slab: float = 0.03) -> np.ndarray:
    """Largest radial extent (bins,) of points ``v`` (M,3) within a slab at height ``y``."""
    sel = v[np.abs(v[:, 1] - y) < slab]
    r = np.full(bins, np.nan)
    if len(sel):
        ang = np.arctan2(sel[:, 2] - cz, sel[:, 0] - cx)
        rad = np.hypot(sel[:, 0] - cx, sel[:, 2] - cz)
        k = ((ang + np.pi) / (2 * np.pi) * bins).astype(int) % bins
        np.fmax.at(r, k, rad)
    if np.isnan(r).all():
        return np.zeros(bins)
    good = ~np.isnan(r)
    idx = np.arange(bins)
    r = np.interp(idx, np.concatenate([idx[good] - bins, idx[good], idx[good] + bins]), np.tile(r[good], 3))
    # widen each bin's value to its neighbours: a sector is bounded by points just outside it too
    return np.maximum.reduce([np.roll(r, s) for s in (-1, 0, 1)])


def _grid_tube(rings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate rings (R,C,3) (top to bottom, closed around) into a tube."""
    R, C = rings.shape[:2]
    idx = np.arange(R * C).reshape(R, C)
    faces = []
    for r in range(R - 1):
        for c in range(C):
            a, b = idx[r, c], idx[r, (c + 1) % C]
            d, e = idx[r + 1, c], idx[r + 1, (c + 1) % C]
            if (r + c) % 2 == 0:
                faces += [[a, d, e], [a, e, b]]
            else:
                faces += [[a, d, b], [b, d, e]]
    return rings.reshape(-1, 3).astype(np.float64), np.asarray(faces, dtype=np.int64)


def _orient_outward(v: np.ndarray, f: np.ndarray, cx: float, cz: float) -> np.ndarray:
    n = mesh_ops.face_normals(v, f)
    c = v[f].mean(1)
    radial = np.stack([c[:, 0] - cx, np.zeros(len(c)), c[:, 2] - cz], 1)
    return f[:, ::-1].copy() if (n * radial).sum() < 0 else f


def push_out_of_body(v: np.ndarray, body: TriangleMeshQuery, clearance: float, iters: int = 12) -> np.ndarray:
    """Move vertices closer than ``clearance`` to the body (or inside it) out along the
    direction from their nearest body point (or the body normal when inside)."""
    v = v.copy()
    fn = mesh_ops.face_normals(body.v, body.f)
    for _ in range(iters):
        sd, res = body.signed_distance(v)
        bad = sd < clearance
        if not bad.any():
            break
        n = fn[res["face"][bad]]
        v[bad] = res["point"][bad] + n * clearance * 1.25
    return v


def _smooth(v: np.ndarray, f: np.ndarray, iters: int, lam: float = 0.5, fixed: np.ndarray | None = None) -> np.ndarray:
    e = mesh_ops.unique_edges(f)
    n = len(v)
    deg = np.bincount(e.ravel(), minlength=n).astype(np.float64)
    for _ in range(iters):
        acc = np.zeros_like(v)
        np.add.at(acc, e[:, 0], v[e[:, 1]])
        np.add.at(acc, e[:, 1], v[e[:, 0]])
        target = acc / np.maximum(deg, 1)[:, None]
        step = lam * (target - v)
        if fixed is not None:
            step[fixed] = 0
        v = v + step
    return v


def _winds_around(loop_xz: np.ndarray, axis_xz: np.ndarray) -> bool:
    """Whether the closed polyline loop_xz (L,2) winds around the point axis_xz (2,)."""
    d = loop_xz - axis_xz
    ang = np.arctan2(d[:, 1], d[:, 0])
    turn = np.diff(np.concatenate([ang, ang[:1]]))
    turn = (turn + np.pi) % (2 * np.pi) - np.pi
    return abs(turn.sum()) > np.pi  # +-2 pi around it, 0 beside it


#: m: a loop chosen by ``pins: top`` may rise and fall by at most this much (a waistband or
#: collar is level; a loop that also runs round an armhole is not)
TOP_LOOP_MAX_SPAN = 0.2


def top_loop(v: np.ndarray, f: np.ndarray, body: BodyModel | None, where: str) -> np.ndarray:
    """The vertex indices (L,) of the boundary loop ``pins: top`` pins: the highest (by mean
    height) of the loops that go around the body's vertical axis (a waistband or collar;
    sleeve and trouser hems go around a limb beside it); with no body, or when no loop goes
    around it, the highest loop. MeshError naming ``where`` when there is no boundary, or
    when the chosen loop rises and falls by more than TOP_LOOP_MAX_SPAN (a collar merged
    with the armholes: pin by index, or ``pins: none``)."""
    loops = mesh_ops.boundary_loops(f)
    if not loops:
        raise MeshError(f"{where}: garment has no boundary, so no waistband or collar to pin")
    around = loops
    if body is not None:
        bv = body.rest_vertices.numpy().astype(np.float64)
        try:
            core = bv[body.part_mask("torso", "pelvis").numpy()]
        except (AttributeError, ValueError, IndexError):
            core = bv
        axis = (core if len(core) else bv)[:, [0, 2]].mean(0)
        around = [L for L in loops if _winds_around(v[L][:, [0, 2]], axis)] or loops
    best = max(around, key=lambda L: v[L, 1].mean())
    span = float(np.ptp(v[best, 1]))
    if span > TOP_LOOP_MAX_SPAN:
        raise MeshError(f"{where}: pins: top found the boundary loop of vertex {int(best[0])} ({len(best)} vertices), "
                        f"but it rises and falls by {100 * span:.0f} cm (a waistband or collar is level, at most "
                        f"{100 * TOP_LOOP_MAX_SPAN:.0f} cm): give the pins by index, or pins: none")
    return best


# ---------------------------------------------------------------- templates
def _tube_garment(body: BodyModel, p: dict, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Skirt or dress: an open tube from the waist down, flaring to the hem."""
    v = body.rest_vertices.numpy().astype(np.float64)
    H = body.height
    legs = body.part_mask("torso", "pelvis", "upperleg_l", "upperleg_r", "lowerleg_l", "lowerleg_r").numpy()
    core = v[legs]
    waist_y = p["waist"] * H
    near = core[np.abs(core[:, 1] - waist_y) < 0.03]
    cx, cz = 0.0, float(near[:, 2].mean())
    L = p["edge_length"]
    bins = 72
    length = p["length"]
    rows = max(3, int(math.ceil(length / (L * math.sqrt(3) / 2))) + 1)
    r_w = _body_outline(core, waist_y, cx, cz, bins) + p["ease"]
    hem_extra = p["flare"]
    ys = waist_y - np.linspace(0.0, length, rows)
    radii = np.empty((rows, bins))
    for i, y in enumerate(ys):
        s = (waist_y - y) / length
        r = r_w + hem_extra * s ** 1.5
        rb = _body_outline(core, y, cx, cz, bins) + p["ease"]
        radii[i] = np.maximum(r, rb)
        if i:
            radii[i] = np.maximum(radii[i], radii[i - 1])  # hangs: never narrower below
    # columns from the mean hem circumference; remeshing evens out the waist
    cols = max(12, int(math.ceil(2 * math.pi * radii[-1].mean() / L)))
    theta = np.linspace(-math.pi, math.pi, cols, endpoint=False) + math.pi / cols
    ang_bins = -math.pi + (np.arange(bins) + 0.5) * 2 * math.pi / bins
    rings = np.empty((rows, cols, 3))
    for i in range(rows):
        r = np.interp(theta, ang_bins, radii[i], period=2 * math.pi)
        rings[i, :, 0] = cx + r * np.cos(theta)
        rings[i, :, 1] = ys[i]
        rings[i, :, 2] = cz + r * np.sin(theta)
    gv, gf = _grid_tube(rings)
    gf = _orient_outward(gv, gf, cx, cz)
    return gv, gf


def _cut_garment(body: BodyModel, p: dict, kind: str, where: str, phenotype: dict) -> tuple[np.ndarray, np.ndarray]:
    """T-shirt or pants: the body's part region cut from the fine Anny mesh, offset outward."""
    fine = load_anny(phenotype, topology="notoes", where=where)
    v = fine.rest_vertices.numpy().astype(np.float64)
    f = fine.faces.numpy()
    H = fine.height
    y = v[:, 1]
    if kind == "tshirt":
        keep = fine.part_mask("torso", "pelvis", "upperarm_l", "upperarm_r").numpy()
        keep &= y > p["hem"] * H
        for side in ("L", "R"):
            sh = fine.bone_heads[fine.bone(f"upperarm01.{side}")].numpy()
            arm = fine.part_mask(f"upperarm_{side.lower()}").numpy()
            keep &= ~(arm & (np.linalg.norm(v - sh, axis=1) > p["sleeve"]))
    else:
        keep = fine.part_mask("torso", "pelvis", "upperleg_l", "upperleg_r", "lowerleg_l", "lowerleg_r").numpy()
        keep &= (y < p["waist"] * H) & (y > p["hem"] * H)
    fkeep = keep[f].all(1)
    if fkeep.sum() < 10:
        raise MeshError(f"{where}: the {kind} region of the body is empty; check the template parameters")
    sv, sf, _ = mesh_ops.clean_submesh(v, f[fkeep], where=where)
    n = mesh_ops.vertex_normals(sv, sf)
    sv = sv + n * p["ease"]
    sv = _smooth(sv, sf, iters=10, lam=0.5)
    # smoothing pulls concave parts (the crotch, the armpits) into the body. The cut follows this
    # very body's surface, so projecting those vertices back out is local here (neighbours go
    # to neighbouring body points), and it leaves the slack that a tight crotch needs in a
    # stride: the growth placement instead re-rests the crotch taut, and walking then
    # stretched hard/inside_5mm's pants to 1.66 (limit 1.5)
    q = TriangleMeshQuery(v, f)
    sv = push_out_of_body(sv, q, MIN_CLEARANCE)
    return sv, sf


TEMPLATE_DEFAULTS = {
    # waist/hem: fractions of body height; length, flare, ease, sleeve, edge_length: metres
    "skirt": dict(waist=0.60, length=0.45, flare=0.16, ease=0.02, edge_length=0.03),
    "dress": dict(waist=0.60, length=0.80, flare=0.30, ease=0.02, edge_length=0.03),
    "tshirt": dict(hem=0.52, sleeve=0.18, ease=0.015, edge_length=0.03),
    "pants": dict(waist=0.60, hem=0.09, ease=0.015, edge_length=0.03),
}


def template_params(template: str, params: dict | None, where: str) -> dict:
    """Defaults of ``template`` overridden by ``params``, validated (positive numbers)."""
    if template not in TEMPLATES:
        raise SceneError(f"{where}: unknown garment template {template!r} (expected one of {', '.join(TEMPLATES)})")
    out = dict(TEMPLATE_DEFAULTS[template])
    for k, val in (params or {}).items():
        if k not in out:
            raise SceneError(f"{where}.params: unknown key {k!r} for template {template!r} "
                             f"(expected one of {', '.join(out)})")
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
            raise SceneError(f"{where}.params.{k}: expected a positive number, got {val!r}")
        if k == "ease" and template in ("tshirt", "pants"):
            # a cut garment may start inside the body (a hard case); it is pushed out before
            # the first step
            if not -0.02 <= val <= 0.1:
                raise SceneError(f"{where}.params.ease: expected a number in [-0.02, 0.1] m, got {val!r}")
        elif val <= 0:
            raise SceneError(f"{where}.params.{k}: expected a positive number, got {val!r}")
        out[k] = float(val)
    if out["edge_length"] < 0.005:
        raise SceneError(f"{where}.params.edge_length: {out['edge_length']} m is below the 0.005 m minimum")
    for k in ("waist", "hem"):
        if k in out and out[k] >= 1:
            raise SceneError(f"{where}.params.{k}: a fraction of body height below 1, got {out[k]}")
    return out


def transfer_weights(points: np.ndarray, body: BodyModel) -> np.ndarray:
    """Skinning weights (N,J) for ``points`` (N,3) from their nearest body surface points."""
    q = TriangleMeshQuery(body.rest_vertices.numpy(), body.faces.numpy())
    res = q.closest(points)
    w = body.weights.numpy().astype(np.float64)
    tri = body.faces.numpy()[res["face"]]
    out = np.einsum("nk,nkj->nj", res["bary"], w[tri])
    return (out / out.sum(1, keepdims=True)).astype(np.float32)


PIN_MODES = ("top", "none")


def finish_garment(name: str, template: str, v: np.ndarray, f: np.ndarray, body: BodyModel,
                   material: Material, edge_length: float | None, pins, where: str,
                   vertex_map: np.ndarray | None = None, elastic: float | None = None) -> Garment:
    """Remesh (when ``edge_length``), place it outside the body
    (:func:`pica_ti.cloth.placement.place_on_body`; the placed mesh is its rest shape),
    pick pins, transfer weights. pins: "top" (:func:`top_loop`), "none" (held by contact
    and friction alone) or vertex indices into the given mesh (through ``vertex_map``,
    input index -> mesh index, when the mesh was repaired). ``elastic``: the top loop
    becomes an elastic waistband whose rest length is this fraction (< 1) of its placed
    length (see ClothModel.from_garment)."""
    from pica_ti.cloth.placement import place_on_body

    mesh_ops.validate_mesh(v, f, where=where)
    if edge_length:
        v, f = remesh_isotropic(v, f, edge_length, where=where)
    v, report = place_on_body(v, f, body.rest_vertices.numpy(), body.faces.numpy(), body.bone_heads.numpy(),
                              body.parents.numpy(), MIN_CLEARANCE, material, where=where)
    mesh_ops.validate_mesh(v, f, where=where)
    if isinstance(pins, str):
        if pins not in PIN_MODES:
            raise SceneError(f"{where}.pins: expected 'top', 'none' or a list of vertex indices, got {pins!r}")
        pinned = top_loop(v, f, body, where) if pins == "top" else np.zeros(0, np.int64)
    elif pins is None:
        pinned = top_loop(v, f, body, where)
    else:
        given = np.asarray(pins, dtype=np.int64).reshape(-1)
        n_in = len(v) if vertex_map is None else len(vertex_map)
        bad = np.nonzero((given < 0) | (given >= n_in))[0]
        if len(bad):
            raise SceneError(f"{where}.pins[{bad[0]}] = {given[bad[0]]} is not a vertex index in [0, {n_in})")
        pinned = given if vertex_map is None else vertex_map[given]
        gone = np.nonzero(pinned < 0)[0]
        if len(gone):
            raise SceneError(f"{where}.pins[{gone[0]}] = {given[gone[0]]}: that vertex was dropped by the mesh repair "
                             f"(unreferenced)")
    band = None
    if elastic is not None:
        if not (isinstance(elastic, (int, float)) and 0.5 <= elastic < 1.0):
            raise SceneError(f"{where}.waistband.elastic: expected a rest-length factor in [0.5, 1), got {elastic!r}")
        band = (top_loop(v, f, body, where), float(elastic))
    w = transfer_weights(v, body)
    return Garment(name, template, v, f, np.unique(pinned), w, material, edge_length or 0.0, report, band=band)


def make_template(template: str, body: BodyModel, params: dict | None = None, material: Material | None = None,
                  name: str | None = None, phenotype: dict | None = None, where: str | None = None,
                  pins: str = "top", elastic: float | None = None) -> Garment:
    """Build garment ``template`` (one of TEMPLATES) around ``body``, pinned at its top loop
    (``pins="top"``) or held by contact alone (``pins="none"``), optionally with an elastic
    waistband (``elastic``: see :func:`finish_garment`).

    ``phenotype`` is the Anny phenotype of the body, used to cut t-shirts and pants from the
    fine Anny mesh of the same person. Parameters: see TEMPLATE_DEFAULTS.
    """
    where = where or f"garment {name or template!r}"
    p = template_params(template, params, where)
    if template in ("skirt", "dress"):
        v, f = _tube_garment(body, p, where)
    else:
        v, f = _cut_garment(body, p, template, where, phenotype or {})
    return finish_garment(name or template, template, v, f, body, material or Material(), p["edge_length"],
                          pins, where, elastic=elastic)


def unpose_garment(v: np.ndarray, body: BodyModel, pose: str, where: str) -> np.ndarray:
    """Vertices (N,3) m of a garment authored on ``body`` in the static pose ``pose``
    (pica_ti.body.motion.STATIC_POSES) carried back to the body's rest pose: skinning weights
    from the nearest point on the posed body, then the inverse of the blended transform."""
    import torch

    from pica_ti.body.motion import MotionError, static_pose
    from pica_ti.body.rig import linear_blend_skinning

    if pose == "rest":
        return v
    try:
        rot = static_pose(pose, body.bone_names, body.bone_heads.numpy())
    except MotionError as e:
        raise SceneError(f"{where}: {e}") from None
    with torch.no_grad():
        G = body.transforms(torch.from_numpy(rot)[None].double())[0]
        posed = linear_blend_skinning(body.rest_vertices.double(), body.weights.double(), G[None])[0].numpy()
    q = TriangleMeshQuery(posed, body.faces.numpy())
    res = q.closest(v)
    w = np.einsum("nk,nkj->nj", res["bary"], body.weights.numpy().astype(np.float64)[body.faces.numpy()[res["face"]]])
    w /= w.sum(1, keepdims=True)
    A = np.einsum("nj,jab->nab", w, G.numpy())
    vh = np.concatenate([v, np.ones((len(v), 1))], 1)
    return np.einsum("nab,nb->na", np.linalg.inv(A), vh)[:, :3]


def load_garment_mesh(path: str | Path, body: BodyModel, pins, material: Material | None = None,
                      name: str | None = None, edge_length: float | None = None, where: str | None = None,
                      units="m", up: str = "y", pose: str = "rest", elastic: float | None = None) -> Garment:
    """A garment from a mesh file (OBJ, PLY, STL, OFF, glTF/GLB) in the body's rest pose,
    read and repaired by :func:`pica_ti.mesh.repair.read_mesh` (``units`` "m", "cm", "mm",
    "in" or metres per unit; ``up`` the file's up axis), optionally remeshed to
    ``edge_length``, carried to the rest pose from the static ``pose`` it was authored in
    (:func:`unpose_garment`), then placed outside the body (:func:`finish_garment`). ``pins``: vertex
    indices of the file, "top" (:func:`top_loop`) or "none". The repair report is kept in
    ``Garment.repair``."""
    from pica_ti.mesh.repair import read_mesh

    path = Path(path)
    where = where or str(path)
    # a scene's garment is named by its key path; the mesh file is named too
    v, f, report = read_mesh(path, units=units, up=up, where=where if str(path) in where else f"{where}: {path}")
    v = unpose_garment(v, body, pose, where)
    g = finish_garment(name or path.stem, "mesh", v, f, body, material or Material(), edge_length, pins, where,
                       vertex_map=report.vertex_map, elastic=elastic)
    g.repair = report
    return g
