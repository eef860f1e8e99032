"""A coarse-space correction of a predicted cloth step (used after the neural stepper).

The network's error on held-out motions is smooth: the garment as a whole lags or leads the
waist by 5-13 mm, the lowest modes of the cloth, which a few hops of message passing carry
worst. One Galerkin Newton step on the incremental potential restricted to piecewise-constant
displacements of ``C`` vertex clusters removes much of it for the cost of one gradient, one
Hessian evaluation and a dense 3C x 3C solve: with ``C = 1`` it is a rigid translation of all
free vertices.

For ``x + P d`` (P (3N, 3C): vertex i of cluster c moves by d_c; pinned vertices by nothing)
the step solves ``(P^T H P) d = -P^T g`` on the solver's PSD Hessian approximation H (the
blocks the Taichi kernels build: spring blocks, rank-one hinge blocks, the per-vertex
diagonal), then backtracks along ``P d`` until the energy drops (never raising it).
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from .. import mesh_ops
from ..energy import StepInputs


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


def _galerkin(K, model, labels: np.ndarray, C: int) -> np.ndarray:
    """P^T H P (3C, 3C) from the Hessian blocks the kernels hold (after ``K._hessian()``)."""
    n3 = 3 * C
    out = np.zeros(n3 * n3)
    ab = np.arange(3)

    def add(ci, cj, blocks, sign=1.0):
        ok = (ci >= 0) & (cj >= 0)
        ci, cj, blocks = ci[ok], cj[ok], blocks[ok]
        idx = ((3 * ci)[:, None, None] + ab[None, :, None]) * n3 + (3 * cj)[:, None, None] + ab[None, None, :]
        out[:] += np.bincount(idx.ravel(), (sign * blocks).ravel(), n3 * n3)

    # A spring inside one cluster, or a hinge with all four vertices in one, does not deform
    # under that cluster's translation (its blocks cancel; a dihedral angle's gradient sums to
    # zero), so only the elements that span clusters are assembled (at 4879 vertices and 128
    # clusters: 68 -> 31 ms for the assembly).
    spr = np.concatenate([model.edges, model.shear]).astype(np.int64)
    if len(spr):
        Hs = K.Hs.to_numpy().astype(np.float64)[: len(spr)]
        li, lj = labels[spr[:, 0]], labels[spr[:, 1]]
        span = li != lj
        Hs, li, lj = Hs[span], li[span], lj[span]
        add(li, li, Hs)
        add(lj, lj, Hs)
        add(li, lj, Hs, -1.0)
        add(lj, li, Hs, -1.0)
    if len(model.hinges):
        H = len(model.hinges)
        hg = K.hg.to_numpy().astype(np.float64)[: 4 * H].reshape(H, 4, 3)
        hc = K.hc.to_numpy().astype(np.float64)[:H]
        lab = labels[model.hinges]
        span = (lab != lab[:, :1]).any(1)
        hg, hc, lab = hg[span], hc[span], lab[span]
        for a in range(4):
            for b in range(4):
                add(lab[:, a], lab[:, b], hc[:, None, None] * hg[:, a, :, None] * hg[:, b, None, :])
    D = K.D.to_numpy().astype(np.float64)[: model.num_vertices]
    add(labels, labels, D)
    return out.reshape(n3, n3)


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
        Hc = _galerkin(K, model, labels, C)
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
