"""A two-grid cycle on the incremental potential: a coarse-space (Galerkin) Newton step over
vertex clusters and a block-Jacobi smoother. The neural stepper corrects the network's
answer with it; the classical stepper's ``solver="twogrid"`` uses it in place of Newton-PCG.

The network's error on held-out motions is smooth: the garment as a whole lags or leads the
waist by 5-13 mm, the lowest modes of the cloth, which a few hops of message passing carry
worst. One Galerkin Newton step on the incremental potential restricted to piecewise-constant
displacements of ``C`` vertex clusters removes much of it for the cost of one gradient, one
Hessian evaluation and a dense 3C x 3C solve: with ``C = 1`` it is a rigid translation of all
free vertices.

For ``x + P d`` (P (3N, 3C): vertex i of cluster c moves by d_c; pinned vertices by nothing)
the step solves ``(P^T H P) d = -P^T g`` on the solver's PSD Hessian approximation H (the
blocks the Taichi kernels build: spring blocks, rank-one hinge blocks, the per-vertex
diagonal), then backtracks along ``P d`` until the energy drops (never raising it). The
smoother (:func:`jacobi_smooth`) damps the fine-scale error the coarse space cannot hold.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from . import mesh_ops
from .energy import StepInputs


def cluster_labels(rest: np.ndarray, faces: np.ndarray, pinned: np.ndarray, count: int) -> np.ndarray:
    """Cluster of each vertex (N,) int64 in [0, C), -1 for pinned vertices: ``count`` seeds by
    farthest-point sampling over the free rest positions (N,3) m, each free vertex joining
    the seed nearest in mesh hops (so clusters are connected patches of the garment)."""
    n = len(rest)
    free = np.flatnonzero(~pinned)
    labels = np.full(n, -1, np.int64)
    if len(free) == 0 or count < 1:
        return labels
    count = min(count, len(free))
    seeds = [free[np.argmin(rest[free, 1])]]  # start at the lowest free vertex: deterministic
    d = np.linalg.norm(rest[free] - rest[seeds[0]], axis=1)
    for _ in range(count - 1):
        seeds.append(free[int(np.argmax(d))])
        d = np.minimum(d, np.linalg.norm(rest[free] - rest[seeds[-1]], axis=1))
    if count == 1:
        labels[free] = 0
        return labels
    e = mesh_ops.unique_edges(np.asarray(faces, np.int64))
    A = csr_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    hops = shortest_path(A, unweighted=True, directed=False, indices=np.asarray(seeds))
    labels[free] = np.argmin(hops[:, free], axis=0)
    return labels


class _GalerkinPlan:
    """P^T H P as sparse products with a fixed pattern, built once per (garment, clustering).

    H is a sum of element terms, so P^T H P = S B S^T + W diag(c) W^T + Q D Q^T: springs
    (S: 3C x 3M, +I at the cluster of a free end i and -I at that of a free end j, B the
    3x3 spring blocks), hinges (each a rank-one term c g g^T; W: 3C x M holds P^T g) and the
    per-vertex diagonal blocks D (Q: 3C x 3F, I at each free vertex's cluster). A spring
    inside one cluster, or a hinge with all four vertices in one, does not deform under that
    cluster's translation (its blocks cancel; a dihedral angle's gradient sums to zero), so
    only the elements that span clusters enter (at 4879 vertices and 128 clusters: 7.5k of
    15k springs, 5.5k of 14k hinges)."""

    def __init__(self, model, labels: np.ndarray, C: int):
        self.C = n = C
        n3 = 3 * n
        k3 = np.arange(3)
        spr = np.concatenate([model.edges, model.shear]).astype(np.int64).reshape(-1, 2)
        li, lj = labels[spr[:, 0]], labels[spr[:, 1]]
        self.spr = np.flatnonzero(li != lj)  # includes springs to a pinned vertex (label -1)
        M = len(self.spr)
        rows, cols, vals = [], [], []
        for lab, sign in ((li[self.spr], 1.0), (lj[self.spr], -1.0)):
            ok = lab >= 0
            m = np.flatnonzero(ok)
            rows.append((3 * lab[m, None] + k3).ravel())
            cols.append((3 * m[:, None] + k3).ravel())
            vals.append(np.full(3 * len(m), sign))
        self.S = csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n3, 3 * M))
        self.n_spr = len(spr)
        H = len(model.hinges)
        self.n_hin = H
        if H:
            lab = labels[np.asarray(model.hinges, np.int64)]
            self.hin = np.flatnonzero((lab != lab[:, :1]).any(1))
            lh = lab[self.hin]
            self.h_ok = np.repeat(lh >= 0, 3, 1)  # (Mh, 12): entries of free vertices
            r = (3 * lh[:, :, None] + k3).reshape(len(lh), 12)
            c = np.repeat(np.arange(len(lh)), 12).reshape(len(lh), 12)
            self.h_rows, self.h_cols = r[self.h_ok], c[self.h_ok]
        self.free = np.flatnonzero(labels >= 0)
        F = len(self.free)
        self.Q = csr_matrix((np.ones(3 * F), ((3 * labels[self.free, None] + k3).ravel(), np.arange(3 * F))),
                            shape=(n3, 3 * F))

    @staticmethod
    def _blockdiag(blocks: np.ndarray):
        from scipy.sparse import bsr_matrix

        m = len(blocks)
        return bsr_matrix((blocks, np.arange(m), np.arange(m + 1)), shape=(3 * m, 3 * m))

    def assemble(self, K) -> np.ndarray:
        """P^T H P (3C, 3C) from the Hessian blocks the kernels hold (after ``K._hessian()``)."""
        from scipy.sparse import diags

        n3 = 3 * self.C
        out = np.zeros((n3, n3))
        if self.n_spr and len(self.spr):
            B = K.Hs.to_numpy().astype(np.float64)[: self.n_spr][self.spr]
            out += (self.S @ self._blockdiag(B) @ self.S.T).toarray()
        if self.n_hin and len(self.hin):
            hg = K.hg.to_numpy().astype(np.float64)[: 4 * self.n_hin].reshape(self.n_hin, 12)[self.hin]
            hc = K.hc.to_numpy().astype(np.float64)[: self.n_hin][self.hin]
            W = csr_matrix((hg[self.h_ok], (self.h_rows, self.h_cols)), shape=(n3, len(self.hin)))
            out += (W @ diags(hc) @ W.T).toarray()
        D = K.D.to_numpy().astype(np.float64)[self.free]
        out += (self.Q @ self._blockdiag(D) @ self.Q.T).toarray()
        return out


def _plan(K, model, labels: np.ndarray, C: int) -> _GalerkinPlan:
    """The plan for (model, labels), kept on the garment's kernels K (one clustering each)."""
    cached = getattr(K, "_galerkin_plan", None)
    if cached is None or cached[0] != (id(model), C) or not np.array_equal(cached[1], labels):
        cached = ((id(model), C), labels.copy(), _GalerkinPlan(model, labels, C))
        K._galerkin_plan = cached
    return cached[2]


def coarse_correction(K, model, inputs: StepInputs, x: np.ndarray, labels: np.ndarray,
                      iterations: int = 1) -> np.ndarray:
    """``x`` (N,3) m after ``iterations`` Galerkin Newton steps over the clusters ``labels``
    (N,) (see :func:`cluster_labels`) on the energy of ``inputs``; K: the garment's
    ClothKernels. Each step only lowers the energy (or leaves x unchanged)."""
    C = int(labels.max()) + 1
    if C < 1:
        return x
    K.set_inputs(inputs)
    x = x.copy()
    moving = labels >= 0
    for _ in range(iterations):
        g = K.gradient(x, free_only=True)
        K._hessian()
        gc = np.stack([np.bincount(labels[moving], g[moving, k], C) for k in range(3)], 1).ravel()
        Hc = _plan(K, model, labels, C).assemble(K)
        Hc = 0.5 * (Hc + Hc.T)
        try:
            d = -np.linalg.solve(Hc + 1e-12 * np.trace(Hc) / len(Hc) * np.eye(len(Hc)), gc)
        except np.linalg.LinAlgError:
            break
        slope = float(gc @ d)
        if not slope < 0:
            break
        step = np.zeros_like(x)
        step[moving] = d.reshape(C, 3)[labels[moving]]
        E0 = K.energy(x)
        alpha, moved = 1.0, False
        for _ in range(12):
            xn = x + alpha * step
            if K.energy(xn) <= E0 + 1e-4 * alpha * slope:
                x, moved = xn, True
                break
            alpha *= 0.5
        if not moved:
            break
    return x


def two_grid_cycle(K, model, inputs: StepInputs, x: np.ndarray, labels: np.ndarray, smooth: int,
                   sweeps: int = 1) -> np.ndarray:
    """``x`` (N,3) m after a two-grid cycle on the energy of ``inputs``: a coarse step over
    ``labels``, then ``sweeps`` times ``smooth`` block-Jacobi steps and another coarse step
    (smooth = 0: the coarse step alone). Coarse first: a rigid or smooth motion (a free
    fall) is then taken exactly and the smoother only sees the fine error; the coarse step
    after it removes the smooth error the smoother's uneven diagonal scaling puts back.
    Each coarse step assembles and factors its own Hessian: reusing the first step's factor
    saved about 13 ms per step at 5k vertices but cost accuracy (held-out run, two sweeps
    after the network: 2.52 -> 3.10 mm)."""
    x = coarse_correction(K, model, inputs, x, labels)
    if smooth:
        for _ in range(sweeps):
            x = jacobi_smooth(K, inputs, x, smooth)
            x = coarse_correction(K, model, inputs, x, labels)
    return x


def jacobi_smooth(K, inputs: StepInputs, x: np.ndarray, steps: int) -> np.ndarray:
    """``x`` (N,3) m after ``steps`` block-Jacobi gradient steps (the classical solver's 3x3
    diagonal preconditioner) on the energy of ``inputs``, each backtracked until the energy
    drops: the smoother of a two-grid cycle, it damps the fine-scale error the coarse step
    cannot represent."""
    K.set_inputs(inputs)
    x = x.copy()
    E0 = K.energy(x) if steps else 0.0
    for _ in range(steps):
        d = K.jacobi_step(x)
        g = K.grad.to_numpy().astype(np.float64)  # the free-only gradient jacobi_step just took
        slope = float(np.sum(g * d))
        if not slope < 0:
            break
        alpha, moved = 1.0, False
        for _ in range(8):
            xn = x + alpha * d
            E = K.energy(xn)
            if E <= E0 + 1e-4 * alpha * slope:
                x, E0, moved = xn, E, True
                break
            alpha *= 0.5
        if not moved:
            break
    return x
