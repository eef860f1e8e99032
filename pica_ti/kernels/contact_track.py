"""Per-step contact work of :class:`pica_ti.cloth.contacts.BodyContacts` as Taichi kernels:
growing the body proxy near the cloth, and turning the collider's nearest points into a
step's contacts (body point carried from t to t+1, interpolated normal, lagged force).

Both replace numpy/scipy code that ran every step (a cKDTree over the cloth, whole-body
vertex normals with bincount, gathers and einsums); the results are the same to rounding
(``tests/test_contact_track.py`` keeps the numpy forms as the reference). Positions, normals
and forces are float64 whatever the runtime precision, as the numpy path computed them; only
the collider's barycentrics come in the runtime precision.
"""

import numpy as np
import taichi as ti

from pica_ti import runtime

_ND = ti.types.ndarray()
_MAX_CELLS = 1 << 18  # the cloth grid never has more cells; larger garments get larger cells


@ti.func
def _v3(a: ti.template(), i):
    return ti.Vector([a[i, 0], a[i, 1], a[i, 2]], dt=ti.f64)


@ti.kernel
def _k_vertex_normals(v: _ND, faces: _ND, vf_start: _ND, vf_face: _ND, vn: _ND):
    """Per vertex, a gather over its faces (no atomics): the area-weighted unit normal, 0 if
    it has no face. Each face's cross product is recomputed by its three vertices, cheaper
    than a second launch at a body's size."""
    for i in range(vn.shape[0]):
        s = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
        for e in range(vf_start[i], vf_start[i + 1]):
            f = vf_face[e]
            a = _v3(v, faces[f, 0])
            s += (_v3(v, faces[f, 1]) - a).cross(_v3(v, faces[f, 2]) - a)
        n = s.norm()
        for j in ti.static(range(3)):
            vn[i, j] = s[j] / n if n > 0 else 0.0


@ti.kernel
def _k_track(x: _ND, face: _ND, bary: _ND, qnormal: _ND, faces: _ND, b0: _ND, b1: _ND, vn: _ND, free: _ND,
             track: ti.i32, kappa: ti.f64, eps: ti.f64,
             point: _ND, normal: _ND, active: _ND, lam: _ND, motion: _ND):
    """Per cloth vertex: contact point on the moved body, normal, activity, lagged normal
    force and the body point's motion over the step (zeros where inactive)."""
    for i in range(x.shape[0]):
        f = face[i]
        act = 0
        p1 = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
        p0 = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
        n = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
        if f >= 0 and free[i] != 0:
            act = 1
            for k in ti.static(range(3)):
                w = ti.cast(bary[i, k], ti.f64)
                p0 += w * _v3(b0, faces[f, k])
                p1 += w * _v3(b1, faces[f, k])
            if track != 0:
                for k in ti.static(range(3)):
                    n += ti.cast(bary[i, k], ti.f64) * _v3(vn, faces[f, k])
                n = n / ti.max(n.norm(), 1e-12)
            else:
                n = ti.Vector([qnormal[i, 0], qnormal[i, 1], qnormal[i, 2]], dt=ti.f64)
        gap = (_v3(x, i) - p1).dot(n)
        active[i] = ti.cast(act, ti.u8)
        lam[i] = 3.0 * kappa * ti.max(eps - gap, 0.0) ** 2 if act else 0.0
        for j in ti.static(range(3)):
            point[i, j] = p1[j]
            normal[i, j] = n[j]
            motion[i, j] = p1[j] - p0[j]


@ti.func
def _cell_of(p, lo, h, dims):
    c = ti.cast(ti.floor((p - lo) / h), ti.i32)
    return ti.max(ti.min(c, dims - 1), 0)


@ti.kernel
def _k_near(x: _ND, q: _ND, reach: ti.f64, max_cells: ti.i32, cell: _ND, count: _ND, start: _ND, entries: _ND,
            near: _ND) -> ti.i32:
    """near[u] = 1 if a point of x lies strictly within ``reach`` of q[u], else 0; returns the
    number of grid cells used (more than ``max_cells``: nothing done, call again with more).

    One launch: the bounding box, a counting sort of x into cells of edge >= reach (so a hit
    lies in the 27 cells around the query's) and the queries. The sort runs serially (N is a
    garment's vertex count, and a serial pass needs no atomics); the queries in parallel."""
    lo = _v3(x, 0)
    hi = _v3(x, 0)
    ti.loop_config(serialize=True)
    for i in range(x.shape[0]):
        lo = ti.min(lo, _v3(x, i))
        hi = ti.max(hi, _v3(x, i))
    lo -= reach
    ext = hi + reach - lo
    h = reach
    dims = ti.cast(ti.floor(ext / h), ti.i32) + 1
    while ti.cast(dims[0], ti.f64) * dims[1] * dims[2] > max_cells:
        h *= 1.25
        dims = ti.cast(ti.floor(ext / h), ti.i32) + 1
    ncell = dims[0] * dims[1] * dims[2]
    if ncell <= count.shape[0]:
        ti.loop_config(serialize=True)
        for k in range(ncell):
            count[k] = 0
        ti.loop_config(serialize=True)
        for i in range(x.shape[0]):
            c = _cell_of(_v3(x, i), lo, h, dims)
            k = (c[2] * dims[1] + c[1]) * dims[0] + c[0]
            cell[i] = k
            count[k] += 1
        ti.loop_config(serialize=True)
        for k in range(ncell):
            start[k] = 0 if k == 0 else start[k - 1] + count[k - 1]
        ti.loop_config(serialize=True)
        for i in range(x.shape[0]):  # count doubles as the fill cursor, then holds the counts again
            k = cell[i]
            entries[start[k] + count[k] - 1] = i
            count[k] -= 1
        ti.loop_config(serialize=True)
        for i in range(x.shape[0]):
            count[cell[i]] += 1
        for u in range(q.shape[0]):
            p = _v3(q, u)
            c = _cell_of(p, lo, h, dims)
            hit = 0
            r2 = reach * reach
            for dz in range(-1, 2):
                for dy in range(-1, 2):
                    for dx in range(-1, 2):
                        cc = c + ti.Vector([dx, dy, dz])
                        if hit == 0 and (cc >= 0).all() and (cc < dims).all():
                            k = (cc[2] * dims[1] + cc[1]) * dims[0] + cc[0]
                            for e in range(start[k], start[k] + count[k]):
                                if hit == 0 and (_v3(x, entries[e]) - p).norm_sqr() < r2:
                                    hit = 1
            near[u] = hit
    return ncell


class VertexNormals:
    """Area-weighted unit vertex normals of a fixed-topology mesh, by Taichi kernels (float64).

    faces (F,3) int, num_vertices V. ``__call__(vertices (V,3) m) -> (V,3)``, the same as
    :func:`pica_ti.mesh.topology.vertex_normals` to rounding."""

    def __init__(self, faces: np.ndarray, num_vertices: int):
        f = np.ascontiguousarray(np.asarray(faces).reshape(-1, 3), np.int32)
        order = np.argsort(f.ravel(), kind="stable")
        self.faces = f
        self.vf_face = np.ascontiguousarray(order // 3, np.int32)
        self.vf_start = np.zeros(num_vertices + 1, np.int32)
        np.cumsum(np.bincount(f.ravel(), minlength=num_vertices), out=self.vf_start[1:])
        self.out = np.empty((num_vertices, 3))

    def __call__(self, vertices: np.ndarray) -> np.ndarray:
        runtime.ensure()
        v = np.ascontiguousarray(vertices, np.float64)
        _k_vertex_normals(v, self.faces, self.vf_start, self.vf_face, self.out)
        return self.out.copy()  # the buffer is rewritten by the next call


def track_contacts(x, face, bary, qnormal, faces, b0, b1, vn, free, track: bool, kappa: float, eps: float):
    """The step's contacts from the collider's nearest points (see BodyContacts.contacts).

    x (N,3) cloth m; face (N,) proxy face index or -1, bary (N,3), qnormal (N,3) from the
    collider's query; faces (Fp,3) the proxy faces; b0, b1 (V,3) body at the step's start and
    end; vn (V,3) unit vertex normals of b1 (used when ``track``, else qnormal); free (N,) bool.
    Returns (point, normal, active bool, lam, motion), float64."""
    runtime.ensure()
    n = len(x)
    point, normal, motion = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    active, lam = np.empty(n, np.uint8), np.empty(n)
    if n:
        _k_track(np.ascontiguousarray(x, np.float64), np.ascontiguousarray(face, np.int32), bary, qnormal,
                 faces, np.ascontiguousarray(b0, np.float64), np.ascontiguousarray(b1, np.float64), vn,
                 np.ascontiguousarray(free, np.uint8), int(track), float(kappa), float(eps),
                 point, normal, active, lam, motion)
    return point, normal, active.view(bool), lam, motion


class PointProximity:
    """Which query points lie within ``reach`` of a point cloud (strictly closer), by a
    counting-sort grid of the cloud rebuilt on each call (Taichi; integer atomics only).
    Stands in for ``cKDTree(cloud).query(q, distance_upper_bound=reach)`` finiteness."""

    def __init__(self, reach: float, max_cells: int = 1 << 16):
        self.reach = float(reach)
        self.max_cells = int(max_cells)
        self.count = np.zeros(self.max_cells, np.int32)
        self.start = np.zeros(self.max_cells, np.int32)

    def near(self, cloud: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(Q,) bool: query point q[u] has a cloud point within ``reach``."""
        runtime.ensure()
        if len(cloud) == 0 or len(q) == 0:
            return np.zeros(len(q), bool)
        x = np.ascontiguousarray(cloud, np.float64)
        cell = np.empty(len(x), np.int32)
        entries = np.empty(len(x), np.int32)
        out = np.empty(len(q), np.int32)
        _k_near(x, np.ascontiguousarray(q, np.float64), self.reach, self.max_cells, cell, self.count, self.start,
                entries, out)
        return out.astype(bool)


__all__ = ["VertexNormals", "PointProximity", "track_contacts"]
