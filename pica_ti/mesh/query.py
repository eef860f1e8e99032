"""Exact nearest points on triangle meshes and signed distances (numpy, CPU).

Used for garment construction, skinning-weight transfer and the penetration metric. The
candidate pruning is exact: a triangle whose centroid lies farther than
``d_nearest_vertex + max_circumradius`` from the query cannot hold the nearest point.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Closest points of points ``p`` (M,3) on triangles ``(a, b, c)`` (each (M,3)), pairwise.

    Returns ``(q (M,3), bary (M,3))`` with ``q = bary[:,0]*a + bary[:,1]*b + bary[:,2]*c``.
    Follows the Voronoi-region case analysis of Ericson, Real-Time Collision Detection 5.1.5.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    m = len(p)
    bary = np.zeros((m, 3))
    done = np.zeros(m, bool)

    def put(mask, u, v, w):
        nonlocal done
        mask = mask & ~done
        bary[mask, 0], bary[mask, 1], bary[mask, 2] = u[mask], v[mask], w[mask]
        done |= mask

    one, zero = np.ones(m), np.zeros(m)
    put((d1 <= 0) & (d2 <= 0), one, zero, zero)
    put((d3 >= 0) & (d4 <= d3), zero, one, zero)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = d1 / (d1 - d3)
        put((vc <= 0) & (d1 >= 0) & (d3 <= 0), 1 - t, t, zero)
        put((d6 >= 0) & (d5 <= d6), zero, zero, one)
        t = d2 / (d2 - d6)
        put((vb <= 0) & (d2 >= 0) & (d6 <= 0), 1 - t, zero, t)
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        put((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), zero, 1 - t, t)
        denom = 1.0 / (va + vb + vc)
        v, w = vb * denom, vc * denom
        put(np.ones(m, bool), 1 - v - w, v, w)
    q = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    return q, bary


class TriangleMeshQuery:
    """Nearest-surface-point queries against one triangle mesh.

    ``vertices`` (V,3) metres, ``faces`` (F,3). Build once per body frame.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.v = np.asarray(vertices, dtype=np.float64)
        self.f = np.asarray(faces, dtype=np.int64)
        tri = self.v[self.f]
        self.centroids = tri.mean(axis=1)
        self.rmax = float(np.linalg.norm(tri - self.centroids[:, None], axis=2).max())
        self.vtree = cKDTree(self.v)
        self.ctree = cKDTree(self.centroids)
        self._normals = None

    def closest(self, points: np.ndarray):
        """Exact nearest surface points of ``points`` (N,3).

        Returns dict with ``point`` (N,3), ``face`` (N,), ``bary`` (N,3), ``distance`` (N,).
        """
        p = np.asarray(points, dtype=np.float64)
        n = len(p)
        dv, _ = self.vtree.query(p)
        lists = self.ctree.query_ball_point(p, dv + self.rmax + 1e-12, return_sorted=False)
        counts = np.fromiter((len(x) for x in lists), dtype=np.int64, count=n)
        cand = np.fromiter((i for x in lists for i in x), dtype=np.int64, count=int(counts.sum()))
        owner = np.repeat(np.arange(n), counts)
        tri = self.v[self.f[cand]]
        q, bary = closest_point_on_triangles(p[owner], tri[:, 0], tri[:, 1], tri[:, 2])
        d2 = ((q - p[owner]) ** 2).sum(1)
        # per query, the candidate with the least distance (ties: lowest face index)
        order = np.lexsort((cand, d2, owner))
        first = np.searchsorted(owner[order], np.arange(n))
        best = order[first]
        return {"point": q[best], "face": cand[best], "bary": bary[best], "distance": np.sqrt(d2[best])}

    def _pseudo_normals(self):
        if self._normals is None:
            v, f = self.v, self.f
            fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
            fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)
            # angle-weighted vertex pseudo-normals (Baerentzen & Aanaes 2005)
            vn = np.zeros_like(v)
            for k in range(3):
                e1 = v[f[:, (k + 1) % 3]] - v[f[:, k]]
                e2 = v[f[:, (k + 2) % 3]] - v[f[:, k]]
                cosang = np.einsum("ij,ij->i", e1, e2) / np.maximum(
                    np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-30)
                np.add.at(vn, f[:, k], fn * np.arccos(np.clip(cosang, -1, 1))[:, None])
            vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-30)
            # edge pseudo-normals: sum of the two adjacent face normals, keyed a * V + b (a < b)
            a = f.reshape(-1)
            b = f[:, [1, 2, 0]].reshape(-1)
            keys = np.minimum(a, b) * len(v) + np.maximum(a, b)
            ukeys, inv = np.unique(keys, return_inverse=True)
            en = np.zeros((len(ukeys), 3))
            np.add.at(en, inv, np.repeat(fn, 3, axis=0))
            self._normals = (fn, vn, (ukeys, en))
        return self._normals

    def signed_distance(self, points: np.ndarray):
        """Signed distance (N,) of ``points`` to a closed, consistently outward-oriented mesh.

        Negative inside. The sign uses angle-weighted pseudo-normals, which is exact for
        closed manifold meshes. Also returns the ``closest`` dict.
        """
        res = self.closest(points)
        fn, vn, en = self._pseudo_normals()
        bary, face = res["bary"], res["face"]
        normal = fn[face].copy()
        zero = bary < 1e-9
        nz = zero.sum(1)
        tri = self.f[face]
        at_vertex = np.nonzero(nz == 2)[0]
        normal[at_vertex] = vn[tri[at_vertex, np.argmax(bary[at_vertex], axis=1)]]
        on_edge = np.nonzero(nz == 1)[0]
        if len(on_edge):
            k = np.argmax(zero[on_edge], axis=1)  # the edge opposite the zero coordinate
            ea = tri[on_edge, (k + 1) % 3]
            eb = tri[on_edge, (k + 2) % 3]
            ukeys, en_vec = en
            idx = np.searchsorted(ukeys, np.minimum(ea, eb) * len(self.v) + np.maximum(ea, eb))
            normal[on_edge] = en_vec[idx]
        sign = np.sign(np.einsum("ij,ij->i", np.asarray(points, np.float64) - res["point"], normal))
        sign[sign == 0] = 1.0
        return sign * res["distance"], res
