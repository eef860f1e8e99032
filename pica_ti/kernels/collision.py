"""Body collision: exact nearest points on a moving body mesh, push-out, and the cubic penalty.

Conventions: metres, y up, points ``(N,3)``, body faces ``(F,3)`` integer indices of an
outward-oriented closed triangle mesh.

:class:`BodyCollider` keeps a uniform grid over the body's bounding box that is rebuilt every
frame by :meth:`BodyCollider.update` (count pass with integer atomics, block prefix sum, fill
pass). :meth:`BodyCollider.query` returns, for each point, the exact nearest point on the
body among the triangles within a radius. The search first visits grid cells in rings of growing
Chebyshev distance around the point's cell until a triangle within the radius turns up (or
no unvisited cell can hold one), then scans the remaining cells of the box of the sphere
through that candidate; cells and triangles whose bounding box (and, for triangles, plane) is
farther than the running best are skipped. This is exact and touches far fewer cells than the
whole box of the query sphere.

:func:`collision_energy` evaluates the cubic penalty ``kappa * max(eps - (x-p).n, 0)^3`` and
its gradient in a Taichi kernel; the differentiable torch form (the fitting loss of the
paper's Eq. 15) is :mod:`pica_ti.avatar.penalty`.

Persistent per-body data live in Taichi ndarrays allocated in ``__init__`` (sized from F and
V; the cell table and the cell-entry list grow only if a frame needs more). Per-call inputs
and outputs are numpy arrays passed straight to the kernels (zero-copy on the CPU backend),
so every kernel compiles once per process and precision, not once per collider.
"""

import math
import numbers

import numpy as np
import taichi as ti
import torch

from pica_ti import runtime
from pica_ti.errors import MeshError, PicaError

__all__ = ["BodyCollider", "collision_energy", "checked_points", "checked_scalar", "to_numpy_array"]

_ND = ti.types.ndarray()
_SCAN_BLOCK = 1024  # cells per block of the prefix sum
#: a body of at most this many faces builds its grid in one serial launch (BodyCollider.update):
#: six launches cost about 1 ms to dispatch here, the serial build of a garment's body proxy
#: (~550 faces) far less; above it the parallel passes run
SERIAL_BUILD_MAX_FACES = 4096

# closest-point regions (which feature of the triangle holds the nearest point)
REGION_FACE = 0
REGION_VERTEX = (1, 2, 3)  # vertex k of the face
REGION_EDGE = (4, 5, 6)  # edge k: (face[k], face[(k+1)%3])


# ----------------------------------------------------------------------------------------
# Taichi functions and kernels
# ----------------------------------------------------------------------------------------
@ti.func
def _v3(a: ti.template(), i):
    return ti.Vector([a[i, 0], a[i, 1], a[i, 2]])


@ti.func
def _tri(ftri: ti.template(), f, k):
    return ti.Vector([ftri[f, k, 0], ftri[f, k, 1], ftri[f, k, 2]])


@ti.func
def _normalized(v):
    n = v.norm()
    out = v * 0.0
    if n > 0.0:
        out = v / n
    return out


@ti.func
def _closest_on_triangle(p, a, b, c):
    """Ericson's Voronoi-region closest point: returns (barycentrics (3,), region code)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = ab.dot(ap)
    d2 = ac.dot(ap)
    bp = p - b
    d3 = ab.dot(bp)
    d4 = ac.dot(bp)
    cp = p - c
    d5 = ab.dot(cp)
    d6 = ac.dot(cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    tiny = 1e-30
    u = 1.0
    v = 0.0
    w = 0.0
    region = 1
    if d1 <= 0.0 and d2 <= 0.0:  # vertex a
        region = 1
    elif d3 >= 0.0 and d4 <= d3:  # vertex b
        u = 0.0
        v = 1.0
        region = 2
    elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:  # edge ab
        t = d1 / ti.max(d1 - d3, tiny)
        u = 1.0 - t
        v = t
        region = 4
    elif d6 >= 0.0 and d5 <= d6:  # vertex c
        u = 0.0
        w = 1.0
        region = 3
    elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:  # edge ca
        t = d2 / ti.max(d2 - d6, tiny)
        u = 1.0 - t
        w = t
        region = 6
    elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:  # edge bc
        t = (d4 - d3) / ti.max((d4 - d3) + (d5 - d6), tiny)
        u = 0.0
        v = 1.0 - t
        w = t
        region = 5
    else:  # interior
        denom = 1.0 / ti.max(va + vb + vc, tiny)
        v = vb * denom
        w = vc * denom
        u = 1.0 - v - w
        region = 0
    return ti.Vector([u, v, w]), region


@ti.func
def _face_pass(verts: ti.template(), faces: ti.template(), ftri: ti.template(), fbox: ti.template(),
               fcross: ti.template(), fnormal: ti.template(), fcell: ti.template(), cnt: ti.template(),
               ox, oy, oz, h, nx, ny, nz):
    """Per face: corner coordinates, AABB, normals; count the grid cells its AABB overlaps.
    Returns the total of the counts."""
    o = ti.Vector([ox, oy, oz])
    dims = ti.Vector([nx, ny, nz])
    total = 0
    for f in range(faces.shape[0]):
        a = _v3(verts, faces[f, 0])
        b = _v3(verts, faces[f, 1])
        c = _v3(verts, faces[f, 2])
        for j in ti.static(range(3)):
            ftri[f, 0, j] = a[j]
            ftri[f, 1, j] = b[j]
            ftri[f, 2, j] = c[j]
        lo = ti.min(a, ti.min(b, c))
        hi = ti.max(a, ti.max(b, c))
        cr = (b - a).cross(c - a)
        un = _normalized(cr)
        for j in ti.static(range(3)):
            fbox[f, 0, j] = lo[j]
            fbox[f, 1, j] = hi[j]
            fcross[f, j] = cr[j]
            fnormal[f, j] = un[j]
        i0 = ti.Vector([0, 0, 0])
        i1 = ti.Vector([0, 0, 0])
        for j in ti.static(range(3)):
            i0[j] = ti.min(ti.max(int(ti.floor((lo[j] - o[j]) / h)), 0), dims[j] - 1)
            i1[j] = ti.min(ti.max(int(ti.floor((hi[j] - o[j]) / h)), 0), dims[j] - 1)
            fcell[f, 0, j] = i0[j]
            fcell[f, 1, j] = i1[j]
        for iz in range(i0[2], i1[2] + 1):
            for iy in range(i0[1], i1[1] + 1):
                for ix in range(i0[0], i1[0] + 1):
                    ti.atomic_add(cnt[(iz * ny + iy) * nx + ix], 1)
        total += (i1[0] - i0[0] + 1) * (i1[1] - i0[1] + 1) * (i1[2] - i0[2] + 1)
    return total


@ti.func
def _vertex_pass(vf_start: ti.template(), vf_face: ti.template(), fcross: ti.template(), vnormal: ti.template()):
    """Per vertex (gather over incident faces, no atomics): area-weighted unit normal."""
    for v in range(vnormal.shape[0]):
        sa = ti.Vector([0.0, 0.0, 0.0])
        for e in range(vf_start[v], vf_start[v + 1]):
            sa += _v3(fcross, vf_face[e])
        na = _normalized(sa)
        for j in ti.static(range(3)):
            vnormal[v, j] = na[j]


@ti.func
def _fill_pass(fcell: ti.template(), cursor: ti.template(), entries: ti.template(), nx, ny):
    """Register each face in every cell its AABB overlaps (slots from the prefix sum)."""
    for f in range(fcell.shape[0]):
        for iz in range(fcell[f, 0, 2], fcell[f, 1, 2] + 1):
            for iy in range(fcell[f, 0, 1], fcell[f, 1, 1] + 1):
                for ix in range(fcell[f, 0, 0], fcell[f, 1, 0] + 1):
                    slot = ti.atomic_add(cursor[(iz * ny + iy) * nx + ix], 1)
                    entries[slot] = f


@ti.kernel
def _k_faces(verts: _ND, faces: _ND, ftri: _ND, fbox: _ND, fcross: _ND, fnormal: _ND, fcell: _ND, cnt: _ND,
             ox: float, oy: float, oz: float, h: float, nx: int, ny: int, nz: int) -> int:
    return _face_pass(verts, faces, ftri, fbox, fcross, fnormal, fcell, cnt, ox, oy, oz, h, nx, ny, nz)


@ti.kernel
def _k_vertices(vf_start: _ND, vf_face: _ND, fcross: _ND, vnormal: _ND):
    _vertex_pass(vf_start, vf_face, fcross, vnormal)


@ti.func
def _vertex_pseudo_normal(vid, vf_start: ti.template(), vf_face: ti.template(), vf_corner: ti.template(),
                          ftri: ti.template(), fnormal: ti.template()):
    """Angle-weighted pseudo-normal (unnormalised) of vertex ``vid``, gathered on demand."""
    sp = ti.Vector([0.0, 0.0, 0.0])
    for e in range(vf_start[vid], vf_start[vid + 1]):
        f = vf_face[e]
        k = vf_corner[e]
        p0 = _tri(ftri, f, k)
        e1 = _tri(ftri, f, (k + 1) % 3) - p0
        e2 = _tri(ftri, f, (k + 2) % 3) - p0
        ang = ti.atan2(e1.cross(e2).norm(), e1.dot(e2))
        sp += ang * _v3(fnormal, f)
    return sp


@ti.kernel
def _k_scan_blocks(cnt: _ND, ncell: int, bs: int, bsum: _ND):
    for b in range((ncell + bs - 1) // bs):
        s = 0
        for i in range(b * bs, ti.min((b + 1) * bs, ncell)):
            s += cnt[i]
        bsum[b] = s


@ti.kernel
def _k_scan_top(bsum: _ND, nb: int):
    acc = 0
    ti.loop_config(serialize=True)
    for b in range(nb):
        s = bsum[b]
        bsum[b] = acc
        acc += s


@ti.kernel
def _k_scan_write(cnt: _ND, ncell: int, bs: int, bsum: _ND, start: _ND, cursor: _ND, total: int):
    """Exclusive prefix sum of the counts into start/cursor; zeroes the counts for next frame."""
    for b in range((ncell + bs - 1) // bs):
        acc = bsum[b]
        for i in range(b * bs, ti.min((b + 1) * bs, ncell)):
            start[i] = acc
            cursor[i] = acc
            acc += cnt[i]
            cnt[i] = 0
    start[ncell] = total


@ti.kernel
def _k_fill(fcell: _ND, cursor: _ND, entries: _ND, nx: int, ny: int):
    _fill_pass(fcell, cursor, entries, nx, ny)


@ti.kernel
def _k_build_serial(verts: _ND, faces: _ND, ftri: _ND, fbox: _ND, fcross: _ND, fnormal: _ND, fcell: _ND, cnt: _ND,
                    vf_start: _ND, vf_face: _ND, vnormal: _ND, start: _ND, cursor: _ND, entries: _ND,
                    ox: float, oy: float, oz: float, h: float, nx: int, ny: int, nz: int, capacity: int) -> int:
    """The whole grid build of :meth:`BodyCollider.update` in one serial launch (a body proxy
    of a few hundred faces costs less to build than six launches cost to dispatch): faces,
    vertex normals, the exclusive prefix sum of the counts (zeroing them) and, when the
    entries fit in ``capacity``, the fill. Returns the number of entries (the caller grows
    the list and fills it when that exceeds the capacity)."""
    total = 0
    ti.loop_config(serialize=True)
    for _ in range(1):
        total = _face_pass(verts, faces, ftri, fbox, fcross, fnormal, fcell, cnt, ox, oy, oz, h, nx, ny, nz)
        _vertex_pass(vf_start, vf_face, fcross, vnormal)
        ncell = nx * ny * nz
        acc = 0
        for i in range(ncell):
            start[i] = acc
            cursor[i] = acc
            acc += cnt[i]
            cnt[i] = 0
        start[ncell] = total
        if total <= capacity:
            _fill_pass(fcell, cursor, entries, nx, ny)
    return total


@ti.func
def _box_dist2(p, lo, hi):
    d = ti.max(lo - p, ti.max(p - hi, 0.0))
    return d.dot(d)


@ti.func
def _scan_cell(p, ix, iy, iz, o, h, nx, ny, start: ti.template(), entries: ti.template(), fbox: ti.template(),
               ftri: ti.template(), fnormal: ti.template(), best2, bestf, bestb, bestr):
    """Test the triangles of cell (ix, iy, iz) against the running best (squared distance,
    face index with ties to the lowest, barycentrics, region); skipped when the cell's box
    is farther than the running best. A triangle is tested exactly only when both its box and
    its plane are within the running best (each a lower bound of its distance)."""
    clo = o + ti.Vector([ix, iy, iz]) * h
    if _box_dist2(p, clo, clo + h) <= best2:
        cell = (iz * ny + iy) * nx + ix
        for e in range(start[cell], start[cell + 1]):
            f = entries[e]
            blo = ti.Vector([fbox[f, 0, 0], fbox[f, 0, 1], fbox[f, 0, 2]])
            bhi = ti.Vector([fbox[f, 1, 0], fbox[f, 1, 1], fbox[f, 1, 2]])
            if _box_dist2(p, blo, bhi) <= best2:
                a = _tri(ftri, f, 0)
                pd = (p - a).dot(_v3(fnormal, f))
                if pd * pd <= best2 * (1.0 + 1e-5):
                    b = _tri(ftri, f, 1)
                    c = _tri(ftri, f, 2)
                    bary, reg = _closest_on_triangle(p, a, b, c)
                    q = bary[0] * a + bary[1] * b + bary[2] * c
                    d2 = (p - q).dot(p - q)
                    if d2 < best2 or (d2 == best2 and (bestf < 0 or f < bestf)):
                        best2 = d2
                        bestf = f
                        bestb = bary
                        bestr = reg
    return best2, bestf, bestb, bestr


@ti.kernel
def _k_query(pts: _ND, ftri: _ND, fbox: _ND, faces: _ND, fnormal: _ND, fadj: _ND,
             vnormal: _ND, vf_start: _ND, vf_face: _ND, vf_corner: _ND, start: _ND, entries: _ND,
             ox: float, oy: float, oz: float, h: float, nx: int, ny: int, nz: int,
             radius: float, rings: int,
             o_face: _ND, o_bary: _ND, o_point: _ND, o_dist: _ND, o_normal: _ND, o_signed: _ND):
    o = ti.Vector([ox, oy, oz])
    dims = ti.Vector([nx, ny, nz])
    glo = o - radius
    ghi = o + dims * h + radius
    slack = 1e-5 * h
    for i in range(pts.shape[0]):
        p = _v3(pts, i)
        best2 = radius * radius
        bestf = -1
        bestb = ti.Vector([0.0, 0.0, 0.0])
        bestr = 0
        if (p >= glo).all() and (p <= ghi).all():
            c = ti.Vector([0, 0, 0])
            m = h
            for j in ti.static(range(3)):
                rel = (p[j] - o[j]) / h
                c[j] = int(ti.floor(rel))
                fr = rel - c[j]
                m = ti.min(m, ti.min(fr, 1.0 - fr) * h)
            # phase 1: rings of growing Chebyshev distance until a candidate is found; rings
            # before r0 hold no grid cell (p outside the grid)
            r0 = 0
            for j in ti.static(range(3)):
                r0 = ti.max(r0, ti.max(-c[j], c[j] - (dims[j] - 1)))
            r_done = r0 - 1
            for r in range(r0, rings):
                if r > 0:
                    lb = (r - 1) * h + m - slack
                    if lb > 0.0 and lb * lb > best2:
                        break
                for dz in range(ti.max(-r, -c[2]), ti.min(r, nz - 1 - c[2]) + 1):
                    iz = c[2] + dz
                    for dy in range(ti.max(-r, -c[1]), ti.min(r, ny - 1 - c[1]) + 1):
                        iy = c[1] + dy
                        full = (ti.abs(dz) == r) or (ti.abs(dy) == r)
                        dx = -r
                        dxe = r
                        step = 2 * r
                        if full:
                            dx = ti.max(-r, -c[0])
                            dxe = ti.min(r, nx - 1 - c[0])
                            step = 1
                        while dx <= dxe:
                            ix = c[0] + dx
                            if ix >= 0 and ix < nx:
                                best2, bestf, bestb, bestr = _scan_cell(
                                    p, ix, iy, iz, o, h, nx, ny, start, entries, fbox, ftri, fnormal,
                                    best2, bestf, bestb, bestr)
                            dx += step
                r_done = r
                if bestf >= 0:
                    break
                # this ring already reaches past the grid on every side: nothing is left
                if c[0] - r <= 0 and c[1] - r <= 0 and c[2] - r <= 0 and \
                        c[0] + r >= nx - 1 and c[1] + r >= ny - 1 and c[2] + r >= nz - 1:
                    break
            # phase 2: the cells not yet visited that overlap the box of the best-distance sphere
            if bestf >= 0:
                rr = ti.sqrt(best2) + slack
                i0 = ti.Vector([0, 0, 0])
                i1 = ti.Vector([0, 0, 0])
                for j in ti.static(range(3)):
                    i0[j] = ti.max(int(ti.floor((p[j] - rr - o[j]) / h)), 0)
                    i1[j] = ti.min(int(ti.floor((p[j] + rr - o[j]) / h)), dims[j] - 1)
                for iz in range(i0[2], i1[2] + 1):
                    for iy in range(i0[1], i1[1] + 1):
                        for ix in range(i0[0], i1[0] + 1):
                            cheb = ti.max(ti.abs(ix - c[0]), ti.max(ti.abs(iy - c[1]), ti.abs(iz - c[2])))
                            if cheb > r_done:  # the rings up to r_done are done
                                best2, bestf, bestb, bestr = _scan_cell(
                                    p, ix, iy, iz, o, h, nx, ny, start, entries, fbox, ftri, fnormal,
                                    best2, bestf, bestb, bestr)
        o_face[i] = bestf
        if bestf >= 0:
            f = bestf
            a = _tri(ftri, f, 0)
            b = _tri(ftri, f, 1)
            cc = _tri(ftri, f, 2)
            q = bestb[0] * a + bestb[1] * b + bestb[2] * cc
            dist = (p - q).norm()
            fn = _v3(fnormal, f)
            nrm = _normalized(bestb[0] * _v3(vnormal, faces[f, 0]) + bestb[1] * _v3(vnormal, faces[f, 1])
                              + bestb[2] * _v3(vnormal, faces[f, 2]))
            if nrm.norm() == 0.0:
                nrm = fn
            pn = fn
            if bestr >= 1 and bestr <= 3:
                pn = _vertex_pseudo_normal(faces[f, bestr - 1], vf_start, vf_face, vf_corner, ftri, fnormal)
            elif bestr >= 4:
                g = fadj[f, bestr - 4]
                if g >= 0:
                    pn = fn + _v3(fnormal, g)
            sgn = 1.0
            if (p - q).dot(pn) < 0.0:
                sgn = -1.0
            for j in ti.static(range(3)):
                o_bary[i, j] = bestb[j]
                o_point[i, j] = q[j]
                o_normal[i, j] = nrm[j]
            o_dist[i] = dist
            o_signed[i] = sgn * dist
        else:
            for j in ti.static(range(3)):
                o_bary[i, j] = 0.0
                o_point[i, j] = ti.math.nan
                o_normal[i, j] = 0.0
            o_dist[i] = ti.math.inf
            o_signed[i] = ti.math.inf


@ti.kernel
def _k_energy(x: _ND, p: _ND, n: _ND, active: _ND, eps: float, kappa: float, e: _ND, g: _ND):
    """Per contact: energy kappa*gap^3 and its gradient -3*kappa*gap^2*n (per-item writes)."""
    for i in range(x.shape[0]):
        ei = 0.0
        gi = ti.Vector([0.0, 0.0, 0.0])
        if active[i] != 0:
            ni = _v3(n, i)
            gap = eps - (_v3(x, i) - _v3(p, i)).dot(ni)
            if gap > 0.0:
                ei = kappa * gap * gap * gap
                gi = -3.0 * kappa * gap * gap * ni
        e[i] = ei
        for j in ti.static(range(3)):
            g[i, j] = gi[j]


# ----------------------------------------------------------------------------------------
# input checking
# ----------------------------------------------------------------------------------------
def to_numpy_array(name: str, a) -> np.ndarray:
    if isinstance(a, torch.Tensor):
        t = a.detach()
        if t.dtype in (torch.bfloat16,):
            t = t.float()
        return t.cpu().numpy()
    if isinstance(a, np.ndarray):
        return a
    try:
        return np.asarray(a)
    except Exception as exc:  # noqa: BLE001 - report any conversion failure as an input error
        raise PicaError(f"{name}: expected a numpy array or torch tensor, got {type(a).__name__}") from exc


def checked_points(name: str, a, rows: int | None = None, finite: bool = True,
            err: type[PicaError] = PicaError) -> np.ndarray:
    """Validated C-contiguous copy of an (N,3) coordinate array in the runtime float type."""
    arr = to_numpy_array(name, a)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise err(f"{name}: expected an (N,3) array of coordinates in metres, got shape {tuple(arr.shape)}")
    if rows is not None and arr.shape[0] != rows:
        raise err(f"{name}: expected {rows} rows (one per vertex/point), got {arr.shape[0]}")
    if arr.dtype.kind not in "fiu":
        raise err(f"{name}: expected a real floating-point array, got dtype {arr.dtype}")
    out = np.array(arr, dtype=runtime.ensure().numpy_dtype, order="C", copy=True)
    if finite:
        if not np.isfinite(out).all():
            bad = ~np.isfinite(out).all(axis=1)
            i = int(np.flatnonzero(bad)[0])
            raise err(f"{name}: row {i} has a non-finite coordinate {arr[i].tolist()}; "
                      f"expected finite values (in the runtime precision)")
    return out


def checked_scalar(name: str, value, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        if isinstance(value, (np.ndarray, torch.Tensor)) and np.ndim(value) == 0:
            value = float(value)
        else:
            raise PicaError(f"{name}: expected a real number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise PicaError(f"{name}: expected a finite number, got {v}")
    if positive and not v > 0:
        raise PicaError(f"{name}: expected a value > 0, got {v}")
    if nonneg and not v >= 0:
        raise PicaError(f"{name}: expected a value >= 0, got {v}")
    return v


def _faces_array(faces, num_vertices: int) -> np.ndarray:
    arr = to_numpy_array("faces", faces)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] == 0:
        raise MeshError(f"faces: expected a non-empty (F,3) array of vertex indices, got shape {tuple(arr.shape)}")
    if arr.dtype.kind not in "iu":
        raise MeshError(f"faces: expected an integer array of vertex indices, got dtype {arr.dtype}")
    bad = ((arr < 0) | (arr >= num_vertices)).any(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise MeshError(f"faces: face {i} = {arr[i].tolist()} has a vertex index outside [0, {num_vertices})")
    return np.ascontiguousarray(arr, dtype=np.int32)


# ----------------------------------------------------------------------------------------
# the collider
# ----------------------------------------------------------------------------------------
class BodyCollider:
    """Nearest-point queries of points against a body triangle mesh via a uniform grid
    rebuilt every frame (Taichi kernels).

    ``faces`` (F,3) integer vertex indices of the outward-oriented closed body mesh (the
    topology is fixed for the collider's lifetime); ``num_vertices`` V; ``cell_size`` the
    grid cell edge in metres (default: the mean edge length of the first frame given to
    :meth:`update`, times 1.5). The grid never has more than ``max(32768, 8 F)`` cells; a body
    whose bounding box would need more gets proportionally larger cells (results stay exact).
    """

    def __init__(self, faces: np.ndarray, num_vertices: int, cell_size: float | None = None):
        if isinstance(num_vertices, bool) or not isinstance(num_vertices, numbers.Integral) or num_vertices < 3:
            raise PicaError(f"num_vertices: expected an integer >= 3, got {num_vertices!r}")
        self.num_vertices = int(num_vertices)
        self.faces = _faces_array(faces, self.num_vertices)
        self.num_faces = int(self.faces.shape[0])
        self.cell_size_arg = None if cell_size is None else checked_scalar("cell_size", cell_size, positive=True)
        self._build_topology()
        self._cfg = None
        self._h0: float | None = None
        self._grid = None  # (origin (3,), h, dims (3,), ncell)
        self._last_vertices: np.ndarray | None = None
        #: grid builds so far (an update to the vertices of the last one builds nothing)
        self.builds = 0
        self._alloc()

    # --- topology (numpy, once) ---------------------------------------------------------
    def _build_topology(self) -> None:
        f = self.faces.astype(np.int64)
        nv, nf = self.num_vertices, self.num_faces
        flat = f.ravel()
        order = np.argsort(flat, kind="stable")
        self._vf_face = np.ascontiguousarray(order // 3, dtype=np.int32)
        self._vf_corner = np.ascontiguousarray(order % 3, dtype=np.int32)
        counts = np.bincount(flat, minlength=nv)
        self._vf_start = np.zeros(nv + 1, np.int32)
        np.cumsum(counts, out=self._vf_start[1:])
        # neighbour across edge k = (f[k], f[(k+1)%3]); -1 on boundary / non-manifold edges
        a = f
        b = np.roll(f, -1, axis=1)
        key = (np.minimum(a, b) * nv + np.maximum(a, b)).ravel()
        o = np.argsort(key, kind="stable")
        ks = key[o]
        grp_start = np.r_[0, np.flatnonzero(ks[1:] != ks[:-1]) + 1]
        grp_size = np.diff(np.r_[grp_start, len(ks)])
        adj = np.full(nf * 3, -1, np.int64)
        pairs = grp_start[grp_size == 2]
        e0, e1 = o[pairs], o[pairs + 1]
        adj[e0] = e1 // 3
        adj[e1] = e0 // 3
        self._fadj = np.ascontiguousarray(adj.reshape(nf, 3), dtype=np.int32)
        self._edges = np.unique(np.sort(np.stack([a.ravel(), b.ravel()], 1), axis=1), axis=0)
        used = np.flatnonzero(counts)
        self._used = None if len(used) == nv else used  # e.g. a body-proxy subset of the faces

    # --- Taichi storage ---------------------------------------------------------------------
    def _alloc(self) -> None:
        cfg = runtime.ensure()
        real = runtime.real()
        nv, nf = self.num_vertices, self.num_faces
        self._cfg = cfg
        self._faces_nd = ti.ndarray(ti.i32, (nf, 3))
        self._faces_nd.from_numpy(self.faces)
        self._vf_start_nd = ti.ndarray(ti.i32, (nv + 1,))
        self._vf_start_nd.from_numpy(self._vf_start)
        self._vf_face_nd = ti.ndarray(ti.i32, (3 * nf,))
        self._vf_face_nd.from_numpy(self._vf_face)
        self._vf_corner_nd = ti.ndarray(ti.i32, (3 * nf,))
        self._vf_corner_nd.from_numpy(self._vf_corner)
        self._fadj_nd = ti.ndarray(ti.i32, (nf, 3))
        self._fadj_nd.from_numpy(self._fadj)
        self._ftri = ti.ndarray(real, (nf, 3, 3))
        self._fbox = ti.ndarray(real, (nf, 2, 3))
        self._fcell = ti.ndarray(ti.i32, (nf, 2, 3))  # first/last grid cell of each face's AABB
        self._fcross = ti.ndarray(real, (nf, 3))
        self._fnormal = ti.ndarray(real, (nf, 3))
        self._vnormal = ti.ndarray(real, (nv, 3))
        self._max_cells = max(32768, 8 * nf)
        self._cnt = ti.ndarray(ti.i32, (self._max_cells,))
        self._cnt.fill(0)
        self._start = ti.ndarray(ti.i32, (self._max_cells + 1,))
        self._cursor = ti.ndarray(ti.i32, (self._max_cells,))
        self._bsum = ti.ndarray(ti.i32, ((self._max_cells + _SCAN_BLOCK - 1) // _SCAN_BLOCK + 1,))
        self._entries_cap = 8 * nf + 1024
        self._entries = ti.ndarray(ti.i32, (self._entries_cap,))
        self._grid = None

    def _check_runtime(self) -> None:
        """Taichi was re-initialised since allocation: allocate again (and rebuild the frame)."""
        if runtime.ensure() is not self._cfg:
            last = self._last_vertices
            self._alloc()
            if last is not None:
                self.update(last)

    # --- per frame ----------------------------------------------------------------------
    @property
    def cell_size(self) -> float | None:
        """The grid cell edge (metres) of the current frame; None before the first update."""
        return None if self._grid is None else self._grid[1]

    def update(self, vertices) -> None:
        """Set the body's vertex positions for this frame and rebuild normals and the grid
        (nothing to do when they equal the last update's).

        ``vertices`` (V,3) numpy array or torch tensor, metres. Computes unit face normals,
        area-weighted unit vertex normals, angle-weighted vertex pseudo-normals, and the
        uniform grid (each triangle registered in every cell its bounding box overlaps).
        """
        v = checked_points("vertices", vertices, rows=self.num_vertices, err=MeshError)
        self._check_runtime()
        if self._grid is not None and np.array_equal(v, self._last_vertices):
            # the same frame again (a step starts on the body the last one ended on): the
            # normals and grid are already these
            return
        if self._h0 is None:
            if self.cell_size_arg is not None:
                self._h0 = self.cell_size_arg
            else:
                e = v[self._edges[:, 0]].astype(np.float64) - v[self._edges[:, 1]]
                mean_edge = float(np.linalg.norm(e, axis=1).mean())
                if not mean_edge > 0:
                    raise MeshError("vertices: every edge of the body mesh has zero length; "
                                    "expected a non-degenerate mesh (or pass cell_size)")
                self._h0 = 1.5 * mean_edge
        vu = v if self._used is None else v[self._used]  # the grid covers the vertices faces use
        lo = vu.min(axis=0).astype(np.float64)
        hi = vu.max(axis=0).astype(np.float64)
        ext = hi - lo
        h = self._h0
        dims = np.floor(ext / h).astype(np.int64) + 1
        while int(np.prod(dims)) > self._max_cells:
            h *= (float(np.prod(dims)) / self._max_cells) ** (1.0 / 3.0) * 1.001
            dims = np.floor(ext / h).astype(np.int64) + 1
        nx, ny, nz = (int(d) for d in dims)
        ncell = nx * ny * nz
        ox, oy, oz = (float(x) for x in lo)
        if self.num_faces <= SERIAL_BUILD_MAX_FACES:
            total = _k_build_serial(v, self._faces_nd, self._ftri, self._fbox, self._fcross, self._fnormal,
                                    self._fcell, self._cnt, self._vf_start_nd, self._vf_face_nd, self._vnormal,
                                    self._start, self._cursor, self._entries, ox, oy, oz, h, nx, ny, nz,
                                    self._entries_cap)
            if total > self._entries_cap:
                self._grow_entries(total)
                _k_fill(self._fcell, self._cursor, self._entries, nx, ny)
        else:
            total = _k_faces(v, self._faces_nd, self._ftri, self._fbox, self._fcross, self._fnormal, self._fcell,
                             self._cnt, ox, oy, oz, h, nx, ny, nz)
            _k_vertices(self._vf_start_nd, self._vf_face_nd, self._fcross, self._vnormal)
            nb = (ncell + _SCAN_BLOCK - 1) // _SCAN_BLOCK
            _k_scan_blocks(self._cnt, ncell, _SCAN_BLOCK, self._bsum)
            _k_scan_top(self._bsum, nb)
            _k_scan_write(self._cnt, ncell, _SCAN_BLOCK, self._bsum, self._start, self._cursor, int(total))
            if total > self._entries_cap:
                self._grow_entries(total)
            _k_fill(self._fcell, self._cursor, self._entries, nx, ny)
        self._grid = (np.array([ox, oy, oz]), float(h), (nx, ny, nz), ncell)
        self._last_vertices = v
        self.builds += 1

    @property
    def entries_capacity(self) -> int:
        """Slots of the grid's cell-entry list (grown when a frame needs more)."""
        return self._entries_cap

    def _grow_entries(self, total: int) -> None:
        self._entries_cap = int(total * 1.25) + 1024
        self._entries = ti.ndarray(ti.i32, (self._entries_cap,))

    def query(self, points, radius: float) -> dict[str, np.ndarray]:
        """Exact nearest points on the body of ``points`` (N,3) (metres) within ``radius`` (m).

        For each point: the nearest point on the body's triangles among all triangles within
        ``radius``; the same answer as a brute-force search over all triangles whenever the
        true nearest distance is <= radius (ties: lowest face index). Returns numpy arrays
        (floats in the runtime precision):

        - ``face`` (N,) int64, -1 where no triangle is within ``radius``;
        - ``bary`` (N,3) barycentrics of the nearest point in its face (0 where face == -1);
        - ``point`` (N,3) the nearest point (NaN where face == -1);
        - ``distance`` (N,) metres (inf where face == -1);
        - ``normal`` (N,3) unit barycentric interpolation of the area-weighted vertex normals at
          the nearest point (0 where face == -1);
        - ``signed`` (N,) signed distance, negative inside; the sign comes from the
          angle-weighted pseudo-normal of the face / edge / vertex holding the nearest point
          (exact for closed, outward-oriented meshes; inf where face == -1).

        ``radius`` above 10^6 grid cells is treated as 10^6 cells.
        """
        r = checked_scalar("radius", radius, positive=True)
        p = checked_points("points", points)
        self._check_runtime()
        if self._grid is None:
            raise PicaError("BodyCollider.query: no body positions yet; call update(vertices) first")
        return self._query(p, r)

    def _query(self, p: np.ndarray, r: float) -> dict[str, np.ndarray]:
        n = p.shape[0]
        dt = self._cfg.numpy_dtype
        out = {
            "face": np.empty(n, np.int64),
            "bary": np.empty((n, 3), dt),
            "point": np.empty((n, 3), dt),
            "distance": np.empty(n, dt),
            "normal": np.empty((n, 3), dt),
            "signed": np.empty(n, dt),
        }
        if n == 0:
            return out
        origin, h, (nx, ny, nz), _ = self._grid
        r = min(r, 1e6 * h)  # keeps cell indices in int32 range
        rings = int(math.ceil(r / h)) + 3
        _k_query(p, self._ftri, self._fbox, self._faces_nd, self._fnormal, self._fadj_nd,
                 self._vnormal, self._vf_start_nd, self._vf_face_nd, self._vf_corner_nd,
                 self._start, self._entries,
                 float(origin[0]), float(origin[1]), float(origin[2]), h, nx, ny, nz, r, rings,
                 out["face"], out["bary"], out["point"], out["distance"], out["normal"], out["signed"])
        return out

    def push_out(self, points, eps: float, radius: float) -> np.ndarray:
        """Copy of ``points`` (N,3) with every point inside the body or within ``eps`` (m) of it
        moved to ``nearest point + eps * normal``.

        Only points with a body triangle within ``radius`` (m, must exceed ``eps``) are
        considered; the others are returned unchanged, as are points whose signed distance is
        already >= eps. The move is repeated (up to 10 passes, later passes moving outside
        points along the direction away from their nearest point) until all considered
        points have signed distance >= ``eps * 0.999``.
        """
        e = checked_scalar("eps", eps, nonneg=True)
        r = checked_scalar("radius", radius, positive=True)
        if not e < r:
            raise PicaError(f"eps: expected a value < radius ({r}), got {e}")
        x = checked_points("points", points)
        self._check_runtime()
        if self._grid is None:
            raise PicaError("BodyCollider.push_out: no body positions yet; call update(vertices) first")
        res = self._query(x, r)
        within = np.flatnonzero(res["face"] >= 0)
        idx = within[res["signed"][within] < e]
        if idx.size:
            x[idx] = res["point"][idx] + e * res["normal"][idx]
        target = e * (1.0 - 2e-4)
        for _ in range(10):
            if idx.size == 0:
                break
            sub = self._query(np.ascontiguousarray(x[idx]), r)
            bad = (sub["face"] < 0) | (sub["signed"] < target)
            idx, s = idx[bad], {k: v[bad] for k, v in sub.items()}
            if idx.size == 0:
                break
            found = s["face"] >= 0
            idx, s = idx[found], {k: v[found] for k, v in s.items()}
            d = x[idx] - s["point"]
            away = s["signed"] > 0
            direction = np.where(away[:, None], d / np.maximum(s["distance"], 1e-30)[:, None], s["normal"])
            x[idx] = s["point"] + e * direction
        return x


# ----------------------------------------------------------------------------------------
# energy
# ----------------------------------------------------------------------------------------
def collision_energy(x, p, n, eps: float, kappa: float) -> tuple[float, np.ndarray]:
    """Cubic penalty ``J = sum_i kappa * max(eps - (x_i - p_i).n_i, 0)^3`` and ``dJ/dx``.

    ``x`` (N,3) points (m); ``p`` (N,3) their contact points on the body — a row is an active
    contact when it is finite (NaN rows, as :meth:`BodyCollider.query` returns for points with
    no triangle in range, are skipped); ``n`` (N,3) contact normals (unit, finite on active
    rows); ``eps`` >= 0 (m) the contact offset; ``kappa`` >= 0 the stiffness (J/m^3).
    Returns ``(energy, gradient (N,3))``; the gradient is ``-3 kappa gap^2 n_i`` on rows with
    ``gap = eps - (x_i - p_i).n_i > 0`` and 0 elsewhere. Evaluated by a Taichi kernel (one
    write per item) and a float64 sum.
    """
    e = checked_scalar("eps", eps, nonneg=True)
    k = checked_scalar("kappa", kappa, nonneg=True)
    xa = checked_points("x", x)
    pa = checked_points("p", p, rows=xa.shape[0], finite=False)
    na = checked_points("n", n, rows=xa.shape[0], finite=False)
    active = np.isfinite(pa).all(axis=1)
    bad = active & ~np.isfinite(na).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise PicaError(f"n: row {i} is not finite ({na[i].tolist()}) although p[{i}] is an active contact")
    dt = runtime.ensure().numpy_dtype
    nn = xa.shape[0]
    en = np.empty(nn, dt)
    grad = np.empty((nn, 3), dt)
    if nn == 0:
        return 0.0, grad
    _k_energy(xa, pa, na, active.astype(np.int32), e, k, en, grad)
    return float(en.sum(dtype=np.float64)), grad
