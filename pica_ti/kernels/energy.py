"""Taichi kernels of the one cloth energy (see :mod:`pica_ti.energy` for its terms).

:class:`ClothKernels` holds one garment's topology and the current step's inputs in Taichi
fields and evaluates, in parallel over elements then vertices:

* the eight energy terms and their sum,
* the gradient with respect to the free (unpinned) positions,
* a positive semi-definite Hessian approximation (springs projected to PSD, Gauss-Newton
  hinges, exact cubic-penalty and IPC-style friction blocks), its matrix-free product and a
  3x3 block-Jacobi preconditioner, for the Newton-PCG solver.

Element contributions are written per element into "slots" and gathered per vertex through a
CSR list, so no float atomics sit in the hot loops (the energy sums use Taichi's reductions).
:class:`IncrementalPotential` exposes energy and gradient to torch (positions and the four
physical parameters).
"""


import numpy as np
import taichi as ti
import torch

from .. import runtime
from ..energy import GRAVITY, TERMS, StepInputs, material_params
from ..errors import PicaError

# indices into the parameter field
CG_BLOCK = 8  # PCG iterations per kernel launch
P_DENSITY, P_STRETCH, P_SHEAR, P_BENDING, P_DT, P_KAPPA, P_EPS, P_EPSU, P_BETA, P_MU, P_WIN, P_WFR = range(12)


def _slots(model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Slot -> vertex map (T,) and a CSR (ptr (N+1,), slot list (T,)) of each vertex's slots.

    Slots: stretch springs 2E, then shear springs 2S, then hinges 4H (element-major)."""
    owners = np.concatenate([model.edges.reshape(-1), model.shear.reshape(-1), model.hinges.reshape(-1)])
    order = np.argsort(owners, kind="stable")
    counts = np.bincount(owners, minlength=model.num_vertices)
    ptr = np.concatenate([[0], np.cumsum(counts)])
    return owners, ptr.astype(np.int32), order.astype(np.int32)


@ti.data_oriented
class ClothKernels:
    """Taichi state of one garment: topology, step inputs, solver buffers.

    Build once per garment (fields are sized from the model) and reuse every step.
    """

    def __init__(self, model):
        cfg = runtime.ensure()
        self.real = runtime.real()
        self.np_real = cfg.numpy_dtype
        self.model = model
        N, E, S, H = model.num_vertices, len(model.edges), len(model.shear), len(model.hinges)
        self.N, self.E, self.S, self.H = N, E, S, H
        real = self.real
        vec = lambda n: ti.Vector.field(3, real, shape=max(n, 1))  # noqa: E731
        sca = lambda n, t=real: ti.field(t, shape=max(n, 1))  # noqa: E731
        self.edge = ti.Vector.field(2, ti.i32, shape=max(E, 1))
        self.shear = ti.Vector.field(2, ti.i32, shape=max(S, 1))
        self.hinge = ti.Vector.field(4, ti.i32, shape=max(H, 1))
        self.rest_len, self.k_edge = sca(E), sca(E)
        self.shear_len, self.k_shear = sca(S), sca(S)
        self.rest_angle, self.k_hinge = sca(H), sca(H)
        self.mass_unit = sca(N)
        self.pinned = sca(N, ti.i32)
        owners, ptr, slots = _slots(model)
        self.T = len(owners)
        self.vptr = ti.field(ti.i32, shape=N + 1)
        self.vslot = ti.field(ti.i32, shape=max(self.T, 1))
        self.slot_vec = vec(self.T)
        self.slot_mat = ti.Matrix.field(3, 3, real, shape=max(self.T, 1))
        # step inputs
        self.x, self.x0, self.xt, self.xtil, self.pin_target = vec(N), vec(N), vec(N), vec(N), vec(N)
        self.cp, self.cn, self.cw = vec(N), vec(N), vec(N)
        self.cact = sca(N, ti.i32)
        self.clam = sca(N)
        self.par = ti.field(real, shape=16)
        # outputs and solver buffers
        # 0-D accumulators: Taichi turns `acc[None] += x` in a parallel loop into a
        # thread-local reduction, whereas an indexed 1-D field would take a float atomic per item
        for k in range(8):
            setattr(self, f"t{k}", ti.field(ti.f64, shape=()))
        for k in range(4):
            setattr(self, f"s{k}", ti.field(ti.f64, shape=()))
        self.cg = ti.field(ti.f64, shape=4)
        self.grad = vec(N)
        self.Hs = ti.Matrix.field(3, 3, real, shape=max(E + S, 1))
        self.hg = ti.Vector.field(3, real, shape=(max(H, 1), 4))
        self.hc = sca(H)
        self.D = ti.Matrix.field(3, 3, real, shape=max(N, 1))
        self.Pinv = ti.Matrix.field(3, 3, real, shape=max(N, 1))
        self.r, self.z, self.p, self.Ap, self.dx = vec(N), vec(N), vec(N), vec(N), vec(N)
        if E:
            self.edge.from_numpy(model.edges.astype(np.int32))
            self.rest_len.from_numpy(model.rest_lengths.astype(self.np_real))
            self.k_edge.from_numpy(model.k_edge.astype(self.np_real))
        if S:
            self.shear.from_numpy(model.shear.astype(np.int32))
            self.shear_len.from_numpy(model.shear_lengths.astype(self.np_real))
            self.k_shear.from_numpy(model.k_shear.astype(self.np_real))
        if H:
            self.hinge.from_numpy(model.hinges.astype(np.int32))
            self.rest_angle.from_numpy(model.rest_angles.astype(self.np_real))
            self.k_hinge.from_numpy(model.k_hinge.astype(self.np_real))
        self.mass_unit.from_numpy(model.mass_unit.astype(self.np_real))
        self.pinned.from_numpy(model.pinned.astype(np.int32))
        self.vptr.from_numpy(ptr)
        if self.T:
            self.vslot.from_numpy(slots)
        self.set_params(material_params(model))

    # ------------------------------------------------------------------ host-side setters
    def _vec(self, a) -> np.ndarray:
        a = np.ascontiguousarray(np.asarray(a, dtype=self.np_real))
        if a.shape != (self.N, 3):
            raise PicaError(f"cloth '{self.model.name}': expected an array of shape ({self.N}, 3), got {a.shape}")
        return a

    def set_params(self, params) -> None:
        """Set (density, stretch, shear, bending) — kg/m^2, N/m, N/m, N*m."""
        p = np.asarray(params, np.float64)
        for i, v in enumerate(p[:4]):
            self.par[i] = float(v)

    def set_inputs(self, inputs: StepInputs, inertia: bool = True, friction: bool = True) -> None:
        """Load one step's inputs; ``inertia``/``friction`` switch those terms (the explicit
        stepper uses forces of the potential without them)."""
        self.xt.from_numpy(self._vec(inputs.x_prev))
        self.xtil.from_numpy(self._vec(inputs.x_tilde))
        self.pin_target.from_numpy(self._vec(inputs.pin_target))
        c = inputs.contacts
        self.cp.from_numpy(self._vec(c.point))
        self.cn.from_numpy(self._vec(c.normal))
        self.cw.from_numpy(self._vec(c.motion))
        self.cact.from_numpy(np.asarray(c.active, np.int32))
        self.clam.from_numpy(np.asarray(c.lam, self.np_real))
        for i, v in ((P_DT, inputs.dt), (P_KAPPA, inputs.kappa), (P_EPS, inputs.eps), (P_EPSU, inputs.eps_u),
                     (P_BETA, inputs.damping), (P_MU, inputs.friction), (P_WIN, 1.0 if inertia else 0.0),
                     (P_WFR, 1.0 if friction else 0.0)):
            self.par[i] = float(v)

    def set_x(self, x) -> None:
        self.x.from_numpy(self._vec(x))

    def get_x(self) -> np.ndarray:
        return self.x.to_numpy().astype(np.float64)

    # ------------------------------------------------------------------ element functions
    @ti.func
    def _hinge_geom(self, h):
        """Dihedral angle and its gradient w.r.t. the hinge's four vertices."""
        ids = self.hinge[h]
        a, b, c, d = self.x[ids[0]], self.x[ids[1]], self.x[ids[2]], self.x[ids[3]]
        e = b - a
        n1 = e.cross(c - a)
        n2 = (a - b).cross(d - b)
        L = e.norm()
        n1s = n1.dot(n1)
        n2s = n2.dot(n2)
        n1h = n1 / ti.sqrt(n1s)
        n2h = n2 / ti.sqrt(n2s)
        th = ti.atan2(n1h.cross(n2h).dot(e / L), n1h.dot(n2h))
        gc = -L / n1s * n1
        gd = -L / n2s * n2
        ac = (c - a).dot(e) / (L * L)
        ad = (d - a).dot(e) / (L * L)
        ga = -(1.0 - ac) * gc - (1.0 - ad) * gd
        gb = -ac * gc - ad * gd
        return th, ga, gb, gc, gd

    @ti.func
    def _huber_d(self, s, eps_u):
        """f0'(s)/s for the friction Huber (finite at s = 0)."""
        r = 1.0 / eps_u
        if s >= eps_u:
            r = 1.0 / s
        return r

    # ------------------------------------------------------------------ energy
    @ti.kernel
    def _energy(self):
        self.t0[None] = 0.0
        self.t1[None] = 0.0
        self.t2[None] = 0.0
        self.t3[None] = 0.0
        self.t4[None] = 0.0
        self.t5[None] = 0.0
        self.t6[None] = 0.0
        self.t7[None] = 0.0
        dt = self.par[P_DT]
        rho = self.par[P_DENSITY]
        for v in range(self.N):
            m = rho * self.mass_unit[v]
            x = self.x[v]
            self.t0[None] += ti.cast(self.par[P_WIN] * m * (x - self.xtil[v]).norm_sqr() / (2.0 * dt * dt), ti.f64)
            self.t1[None] += ti.cast(m * GRAVITY * x[1], ti.f64)
            if self.cact[v] != 0:
                n = self.cn[v]
                gap = (x - self.cp[v]).dot(n)
                viol = ti.max(self.par[P_EPS] - gap, 0.0)
                self.t6[None] += ti.cast(self.par[P_KAPPA] * viol * viol * viol, ti.f64)
                slip = (x - self.xt[v]) - self.cw[v]
                st = slip - slip.dot(n) * n
                s = st.norm()
                eu = self.par[P_EPSU]
                f0 = s - 0.5 * eu
                if s < eu:
                    f0 = s * s / (2.0 * eu)
                self.t7[None] += ti.cast(self.par[P_WFR] * self.par[P_MU] * self.clam[v] * f0, ti.f64)
        for e in range(self.E):
            i, j = self.edge[e][0], self.edge[e][1]
            k = self.par[P_STRETCH] * self.k_edge[e]
            l = (self.x[i] - self.x[j]).norm()
            self.t2[None] += ti.cast(0.5 * k * (l - self.rest_len[e]) ** 2, ti.f64)
            dt0 = self.xt[i] - self.xt[j]
            u = dt0 / dt0.norm()
            rel = (self.x[i] - self.xt[i]) - (self.x[j] - self.xt[j])
            self.t5[None] += ti.cast(self.par[P_BETA] / (2.0 * dt) * k * rel.dot(u) ** 2, ti.f64)
        for s in range(self.S):
            i, j = self.shear[s][0], self.shear[s][1]
            k = self.par[P_SHEAR] * self.k_shear[s]
            l = (self.x[i] - self.x[j]).norm()
            self.t3[None] += ti.cast(0.5 * k * (l - self.shear_len[s]) ** 2, ti.f64)
        for h in range(self.H):
            th, ga, gb, gc, gd = self._hinge_geom(h)
            self.t4[None] += ti.cast(0.5 * self.par[P_BENDING] * self.k_hinge[h] * (th - self.rest_angle[h]) ** 2,
                                     ti.f64)

    def energy_terms(self, x=None) -> np.ndarray:
        """The eight terms (8,) J at ``x`` (default: the current field), order TERMS."""
        if x is not None:
            self.set_x(x)
        self._energy()
        return np.array([getattr(self, f"t{k}")[None] for k in range(8)])

    def energy(self, x=None) -> float:
        """Total potential, J."""
        return float(self.energy_terms(x).sum())

    # ------------------------------------------------------------------ gradient
    @ti.kernel
    def _gradient(self, free_only: ti.i32):
        dt = self.par[P_DT]
        for e in range(self.E):
            i, j = self.edge[e][0], self.edge[e][1]
            k = self.par[P_STRETCH] * self.k_edge[e]
            d = self.x[i] - self.x[j]
            l = d.norm()
            g = k * (l - self.rest_len[e]) / l * d
            dt0 = self.xt[i] - self.xt[j]
            u = dt0 / dt0.norm()
            rel = (self.x[i] - self.xt[i]) - (self.x[j] - self.xt[j])
            g += self.par[P_BETA] / dt * k * rel.dot(u) * u
            self.slot_vec[2 * e] = g
            self.slot_vec[2 * e + 1] = -g
        for s in range(self.S):
            i, j = self.shear[s][0], self.shear[s][1]
            k = self.par[P_SHEAR] * self.k_shear[s]
            d = self.x[i] - self.x[j]
            l = d.norm()
            g = k * (l - self.shear_len[s]) / l * d
            self.slot_vec[2 * self.E + 2 * s] = g
            self.slot_vec[2 * self.E + 2 * s + 1] = -g
        for h in range(self.H):
            th, ga, gb, gc, gd = self._hinge_geom(h)
            c = self.par[P_BENDING] * self.k_hinge[h] * (th - self.rest_angle[h])
            base = 2 * self.E + 2 * self.S + 4 * h
            self.slot_vec[base] = c * ga
            self.slot_vec[base + 1] = c * gb
            self.slot_vec[base + 2] = c * gc
            self.slot_vec[base + 3] = c * gd
        rho = self.par[P_DENSITY]
        for v in range(self.N):
            m = rho * self.mass_unit[v]
            x = self.x[v]
            g = self.par[P_WIN] * m / (dt * dt) * (x - self.xtil[v])
            g[1] += m * GRAVITY
            if self.cact[v] != 0:
                n = self.cn[v]
                gap = (x - self.cp[v]).dot(n)
                viol = ti.max(self.par[P_EPS] - gap, 0.0)
                g += -3.0 * self.par[P_KAPPA] * viol * viol * n
                slip = (x - self.xt[v]) - self.cw[v]
                st = slip - slip.dot(n) * n
                g += self.par[P_WFR] * self.par[P_MU] * self.clam[v] * self._huber_d(st.norm(), self.par[P_EPSU]) * st
            for k in range(self.vptr[v], self.vptr[v + 1]):
                g += self.slot_vec[self.vslot[k]]
            if free_only != 0 and self.pinned[v] != 0:
                g = ti.Vector.zero(self.real, 3)
            self.grad[v] = g

    def gradient(self, x=None, free_only: bool = False) -> np.ndarray:
        """dE/dx (N,3) at ``x``; with ``free_only`` the pinned rows are zero."""
        if x is not None:
            self.set_x(x)
        self._gradient(int(free_only))
        return self.grad.to_numpy().astype(np.float64)

    # ------------------------------------------------------------------ Hessian (PSD approximation)
    @ti.kernel
    def _hessian(self):
        dt = self.par[P_DT]
        I3 = ti.Matrix.identity(self.real, 3)
        for e in range(self.E):
            i, j = self.edge[e][0], self.edge[e][1]
            k = self.par[P_STRETCH] * self.k_edge[e]
            d = self.x[i] - self.x[j]
            l = d.norm()
            u = d / l
            uu = u.outer_product(u)
            H = k * (uu + ti.max(1.0 - self.rest_len[e] / l, 0.0) * (I3 - uu))
            dt0 = self.xt[i] - self.xt[j]
            ut = dt0 / dt0.norm()
            H += self.par[P_BETA] / dt * k * ut.outer_product(ut)
            self.Hs[e] = H
            self.slot_mat[2 * e] = H
            self.slot_mat[2 * e + 1] = H
        for s in range(self.S):
            i, j = self.shear[s][0], self.shear[s][1]
            k = self.par[P_SHEAR] * self.k_shear[s]
            d = self.x[i] - self.x[j]
            l = d.norm()
            u = d / l
            uu = u.outer_product(u)
            H = k * (uu + ti.max(1.0 - self.shear_len[s] / l, 0.0) * (I3 - uu))
            self.Hs[self.E + s] = H
            self.slot_mat[2 * self.E + 2 * s] = H
            self.slot_mat[2 * self.E + 2 * s + 1] = H
        for h in range(self.H):
            th, ga, gb, gc, gd = self._hinge_geom(h)
            c = self.par[P_BENDING] * self.k_hinge[h]
            self.hc[h] = c
            self.hg[h, 0] = ga
            self.hg[h, 1] = gb
            self.hg[h, 2] = gc
            self.hg[h, 3] = gd
            base = 2 * self.E + 2 * self.S + 4 * h
            self.slot_mat[base] = c * ga.outer_product(ga)
            self.slot_mat[base + 1] = c * gb.outer_product(gb)
            self.slot_mat[base + 2] = c * gc.outer_product(gc)
            self.slot_mat[base + 3] = c * gd.outer_product(gd)
        rho = self.par[P_DENSITY]
        for v in range(self.N):
            m = rho * self.mass_unit[v]
            D = self.par[P_WIN] * m / (dt * dt) * I3
            if self.cact[v] != 0:
                n = self.cn[v]
                nn = n.outer_product(n)
                gap = (self.x[v] - self.cp[v]).dot(n)
                viol = ti.max(self.par[P_EPS] - gap, 0.0)
                D += 6.0 * self.par[P_KAPPA] * viol * nn
                slip = (self.x[v] - self.xt[v]) - self.cw[v]
                st = slip - slip.dot(n) * n
                D += self.par[P_WFR] * self.par[P_MU] * self.clam[v] * self._huber_d(st.norm(), self.par[P_EPSU]) * (I3 - nn)
            self.D[v] = D
            B = D
            for k in range(self.vptr[v], self.vptr[v + 1]):
                B += self.slot_mat[self.vslot[k]]
            if self.pinned[v] != 0:
                self.Pinv[v] = ti.Matrix.zero(self.real, 3, 3)
            else:
                # a small diagonal shift keeps the block invertible where the energy is flat
                tr = B.trace() / 3.0 + 1e-12
                self.Pinv[v] = (B + 1e-9 * tr * I3).inverse()

    @ti.kernel
    def _matvec(self, p: ti.template(), y: ti.template()):
        for e in range(self.E):
            i, j = self.edge[e][0], self.edge[e][1]
            s = self.Hs[e] @ (p[i] - p[j])
            self.slot_vec[2 * e] = s
            self.slot_vec[2 * e + 1] = -s
        for q in range(self.S):
            i, j = self.shear[q][0], self.shear[q][1]
            s = self.Hs[self.E + q] @ (p[i] - p[j])
            self.slot_vec[2 * self.E + 2 * q] = s
            self.slot_vec[2 * self.E + 2 * q + 1] = -s
        for h in range(self.H):
            ids = self.hinge[h]
            c = self.hc[h] * (self.hg[h, 0].dot(p[ids[0]]) + self.hg[h, 1].dot(p[ids[1]])
                              + self.hg[h, 2].dot(p[ids[2]]) + self.hg[h, 3].dot(p[ids[3]]))
            base = 2 * self.E + 2 * self.S + 4 * h
            for w in ti.static(range(4)):
                self.slot_vec[base + w] = c * self.hg[h, w]
        self.s0[None] = 0.0
        for v in range(self.N):
            out = self.D[v] @ p[v]
            for k in range(self.vptr[v], self.vptr[v + 1]):
                out += self.slot_vec[self.vslot[k]]
            if self.pinned[v] != 0:
                out = ti.Vector.zero(self.real, 3)
            y[v] = out
            self.s0[None] += ti.cast(p[v].dot(out), ti.f64)

    def hessian_matvec(self, p: np.ndarray, x=None) -> np.ndarray:
        """H(x) p (N,3) with the PSD Hessian approximation (pinned rows and columns zeroed by
        the caller's convention: pinned rows of the result are zero)."""
        if x is not None:
            self.set_x(x)
        self._hessian()
        self.p.from_numpy(self._vec(p))
        self._matvec(self.p, self.Ap)
        return self.Ap.to_numpy().astype(np.float64)

    # ------------------------------------------------------------------ PCG pieces
    @ti.kernel
    def _pcg_start(self):
        """r = -grad (free rows), z = Pinv r, p = z, dx = 0; scal[1] = r.z, scal[2] = r.r."""
        self.s1[None] = 0.0
        self.s2[None] = 0.0
        for v in range(self.N):
            r = -self.grad[v]
            z = self.Pinv[v] @ r
            self.r[v] = r
            self.z[v] = z
            self.p[v] = z
            self.dx[v] = ti.Vector.zero(self.real, 3)
            self.s1[None] += ti.cast(r.dot(z), ti.f64)
            self.s2[None] += ti.cast(r.dot(r), ti.f64)

    @ti.func
    def _matvec_p(self):
        """Ap = H p over the element slots; scal[0] = p . Ap."""
        for e in range(self.E):
            i, j = self.edge[e][0], self.edge[e][1]
            s = self.Hs[e] @ (self.p[i] - self.p[j])
            self.slot_vec[2 * e] = s
            self.slot_vec[2 * e + 1] = -s
        for q in range(self.S):
            i, j = self.shear[q][0], self.shear[q][1]
            s = self.Hs[self.E + q] @ (self.p[i] - self.p[j])
            self.slot_vec[2 * self.E + 2 * q] = s
            self.slot_vec[2 * self.E + 2 * q + 1] = -s
        for h in range(self.H):
            ids = self.hinge[h]
            c = self.hc[h] * (self.hg[h, 0].dot(self.p[ids[0]]) + self.hg[h, 1].dot(self.p[ids[1]])
                              + self.hg[h, 2].dot(self.p[ids[2]]) + self.hg[h, 3].dot(self.p[ids[3]]))
            base = 2 * self.E + 2 * self.S + 4 * h
            for w in ti.static(range(4)):
                self.slot_vec[base + w] = c * self.hg[h, w]
        self.s0[None] = 0.0
        for v in range(self.N):
            out = self.D[v] @ self.p[v]
            for k in range(self.vptr[v], self.vptr[v + 1]):
                out += self.slot_vec[self.vslot[k]]
            if self.pinned[v] != 0:
                out = ti.Vector.zero(self.real, 3)
            self.Ap[v] = out
            self.s0[None] += ti.cast(self.p[v].dot(out), ti.f64)

    @ti.kernel
    def _pcg_block(self, tol2: ti.f64):
        """CG_BLOCK iterations of PCG in one launch (launch overhead dominates small meshes).

        cg[0] = r.z, cg[1] = r0.r0, cg[2] = done flag, cg[3] = iterations done."""
        for _ in ti.static(range(CG_BLOCK)):
            self._matvec_p()
            alpha = ti.cast(0.0, ti.f64)
            if self.cg[2] == 0.0 and self.s0[None] > 0.0:
                alpha = self.cg[0] / self.s0[None]
                self.cg[3] += 1.0
            else:
                self.cg[2] = 1.0
            self.s1[None] = 0.0
            self.s2[None] = 0.0
            for v in range(self.N):
                self.dx[v] += ti.cast(alpha, self.real) * self.p[v]
                r = self.r[v] - ti.cast(alpha, self.real) * self.Ap[v]
                z = self.Pinv[v] @ r
                self.r[v] = r
                self.z[v] = z
                self.s1[None] += ti.cast(r.dot(z), ti.f64)
                self.s2[None] += ti.cast(r.dot(r), ti.f64)
            beta = ti.cast(0.0, ti.f64)
            if self.cg[2] == 0.0:
                if self.s2[None] <= tol2 * self.cg[1]:
                    self.cg[2] = 1.0
                elif self.cg[0] > 0.0:
                    beta = self.s1[None] / self.cg[0]
                    self.cg[0] = self.s1[None]
            for v in range(self.N):
                self.p[v] = self.z[v] + ti.cast(beta, self.real) * self.p[v]

    def pcg(self, max_iter: int, rel_tol: float) -> int:
        """Solve H dx = -grad (both at the current x, after gradient and Hessian kernels)
        by preconditioned CG; the result is left in ``self.dx``. Returns iterations used."""
        self._pcg_start()
        rz = float(self.s1[None])
        rr0 = float(self.s2[None])
        if rr0 == 0.0:
            return 0
        self.cg[0], self.cg[1], self.cg[2], self.cg[3] = rz, rr0, 0.0, 0.0
        done = 0
        while done < max_iter:
            self._pcg_block(rel_tol * rel_tol)
            done += CG_BLOCK
            if self.cg[2] != 0.0:
                break
        return int(self.cg[3])

    @ti.kernel
    def _save_x0(self):
        for v in range(self.N):
            self.x0[v] = self.x[v]

    @ti.kernel
    def _trial(self, alpha: ti.f64):
        for v in range(self.N):
            self.x[v] = self.x0[v] + ti.cast(alpha, self.real) * self.dx[v]

    @ti.kernel
    def _pin(self):
        for v in range(self.N):
            if self.pinned[v] != 0:
                self.x[v] = self.pin_target[v]

    @ti.kernel
    def _dir_stats(self):
        """scal[0] = grad . dx, scal[3] = max |dx|."""
        self.s0[None] = 0.0
        self.s3[None] = 0.0
        for v in range(self.N):
            self.s0[None] += ti.cast(self.grad[v].dot(self.dx[v]), ti.f64)
            ti.atomic_max(self.s3[None], ti.cast(self.dx[v].norm(), ti.f64))


class IncrementalPotential(torch.autograd.Function):
    """E(x; density, stretch, shear, bending) of one step as a torch function (Taichi inside).

    forward(x (N,3), params (4,), kernels: ClothKernels, inputs: StepInputs) -> scalar J.
    backward gives dE/dx (N,3) and dE/dparams (4,) (the energy is linear in each
    parameter: d/d density = (inertia + gravity)/density evaluated at unit parameters, etc.).
    """

    @staticmethod
    def forward(ctx, x, params, kernels: ClothKernels, inputs: StepInputs):
        kernels.set_inputs(inputs)
        kernels.set_params(params.detach().cpu().numpy())
        xs = x.detach().cpu().numpy()
        terms = kernels.energy_terms(xs)
        g = kernels.gradient(free_only=False)
        kernels.set_params(np.ones(4))
        unit = kernels.energy_terms()
        kernels.set_params(params.detach().cpu().numpy())
        dparams = np.array([unit[0] + unit[1], unit[2] + unit[5], unit[3], unit[4]])
        ctx.save_for_backward(torch.as_tensor(g, dtype=x.dtype), torch.as_tensor(dparams, dtype=params.dtype))
        return torch.as_tensor(terms.sum(), dtype=x.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        g, dp = ctx.saved_tensors
        return grad_out * g, grad_out * dp, None, None
