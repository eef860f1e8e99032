"""Strain limiting (Provot 1995) as Taichi kernels: the neural stepper's position safeguard.

One pass: every edge longer than ``limit`` times its rest length moves its free endpoints
towards each other by its excess, split equally between the free ones (all of it on the
free end when the other is pinned); each vertex then takes the mean of the corrections of
its over-long edges (a Jacobi-style pass, so the result does not depend on edge order).
Passes repeat until no edge is over or ``iterations`` passes have run.

Per-edge corrections are written per edge and gathered per vertex through a CSR incidence
list, so no float atomics are needed. On the CPU backend all passes run in one serial
kernel: on a few-core CPU one pass over a garment costs less than dispatching one parallel
loop, and 50 passes would launch 100 of them (NOTES.md has the figures). After its first
pass that kernel re-tests only the edges at the vertices the previous pass moved (the others
cannot have changed), with the same result bit for bit: a garment whose few stubborn edges
hold it at the pass cap no longer pays for all its edges 50 times.
On a GPU each pass is two parallel loops (on a many-core CPU those might win too; the
choice is made by the backend only). Positions are float64 whatever the runtime
precision: the safeguard edits the stepper's float64 state in place of a solver, and
rounding it to float32 would move every vertex by up to 1e-7 of its coordinate.
"""

import numpy as np
import taichi as ti

from pica_ti import runtime
from pica_ti.errors import PicaError

VEC3 = ti.types.vector(3, ti.f64)
V3 = ti.types.ndarray(dtype=VEC3, ndim=1)
F1 = ti.types.ndarray(dtype=ti.f64, ndim=1)
I1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
I2 = ti.types.ndarray(dtype=ti.types.vector(2, ti.i32), ndim=1)


@ti.func
def _edge_correction(e, x: ti.template(), edges: ti.template(), rest: ti.template(), w: ti.template(), limit, corr: ti.template(), over: ti.template()) -> ti.i32:
    """Writes edge e's correction (excess along the edge, divided by its free end count)."""
    i, j = edges[e][0], edges[e][1]
    d = x[j] - x[i]
    length = d.norm()
    target = limit * rest[e]
    ws = w[i] + w[j]
    c = ti.Vector([0.0, 0.0, 0.0], ti.f64)
    o = 0
    if length > target and ws > 0.0:
        c = ((length - target) / (length * ws)) * d
        o = 1
    corr[e] = c
    over[e] = o
    return o


@ti.func
def _vertex_update(v, x: ti.template(), w: ti.template(), ptr: ti.template(), inc: ti.template(), corr: ti.template(), over: ti.template()):
    """Moves vertex v by the mean of its over-long edges' corrections (inc: 2e for the edge's
    first end, 2e + 1 for its second)."""
    if w[v] > 0.0:
        delta = ti.Vector([0.0, 0.0, 0.0], ti.f64)
        count = 0
        for k in range(ptr[v], ptr[v + 1]):
            e = inc[k] // 2
            if over[e]:
                sign = 1.0 if inc[k] % 2 == 0 else -1.0
                delta += sign * corr[e]
                count += 1
        if count > 0:
            x[v] += delta / count


@ti.kernel
def _limit_serial(x: V3, edges: I2, rest: F1, w: F1, ptr: I1, inc: I1, corr: V3, over: I1, limit: ti.f64,
                  iterations: ti.i32, active: I1, edge_stamp: I1, cand: I1, moved: I1, vertex_stamp: I1,
                  base: ti.i32) -> ti.i32:
    """All passes in one serial loop. After the first pass only the edges at a vertex the
    previous pass moved are tested again: any other edge kept its length, and it was not over
    (an over edge moves its free ends), so it is still not over. The result is the full
    pass's, bit for bit, at the cost of the few edges near the stubborn ones (a cloth that
    never quite meets the limit runs all its passes on a handful of edges). ``active`` (E,),
    ``edge_stamp`` (E,), ``cand``, ``moved``, ``vertex_stamp`` (N,) are scratch; the stamps
    must hold values below ``base`` on entry, and leave with values below base + iterations + 1
    (so a caller need not clear them between calls)."""
    passes = 0
    n_moved = 0
    ti.loop_config(serialize=True)
    for p in range(iterations):
        n_act = 0
        if p == 0:
            for e in range(edges.shape[0]):
                if _edge_correction(e, x, edges, rest, w, limit, corr, over):
                    active[n_act] = e
                    n_act += 1
        else:
            for k in range(n_moved):
                v = moved[k]
                for q in range(ptr[v], ptr[v + 1]):
                    e = inc[q] // 2
                    if edge_stamp[e] != base + p:
                        edge_stamp[e] = base + p
                        if _edge_correction(e, x, edges, rest, w, limit, corr, over):
                            active[n_act] = e
                            n_act += 1
        if n_act == 0:
            break
        # the vertices of this pass's over edges, once each
        n_cand = 0
        for k in range(n_act):
            for s in ti.static(range(2)):
                v = edges[active[k]][s]
                if vertex_stamp[v] != base + p + 1 and w[v] > 0.0:
                    vertex_stamp[v] = base + p + 1
                    cand[n_cand] = v
                    n_cand += 1
        for k in range(n_cand):
            _vertex_update(cand[k], x, w, ptr, inc, corr, over)
            moved[k] = cand[k]
        n_moved = n_cand
        passes += 1
    return passes


@ti.kernel
def _edge_pass(x: V3, edges: I2, rest: F1, w: F1, limit: ti.f64, corr: V3, over: I1) -> ti.i32:
    n_over = 0
    for e in range(edges.shape[0]):
        n_over += _edge_correction(e, x, edges, rest, w, limit, corr, over)
    return n_over


@ti.kernel
def _vertex_pass(x: V3, w: F1, ptr: I1, inc: I1, corr: V3, over: I1):
    for v in range(x.shape[0]):
        _vertex_update(v, x, w, ptr, inc, corr, over)


class StrainLimiter:
    """Strain limiting of one garment: edges (E,2) vertex indices, rest_lengths (E,) m > 0,
    free (N,) bool (False: pinned, never moved). Call it with positions (N,3) m."""

    def __init__(self, edges: np.ndarray, rest_lengths: np.ndarray, free: np.ndarray):
        edges = np.asarray(edges)
        rest = np.asarray(rest_lengths, dtype=np.float64)
        free = np.asarray(free, dtype=bool)
        n = len(free)
        if not np.issubdtype(edges.dtype, np.integer):
            raise PicaError(f"strain limiter: edges must hold integer vertex indices, got dtype {edges.dtype}")
        if edges.ndim != 2 or edges.shape[1] != 2 or len(edges) == 0:
            raise PicaError(f"strain limiter: edges must be a non-empty (E, 2) array, got shape {edges.shape}")
        if rest.shape != (len(edges),) or not np.all(np.isfinite(rest)) or not np.all(rest > 0):
            raise PicaError(f"strain limiter: rest_lengths must be {len(edges)} finite lengths > 0 "
                            f"(shape {rest.shape})")
        if edges.min() < 0 or edges.max() >= n:
            raise PicaError(f"strain limiter: edge indices must lie in [0, {n}), got [{edges.min()}, {edges.max()}]")
        self.n = n
        self.serial = runtime.ensure().arch == "cpu"
        ends = edges.reshape(-1).astype(np.int64)  # entry 2e + s: edge e's end s
        order = np.argsort(ends, kind="stable")
        ptr = np.zeros(n + 1, np.int32)
        ptr[1:] = np.cumsum(np.bincount(ends, minlength=n))
        self._edges = _nd(edges.astype(np.int32), ti.types.vector(2, ti.i32))
        self._rest = _nd(rest, ti.f64)
        self._w = _nd(free.astype(np.float64), ti.f64)
        self._ptr = _nd(ptr, ti.i32)
        self._inc = _nd(order.astype(np.int32), ti.i32)
        self._x = ti.ndarray(VEC3, shape=n)
        self._corr = ti.ndarray(VEC3, shape=len(edges))
        self._over = ti.ndarray(ti.i32, shape=len(edges))
        if self.serial:  # the active-set scratch (see _limit_serial)
            self._active = ti.ndarray(ti.i32, shape=len(edges))
            self._edge_stamp = _nd(np.zeros(len(edges), np.int32), ti.i32)
            self._cand = ti.ndarray(ti.i32, shape=n)
            self._moved = ti.ndarray(ti.i32, shape=n)
            self._vertex_stamp = _nd(np.zeros(n, np.int32), ti.i32)
            self._base = 1
        self.last_passes = 0

    def __call__(self, x: np.ndarray, limit: float, iterations: int = 50) -> np.ndarray:
        """Positions (N,3) m after up to ``iterations`` passes at ``limit`` (edge length over
        rest length, > 1); the number of passes that moved vertices is left in last_passes."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.n, 3):
            raise PicaError(f"strain limiter: positions must have shape ({self.n}, 3), got {x.shape}")
        if not limit > 1.0:
            raise PicaError(f"strain limiter: limit must be > 1, got {limit}")
        args = (self._edges, self._rest, self._w)
        if self.serial:
            iterations = int(iterations)
            if self._base + iterations + 1 >= 2 ** 31:
                self._edge_stamp.fill(0)
                self._vertex_stamp.fill(0)
                self._base = 1
            # the CPU kernel edits a numpy copy in place (no upload or download launches)
            out = np.array(x, dtype=np.float64, order="C", copy=True)
            self.last_passes = int(_limit_serial(out, *args, self._ptr, self._inc, self._corr, self._over,
                                                 float(limit), iterations, self._active, self._edge_stamp,
                                                 self._cand, self._moved, self._vertex_stamp, self._base))
            self._base += iterations + 1
            return out
        self._x.from_numpy(np.ascontiguousarray(x))
        self.last_passes = 0
        for _ in range(int(iterations)):
            if _edge_pass(self._x, *args, float(limit), self._corr, self._over) == 0:
                break
            _vertex_pass(self._x, self._w, self._ptr, self._inc, self._corr, self._over)
            self.last_passes += 1
        return self._x.to_numpy()


def _nd(a: np.ndarray, dtype):
    """A Taichi ndarray of ``dtype`` (a scalar or vector type) holding numpy array a."""
    out = ti.ndarray(dtype, shape=len(a))
    out.from_numpy(np.ascontiguousarray(a))
    return out
