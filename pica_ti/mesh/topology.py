"""Triangle-mesh topology: edges, boundary loops, validation, cleaning, areas and normals
(isotropic remeshing is :mod:`pica_ti.mesh.remesh`).

Conventions
-----------
* ``vertices``: (N, 3) float array of positions in metres.
* ``faces``: (F, 3) integer array of vertex indices; a face (a, b, c) is oriented
  counter-clockwise when seen from the side its normal points to.
* Undirected edges are (a, b) rows with a < b.

Everything here is plain numpy/scipy.
"""

from __future__ import annotations


import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pica_ti.errors import MeshError

__all__ = [
    "unique_edges",
    "edge_face_counts",
    "boundary_loops",
    "validate_mesh",
    "largest_component",
    "clean_submesh",
    "edge_lengths",
    "face_areas",
    "face_normals",
    "vertex_normals",
    "aspect_ratios",
]


# ----------------------------------------------------------------------------
# small internal helpers
# ----------------------------------------------------------------------------

def as_faces(faces) -> np.ndarray:
    """``faces`` as a contiguous (F,3) int64 array ((0,3) when empty)."""
    f = np.asarray(faces)
    if f.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    return f.reshape(-1, 3).astype(np.int64, copy=False)


def edge_keys(faces: np.ndarray):
    """Half-edges of ``faces`` (F,3): origin u (3F,), destination w (3F,), undirected key, n.

    Half-edge k = 3*f + i runs from faces[f, i] to faces[f, (i+1) % 3].
    """
    u = faces.reshape(-1)
    w = faces[:, [1, 2, 0]].reshape(-1)
    n = int(faces.max()) + 1 if faces.size else 1
    lo = np.minimum(u, w)
    hi = np.maximum(u, w)
    return u, w, lo * n + hi, n


def _half_edge_pairs(faces: np.ndarray):
    """Pairs (h1, h2) of half-edges lying on the same undirected edge.

    For an edge used by k faces, k-1 consecutive pairs are produced (enough for
    connectivity).  Returns (h1, h2, key, n).
    """
    u, w, key, n = edge_keys(faces)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = ks[1:] == ks[:-1]
    return order[:-1][same], order[1:][same], key, n


def corner_fans(faces: np.ndarray):
    """Label the corners (3F,) of ``faces`` by vertex fan.

    Two corners at the same vertex are in the same fan when their faces share an
    edge incident to that vertex (corner 3*f + i is faces[f, i]).  Returns
    (labels (3F,), corner_vertex (3F,), label_vertex (n_labels,)): the fan label of
    every corner, its vertex, and the vertex every label belongs to.
    """
    nc = faces.size
    h1, h2, _, _ = _half_edge_pairs(faces)
    cv = faces.reshape(-1)
    # corners: origin of half-edge k is corner k; destination is the next corner
    nxt = (np.arange(nc) // 3) * 3 + (np.arange(nc) % 3 + 1) % 3
    o1, d1 = h1, nxt[h1]
    o2, d2 = h2, nxt[h2]
    match = cv[o1] == cv[o2]  # same direction (inconsistent) -> origins share a vertex
    ra = np.concatenate([o1, d1])
    rb = np.concatenate([np.where(match, o2, d2), np.where(match, d2, o2)])
    graph = coo_matrix((np.ones(ra.size, dtype=np.float32), (ra, rb)), shape=(nc, nc))
    _, labels = connected_components(graph, directed=False)
    label_vertex = np.zeros(labels.max() + 1 if nc else 0, dtype=np.int64)
    label_vertex[labels] = cv
    return labels, cv, label_vertex


def _face_cross(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    a = v[f[:, 0]]
    return np.cross(v[f[:, 1]] - a, v[f[:, 2]] - a)


# ----------------------------------------------------------------------------
# topology queries
# ----------------------------------------------------------------------------

def unique_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges of a triangle mesh.

    faces: (F, 3) int.  Returns (E, 2) int64, each row (a, b) with a < b, rows
    unique and sorted lexicographically.
    """
    f = as_faces(faces)
    if f.shape[0] == 0:
        return np.zeros((0, 2), dtype=np.int64)
    _, _, key, n = edge_keys(f)
    k = np.unique(key)
    return np.stack([k // n, k % n], axis=1).astype(np.int64)


def edge_face_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Number of faces using each undirected edge.

    faces: (F, 3) int.  Returns (edges (E, 2) int64 as in :func:`unique_edges`,
    counts (E,) int64).
    """
    f = as_faces(faces)
    if f.shape[0] == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
    _, _, key, n = edge_keys(f)
    k, c = np.unique(key, return_counts=True)
    return np.stack([k // n, k % n], axis=1).astype(np.int64), c.astype(np.int64)


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Boundary loops of a manifold triangle mesh.

    faces: (F, 3) int.  Returns a list of (L_i,) int64 arrays of vertex indices,
    each an ordered closed loop (last vertex connects back to the first) running
    in the direction the adjacent faces traverse their boundary edges.  Loops are
    ordered by the position of their first boundary half-edge (smallest start
    vertex first).  A closed mesh gives an empty list.
    """
    f = as_faces(faces)
    if f.shape[0] == 0:
        return []
    u, w, key, _ = edge_keys(f)
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    bmask = cnt[inv] == 1
    bu = u[bmask]
    bw = w[bmask]
    order = np.lexsort((bw, bu))
    bu = bu[order].tolist()
    bw = bw[order].tolist()
    # undirected adjacency of boundary edges, each edge usable once
    adj: dict[int, list[int]] = {}
    for e, (a, b) in enumerate(zip(bu, bw)):
        adj.setdefault(a, []).append(e)
        adj.setdefault(b, []).append(e)
    used = [False] * len(bu)
    loops = []
    for e0 in range(len(bu)):
        if used[e0]:
            continue
        used[e0] = True
        start = bu[e0]
        loop = [start]
        cur = bw[e0]
        while cur != start:
            loop.append(cur)
            nxt_e = -1
            for e in adj[cur]:
                if not used[e]:
                    nxt_e = e
                    break
            if nxt_e < 0:  # open chain: not a manifold boundary
                break
            used[nxt_e] = True
            cur = bw[nxt_e] if bu[nxt_e] == cur else bu[nxt_e]
        loops.append(np.asarray(loop, dtype=np.int64))
    return loops


# ----------------------------------------------------------------------------
# geometry
# ----------------------------------------------------------------------------

def edge_lengths(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Lengths (E,) in metres of the unique edges, in the order of :func:`unique_edges`.

    vertices: (N, 3) float metres; faces: (F, 3) int.
    """
    v = np.asarray(vertices, dtype=np.float64)
    e = unique_edges(faces)
    return np.linalg.norm(v[e[:, 1]] - v[e[:, 0]], axis=1)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Face areas (F,) in m^2.  vertices: (N, 3) float metres; faces: (F, 3) int."""
    v = np.asarray(vertices, dtype=np.float64)
    return 0.5 * np.linalg.norm(_face_cross(v, as_faces(faces)), axis=1)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit face normals (F, 3) following the right-hand rule on (a, b, c).

    Degenerate faces get a zero vector.  vertices: (N, 3) metres; faces: (F, 3) int.
    """
    v = np.asarray(vertices, dtype=np.float64)
    c = _face_cross(v, as_faces(faces))
    nrm = np.linalg.norm(c, axis=1, keepdims=True)
    return np.divide(c, nrm, out=np.zeros_like(c), where=nrm > 0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (N, 3).

    Vertices not used by any (non-degenerate) face get a zero vector.
    vertices: (N, 3) metres; faces: (F, 3) int.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = as_faces(faces)
    c = _face_cross(v, f)  # |c| = 2 * area: area weighting
    acc = np.zeros((v.shape[0], 3))
    for k in range(3):
        for d in range(3):
            acc[:, d] += np.bincount(f[:, k], weights=c[:, d], minlength=v.shape[0])
    nrm = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.divide(acc, nrm, out=np.zeros_like(acc), where=nrm > 0)


def aspect_ratios(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Aspect ratio (F,) = longest edge / shortest altitude (dimensionless).

    Equilateral triangles give 2/sqrt(3) ~ 1.1547; degenerate faces give inf.
    vertices: (N, 3) metres; faces: (F, 3) int.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = as_faces(faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    l2 = np.stack([((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1), ((a - c) ** 2).sum(1)], 1)
    twice_area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    # shortest altitude = 2A / longest edge  ->  ratio = longest^2 / (2A)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = l2.max(1) / twice_area
    r[~(twice_area > 0)] = np.inf
    return r


# ----------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------

def _check_arrays(vertices, faces, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Shape/dtype/emptiness/finiteness/range checks; returns (V float64, F int64)."""
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshError(f"{where}: vertices have shape {v.shape}; expected (N, 3)")
    if not np.issubdtype(v.dtype, np.floating):
        raise MeshError(f"{where}: vertices have dtype {v.dtype}; expected a float dtype")
    if f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(f"{where}: faces have shape {f.shape}; expected (F, 3)")
    if not np.issubdtype(f.dtype, np.integer):
        raise MeshError(f"{where}: faces have dtype {f.dtype}; expected an integer dtype")
    if v.shape[0] == 0:
        raise MeshError(f"{where}: mesh has 0 vertices; expected at least 3")
    if f.shape[0] == 0:
        raise MeshError(f"{where}: mesh has 0 faces; expected at least 1")
    v = v.astype(np.float64, copy=False)
    fin = np.isfinite(v).all(axis=1)
    if not fin.all():
        i = int(np.flatnonzero(~fin)[0])
        raise MeshError(f"{where}: vertex {i} has non-finite coordinates {v[i].tolist()}; "
                        f"expected finite values in metres")
    bad = (f < 0) | (f >= v.shape[0])
    if bad.any():
        i = int(np.flatnonzero(bad.any(axis=1))[0])
        raise MeshError(f"{where}: face {i} has vertex indices {f[i].tolist()} out of range; "
                        f"expected 0 <= index < {v.shape[0]}")
    return v, f.astype(np.int64, copy=False)


def validate_mesh(vertices: np.ndarray, faces: np.ndarray, where: str,
                  min_area: float = 1e-12) -> None:
    """Check that (vertices, faces) is a clean, consistently oriented 2-manifold mesh.

    vertices: (N, 3) float metres; faces: (F, 3) int; min_area in m^2.
    Raises :class:`MeshError` (message starts with ``where``) at the first failing
    check, in this order: shapes/dtypes, zero vertices or faces, non-finite vertex,
    index out of range, face repeating a vertex, face area < min_area, edge used by
    more than 2 faces, non-manifold ("bowtie") vertex, inconsistent orientation.
    Boundaries and unreferenced vertices are allowed.
    """
    v, f = _check_arrays(vertices, faces, where)
    rep = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    if rep.any():
        i = int(np.flatnonzero(rep)[0])
        raise MeshError(f"{where}: face {i} {f[i].tolist()} repeats a vertex; "
                        f"expected 3 distinct vertex indices")
    area = 0.5 * np.linalg.norm(_face_cross(v, f), axis=1)
    small = ~(area >= min_area)
    if small.any():
        i = int(np.flatnonzero(small)[0])
        raise MeshError(f"{where}: face {i} {f[i].tolist()} has area {area[i]:.3e} m^2; "
                        f"expected at least {min_area:.3e} m^2")
    u, w, key, n = edge_keys(f)
    k, cnt = np.unique(key, return_counts=True)
    over = cnt > 2
    if over.any():
        j = int(np.flatnonzero(over)[0])
        a, b = int(k[j] // n), int(k[j] % n)
        raise MeshError(f"{where}: edge ({a}, {b}) is used by {int(cnt[j])} faces; "
                        f"expected at most 2 (non-manifold edge)")
    labels, cv, label_vertex = corner_fans(f)
    fans = np.bincount(label_vertex, minlength=v.shape[0])
    if (fans > 1).any():
        i = int(np.flatnonzero(fans > 1)[0])
        raise MeshError(f"{where}: vertex {i} is non-manifold: its faces form {int(fans[i])} "
                        f"separate fans (bowtie); expected a single fan")
    dkey = u * n + w
    ds = np.sort(dkey)
    dup = ds[1:] == ds[:-1]
    if dup.any():
        d = int(ds[1:][dup][0])
        a, b = d // n, d % n
        raise MeshError(f"{where}: interior edge ({min(a, b)}, {max(a, b)}) is traversed "
                        f"{a}->{b} by both of its faces; expected opposite directions "
                        f"(consistent orientation)")


# ----------------------------------------------------------------------------
# components and cleaning
# ----------------------------------------------------------------------------

def _face_components(f: np.ndarray) -> np.ndarray:
    """Edge-connected component label of every face of f (F,3)."""
    nf = f.shape[0]
    h1, h2, _, _ = _half_edge_pairs(f)
    g = coo_matrix((np.ones(h1.size, dtype=np.float32), (h1 // 3, h2 // 3)), shape=(nf, nf))
    _, labels = connected_components(g, directed=False)
    return labels


def compact(v: np.ndarray, f: np.ndarray):
    """Drop vertices no face uses: (vertices, faces renumbered, old index of each kept vertex)."""
    used = np.unique(f)
    remap = np.full(v.shape[0], -1, dtype=np.int64)
    remap[used] = np.arange(used.size)
    return v[used].copy(), remap[f], used.astype(np.int64)


def largest_component(vertices: np.ndarray, faces: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep the edge-connected component with the most faces (ties: lowest face index).

    vertices: (N, 3) float metres; faces: (F, 3) int.  Returns (V' (N', 3) float64,
    F' (F', 3) int64 indexing V', old_index (N',) int64 with V'[i] = vertices[old_index[i]]).
    Unreferenced vertices are dropped; face order and orientation are kept.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = as_faces(faces)
    if f.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    labels = _face_components(f)
    cnt = np.bincount(labels)
    best = int(np.argmax(cnt))  # labels are numbered in order of first face
    return compact(v, f[labels == best])


def clean_submesh(vertices: np.ndarray, faces: np.ndarray, where: str
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Turn a subset of faces cut from a manifold mesh into a clean manifold patch.

    vertices: (N, 3) float metres (may be the full mesh's vertices); faces: (F, 3) int
    (the subset).  Repeatedly removes: degenerate faces, faces on edges used by more
    than 2 faces, all but the largest fan at non-manifold ("bowtie") vertices, and
    faces with 2 or 3 boundary edges (ears / faces hanging by a vertex or edge),
    until nothing changes; then keeps the largest component.  Returns (V' (N', 3),
    F' (F', 3) int64, old_index (N',) int64).  The result passes :func:`validate_mesh`;
    MeshError (starting with ``where``) if nothing usable is left.

    The subset is assumed consistently oriented (as a cut from an oriented mesh is);
    orientation is not repaired.  Ear removal is repeated until stable, so strips
    only one triangle wide are eroded away completely (unless that would remove
    every face).
    """
    v, f = _check_arrays(vertices, faces, where)
    rep = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    area = 0.5 * np.linalg.norm(_face_cross(v, f), axis=1)
    f = f[~rep & (area >= 1e-12)]
    if f.shape[0]:  # drop repeated faces (same three vertices), keep the first
        _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
        f = f[np.sort(first)]
    for _ in range(10000):
        if f.shape[0] == 0:
            break
        nf = f.shape[0]
        remove = np.zeros(nf, dtype=bool)
        _, _, key, _ = edge_keys(f)
        _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
        he_cnt = cnt[inv].reshape(nf, 3)
        over = (he_cnt > 2).any(axis=1)
        if over.any():
            f = f[~over]
            continue
        # bowties: keep the fan with the most corners at every non-manifold vertex
        labels, cv, label_vertex = corner_fans(f)
        fans = np.bincount(label_vertex, minlength=v.shape[0])
        if (fans > 1).any():
            size = np.bincount(labels)
            nl = size.size
            # best label per vertex: largest size, tie -> smallest label
            order = np.lexsort((np.arange(nl), -size, label_vertex))
            lv = label_vertex[order]
            first = np.ones(nl, dtype=bool)
            first[1:] = lv[1:] != lv[:-1]
            best = np.full(v.shape[0], -1, dtype=np.int64)
            best[lv[first]] = order[first]
            bad_corner = (fans[cv] > 1) & (labels != best[cv])
            remove |= bad_corner.reshape(nf, 3).any(axis=1)
        nbnd = (he_cnt == 1).sum(axis=1)
        ears = nbnd >= 2
        if (remove | ears).all():  # would delete everything: spare the ears
            ears = nbnd >= 3
            if (remove | ears).all():
                ears[:] = False
        remove |= ears
        if not remove.any():
            break
        f = f[~remove]
    if f.shape[0] == 0:
        raise MeshError(f"{where}: no faces left after removing non-manifold and hanging "
                        f"faces; expected a patch of at least one well-connected face")
    v2, f2, old = largest_component(v, f)
    validate_mesh(v2, f2, where)
    return v2, f2, old
