"""Isotropic remeshing of a triangle mesh to a target edge length (split, collapse, flip,
tangential relaxation, projection back onto the input surface), numpy/scipy.

The remesher keeps its connectivity in Python sets/lists (one set of incident faces per
vertex) and does the geometric bulk work (relaxation, projection) vectorised.
"""
from __future__ import annotations

import heapq
import math
from bisect import bisect_right

import numpy as np
from scipy.spatial import cKDTree

from pica_ti.errors import MeshError
from pica_ti.mesh.topology import (as_faces, aspect_ratios, boundary_loops, compact, edge_keys, face_normals,
                                   unique_edges, validate_mesh, vertex_normals)

__all__ = ["remesh_isotropic"]


# ----------------------------------------------------------------------------
# closest points on the reference surface
# ----------------------------------------------------------------------------

def _closest_on_triangles(p, a, b, c):
    """Closest points on triangles (a, b, c) to p; all (..., 3).  Ericson's regions.

    The remesher's own form of :func:`pica_ti.mesh.query.closest_point_on_triangles` (the
    point directly, broadcasting over candidate sets): its rounding steers the remesher's
    flips and collapses, and switching to the barycentric form changed the pants template's
    topology (671 face indices, 746 vertices reordered), so a switch belongs with a
    re-measurement of the shipped garments."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = (ab * ap).sum(-1)
    d2 = (ac * ap).sum(-1)
    bp = p - b
    d3 = (ab * bp).sum(-1)
    d4 = (ac * bp).sum(-1)
    cp = p - c
    d5 = (ab * cp).sum(-1)
    d6 = (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        den = np.where(den != 0, den, 1.0)
        sv = vb / den
        sw = vc / den
        res = a + ab * sv[..., None] + ac * sw[..., None]
        # edge BC
        t1 = d4 - d3
        t2 = d5 - d6
        m = (va <= 0) & (t1 >= 0) & (t2 >= 0)
        t = t1 / np.where(t1 + t2 != 0, t1 + t2, 1.0)
        res = np.where(m[..., None], b + (c - b) * t[..., None], res)
        # edge AC
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        t = d2 / np.where(d2 - d6 != 0, d2 - d6, 1.0)
        res = np.where(m[..., None], a + ac * t[..., None], res)
        # vertex C
        m = (d6 >= 0) & (d5 <= d6)
        res = np.where(m[..., None], c, res)
        # edge AB
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        t = d1 / np.where(d1 - d3 != 0, d1 - d3, 1.0)
        res = np.where(m[..., None], a + ab * t[..., None], res)
        # vertex B
        m = (d3 >= 0) & (d4 <= d3)
        res = np.where(m[..., None], b, res)
        # vertex A
        m = (d1 <= 0) & (d2 <= 0)
        res = np.where(m[..., None], a, res)
    return res


def _refine_triangles(a, b, c, rmax, max_count):
    """Bisect (longest edge) triangles whose centre-to-corner radius exceeds rmax.

    The union of the output triangles is the same surface; it only makes the
    candidate search of the nearest-point queries efficient.
    """
    for _ in range(40):
        cen = (a + b + c) / 3.0
        rad = np.maximum(np.maximum(np.linalg.norm(a - cen, axis=1),
                                    np.linalg.norm(b - cen, axis=1)),
                         np.linalg.norm(c - cen, axis=1))
        big = rad > rmax
        nb = int(big.sum())
        if nb == 0 or a.shape[0] + nb > max_count:
            break
        A, B, C = a[big], b[big], c[big]
        lab = ((A - B) ** 2).sum(1)
        lbc = ((B - C) ** 2).sum(1)
        lca = ((C - A) ** 2).sum(1)
        # rotate every triangle so that (B, C) is its longest edge
        r1 = (lca >= lab) & (lca >= lbc)  # longest is C-A -> (B, C, A)
        r2 = ~r1 & (lab >= lbc)  # longest is A-B -> (C, A, B)
        A2 = np.where(r1[:, None], B, np.where(r2[:, None], C, A))
        B2 = np.where(r1[:, None], C, np.where(r2[:, None], A, B))
        C2 = np.where(r1[:, None], A, np.where(r2[:, None], B, C))
        M = 0.5 * (B2 + C2)
        keep = ~big
        a = np.concatenate([a[keep], A2, A2])
        b = np.concatenate([b[keep], B2, M])
        c = np.concatenate([c[keep], M, C2])
    return a, b, c


class _SurfaceProjector:
    """Exact nearest point on a triangle mesh (the remesher's reference surface).

    Candidates come from a KD-tree on triangle centres; the candidate count grows
    until the bound  dist >= |q - centre| - radius_max  proves the best one.
    Oversized triangles are bisected first so that radius_max stays small.
    """

    def __init__(self, v: np.ndarray, f: np.ndarray):
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        cen = (a + b + c) / 3.0
        rad = np.linalg.norm(np.stack([a - cen, b - cen, c - cen]), axis=2).max(0)
        a, b, c = _refine_triangles(a, b, c, 2.0 * float(np.median(rad)),
                                    max_count=4 * a.shape[0] + 20000)
        self.a, self.b, self.c = a, b, c
        nrm = np.cross(b - a, c - a)
        self.normals = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
        cen = (a + b + c) / 3.0
        self.radius = float(np.linalg.norm(np.stack([a - cen, b - cen, c - cen]),
                                           axis=2).max())
        self.tree = cKDTree(cen)
        self.n = cen.shape[0]

    def project(self, pts: np.ndarray, return_normals: bool = False):
        """Nearest points (M, 3) on the reference triangles to pts (M, 3)
        [and the unit normals (M, 3) of the triangles they lie on]."""
        out = np.empty_like(pts)
        tri = np.empty(pts.shape[0], dtype=np.int64)
        pending = np.arange(pts.shape[0])
        k = min(8, self.n)
        budget = 300_000  # candidate evaluations per chunk (memory bound)
        while pending.size:
            still = []
            step = max(1, budget // k)
            for s in range(0, pending.size, step):
                idx = pending[s:s + step]
                q = pts[idx]
                dk, ik = self.tree.query(q, k=k)
                if k == 1:
                    dk, ik = dk[:, None], ik[:, None]
                qq = np.broadcast_to(q[:, None, :], ik.shape + (3,))
                cp = _closest_on_triangles(qq, self.a[ik], self.b[ik], self.c[ik])
                d = np.linalg.norm(cp - qq, axis=-1)
                j = np.argmin(d, axis=1)
                r = np.arange(idx.size)
                best = d[r, j]
                out[idx] = cp[r, j]
                tri[idx] = ik[r, j]
                ok = (k >= self.n) | (dk[:, -1] - self.radius >= best)
                still.append(idx[~ok])
            pending = np.concatenate(still)
            k = min(self.n, k * 4)
        if return_normals:
            return out, self.normals[tri]
        return out


class _Polyline:
    """A closed boundary polyline parameterised by arc length s in [0, T) metres."""

    def __init__(self, q: np.ndarray):
        self.q = q
        self.seg = np.roll(q, -1, axis=0) - q
        ln = np.linalg.norm(self.seg, axis=1)
        self.ln = np.where(ln > 0, ln, 1.0)
        self.s = np.concatenate([[0.0], np.cumsum(ln)])
        self.T = float(self.s[-1])
        self._s = self.s.tolist()
        self._q = q.tolist()
        self._seg = self.seg.tolist()
        self._ln = self.ln.tolist()

    def at(self, s: np.ndarray) -> np.ndarray:
        """Points (M, 3) at arc-length parameters s (M,)."""
        s = np.mod(s, self.T)
        k = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, self.q.shape[0] - 1)
        t = (s - self.s[k]) / self.ln[k]
        return self.q[k] + self.seg[k] * t[:, None]

    def at1(self, s: float) -> list:
        s = s % self.T
        k = min(max(bisect_right(self._s, s) - 1, 0), len(self._q) - 1)
        t = (s - self._s[k]) / self._ln[k]
        q, d = self._q[k], self._seg[k]
        return [q[0] + d[0] * t, q[1] + d[1] * t, q[2] + d[2] * t]

    def mid(self, su: float, sw: float) -> float:
        """Parameter half-way from su forwards (loop direction) to sw."""
        return (su + 0.5 * ((sw - su) % self.T)) % self.T

    def _turning(self, w: float) -> np.ndarray:
        """Turning angle (degrees) at every vertex between the chords to +-w."""
        si = self.s[:-1]
        din = self.q - self.at(si - w)
        dout = self.at(si + w) - self.q
        din /= np.maximum(np.linalg.norm(din, axis=1, keepdims=True), 1e-300)
        dout /= np.maximum(np.linalg.norm(dout, axis=1, keepdims=True), 1e-300)
        return np.degrees(np.arccos(np.clip((din * dout).sum(1), -1.0, 1.0)))

    def corners(self, window: float, min_angle_deg: float) -> np.ndarray:
        """Indices of sharp corners: vertices where the polyline turns by more than
        min_angle_deg between chords of arc length ``window`` (at least 4 segments)
        and the turn is concentrated (about as large at half that scale: rules out
        tight smooth curves), one vertex (the sharpest) per corner."""
        n = self.q.shape[0]
        if n < 3 or self.T <= 0:
            return np.zeros(0, dtype=np.int64)
        w = min(max(window, 4.0 * float(np.median(self.ln))), self.T / 4.0)
        ang = self._turning(w)
        cand = ang > min_angle_deg
        if cand.any():
            cand &= self._turning(0.5 * w) > 0.7 * ang
        si = self.s[:-1]
        T = self.T
        out = []
        for i in np.flatnonzero(cand).tolist():
            is_max = True
            for step in (1, -1):  # neighbours within half a window on both sides
                j = (i + step) % n
                while j != i and min((si[j] - si[i]) % T, (si[i] - si[j]) % T) < 0.5 * w:
                    if ang[j] > ang[i] or (ang[j] == ang[i] and j < i):
                        is_max = False
                        break
                    j = (j + step) % n
                if not is_max:
                    break
            if is_max:
                out.append(i)
        return np.asarray(out, dtype=np.int64)


# ----------------------------------------------------------------------------
# isotropic remeshing
# ----------------------------------------------------------------------------

def _tri_cross(p0, p1, p2):
    ux, uy, uz = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
    vx, vy, vz = p2[0] - p0[0], p2[1] - p0[1], p2[2] - p0[2]
    return uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx


def _d2(p, q):
    dx, dy, dz = p[0] - q[0], p[1] - q[1], p[2] - q[2]
    return dx * dx + dy * dy + dz * dz


def _tri_aspect(p0, p1, p2):
    """(cross vector, aspect ratio, |cross| = 2*area) of a triangle of 3-sequences."""
    n = _tri_cross(p0, p1, p2)
    tw = math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    l2 = max(_d2(p0, p1), _d2(p1, p2), _d2(p2, p0))
    return n, (l2 / tw if tw > 0 else math.inf), tw


class _Remesher:
    """Editable triangle mesh: faces as lists (None when deleted), vertex->face sets.

    Boundary vertices carry (loop id, arc-length parameter on the original loop);
    sharp corners of the original boundary are pinned.
    """

    COS_MIN = 0.5  # min cosine between a face normal before and after an operation

    def __init__(self, v: np.ndarray, f: np.ndarray, loops: list[np.ndarray],
                 polylines: list[_Polyline], corner_window: float):
        self.P = v.tolist()
        self.F = f.tolist()
        nv = len(self.P)
        self.vf = [set() for _ in range(nv)]
        for i, (a, b, c) in enumerate(self.F):
            self.vf[a].add(i)
            self.vf[b].add(i)
            self.vf[c].add(i)
        self.pl = polylines
        self.vloop = [-1] * nv
        self.vs = [0.0] * nv
        self.vfix = [False] * nv
        for li, (lp, pl) in enumerate(zip(loops, polylines)):
            for k, x in enumerate(lp.tolist()):
                self.vloop[x] = li
                self.vs[x] = float(pl.s[k])
            for k in pl.corners(corner_window, 50.0).tolist():
                self.vfix[int(lp[k])] = True
        self.vb = [x >= 0 for x in self.vloop]

    # -- array views --------------------------------------------------------
    def arrays(self):
        fl = [x for x in self.F if x is not None]
        return np.asarray(self.P, dtype=np.float64), np.asarray(fl, dtype=np.int64).reshape(-1, 3)

    def compact_faces(self):
        self.F = [x for x in self.F if x is not None]
        vf = [set() for _ in range(len(self.P))]
        for i, (a, b, c) in enumerate(self.F):
            vf[a].add(i)
            vf[b].add(i)
            vf[c].add(i)
        self.vf = vf

    def _valence(self, v):
        return len(self.vf[v]) + (1 if self.vb[v] else 0)

    # -- split ----------------------------------------------------------------
    def split_long(self, hi: float) -> int:
        hi2 = hi * hi
        P, F, vf = self.P, self.F, self.vf
        pv, fa = self.arrays()
        e = unique_edges(fa)
        l2 = ((pv[e[:, 0]] - pv[e[:, 1]]) ** 2).sum(1)
        # longest edge first (Rivara-style bisection terminates; depth-first may not)
        sel = np.flatnonzero(l2 > hi2)
        heap = list(zip((-l2[sel]).tolist(), e[sel, 0].tolist(), e[sel, 1].tolist()))
        heapq.heapify(heap)
        nsplit = 0
        while heap:
            _, a, b = heapq.heappop(heap)
            fs = vf[a] & vf[b]
            if not fs:
                continue
            pa, pb = P[a], P[b]
            if _d2(pa, pb) <= hi2:
                continue
            m = len(P)
            P.append([(pa[0] + pb[0]) * 0.5, (pa[1] + pb[1]) * 0.5, (pa[2] + pb[2]) * 0.5])
            vf.append(set())
            self.vb.append(len(fs) == 1)
            self.vloop.append(-1)
            self.vs.append(0.0)
            self.vfix.append(False)
            for fi in fs:
                x, y, z = F[fi]
                if (x == a and y == b) or (x == b and y == a):
                    u, w, c = x, y, z
                elif (y == a and z == b) or (y == b and z == a):
                    u, w, c = y, z, x
                else:
                    u, w, c = z, x, y
                if len(fs) == 1:  # boundary edge: u -> w runs along the loop
                    li = self.vloop[u]
                    self.vloop[m] = li
                    self.vs[m] = self.pl[li].mid(self.vs[u], self.vs[w])
                F[fi] = [u, m, c]
                g = len(F)
                F.append([m, w, c])
                vf[w].discard(fi)
                vf[w].add(g)
                vf[m].add(fi)
                vf[m].add(g)
                vf[c].add(g)
                dc = _d2(P[m], P[c])
                if dc > hi2:
                    heapq.heappush(heap, (-dc, m, c))
            dm = _d2(P[m], pa)
            if dm > hi2:
                heapq.heappush(heap, (-dm, a, m))
                heapq.heappush(heap, (-dm, m, b))
            nsplit += 1
        return nsplit

    # -- collapse -------------------------------------------------------------
    def try_collapse(self, a: int, b: int, hi2: float, aspect_cap: float) -> bool:
        """Collapse edge (a, b) if all checks pass; b is removed (after a possible swap)."""
        P, F, vf, vb, vfix = self.P, self.F, self.vf, self.vb, self.vfix
        fa, fb = vf[a], vf[b]
        fs = fa & fb
        nf = len(fs)
        if nf == 0 or nf > 2:
            return False
        s_new = None
        if nf == 1:  # boundary edge: slide along the original boundary
            if not (vb[a] and vb[b]):
                return False
            if vfix[a] and vfix[b]:
                return False
            if vfix[b]:
                a, b = b, a
                fa, fb = fb, fa
            if vfix[a]:
                p = list(P[a])
            else:
                (fi,) = fs
                t = F[fi]
                i = t.index(a)
                u, w = (a, b) if t[(i + 1) % 3] == b else (b, a)
                pl = self.pl[self.vloop[a]]
                s_new = pl.mid(self.vs[u], self.vs[w])
                p = pl.at1(s_new)
        else:
            if vb[a] and vb[b]:
                return False  # would pinch the boundary into a non-manifold vertex
            if vb[b]:
                a, b = b, a
                fa, fb = fb, fa
            if vb[a]:
                p = list(P[a])  # never move a boundary vertex inwards
            else:
                pa, pb = P[a], P[b]
                p = [(pa[0] + pb[0]) * 0.5, (pa[1] + pb[1]) * 0.5, (pa[2] + pb[2]) * 0.5]
        opp = set()
        for fi in fs:
            opp.update(F[fi])
        opp.discard(a)
        opp.discard(b)
        na = set()
        for fi in fa:
            na.update(F[fi])
        nb = set()
        for fi in fb:
            nb.update(F[fi])
        na.discard(a)
        na.discard(b)
        nb.discard(a)
        nb.discard(b)
        if (na & nb) != opp:
            return False  # link condition (vertices)
        if nf == 2:
            # link condition (edges): c-d must not lie in both links, i.e. faces
            # (a, c, d) and (b, c, d) must not both exist (they would merge)
            c, d = opp
            with_a = with_b = False
            for fi in vf[c] & vf[d]:
                t = F[fi]
                with_a = with_a or a in t
                with_b = with_b or b in t
            if with_a and with_b:
                return False
        for x in na | nb:
            if _d2(p, P[x]) > hi2:
                return False
        rest = (fa | fb) - fs
        if not rest:
            return False
        cos_min = self.COS_MIN
        for fi in rest:
            tri = F[fi]
            q = [P[x] for x in tri]
            n0, asp0, t0 = _tri_aspect(q[0], q[1], q[2])
            q = [p if (x == a or x == b) else P[x] for x in tri]
            n1, asp, tw = _tri_aspect(q[0], q[1], q[2])
            dot = n0[0] * n1[0] + n0[1] * n1[1] + n0[2] * n1[2]
            if tw <= 0 or dot <= cos_min * t0 * tw:
                return False
            if asp > aspect_cap and asp > asp0:
                return False  # would create a (worse) sliver
        # perform: remove faces on the edge, rename b -> a
        for fi in fs:
            for x in F[fi]:
                vf[x].discard(fi)
            F[fi] = None
        for fi in vf[b]:
            tri = F[fi]
            tri[tri.index(b)] = a
            fa.add(fi)
        vf[b] = set()
        P[a] = p
        if s_new is not None:
            self.vs[a] = s_new
        return True

    def collapse_short(self, lo: float, hi: float, aspect_cap: float) -> int:
        lo2, hi2 = lo * lo, hi * hi
        total = 0
        for _ in range(2):
            pv, fa = self.arrays()
            e = unique_edges(fa)
            l2 = ((pv[e[:, 0]] - pv[e[:, 1]]) ** 2).sum(1)
            sel = np.flatnonzero(l2 < lo2)
            sel = sel[np.argsort(l2[sel], kind="stable")]
            n = 0
            P, vf = self.P, self.vf
            for a, b in e[sel].tolist():
                if not vf[a] or not vf[b]:
                    continue
                if _d2(P[a], P[b]) >= lo2:
                    continue
                if self.try_collapse(a, b, hi2, aspect_cap):
                    n += 1
            total += n
            if n == 0:
                break
        return total

    # -- flip -----------------------------------------------------------------
    def _flip_setup(self, a, b):
        F, vf = self.F, self.vf
        fs = vf[a] & vf[b]
        if len(fs) != 2:
            return None
        f, g = fs
        t = F[f]
        i = t.index(a)
        if t[(i + 1) % 3] != b:
            f, g = g, f
            t = F[f]
            i = t.index(a)
        c = t[(i + 2) % 3]
        tg = F[g]
        j = tg.index(b)
        if tg[(j + 1) % 3] != a:
            return None  # inconsistent orientation (cannot happen for valid input)
        d = tg[(j + 2) % 3]
        if c == d or (vf[c] & vf[d]):
            return None
        return f, g, c, d

    def _flip_geometry(self, a, b, c, d):
        """(ok, old_max_aspect, new_max_aspect) for flipping (a,b) -> (c,d)."""
        P = self.P
        pa, pb, pc, pd = P[a], P[b], P[c], P[d]
        o1, oa1, ot1 = _tri_aspect(pa, pb, pc)
        o2, oa2, ot2 = _tri_aspect(pb, pa, pd)
        n1, na1, nt1 = _tri_aspect(pa, pd, pc)
        n2, na2, nt2 = _tri_aspect(pd, pb, pc)
        if nt1 <= 0 or nt2 <= 0 or ot1 <= 0 or ot2 <= 0:
            return False, 0.0, 0.0
        cm = self.COS_MIN
        for n, tn in ((n1, nt1), (n2, nt2)):
            for o, to in ((o1, ot1), (o2, ot2)):
                if n[0] * o[0] + n[1] * o[1] + n[2] * o[2] <= cm * tn * to:
                    return False, 0.0, 0.0
        if n1[0] * n2[0] + n1[1] * n2[1] + n1[2] * n2[2] <= cm * nt1 * nt2:
            return False, 0.0, 0.0
        return True, max(oa1, oa2), max(na1, na2)

    def _do_flip(self, a, b, f, g, c, d):
        F, vf = self.F, self.vf
        F[f] = [a, d, c]
        F[g] = [d, b, c]
        vf[b].discard(f)
        vf[a].discard(g)
        vf[d].add(f)
        vf[c].add(g)

    def _flip_valence_ok(self, a, b):
        # after the flip a and b lose a face: keep interior >= 3 faces, boundary >= 2
        vf, vb = self.vf, self.vb
        for x in (a, b):
            if len(vf[x]) - 1 < (2 if vb[x] else 3):
                return False
        return True

    def flip_valence(self, aspect_cap: float) -> int:
        pv, fa = self.arrays()
        e = unique_edges(fa)
        vb = self.vb
        nflip = 0
        for a, b in e.tolist():
            s = self._flip_setup(a, b)
            if s is None:
                continue
            f, g, c, d = s
            if not self._flip_valence_ok(a, b):
                continue
            va, vbb, vc, vd = (self._valence(x) for x in (a, b, c, d))
            ta, tb, tc, td = (4 if vb[x] else 6 for x in (a, b, c, d))
            before = abs(va - ta) + abs(vbb - tb) + abs(vc - tc) + abs(vd - td)
            after = abs(va - 1 - ta) + abs(vbb - 1 - tb) + abs(vc + 1 - tc) + abs(vd + 1 - td)
            if after >= before:
                continue
            ok, old_a, new_a = self._flip_geometry(a, b, c, d)
            if not ok or new_a > max(old_a, aspect_cap):
                continue
            self._do_flip(a, b, f, g, c, d)
            nflip += 1
        return nflip

    # -- relaxation + projection -------------------------------------------
    def relax_and_project(self, surf: _SurfaceProjector, relax: bool = True):
        pv, fa = self.arrays()
        nv = pv.shape[0]
        used = np.zeros(nv, dtype=bool)
        used[fa.ravel()] = True
        u, w, key, _ = edge_keys(fa)
        _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
        bh = cnt[inv] == 1
        bu, bw = u[bh], w[bh]
        isb = np.zeros(nv, dtype=bool)
        isb[bu] = True
        self.vb = isb.tolist()
        new = pv.copy()
        if relax:
            first = np.unique(key, return_index=True)[1]
            e = np.stack([np.minimum(u, w), np.maximum(u, w)], 1)[first]
            s = np.zeros((nv, 3))
            for d in range(3):
                s[:, d] = (np.bincount(e[:, 0], weights=pv[e[:, 1], d], minlength=nv)
                           + np.bincount(e[:, 1], weights=pv[e[:, 0], d], minlength=nv))
            deg = np.bincount(e.ravel(), minlength=nv).astype(np.float64)
            q = s / np.maximum(deg, 1)[:, None]
            vn = vertex_normals(pv, fa)
            dlt = q - pv
            dlt -= vn * (dlt * vn).sum(1, keepdims=True)  # tangential part only
            inner = used & ~isb
            new[inner] = pv[inner] + dlt[inner]
        vloop = np.asarray(self.vloop, dtype=np.int64)
        vloop[~isb] = -1
        inner = np.flatnonzero(used & (vloop < 0))
        if inner.size:
            new[inner] = surf.project(new[inner])
        vs = np.asarray(self.vs, dtype=np.float64)
        vfix = np.asarray(self.vfix, dtype=bool)
        nxt = np.full(nv, -1, dtype=np.int64)
        prv = np.full(nv, -1, dtype=np.int64)
        nxt[bu] = bw
        prv[bw] = bu
        for li, pl in enumerate(self.pl):
            sel = np.flatnonzero(used & (vloop == li))
            if sel.size == 0:
                continue
            if relax:
                mv = sel[~vfix[sel]]
                dn = np.mod(vs[nxt[mv]] - vs[mv], pl.T)
                dp = np.mod(vs[mv] - vs[prv[mv]], pl.T)
                vs[mv] = np.mod(vs[mv] + 0.5 * (dn - dp), pl.T)
            new[sel] = pl.at(vs[sel])
        self.vs = vs.tolist()
        self.P = new.tolist()

    # -- final quality pass -----------------------------------------------
    def fix_slivers(self, max_aspect: float, hi2: float, surf: _SurfaceProjector) -> int:
        """Flip or collapse faces with aspect > max_aspect or folded against the surface."""
        total = 0
        for _ in range(20):
            pv, fa = self.arrays()
            fids = [i for i, x in enumerate(self.F) if x is not None]
            asp = aspect_ratios(pv, fa)
            _, ref_n = surf.project(pv[fa].mean(1), return_normals=True)
            folded = (face_normals(pv, fa) * ref_n).sum(1) < 0
            asp[folded] = np.inf
            bad = np.flatnonzero(asp > max_aspect)
            if bad.size == 0:
                break
            bad = bad[np.argsort(-asp[bad])]
            changed = 0
            P, F = self.P, self.F
            for k in bad.tolist():
                fi = fids[k]
                tri = F[fi]
                if tri is None:
                    continue
                q = [P[x] for x in tri]
                _, asp_now, _ = _tri_aspect(q[0], q[1], q[2])
                if asp_now <= max_aspect and not folded[k]:
                    continue
                edges = sorted((_d2(q[i], q[(i + 1) % 3]), tri[i], tri[(i + 1) % 3])
                               for i in range(3))
                _, u, w = edges[-1]
                s = self._flip_setup(u, w)
                if s is not None and self._flip_valence_ok(u, w):
                    f, g, c, d = s
                    ok, old_a, new_a = self._flip_geometry(u, w, c, d)
                    if ok and new_a < old_a:
                        self._do_flip(u, w, f, g, c, d)
                        changed += 1
                        continue
                for _, u, w in edges:
                    if self.try_collapse(u, w, hi2, max_aspect):
                        changed += 1
                        break
            total += changed
            if changed == 0:
                break
        return total


def remesh_isotropic(vertices: np.ndarray, faces: np.ndarray, target_edge: float,
                     iterations: int = 8, where: str = "mesh"
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic remeshing (Botsch & Kobbelt 2004) of a manifold triangle mesh, open or closed.

    vertices: (N, 3) float metres; faces: (F, 3) int; target_edge: desired edge
    length L in metres.  Each iteration splits edges > 4/3 L, collapses edges
    < 4/5 L (link condition, no new edge > 4/3 L, no normal flips, boundary vertices
    only collapse along the boundary), flips edges towards valence 6 (interior) / 4
    (boundary), relaxes tangentially and projects back: interior vertices onto the
    nearest point of the original triangles, boundary vertices onto their original
    boundary loop (they slide along it by arc length, so they never leave or
    reorder on it; boundary corners sharper than 50 degrees at the scale of L are
    pinned).  A final pass removes triangles with aspect ratio > 6 where possible.

    The input is checked with :func:`validate_mesh` (errors start with ``where``).
    Returns (V (N', 3) float64, F (F', 3) int64) that passes validate_mesh, with the
    input's orientation and number of boundary loops; unreferenced input vertices are
    dropped.  MeshError if target_edge is not a positive length or is so coarse for
    this mesh that a valid result (aspect ratio <= 10) cannot be produced.
    """
    validate_mesh(vertices, faces, where)
    try:
        L = float(target_edge)
    except (TypeError, ValueError):
        raise MeshError(f"{where}: target_edge {target_edge!r} is not a number; "
                        f"expected a positive length in metres") from None
    if not (math.isfinite(L) and L > 0):
        raise MeshError(f"{where}: target_edge is {target_edge!r}; expected a positive "
                        f"finite length in metres")
    try:
        n_iter = int(iterations)
    except (TypeError, ValueError):
        n_iter = -1
    if n_iter != iterations or n_iter < 0:
        raise MeshError(f"{where}: iterations is {iterations!r}; expected an integer >= 0")
    v0, f0, _ = compact(np.asarray(vertices, dtype=np.float64), as_faces(faces))
    loops = boundary_loops(f0)
    surf = _SurfaceProjector(v0, f0)
    polylines = [_Polyline(v0[lp]) for lp in loops]

    hi = 4.0 / 3.0 * L
    lo = 4.0 / 5.0 * L
    aspect_cap = 6.0
    m = _Remesher(v0, f0, loops, polylines, corner_window=L)
    for _ in range(n_iter):
        m.split_long(hi)
        m.collapse_short(lo, hi, aspect_cap)
        m.compact_faces()
        m.flip_valence(aspect_cap)
        m.relax_and_project(surf)
    for _ in range(3):
        if m.fix_slivers(aspect_cap, hi * hi, surf) == 0:
            break
        m.relax_and_project(surf, relax=False)
    pv, fa = m.arrays()
    v_out, f_out, _ = compact(pv, fa)
    out_where = f"{where} (remeshed with target_edge {L:g} m)"
    worst = float(aspect_ratios(v_out, f_out).max())
    if not worst <= 10.0:
        raise MeshError(f"{out_where}: a face has aspect ratio {worst:.3g}; expected <= 10 "
                        f"(target_edge too coarse for this mesh?)")
    validate_mesh(v_out, f_out, out_where)
    n_loops = len(boundary_loops(f_out))
    if n_loops != len(loops):
        raise MeshError(f"{out_where}: remeshing changed the number of boundary loops from "
                        f"{len(loops)} to {n_loops}; expected it unchanged")
    return v_out, f_out.astype(np.int64)
