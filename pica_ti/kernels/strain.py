"""Strain limiting (Provot 1995) as Taichi kernels: the neural stepper's position safeguard.

One pass: every edge longer than ``limit`` times its rest length moves its free endpoints
towards each other by its excess, split equally between the free ones (all of it on the
free end when the other is pinned); each vertex then takes the mean of the corrections of
its over-long edges (a Jacobi-style pass, so the result does not depend on edge order).
Passes repeat until no edge is over or ``iterations`` passes have run.

Per-edge corrections are written per edge and gathered per vertex through a CSR incidence
list, so no float atomics are needed. On the CPU backend all passes run in one serial
kernel: on a few-core CPU one pass over a garment costs less than dispatching one parallel
loop, and 50 passes would launch 100 of them (NOTES.md has the figures).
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
                  iterations: ti.i32) -> ti.i32:
    passes = 0
    ti.loop_config(serialize=True)
    for _ in range(iterations):
        n_over = 0
        for e in range(edges.shape[0]):
            n_over += _edge_correction(e, x, edges, rest, w, limit, corr, over)
        if n_over == 0:
            break
        for v in range(x.shape[0]):
            _vertex_update(v, x, w, ptr, inc, corr, over)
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
        self.last_passes = 0

    def __call__(self, x: np.ndarray, limit: float, iterations: int = 50) -> np.ndarray:
        """Positions (N,3) m after up to ``iterations`` passes at ``limit`` (edge length over
        rest length, > 1); the number of passes that moved vertices is left in last_passes."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.n, 3):
            raise PicaError(f"strain limiter: positions must have shape ({self.n}, 3), got {x.shape}")
        if not limit > 1.0:
            raise PicaError(f"strain limiter: limit must be > 1, got {limit}")
        self._x.from_numpy(np.ascontiguousarray(x))
        args = (self._edges, self._rest, self._w)
        if self.serial:
            self.last_passes = int(_limit_serial(self._x, *args, self._ptr, self._inc, self._corr, self._over,
                                                 float(limit), int(iterations)))
        else:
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
