"""The neural stepper's per-edge input features as one Taichi loop over every level's edges.

The layout is :data:`pica_ti.nn.features.EDGE_FEATURES`: offset x_r - x_s over the rest
length (3), strain at x and at the inertial guess (2), rest offset over rest length (3) and
log(rest length / 3 cm) (1). The static columns are computed once per garment, in float64
then rounded to float32 as the numpy reference does. One loop replaces the numpy version's
gathers and temporaries (NOTES.md has the timings).
"""
import numpy as np
import taichi as ti

from pica_ti import runtime
from pica_ti.errors import PicaError

VEC3 = ti.types.vector(3, ti.f64)


@ti.kernel
def _edge_features(x: ti.types.ndarray(dtype=VEC3, ndim=1), xp: ti.types.ndarray(dtype=VEC3, ndim=1),
                   ends: ti.types.ndarray(dtype=ti.types.vector(2, ti.i32), ndim=1),
                   rest: ti.types.ndarray(dtype=ti.f64, ndim=1), out: ti.types.ndarray(dtype=ti.f32, ndim=2)):
    for e in range(ends.shape[0]):
        s, r = ends[e][0], ends[e][1]
        L = rest[e]
        d = x[r] - x[s]
        dp = xp[r] - xp[s]
        for k in ti.static(range(3)):
            out[e, k] = ti.cast(d[k] / L, ti.f32)
        out[e, 3] = ti.cast(d.norm() / L - 1.0, ti.f32)
        out[e, 4] = ti.cast(dp.norm() / L - 1.0, ti.f32)


class EdgeFeatures:
    """Edge features of a multi-level graph: senders, receivers (per level (E_l,) int) and
    the rest positions (N,3) m. Called with positions x and the inertial guess x_pred (N,3)
    m, it returns per level a float32 (E_l, 9) array (row blocks of one new array)."""

    def __init__(self, senders, receivers, rest: np.ndarray):
        runtime.ensure()
        rest = np.asarray(rest, np.float64)
        self.n = len(rest)
        self.bounds = np.concatenate([[0], np.cumsum([len(s) for s in senders])]).astype(int)
        ends = np.concatenate([np.stack([np.asarray(s), np.asarray(r)], 1) for s, r in zip(senders, receivers)]
                              or [np.zeros((0, 2), np.int64)])
        if len(ends) and (ends.min() < 0 or ends.max() >= self.n):
            raise PicaError(f"edge features: edge ends must lie in [0, {self.n}), got [{ends.min()}, {ends.max()}]")
        offs = rest[ends[:, 1]] - rest[ends[:, 0]]
        L = np.linalg.norm(offs, axis=1)
        ends = ends.astype(np.int32)
        self.static = np.concatenate([offs / L[:, None], np.log(L / 0.03)[:, None]], 1).astype(np.float32)
        E = max(len(L), 1)
        self._ends = ti.ndarray(ti.types.vector(2, ti.i32), shape=E)
        self._rest = ti.ndarray(ti.f64, shape=E)
        if len(L):
            self._ends.from_numpy(ends)
            self._rest.from_numpy(L)
        self._out = ti.ndarray(ti.f32, shape=(E, 9))
        self._x = ti.ndarray(VEC3, shape=max(self.n, 1))
        self._xp = ti.ndarray(VEC3, shape=max(self.n, 1))

    def __call__(self, x: np.ndarray, x_pred: np.ndarray) -> list:
        for name, a in (("x", x), ("x_pred", x_pred)):
            if np.shape(a) != (self.n, 3):
                raise PicaError(f"edge features: {name} must have shape ({self.n}, 3), got {np.shape(a)}")
        self._x.from_numpy(np.ascontiguousarray(x, dtype=np.float64))
        self._xp.from_numpy(np.ascontiguousarray(x_pred, dtype=np.float64))
        _edge_features(self._x, self._xp, self._ends, self._rest, self._out)
        out = self._out.to_numpy()
        out[: len(self.static), 5:] = self.static
        b = self.bounds
        return [out[b[k]:b[k + 1]] for k in range(len(b) - 1)]
