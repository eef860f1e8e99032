"""Reading triangle meshes from asset files and repairing the usual defects of such files.

:func:`read_mesh` reads .obj/.ply/.stl/.off/.glb/.gltf with trimesh, converts units to metres
and the up axis to +y, and calls :func:`repair_mesh`, which fixes what can be fixed without
guessing (duplicate vertices, degenerate and repeated faces, stray vertices, inconsistent
winding, bowtie vertices) and raises :class:`~pica_ti.errors.MeshError` on what cannot
(non-finite coordinates used by a face, non-manifold edges, non-orientable surfaces).  The
result passes :func:`pica_ti.mesh.topology.validate_mesh`; a :class:`RepairReport` says what was
changed and maps input vertex/face indices to output ones (pins given by index in the file).

Decisions
---------
* Input numbering.  "Input" is the vertex list as read.  For OBJ, trimesh's default loader
  drops unreferenced vertices and splits vertices along UV/normal seams even with
  ``process=False``, which would renumber the file; ``maintain_order=True`` (with materials
  skipped) keeps the file's ``v`` numbering, so a vertex index in an .obj file is an index into
  ``RepairReport.vertex_map``.  (trimesh still leaves out unreferenced vertices after the last
  referenced one when faces carry ``vt``/``vn`` indices; ``vertex_map`` is then shorter than the
  file's vertex count.)  PLY and OFF keep their numbering.  STL stores separate corners per
  triangle, so its numbering means nothing.  Polygons are split into triangles by trimesh;
  ``face_map`` indexes those triangles.
* Several meshes in one file (a glTF scene, an OBJ with several materials or objects) are
  concatenated into one mesh, with each instance's node transform applied, in the order trimesh
  lists the instances (``RepairReport.parts`` counts them).  Separate pieces stay separate
  components unless their vertices coincide within ``merge_tol``.  For OBJ the pieces share the
  file's vertex list, so they are joined on it and the file numbering is kept.  Point and line
  primitives are ignored; a file with no triangles is a MeshError.
* Up axis.  The result is y-up.  Each supported up axis has one fixed proper rotation
  (determinant +1, so windings and normals keep their sense), chosen to leave z (the body's
  forward) alone where possible:

  ====== ========================== =============================
  up     rotation                   (x, y, z) ->
  ====== ========================== =============================
  y      identity                   (x, y, z)
  -y     180 deg about z            (-x, -y, z)
  z      -90 deg about x            (x, z, -y)   (Blender: its -y front becomes +z)
  -z     +90 deg about x            (x, -z, y)
  x      +90 deg about z            (-y, x, z)
  -x     -90 deg about z            (y, -x, z)
  ====== ========================== =============================

* Merging is single-linkage: vertices at most ``merge_tol`` apart are joined transitively (union
  find via connected components of the close-pair graph) and every cluster is represented by
  its lowest input index, whose position is kept (no averaging, so untouched vertices keep
  their exact coordinates).  Only vertices used by a face are merged; unreferenced vertices are
  dropped, never merged into the mesh.
* Orientation is made consistent per edge-connected component by solving the flip/no-flip
  constraints of all shared edges at once (connected components of the orientation double
  cover, equivalent to a BFS); in each component the larger class of faces keeps its winding
  (ties: the class of the component's lowest-index face).  Which side is "outward" is the
  caller's business.
* Bowtie vertices (one vertex shared by face fans that touch only at that vertex; merging
  panels whose corners coincide makes them) are split: the fan holding the vertex's
  lowest-index corner keeps the vertex (``vertex_map`` points there), each other fan gets a
  copy appended after the other vertices.  This only separates topology; positions are
  unchanged.
* Counts are exclusive, so ``n_output_vertices == n_input_vertices - merged_vertices -
  dropped_nonfinite_vertices - dropped_unreferenced_vertices + split_vertices`` and
  ``n_output_faces == n_input_faces - dropped_degenerate_faces - dropped_duplicate_faces``.

Plain numpy/scipy except for reading files (trimesh).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from numbers import Real
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pica_ti.errors import MeshError, SceneError
from pica_ti.mesh.topology import corner_fans, edge_keys, validate_mesh

__all__ = ["RepairReport", "read_mesh", "repair_mesh", "MESH_SUFFIXES", "UNITS", "UP_ROTATIONS"]

#: file suffixes :func:`read_mesh` reads
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")

#: metres per unit
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}

#: the proper rotation (3, 3) taking each up axis to +y (see the module docstring)
UP_ROTATIONS = {
    "y": np.eye(3),
    "-y": np.array([[-1.0, 0, 0], [0, -1, 0], [0, 0, 1]]),
    "z": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
    "-z": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
    "x": np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]),
    "-x": np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]]),
}


def _count(n: int, singular: str, plural: str | None = None) -> str:
    return f"{n} {singular}" if n == 1 else f"{n} {plural or singular + 's'}"


@dataclass
class RepairReport:
    """What :func:`repair_mesh` (and :func:`read_mesh`) changed.

    Counts are exclusive (each dropped input vertex or face is counted once).
    ``vertex_map`` (N_in,) int64: output vertex of every input vertex (merged duplicates map
    to their cluster's vertex; dropped vertices -1).  ``face_map`` (F_in,) int64: output face of
    every input face, -1 for dropped (degenerate or duplicate) faces; a flipped face keeps its
    index.  ``scale`` (metres per input unit) and ``up`` / ``rotation`` (3, 3) are the
    conversion :func:`read_mesh` applied before repairing (output = rotation @ (scale * input)).
    """

    where: str
    n_input_vertices: int = 0
    n_input_faces: int = 0
    n_output_vertices: int = 0
    n_output_faces: int = 0
    merged_vertices: int = 0
    dropped_nonfinite_vertices: int = 0
    dropped_unreferenced_vertices: int = 0
    dropped_degenerate_faces: int = 0
    dropped_duplicate_faces: int = 0
    flipped_faces: int = 0
    bowtie_vertices: int = 0
    split_vertices: int = 0
    merge_tol: float = 1e-6
    min_area: float = 1e-12
    vertex_map: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    face_map: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    scale: float = 1.0
    up: str = "y"
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3), repr=False)
    parts: int = 1

    _COUNTS = ("merged_vertices", "dropped_nonfinite_vertices", "dropped_unreferenced_vertices",
               "dropped_degenerate_faces", "dropped_duplicate_faces", "flipped_faces",
               "split_vertices")

    def changed(self) -> bool:
        """True when the mesh itself was repaired (unit/axis conversion does not count)."""
        return any(getattr(self, k) for k in self._COUNTS)

    def summary(self) -> str:
        """One human-readable line: the repairs made, or ``"no repairs"``; then the conversion."""
        parts = []
        if self.merged_vertices:
            parts.append(f"merged {_count(self.merged_vertices, 'duplicate vertex', 'duplicate vertices')} "
                         f"(within {self.merge_tol:g} m)")
        if self.dropped_degenerate_faces:
            parts.append(f"dropped {_count(self.dropped_degenerate_faces, 'degenerate face')} "
                         f"(zero area or a repeated vertex)")
        if self.dropped_duplicate_faces:
            parts.append(f"dropped {_count(self.dropped_duplicate_faces, 'duplicate face')}")
        if self.flipped_faces:
            parts.append(f"flipped {_count(self.flipped_faces, 'face')} to a consistent orientation")
        if self.dropped_unreferenced_vertices:
            parts.append(f"dropped {_count(self.dropped_unreferenced_vertices, 'unreferenced vertex', 'unreferenced vertices')}")
        if self.dropped_nonfinite_vertices:
            parts.append(f"dropped {_count(self.dropped_nonfinite_vertices, 'unreferenced non-finite vertex', 'unreferenced non-finite vertices')}")
        if self.split_vertices:
            parts.append(f"split {_count(self.bowtie_vertices, 'bowtie vertex', 'bowtie vertices')} "
                         f"({_count(self.split_vertices, 'copy', 'copies')} added)")
        line = ", ".join(parts) if parts else "no repairs"
        conv = []
        if self.scale != 1.0:
            conv.append(f"scaled by {self.scale:g} to metres")
        if self.up != "y":
            conv.append(f"rotated {self.up}-up to y-up")
        if self.parts > 1:
            conv.append(f"joined {self.parts} meshes")
        return line + ("; " + ", ".join(conv) if conv else "")

    def to_json(self, include_maps: bool = False) -> dict:
        """The report as JSON-ready Python types (maps as lists only when ``include_maps``)."""
        out = {k: getattr(self, k) for k in (
            "where", "n_input_vertices", "n_input_faces", "n_output_vertices", "n_output_faces",
            "merged_vertices", "dropped_nonfinite_vertices", "dropped_unreferenced_vertices",
            "dropped_degenerate_faces", "dropped_duplicate_faces", "flipped_faces",
            "bowtie_vertices", "split_vertices", "parts", "up")}
        out = {k: (int(v) if isinstance(v, (int, np.integer)) else v) for k, v in out.items()}
        out.update(merge_tol=float(self.merge_tol), min_area=float(self.min_area),
                   scale=float(self.scale), rotation=np.asarray(self.rotation).tolist(),
                   changed=self.changed(), summary=self.summary())
        if include_maps:
            out["vertex_map"] = np.asarray(self.vertex_map).tolist()
            out["face_map"] = np.asarray(self.face_map).tolist()
        return out


# ----------------------------------------------------------------------------
# repair
# ----------------------------------------------------------------------------

def _merge_clusters(p: np.ndarray, tol: float) -> np.ndarray:
    """Cluster representative (lowest index) of every point of p (M, 3) under single linkage
    (points at distance <= tol are joined, transitively)."""
    m = p.shape[0]
    # exact copies first (STL corners, glTF seams): a sort is ~5x cheaper than the tree on them
    o = np.lexsort((p[:, 2], p[:, 1], p[:, 0]))
    ps = p[o]
    new = np.ones(m, dtype=bool)
    new[1:] = (ps[1:] != ps[:-1]).any(axis=1)
    grp = np.empty(m, dtype=np.int64)
    grp[o] = np.cumsum(new) - 1
    u = ps[new]
    lab = np.arange(u.shape[0])
    if tol > 0 and u.shape[0] > 1:
        pairs = cKDTree(u).query_pairs(tol, output_type="ndarray")
        if pairs.shape[0]:
            g = coo_matrix((np.ones(pairs.shape[0], dtype=np.int8), (pairs[:, 0], pairs[:, 1])),
                           shape=(u.shape[0], u.shape[0]))
            _, lab = connected_components(g, directed=False)
    lab = lab[grp]
    # the lowest member index represents a cluster, whatever order the labels come in
    rep_of_label = np.full(lab.max() + 1, m, dtype=np.int64)
    np.minimum.at(rep_of_label, lab, np.arange(m))
    return rep_of_label[lab]


def _orientation_flips(f: np.ndarray, where: str, face_id: np.ndarray) -> np.ndarray:
    """Faces (bool (F,)) to flip so every interior edge is traversed in opposite directions.

    f (F, 3) must have no edge used by more than 2 faces.  face_id (F,) names faces in errors.
    """
    nf = f.shape[0]
    u, _, key, _ = edge_keys(f)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = ks[1:] == ks[:-1]
    h1, h2 = order[:-1][same], order[1:][same]
    fa, fb = h1 // 3, h2 // 3
    inc = (u[h1] == u[h2]).astype(np.int64)  # same direction: exactly one of the two must flip
    # double cover: node f = "f as is", node f + nf = "f flipped"; a shared edge links the
    # states that agree, so each orientable component splits into two mirror halves
    r = np.concatenate([fa, fa + nf])
    c = np.concatenate([fb + nf * inc, fb + nf * (1 - inc)])
    g = coo_matrix((np.ones(r.size, dtype=np.int8), (r, c)), shape=(2 * nf, 2 * nf))
    _, lab = connected_components(g, directed=False)
    l0, l1 = lab[:nf], lab[nf:]
    bad = l0 == l1
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise MeshError(f"{where}: the surface containing input face {int(face_id[i])} is not "
                        f"orientable (a Moebius-like strip: no consistent winding exists); "
                        f"expected an orientable surface")
    comp = np.minimum(l0, l1)
    as_is = l0 == comp  # class of every face within its component
    n_comp = lab.max() + 1
    n_all = np.bincount(comp, minlength=n_comp)
    n_as_is = np.bincount(comp, weights=as_is, minlength=n_comp)
    _, first = np.unique(comp, return_index=True)  # lowest face index of every component
    first_of = np.zeros(n_comp, dtype=np.int64)
    first_of[comp[first]] = first
    keep_as_is = (2 * n_as_is > n_all) | ((2 * n_as_is == n_all) & as_is[first_of])
    return as_is != keep_as_is[comp]


def _split_bowties(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Give every extra face fan at a non-manifold vertex its own copy of the vertex.

    Returns (v', f', number of bowtie vertices, number of copies added).
    """
    labels, cv, label_vertex = corner_fans(f)
    nl = label_vertex.size
    nv = v.shape[0]
    fans = np.bincount(label_vertex, minlength=nv)
    if not (fans > 1).any():
        return v, f, 0, 0
    # the fan holding a vertex's lowest-index corner keeps the vertex
    first_corner = np.full(nv, cv.size, dtype=np.int64)
    np.minimum.at(first_corner, cv, np.arange(cv.size))
    min_corner = np.full(nl, cv.size, dtype=np.int64)
    np.minimum.at(min_corner, labels, np.arange(cv.size))
    keeper = np.zeros(nl, dtype=bool)
    keeper[labels[first_corner[fans > 0]]] = True
    extra = np.flatnonzero(~keeper)
    extra = extra[np.argsort(min_corner[extra], kind="stable")]  # deterministic copy order
    new_index = np.full(nl, -1, dtype=np.int64)
    new_index[extra] = nv + np.arange(extra.size)
    corner_new = new_index[labels]
    cv2 = np.where(corner_new >= 0, corner_new, cv)
    v2 = np.concatenate([v, v[label_vertex[extra]]], axis=0)
    return v2, cv2.reshape(-1, 3), int((fans > 1).sum()), int(extra.size)


def repair_mesh(vertices, faces, where: str, merge_tol: float = 1e-6, min_area: float = 1e-12
                ) -> tuple[np.ndarray, np.ndarray, RepairReport]:
    """Repair a triangle mesh into one that passes :func:`~pica_ti.mesh.topology.validate_mesh`.

    vertices: (N, 3) real array, metres; faces: (F, 3) integer array of vertex indices.
    merge_tol: metres (absolute); vertices at most this far apart are merged.  min_area: m^2;
    faces with less area are dropped.  Returns (V (N', 3) float64 metres, F (F', 3) int64,
    :class:`RepairReport`).  Output vertices keep the input order (dropped ones left out) with
    bowtie copies appended; output faces keep the input order.

    Fixed: unreferenced vertices (also non-finite ones), duplicate vertices, faces repeating a
    vertex, faces of area < min_area, duplicate faces (same three vertices, either winding),
    inconsistent winding, bowtie vertices.  MeshError (message starting with ``where``) for:
    bad shapes/dtypes/indices, a non-finite vertex used by a face (named by input index), an
    edge used by more than 2 faces (named by input vertex and face indices), a non-orientable
    surface, nothing left.
    """
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshError(f"{where}: vertices have shape {v.shape}; expected (N, 3)")
    if not (np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)):
        raise MeshError(f"{where}: vertices have dtype {v.dtype}; expected real numbers")
    if f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(f"{where}: faces have shape {f.shape}; expected (F, 3) triangles")
    if not np.issubdtype(f.dtype, np.integer):
        raise MeshError(f"{where}: faces have dtype {f.dtype}; expected integer vertex indices")
    if f.shape[0] == 0:
        raise MeshError(f"{where}: mesh has 0 faces; expected at least 1 triangle")
    if not (isinstance(merge_tol, Real) and math.isfinite(merge_tol) and merge_tol >= 0):
        raise SceneError(f"{where}: merge_tol is {merge_tol!r}; expected a distance >= 0 in metres")
    if not (isinstance(min_area, Real) and math.isfinite(min_area) and min_area >= 0):
        raise SceneError(f"{where}: min_area is {min_area!r}; expected an area >= 0 in m^2")
    v = v.astype(np.float64)
    f = f.astype(np.int64)
    n_in, f_in = v.shape[0], f.shape[0]
    out_of_range = (f < 0) | (f >= n_in)
    if out_of_range.any():
        i = int(np.flatnonzero(out_of_range.any(axis=1))[0])
        raise MeshError(f"{where}: face {i} has vertex indices {f[i].tolist()} out of range; "
                        f"expected 0 <= index < {n_in}")
    rep = RepairReport(where=where, n_input_vertices=n_in, n_input_faces=f_in,
                       merge_tol=float(merge_tol), min_area=float(min_area))
    referenced = np.zeros(n_in, dtype=bool)
    referenced[f.ravel()] = True
    finite = np.isfinite(v).all(axis=1)
    bad = referenced & ~finite
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        j = int(np.flatnonzero((f == i).any(axis=1))[0])
        raise MeshError(f"{where}: vertex {i} has non-finite coordinates {v[i].tolist()} and is "
                        f"used by face {j}; expected finite coordinates (a NaN/inf vertex that "
                        f"a face uses cannot be repaired)")
    rep.dropped_nonfinite_vertices = int((~finite).sum())

    # merge: faces are rewritten in terms of each cluster's lowest input index, so until the
    # final compaction every index below is still an input index (errors can name them)
    used = np.flatnonzero(referenced)
    cluster = np.arange(n_in)
    cluster[used] = used[_merge_clusters(v[used], float(merge_tol))]
    rep.merged_vertices = int((cluster[used] != used).sum())
    fm = cluster[f]

    keep = np.ones(f_in, dtype=bool)
    repeats = (fm[:, 0] == fm[:, 1]) | (fm[:, 1] == fm[:, 2]) | (fm[:, 2] == fm[:, 0])
    a = v[fm[:, 0]]
    area = 0.5 * np.linalg.norm(np.cross(v[fm[:, 1]] - a, v[fm[:, 2]] - a), axis=1)
    keep &= ~repeats & (area >= min_area)
    rep.dropped_degenerate_faces = int(f_in - keep.sum())

    kept = np.flatnonzero(keep)
    s = np.sort(fm[kept], axis=1)
    order = np.lexsort((kept, s[:, 2], s[:, 1], s[:, 0]))  # ties: lowest face index first
    ss = s[order]
    dup = (ss[1:] == ss[:-1]).all(axis=1)
    keep[kept[order[1:][dup]]] = False
    rep.dropped_duplicate_faces = int(dup.sum())

    kept = np.flatnonzero(keep)
    if kept.size == 0:
        raise MeshError(f"{where}: no faces left after dropping {rep.dropped_degenerate_faces} "
                        f"degenerate and {rep.dropped_duplicate_faces} duplicate faces; expected "
                        f"at least one triangle of area >= {min_area:g} m^2")
    fk = fm[kept]

    _, _, key, n = edge_keys(fk)
    uk, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    over = cnt > 2
    if over.any():
        j = int(np.flatnonzero(over)[0])
        ea, eb = int(uk[j] // n), int(uk[j] % n)
        users = kept[np.flatnonzero(inv == j) // 3].tolist()
        users = str(users[:8])[:-1] + ", ...]" if len(users) > 8 else str(users)
        hint = (f" (after merging vertices within {merge_tol:g} m; a smaller merge_tol "
                f"keeps coincident panels apart)" if rep.merged_vertices else "")
        raise MeshError(f"{where}: edge between input vertices {ea} and {eb} is used by "
                        f"{int(cnt[j])} faces (input faces {users}){hint}; expected at most 2 "
                        f"(a non-manifold edge, e.g. three panels sewn along one seam or an "
                        f"internal wall)")

    flip = _orientation_flips(fk, where, kept)
    fk[flip] = fk[flip][:, [0, 2, 1]]
    rep.flipped_faces = int(flip.sum())

    used_after = np.zeros(n_in, dtype=bool)
    used_after[fk.ravel()] = True
    new_of_old = np.full(n_in, -1, dtype=np.int64)
    new_of_old[used_after] = np.arange(int(used_after.sum()))
    rep.dropped_unreferenced_vertices = int(
        n_in - rep.dropped_nonfinite_vertices - rep.merged_vertices - used_after.sum())
    v_out = v[used_after]
    f_out = new_of_old[fk]
    vertex_map = np.where(finite, new_of_old[cluster], -1)

    v_out, f_out, rep.bowtie_vertices, rep.split_vertices = _split_bowties(v_out, f_out)

    face_map = np.full(f_in, -1, dtype=np.int64)
    face_map[kept] = np.arange(kept.size)
    rep.vertex_map = vertex_map.astype(np.int64)
    rep.face_map = face_map
    rep.n_output_vertices = int(v_out.shape[0])
    rep.n_output_faces = int(f_out.shape[0])
    validate_mesh(v_out, f_out, where, min_area)
    return v_out, f_out, rep


# ----------------------------------------------------------------------------
# reading
# ----------------------------------------------------------------------------

def _parse_units(units, where: str) -> float:
    if isinstance(units, str):
        key = units.strip().lower()
        if key in UNITS:
            return UNITS[key]
    elif isinstance(units, Real) and not isinstance(units, bool):
        if math.isfinite(units) and units > 0:
            return float(units)
    raise SceneError(f"{where}: units {units!r} not understood; expected one of "
                     f"{', '.join(repr(k) for k in UNITS)} or a positive number of metres per unit")


def _parse_up(up, where: str) -> str:
    if isinstance(up, str):
        key = up.strip().lower().lstrip("+")
        if key in UP_ROTATIONS:
            return key
    raise SceneError(f"{where}: up axis {up!r} not understood; expected one of "
                     f"{', '.join(repr(k) for k in UP_ROTATIONS)}")


def _rotate(v: np.ndarray, r: np.ndarray) -> np.ndarray:
    # the rotations are signed permutations: index instead of multiplying, so coordinates stay
    # bit-exact and an inf stays an inf (inf * 0 would turn into NaN in a matrix product)
    j = np.argmax(np.abs(r), axis=1)
    return v[:, j] * r[np.arange(3), j]


def _triangle_meshes(scene) -> list:
    import trimesh

    return [g for g in scene if isinstance(g, trimesh.Trimesh) and len(g.faces)]


def _load(path: Path, suffix: str, where: str) -> tuple[np.ndarray, np.ndarray, int]:
    """Vertices (N, 3), faces (F, 3) and number of meshes joined, read from ``path``."""
    import trimesh

    kwargs = {}
    if suffix == ".obj":
        # without these trimesh renumbers the file (see the module docstring)
        kwargs = dict(maintain_order=True, skip_materials=True)
    try:
        with warnings.catch_warnings():
            # trimesh's OBJ UV bookkeeping warns about NaN medians for vertices without UVs
            warnings.simplefilter("ignore", RuntimeWarning)
            scene = trimesh.load(str(path), file_type=suffix[1:], process=False, force="scene",
                                 **kwargs)
        if suffix == ".obj":
            # OBJ pieces are loaded with identity transforms onto prefixes of the file's vertex list
            geoms = _triangle_meshes(scene.geometry.values())
        else:
            geoms = _triangle_meshes(scene.dump(concatenate=False))
    except Exception as e:  # noqa: BLE001  (any parser failure is the file's fault)
        raise SceneError(f"{where}: cannot read {str(path)!r} as a {suffix} mesh "
                         f"({type(e).__name__}: {e}); expected a valid {suffix} file") from None
    if not geoms:
        npts = sum(len(getattr(g, "vertices", ())) for g in scene.geometry.values())
        what = f"{npts} points but no triangles" if npts else "no geometry"
        raise MeshError(f"{where}: {str(path)!r} contains {what}; expected a triangle mesh")
    if suffix == ".obj":
        longest = max(geoms, key=lambda g: len(g.vertices))
        lv = np.asarray(longest.vertices, dtype=np.float64)
        if all(np.array_equal(np.asarray(g.vertices), lv[:len(g.vertices)], equal_nan=True)
               for g in geoms):
            f = np.concatenate([np.asarray(g.faces, dtype=np.int64) for g in geoms])
            return lv, f, len(geoms)
        # trimesh loaded the pieces some other way: fall back to plain concatenation
    vs, fs, off = [], [], 0
    for g in geoms:
        vs.append(np.asarray(g.vertices, dtype=np.float64))
        fs.append(np.asarray(g.faces, dtype=np.int64) + off)
        off += len(g.vertices)
    return np.concatenate(vs), np.concatenate(fs), len(geoms)


def read_mesh(path, units="m", up="y", where: str | None = None, merge_tol: float = 1e-6,
              min_area: float = 1e-12) -> tuple[np.ndarray, np.ndarray, RepairReport]:
    """Read a triangle mesh file, convert it to metres and y-up, and repair it.

    path: .obj, .ply, .stl, .off, .glb or .gltf.  units: "m", "cm", "mm", "in" or a positive
    number of metres per file unit.  up: the file's up axis, one of "y", "-y", "z", "-z",
    "x", "-x" (a leading "+" is allowed), rotated to +y by the proper rotation listed in the
    module docstring.  where: prefix of error messages (default: the path).  merge_tol
    (metres, after scaling) and min_area (m^2) go to :func:`repair_mesh`.

    Returns (V (N, 3) float64 metres y-up, F (F, 3) int64, :class:`RepairReport`) with the
    report's maps indexing the file's vertices and triangles.  SceneError for a missing or
    unreadable file, an unsupported suffix, unknown units or up axis; MeshError for a file
    without triangles and for what :func:`repair_mesh` cannot repair.
    """
    path = Path(path)
    where = where or str(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise SceneError(f"{where}: mesh file {str(path)!r} does not exist; expected an existing "
                         f"{'/'.join(MESH_SUFFIXES)} file")
    if suffix not in MESH_SUFFIXES:
        raise SceneError(f"{where}: mesh file {str(path)!r} has suffix {path.suffix!r}; expected "
                         f"one of {', '.join(MESH_SUFFIXES)}")
    scale = _parse_units(units, where)
    up_key = _parse_up(up, where)
    v, f, parts = _load(path, suffix, where)
    rot = UP_ROTATIONS[up_key]
    v = _rotate(v * scale, rot)
    v, f, report = repair_mesh(v, f, where, merge_tol=merge_tol, min_area=min_area)
    report.scale, report.up, report.rotation, report.parts = scale, up_key, rot.copy(), parts
    return v, f, report
