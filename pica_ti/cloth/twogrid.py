"""A two-grid cycle on the incremental potential: a coarse-space (Galerkin) Newton step over
vertex clusters and a block-Jacobi smoother. The neural stepper corrects the network's
answer with it; the classical stepper's ``solver="twogrid"`` uses it in place of Newton-PCG.

The network's error on held-out motions is smooth: the garment as a whole lags or leads the
waist (NOTES.md has the figures), the lowest modes of the cloth, which a few hops of message passing carry
worst. One Galerkin Newton step on the incremental potential restricted to piecewise-constant
displacements of ``C`` vertex clusters removes much of it for the cost of one gradient, one
Hessian evaluation and a banded 3C x 3C Cholesky solve, all in one Taichi launch, plus its
line-search trials. With ``C = 1`` it is a rigid translation of all free vertices.

For ``x + P d`` (P (3N, 3C): vertex i of cluster c moves by d_c; pinned vertices by nothing)
the step solves ``(P^T H P) d = -P^T g`` on the solver's PSD Hessian approximation H (the
blocks the Taichi kernels build: spring blocks, rank-one hinge blocks, the per-vertex
diagonal), then backtracks along ``P d`` until the energy drops (never raising it). The
smoother (:func:`jacobi_smooth`) damps the fine-scale error the coarse space cannot hold.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import csc_matrix, csr_matrix
from scipy.sparse.csgraph import reverse_cuthill_mckee, shortest_path

from pica_ti import runtime
from pica_ti.mesh import topology as mesh_ops
from pica_ti.cloth.energy import StepInputs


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


class GalerkinPlan:
    """P^T H P as one fixed sparse map from element values, built once per (garment, clustering).

    H is a sum of element terms, so P^T H P is a sum of their blocks moved to cluster rows and
    columns: a spring block B between free ends in clusters a and b adds B at (a, a) and
    (b, b) and -B at (a, b) and (b, a); a hinge's rank-one term c g g^T adds its 3x3 block
    (k, l) at (cluster of vertex k, cluster of vertex l); a vertex's diagonal block D adds at
    (its cluster, its cluster). Pinned ends (label -1) drop out. A Taichi kernel writes every
    value once (``galerkin_values``) and one sparse product ``A @ values`` sums them, so no
    atomics and no per-step sparse-sparse products. A spring inside one cluster, or a hinge
    with all four vertices in one, does not deform under that cluster's translation (its
    blocks cancel; a dihedral angle's gradient sums to zero), so only the elements that span
    clusters enter (about half of them at 128 clusters)."""

    def __init__(self, model, labels: np.ndarray, C: int):
        import taichi as ti

        self.C = C
        self.labels = np.asarray(labels, np.int64).copy()
        self._band = None
        n3 = 3 * C
        r3 = np.arange(3)
        rows, cols = [], []  # (flat index into the 3C x 3C matrix, index into the values)
        spr = np.concatenate([model.edges, model.shear]).astype(np.int64).reshape(-1, 2)
        li, lj = labels[spr[:, 0]], labels[spr[:, 1]]
        self.spr = np.flatnonzero(li != lj)  # includes springs to a pinned vertex (label -1)
        la, lb = li[self.spr], lj[self.spr]
        val = 9 * np.arange(len(self.spr))[:, None, None] + 3 * r3[None, :, None] + r3[None, None, :]  # (M,3,3)
        for ra, cb, sign_ok in ((la, la, la >= 0), (lb, lb, lb >= 0), (la, lb, (la >= 0) & (lb >= 0)),
                                (lb, la, (la >= 0) & (lb >= 0))):
            q = np.flatnonzero(sign_ok)
            R = 3 * ra[q, None, None] + r3[None, :, None]
            Cc = 3 * cb[q, None, None] + r3[None, None, :]
            rows.append((R * n3 + Cc).ravel())
            cols.append(val[q].ravel())
        signs = [np.ones(len(rows[0]) + len(rows[1])), -np.ones(len(rows[2]) + len(rows[3]))]
        off = 9 * len(self.spr)
        self.hin = np.zeros(0, np.int64)
        if len(model.hinges):
            lab = labels[np.asarray(model.hinges, np.int64)]
            self.hin = np.flatnonzero((lab != lab[:, :1]).any(1))
            lh = lab[self.hin]  # (Mh, 4)
            k12 = np.arange(12)
            lv = lh[:, k12 // 3]  # (Mh, 12): cluster of each gradient entry's vertex
            R = 3 * lv + (k12 % 3)
            ok = (lv[:, :, None] >= 0) & (lv[:, None, :] >= 0)
            flat = R[:, :, None] * n3 + R[:, None, :]
            val = off + 144 * np.arange(len(self.hin))[:, None, None] + 12 * k12[:, None] + k12[None, :]
            rows.append(flat[ok])
            cols.append(val[ok])
            signs.append(np.ones(int(ok.sum())))
        off2 = off + 144 * len(self.hin)
        self.free = np.flatnonzero(labels >= 0)
        lf = labels[self.free]
        R = 3 * lf[:, None, None] + r3[None, :, None]
        Cc = 3 * lf[:, None, None] + r3[None, None, :]
        rows.append((R * n3 + Cc).ravel())
        cols.append((off2 + 9 * np.arange(len(self.free))[:, None, None] + 3 * r3[None, :, None]
                     + r3[None, None, :]).ravel())
        signs.append(np.ones(9 * len(self.free)))
        self.n_values = off2 + 9 * len(self.free)
        # CSC: its index array runs over the values, not over the 9 C^2 entries of the result
        self.A = csc_matrix((np.concatenate(signs), (np.concatenate(rows), np.concatenate(cols))),
                            shape=(n3 * n3, self.n_values))
        nd = lambda a: _ndarray(ti.i32, np.asarray(a, np.int32))  # noqa: E731
        self._spr, self._hin, self._free = nd(self.spr), nd(self.hin), nd(self.free)
        self._out = ti.ndarray(runtime.real(), shape=max(self.n_values, 1))

    def assemble(self, K) -> np.ndarray:
        """P^T H P (3C, 3C) from the Hessian blocks the kernels hold (after ``K.update_hessian()``)."""
        K.k["galerkin_values"](len(self.spr), len(self.hin), len(self.free), self._spr, self._hin, self._free,
                               K.Hs, K.hg, K.hc, K.D, self._out)
        values = self._out.to_numpy()[: self.n_values].astype(np.float64)
        n3 = 3 * self.C
        return (self.A @ values).reshape(n3, n3)

    def band(self):
        """The plan as a banded coarse matrix for the one-launch coarse step
        (:class:`pica_ti.kernels.energy.GalerkinBand`, built on first use). The clusters are
        renumbered by reverse Cuthill-McKee on their adjacency, which keeps the band narrow
        (measured on the 984-vertex benchmark skirt at 128 clusters: half-bandwidth 22
        clusters against 117 in the seeds' order), so the Cholesky factor costs about
        3C (3b)^2 / 2 multiply-adds instead of (3C)^3 / 6. Each off-diagonal entry is averaged
        with its transpose, as the dense path symmetrises."""
        if self._band is None:
            from pica_ti.kernels.energy import GalerkinBand

            C, n3 = self.C, 3 * self.C
            csr = self.A.tocsr()
            flat = np.flatnonzero(np.diff(csr.indptr))  # the dense entries some value reaches
            R, Cc = flat // n3, flat % n3
            adj = csr_matrix((np.ones(len(flat)), (R // 3, Cc // 3)), shape=(C, C))
            order = reverse_cuthill_mckee(adj, symmetric_mode=True)
            pos = np.empty(C, np.int64)
            pos[order] = np.arange(C)
            pr, pc = 3 * pos[R // 3] + R % 3, 3 * pos[Cc // 3] + Cc % 3
            hi, lo = np.maximum(pr, pc), np.minimum(pr, pc)
            bw = int((hi - lo).max()) if len(flat) else 0
            slot = hi * (bw + 1) + (hi - lo)
            S = csr_matrix((np.where(pr == pc, 1.0, 0.5), (slot, flat)), shape=(n3 * (bw + 1), n3 * n3))
            Ab = (S @ csr).tocsr()
            Ab.sum_duplicates()
            Ab.sort_indices()
            self._band = GalerkinBand(self.labels, (len(self.spr), len(self.hin), len(self.free)), self._spr,
                                      self._hin, self._free, self._out, Ab.indptr, Ab.indices, Ab.data, bw, pos)
        return self._band


def _ndarray(dtype, data: np.ndarray):
    """A Taichi ndarray holding ``data`` (at least one element, so empty selections work)."""
    import taichi as ti

    out = ti.ndarray(dtype, shape=max(len(data), 1))
    if len(data):
        out.from_numpy(np.ascontiguousarray(data))
    return out


def galerkin_plan(K, model, labels: np.ndarray, C: int) -> GalerkinPlan:
    """The plan for (model, labels), kept on the garment's kernels K (one clustering each)."""
    cached = K.galerkin_plan
    if cached is None or cached[0] != (id(model), C) or not np.array_equal(cached[1], labels):
        cached = ((id(model), C), labels.copy(), GalerkinPlan(model, labels, C))
        K.galerkin_plan = cached
    return cached[2]


def _band_of(K, model, labels: np.ndarray):
    """The banded plan of the clustering ``labels`` on K (None where no vertex is free)."""
    C = int(labels.max()) + 1
    return galerkin_plan(K, model, labels, C).band() if C >= 1 else None


def two_level_preconditioner(K, model, labels: np.ndarray):
    """The cluster space of ``labels`` (N,) with the Galerkin matrix P^T H P of K's current
    Hessian (after ``K.update_hessian()``) assembled into its band and factored, in one launch
    (:meth:`pica_ti.kernels.energy.ClothKernels.coarse_factor`), for
    :meth:`ClothKernels.pcg`; returns the :class:`pica_ti.kernels.energy.GalerkinBand`, or None
    where there is no free vertex or the matrix is not positive definite (then block Jacobi
    alone serves).

    Block Jacobi damps the error of single vertices but takes O(sqrt N) iterations to move a
    whole garment: the smooth, low-energy modes (a skirt swinging against its pins, a sheet
    sagging) are what PCG converges on last. Piecewise-constant cluster translations hold
    those modes; adding their exact Galerkin solve to the Jacobi preconditioner (additively,
    so it stays symmetric positive definite) leaves CG the modes between the two."""
    band = _band_of(K, model, labels)
    return band if band is not None and K.coarse_factor(band) else None


def coarse_correction(K, model, inputs: StepInputs, x: np.ndarray, labels: np.ndarray,
                      iterations: int = 1, loaded: bool = False) -> np.ndarray:
    """``x`` (N,3) m after ``iterations`` Galerkin Newton steps over the clusters ``labels``
    (N,) (see :func:`cluster_labels`) on the energy of ``inputs``; K: the garment's
    ClothKernels. Each step only lowers the energy (or leaves x unchanged). loaded: K already
    holds ``inputs`` (its last ``set_inputs``), so they are not loaded again."""
    if not loaded:
        K.set_inputs(inputs)
    return _coarse_steps(K, model, x, labels, iterations)


def _coarse_steps(K, model, x: np.ndarray, labels: np.ndarray, iterations: int) -> np.ndarray:
    """coarse_correction on the inputs K already holds."""
    band = _band_of(K, model, labels)
    if band is None:
        return x
    K.set_x(x)
    held = K.as_held(x)
    _coarse_on_device(K, band, iterations)
    return x + (K.get_x() - held)  # rows that never move (pins) keep their exact values


def _coarse_on_device(K, band, iterations: int) -> float:
    """``iterations`` Galerkin Newton steps from the kernels' x, which they leave at the
    result: per step one launch for the direction (:meth:`ClothKernels.coarse_direction`) and
    one per line-search trial. Returns the energy at the result (J)."""
    E = None
    for _ in range(iterations):
        ok, slope, E0 = K.coarse_direction(band)
        E = E0
        if not ok or not slope < 0:
            break
        alpha, moved = 1.0, False
        for _ in range(12):
            En = K.trial_energy(alpha)
            if En <= E0 + 1e-4 * alpha * slope:
                E, moved = En, True
                break
            alpha *= 0.5
        if not moved:
            K.restore_x0()
            break
    return K.energy() if E is None else E


def coarse_step_dense(K, model, x: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """One Galerkin Newton step as :func:`coarse_correction` takes it, on the host: the dense
    (3C, 3C) matrix from :meth:`GalerkinPlan.assemble`, LAPACK's solve, the line search over
    whole-energy evaluations: the independent reference of the one-launch banded step in the
    tests. K holds the inputs."""
    C = int(labels.max()) + 1
    if C < 1:
        return x
    x = x.copy()
    moving = labels >= 0
    g = K.gradient(x, free_only=True)
    K.update_hessian()
    gc = np.stack([np.bincount(labels[moving], g[moving, k], C) for k in range(3)], 1).ravel()
    Hc = galerkin_plan(K, model, labels, C).assemble(K)
    Hc = 0.5 * (Hc + Hc.T)
    try:
        d = -np.linalg.solve(Hc + 1e-12 * np.trace(Hc) / len(Hc) * np.eye(len(Hc)), gc)
    except np.linalg.LinAlgError:
        return x
    slope = float(gc @ d)
    if not slope < 0:
        return x
    step = np.zeros_like(x)
    step[moving] = d.reshape(C, 3)[labels[moving]]
    E0 = K.energy()  # x is still loaded (the gradient set it)
    alpha = 1.0
    for _ in range(12):
        xn = x + alpha * step
        if K.energy(xn) <= E0 + 1e-4 * alpha * slope:
            return xn
        alpha *= 0.5
    return x


def two_grid_cycle(K, model, inputs: StepInputs, x: np.ndarray, labels: np.ndarray, smooth: int,
                   sweeps: int = 1) -> np.ndarray:
    """``x`` (N,3) m after a two-grid cycle on the energy of ``inputs``: a coarse step over
    ``labels``, then ``sweeps`` times ``smooth`` block-Jacobi steps and another coarse step
    (smooth = 0: the coarse step alone). Coarse first: a rigid or smooth motion (a free
    fall) is then taken exactly and the smoother only sees the fine error; the coarse step
    after it removes the smooth error the smoother's uneven diagonal scaling puts back.
    Each coarse step assembles and factors its own Hessian: reusing the first step's factor
    was faster but less accurate (NOTES.md, "Reusing the first coarse step's Cholesky factor")."""
    K.set_inputs(inputs)  # once: every stage below evaluates the same energy
    band = _band_of(K, model, labels)
    if band is None:  # every vertex pinned: no stage moves anything
        return x
    # the stages hand the point over in the kernels' buffers, and each the energy there
    K.set_x(x)
    held = K.as_held(x)
    E = _coarse_on_device(K, band, 1)
    if smooth:
        for _ in range(sweeps):
            E = _smooth_on_device(K, smooth, E)
            E = _coarse_on_device(K, band, 1)
    return x + (K.get_x() - held)


def jacobi_smooth(K, inputs: StepInputs, x: np.ndarray, steps: int) -> np.ndarray:
    """``x`` (N,3) m after ``steps`` block-Jacobi gradient steps (the classical solver's 3x3
    diagonal preconditioner) on the energy of ``inputs``, each backtracked until the energy
    drops: the smoother of a two-grid cycle, it damps the fine-scale error the coarse step
    cannot represent."""
    K.set_inputs(inputs)
    return _smooth_steps(K, x, steps)


def _smooth_steps(K, x: np.ndarray, steps: int) -> np.ndarray:
    """jacobi_smooth on the inputs K already holds. The steps run on the kernels' buffers
    (direction, slope, trial point and its energy without a host round trip); the result
    is ``x`` plus the accumulated displacement, so rows that never move (pins) keep their
    exact values whatever the kernels' precision."""
    if not steps:
        return x.copy()
    K.set_x(x)
    held = K.as_held(x)
    _smooth_on_device(K, steps)
    return x + (K.get_x() - held)


def _smooth_on_device(K, steps: int, E0: float | None = None) -> float:
    """``steps`` smoothing steps from the kernels' x (energy ``E0`` there, or evaluated),
    leaving them at the last accepted point; returns its energy (J)."""
    if E0 is None:
        E0 = K.energy()
    for _ in range(steps):
        slope = K.jacobi_direction()  # the free gradient, the direction and x0 = x, one launch
        if not (np.isfinite(slope) and slope < 0):
            break
        alpha, moved = 1.0, False
        for _ in range(8):
            E = K.trial_energy(alpha)
            if E <= E0 + 1e-4 * alpha * slope:
                E0, moved = E, True
                break
            alpha *= 0.5
        if not moved:
            K.restore_x0()  # back to the last accepted point
            break
    return E0
