"""Taichi kernels of the one cloth energy (see :mod:`pica_ti.cloth.energy` for its terms).

:class:`ClothKernels` holds one garment's topology and the current step's inputs in Taichi
ndarrays and evaluates, in parallel over elements then vertices:

* the eight energy terms and their sum,
* the gradient with respect to the positions (pinned rows optionally zeroed),
* a positive semi-definite Hessian approximation (springs projected to PSD, Gauss-Newton
  hinges, exact cubic-penalty and IPC-style friction blocks), its matrix-free product and a
  3x3 block-Jacobi preconditioner, for the Newton-PCG solver.

Element contributions are written per element into "slots" and gathered per vertex through a
CSR list, so no float atomics sit in the hot loops; sums use 0-D fields, which Taichi reduces
thread-locally. The kernels take ndarrays, so they compile once per precision and process
(and come from Taichi's offline cache after that), whatever the mesh.
:class:`IncrementalPotential` exposes energy and gradient to torch (positions and the four
physical parameters).
"""
import numpy as np
import taichi as ti
import torch

from pica_ti import runtime
from pica_ti.cloth.energy import StepInputs, material_params
from pica_ti.constants import GRAVITY
from pica_ti.errors import PicaError
from pica_ti.kernels.launch import graph_launcher

#: columns of ClothKernels.set_inputs' packed upload: x_prev, x_tilde, pin_target, contact
#: point, normal and motion (3 each), active, lam
INPUT_COLUMNS = 20
CG_BLOCK = 8  # PCG iterations per kernel launch: launch overhead dominates small meshes
# indices into the parameter array
P_DENSITY, P_STRETCH, P_SHEAR, P_BENDING, P_DT, P_KAPPA, P_EPS, P_EPSU, P_BETA, P_MU, P_WIN, P_WFR = range(12)

_BUILT = {}


def _kernels(serial: bool | None = None):
    """The kernel namespace for the active precision and loop mode (built on first use);
    serial: None takes :func:`pica_ti.runtime.cloth_loops_serial`."""
    cfg = runtime.ensure()
    serial = runtime.cloth_loops_serial() if serial is None else bool(serial) and cfg.arch == "cpu"
    key = (cfg.precision, serial)
    if key not in _BUILT:
        _BUILT[key] = _build(runtime.real(), serial)
    return _BUILT[key]


def _build(real, serial: bool):  # noqa: C901 - one closure holding the kernels of one precision
    # serial: every top-level loop runs on one thread (ti.loop_config before each), see
    # runtime.cloth_loops_serial
    vec3 = ti.types.vector(3, real)
    mat3 = ti.types.matrix(3, 3, real)
    Vf = ti.types.ndarray(dtype=vec3, ndim=1)
    Mf = ti.types.ndarray(dtype=mat3, ndim=1)
    Sf = ti.types.ndarray(dtype=real, ndim=1)
    If = ti.types.ndarray(dtype=ti.i32, ndim=1)
    I2 = ti.types.ndarray(dtype=ti.types.vector(2, ti.i32), ndim=1)
    I4 = ti.types.ndarray(dtype=ti.types.vector(4, ti.i32), ndim=1)
    Df = ti.types.ndarray(dtype=ti.f64, ndim=1)
    acc = [ti.field(ti.f64, shape=()) for _ in range(8)]
    red = [ti.field(ti.f64, shape=()) for _ in range(4)]

    @ti.func
    def hinge_geom(x: ti.template(), ids):
        a, b, c, d = x[ids[0]], x[ids[1]], x[ids[2]], x[ids[3]]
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
    def huber_d(s, eps_u):
        """f0'(s)/s of the friction Huber (finite at s = 0)."""
        r = 1.0 / eps_u
        if s >= eps_u:
            r = 1.0 / s
        return r

    @ti.func
    def spring_k(k_stretch, k_shear, kind, ku):
        k = k_stretch * ku
        if kind != 0:
            k = k_shear * ku
        return k

    @ti.func
    def energy_f(ns, nh, n, par: ti.template(), spr: ti.template(), spr_L: ti.template(), spr_k: ti.template(),
                 spr_kind: ti.template(), hin: ti.template(), hin_rest: ti.template(), hin_k: ti.template(),
                 mass: ti.template(), x: ti.template(), xt: ti.template(), xtil: ti.template(), cp: ti.template(),
                 cn: ti.template(), cw: ti.template(), cact: ti.template(), clam: ti.template()):
        for k in ti.static(range(8)):
            acc[k][None] = 0.0
        dt = par[P_DT]
        ti.loop_config(serialize=serial)
        for v in range(n):
            m = par[P_DENSITY] * mass[v]
            xv = x[v]
            acc[0][None] += ti.cast(par[P_WIN] * m * (xv - xtil[v]).norm_sqr() / (2.0 * dt * dt), ti.f64)
            acc[1][None] += ti.cast(m * GRAVITY * xv[1], ti.f64)
            if cact[v] != 0:
                nv = cn[v]
                viol = ti.max(par[P_EPS] - (xv - cp[v]).dot(nv), 0.0)
                acc[6][None] += ti.cast(par[P_KAPPA] * viol * viol * viol, ti.f64)
                slip = (xv - xt[v]) - cw[v]
                s = (slip - slip.dot(nv) * nv).norm()
                eu = par[P_EPSU]
                f0 = s - 0.5 * eu
                if s < eu:
                    f0 = s * s / (2.0 * eu)
                acc[7][None] += ti.cast(par[P_WFR] * par[P_MU] * clam[v] * f0, ti.f64)
        ti.loop_config(serialize=serial)
        for e in range(ns):
            i, j = spr[e][0], spr[e][1]
            k = spring_k(par[P_STRETCH], par[P_SHEAR], spr_kind[e], spr_k[e])
            l = (x[i] - x[j]).norm()
            en = ti.cast(0.5 * k * (l - spr_L[e]) ** 2, ti.f64)
            if spr_kind[e] == 0:
                acc[2][None] += en
                d0 = xt[i] - xt[j]
                u = d0 / d0.norm()
                rel = (x[i] - xt[i]) - (x[j] - xt[j])
                acc[5][None] += ti.cast(par[P_BETA] / (2.0 * dt) * k * rel.dot(u) ** 2, ti.f64)
            else:
                acc[3][None] += en
        ti.loop_config(serialize=serial)
        for h in range(nh):
            th, ga, gb, gc, gd = hinge_geom(x, hin[h])
            acc[4][None] += ti.cast(0.5 * par[P_BENDING] * hin_k[h] * (th - hin_rest[h]) ** 2, ti.f64)

    @ti.kernel
    def energy(ns: ti.i32, nh: ti.i32, n: ti.i32, par: Sf, spr: I2, spr_L: Sf, spr_k: Sf, spr_kind: If, hin: I4,
               hin_rest: Sf, hin_k: Sf, mass: Sf, x: Vf, xt: Vf, xtil: Vf, cp: Vf, cn: Vf, cw: Vf, cact: If,
               clam: Sf):
        energy_f(ns, nh, n, par, spr, spr_L, spr_k, spr_kind, hin, hin_rest, hin_k, mass, x, xt, xtil, cp, cn, cw,
                 cact, clam)

    @ti.func
    def gradient_f(ns, nh, n, free_only, par: ti.template(), spr: ti.template(), spr_L: ti.template(),
                   spr_k: ti.template(), spr_kind: ti.template(), hin: ti.template(), hin_rest: ti.template(),
                   hin_k: ti.template(), mass: ti.template(), pinned: ti.template(), vptr: ti.template(),
                   vslot: ti.template(), slot_v: ti.template(), x: ti.template(), xt: ti.template(),
                   xtil: ti.template(), cp: ti.template(), cn: ti.template(), cw: ti.template(), cact: ti.template(),
                   clam: ti.template(), grad: ti.template()):
        dt = par[P_DT]
        ti.loop_config(serialize=serial)
        for e in range(ns):
            i, j = spr[e][0], spr[e][1]
            k = spring_k(par[P_STRETCH], par[P_SHEAR], spr_kind[e], spr_k[e])
            d = x[i] - x[j]
            l = d.norm()
            g = k * (l - spr_L[e]) / l * d
            if spr_kind[e] == 0:
                d0 = xt[i] - xt[j]
                u = d0 / d0.norm()
                rel = (x[i] - xt[i]) - (x[j] - xt[j])
                g += par[P_BETA] / dt * k * rel.dot(u) * u
            slot_v[2 * e] = g
            slot_v[2 * e + 1] = -g
        ti.loop_config(serialize=serial)
        for h in range(nh):
            th, ga, gb, gc, gd = hinge_geom(x, hin[h])
            c = par[P_BENDING] * hin_k[h] * (th - hin_rest[h])
            base = 2 * ns + 4 * h
            slot_v[base] = c * ga
            slot_v[base + 1] = c * gb
            slot_v[base + 2] = c * gc
            slot_v[base + 3] = c * gd
        ti.loop_config(serialize=serial)
        for v in range(n):
            m = par[P_DENSITY] * mass[v]
            xv = x[v]
            g = par[P_WIN] * m / (dt * dt) * (xv - xtil[v])
            g[1] += m * GRAVITY
            if cact[v] != 0:
                nv = cn[v]
                viol = ti.max(par[P_EPS] - (xv - cp[v]).dot(nv), 0.0)
                g += -3.0 * par[P_KAPPA] * viol * viol * nv
                slip = (xv - xt[v]) - cw[v]
                st = slip - slip.dot(nv) * nv
                g += par[P_WFR] * par[P_MU] * clam[v] * huber_d(st.norm(), par[P_EPSU]) * st
            for k in range(vptr[v], vptr[v + 1]):
                g += slot_v[vslot[k]]
            if free_only != 0 and pinned[v] != 0:
                g = ti.Vector.zero(real, 3)
            grad[v] = g

    @ti.kernel
    def gradient(ns: ti.i32, nh: ti.i32, n: ti.i32, free_only: ti.i32, par: Sf, spr: I2, spr_L: Sf, spr_k: Sf,
                 spr_kind: If, hin: I4, hin_rest: Sf, hin_k: Sf, mass: Sf, pinned: If, vptr: If, vslot: If,
                 slot_v: Vf, x: Vf, xt: Vf, xtil: Vf, cp: Vf, cn: Vf, cw: Vf, cact: If, clam: Sf, grad: Vf):
        gradient_f(ns, nh, n, free_only, par, spr, spr_L, spr_k, spr_kind, hin, hin_rest, hin_k, mass, pinned, vptr,
                   vslot, slot_v, x, xt, xtil, cp, cn, cw, cact, clam, grad)

    @ti.func
    def spring_block(e, par: ti.template(), spr: ti.template(), spr_L: ti.template(), spr_k: ti.template(),
                     spr_kind: ti.template(), x: ti.template(), xt: ti.template()):
        """The PSD 3x3 Hessian block of spring e (stretch/shear projected, plus damping)."""
        I3 = ti.Matrix.identity(real, 3)
        i, j = spr[e][0], spr[e][1]
        k = spring_k(par[P_STRETCH], par[P_SHEAR], spr_kind[e], spr_k[e])
        d = x[i] - x[j]
        l = d.norm()
        u = d / l
        uu = u.outer_product(u)
        H = k * (uu + ti.max(1.0 - spr_L[e] / l, 0.0) * (I3 - uu))
        if spr_kind[e] == 0:
            d0 = xt[i] - xt[j]
            ut = d0 / d0.norm()
            H += par[P_BETA] / par[P_DT] * k * ut.outer_product(ut)
        return H

    @ti.func
    def vertex_block(v, par: ti.template(), mass: ti.template(), x: ti.template(), xt: ti.template(),
                     cp: ti.template(), cn: ti.template(), cw: ti.template(), cact: ti.template(), clam: ti.template()):
        """The per-vertex 3x3 block: inertia, contact penalty, friction."""
        I3 = ti.Matrix.identity(real, 3)
        dt = par[P_DT]
        m = par[P_DENSITY] * mass[v]
        Dv = par[P_WIN] * m / (dt * dt) * I3
        if cact[v] != 0:
            nv = cn[v]
            nn = nv.outer_product(nv)
            viol = ti.max(par[P_EPS] - (x[v] - cp[v]).dot(nv), 0.0)
            Dv += 6.0 * par[P_KAPPA] * viol * nn
            slip = (x[v] - xt[v]) - cw[v]
            st = slip - slip.dot(nv) * nv
            Dv += par[P_WFR] * par[P_MU] * clam[v] * huber_d(st.norm(), par[P_EPSU]) * (I3 - nn)
        return Dv

    @ti.func
    def hinge_slots(h, ns, par: ti.template(), hin: ti.template(), hin_k: ti.template(), x: ti.template(),
                    slot_m: ti.template()):
        """Hinge h's Gauss-Newton diagonal blocks c g_k g_k^T into its four vertex slots;
        returns (c, the four angle gradients)."""
        th, ga, gb, gc, gd = hinge_geom(x, hin[h])
        c = par[P_BENDING] * hin_k[h]
        base = 2 * ns + 4 * h
        slot_m[base] = c * ga.outer_product(ga)
        slot_m[base + 1] = c * gb.outer_product(gb)
        slot_m[base + 2] = c * gc.outer_product(gc)
        slot_m[base + 3] = c * gd.outer_product(gd)
        return c, ga, gb, gc, gd

    @ti.func
    def block_inverse(B, pinned_v):
        """The block-Jacobi preconditioner block (zero for a pinned vertex)."""
        I3 = ti.Matrix.identity(real, 3)
        out = ti.Matrix.zero(real, 3, 3)
        if pinned_v == 0:
            # a tiny diagonal shift keeps the block invertible where the energy is flat
            tr = B.trace() / 3.0 + 1e-12
            out = (B + 1e-9 * tr * I3).inverse()
        return out

    @ti.func
    def hessian_f(ns, nh, n, par: ti.template(), spr: ti.template(), spr_L: ti.template(), spr_k: ti.template(),
                  spr_kind: ti.template(), hin: ti.template(), hin_k: ti.template(), mass: ti.template(),
                  pinned: ti.template(), vptr: ti.template(), vslot: ti.template(), slot_m: ti.template(),
                  Hs: ti.template(), hg: ti.template(), hc: ti.template(), D: ti.template(), Pinv: ti.template(),
                  x: ti.template(), xt: ti.template(), cp: ti.template(), cn: ti.template(), cw: ti.template(),
                  cact: ti.template(), clam: ti.template()):
        ti.loop_config(serialize=serial)
        for e in range(ns):
            H = spring_block(e, par, spr, spr_L, spr_k, spr_kind, x, xt)
            Hs[e] = H
            slot_m[2 * e] = H
            slot_m[2 * e + 1] = H
        ti.loop_config(serialize=serial)
        for h in range(nh):
            c, ga, gb, gc, gd = hinge_slots(h, ns, par, hin, hin_k, x, slot_m)
            hc[h] = c
            hg[4 * h] = ga
            hg[4 * h + 1] = gb
            hg[4 * h + 2] = gc
            hg[4 * h + 3] = gd
        ti.loop_config(serialize=serial)
        for v in range(n):
            Dv = vertex_block(v, par, mass, x, xt, cp, cn, cw, cact, clam)
            D[v] = Dv
            B = Dv
            for k in range(vptr[v], vptr[v + 1]):
                B += slot_m[vslot[k]]
            Pinv[v] = block_inverse(B, pinned[v])

    @ti.kernel
    def hessian(ns: ti.i32, nh: ti.i32, n: ti.i32, par: Sf, spr: I2, spr_L: Sf, spr_k: Sf, spr_kind: If, hin: I4,
                hin_k: Sf, mass: Sf, pinned: If, vptr: If, vslot: If, slot_m: Mf, Hs: Mf, hg: Vf, hc: Sf, D: Mf,
                Pinv: Mf, x: Vf, xt: Vf, cp: Vf, cn: Vf, cw: Vf, cact: If, clam: Sf):
        hessian_f(ns, nh, n, par, spr, spr_L, spr_k, spr_kind, hin, hin_k, mass, pinned, vptr, vslot, slot_m, Hs, hg,
                  hc, D, Pinv, x, xt, cp, cn, cw, cact, clam)

    @ti.func
    def jacobi_dir_f(ns, nh, n, par: ti.template(), spr: ti.template(), spr_L: ti.template(), spr_k: ti.template(),
                     spr_kind: ti.template(), hin: ti.template(), hin_k: ti.template(), mass: ti.template(),
                     pinned: ti.template(), vptr: ti.template(), vslot: ti.template(), slot_m: ti.template(),
                     x: ti.template(), xt: ti.template(), cp: ti.template(), cn: ti.template(), cw: ti.template(),
                     cact: ti.template(), clam: ti.template(), grad: ti.template(), dx: ti.template()):
        """dx = -Pinv grad from the diagonal blocks alone (what ``hessian`` gives Pinv, without
        writing the off-diagonal data); red[0] = grad . dx."""
        ti.loop_config(serialize=serial)
        for e in range(ns):
            H = spring_block(e, par, spr, spr_L, spr_k, spr_kind, x, xt)
            slot_m[2 * e] = H
            slot_m[2 * e + 1] = H
        ti.loop_config(serialize=serial)
        for h in range(nh):
            hinge_slots(h, ns, par, hin, hin_k, x, slot_m)
        red[0][None] = 0.0
        ti.loop_config(serialize=serial)
        for v in range(n):
            B = vertex_block(v, par, mass, x, xt, cp, cn, cw, cact, clam)
            for k in range(vptr[v], vptr[v + 1]):
                B += slot_m[vslot[k]]
            d = -(block_inverse(B, pinned[v]) @ grad[v])
            dx[v] = d
            red[0][None] += ti.cast(grad[v].dot(d), ti.f64)

    @ti.kernel
    def jacobi_dir(ns: ti.i32, nh: ti.i32, n: ti.i32, par: Sf, spr: I2, spr_L: Sf, spr_k: Sf, spr_kind: If,
                   hin: I4, hin_k: Sf, mass: Sf, pinned: If, vptr: If, vslot: If, slot_m: Mf, x: Vf, xt: Vf,
                   cp: Vf, cn: Vf, cw: Vf, cact: If, clam: Sf, grad: Vf, dx: Vf):
        jacobi_dir_f(ns, nh, n, par, spr, spr_L, spr_k, spr_kind, hin, hin_k, mass, pinned, vptr, vslot, slot_m, x,
                     xt, cp, cn, cw, cact, clam, grad, dx)

    @ti.kernel
    def jacobi_direction(ns: ti.i32, nh: ti.i32, n: ti.i32, par: Sf, spr: I2, spr_L: Sf, spr_k: Sf,
                         spr_kind: If, hin: I4, hin_rest: Sf, hin_k: Sf, mass: Sf, pinned: If, vptr: If, vslot: If,
                         slot_v: Vf, slot_m: Mf, x: Vf, xt: Vf, xtil: Vf, cp: Vf, cn: Vf, cw: Vf, cact: If,
                         clam: Sf, grad: Vf, dx: Vf, x0: Vf):
        """``gradient`` (free rows), ``jacobi_dir`` and x0 = x in one launch (the smoother's step)."""
        gradient_f(ns, nh, n, 1, par, spr, spr_L, spr_k, spr_kind, hin, hin_rest, hin_k, mass, pinned, vptr, vslot,
                   slot_v, x, xt, xtil, cp, cn, cw, cact, clam, grad)
        jacobi_dir_f(ns, nh, n, par, spr, spr_L, spr_k, spr_kind, hin, hin_k, mass, pinned, vptr, vslot, slot_m, x,
                     xt, cp, cn, cw, cact, clam, grad, dx)
        ti.loop_config(serialize=serial)
        for v in range(n):
            x0[v] = x[v]

    @ti.func
    def galerkin_values_f(ms, mh, mf, spr_sel: ti.template(), hin_sel: ti.template(), free_sel: ti.template(),
                          Hs: ti.template(), hg: ti.template(), hc: ti.template(), D: ti.template(),
                          out: ti.template()):
        ti.loop_config(serialize=serial)
        for q in range(ms):
            H = Hs[spr_sel[q]]
            for r in ti.static(range(3)):
                for c in ti.static(range(3)):
                    out[9 * q + 3 * r + c] = H[r, c]
        off = 9 * ms
        ti.loop_config(serialize=serial)
        for q in range(mh):
            h = hin_sel[q]
            ch = hc[h]
            for a in ti.static(range(4)):
                for b in ti.static(range(4)):
                    ga = hg[4 * h + a]
                    gb = hg[4 * h + b]
                    for r in ti.static(range(3)):
                        for c in ti.static(range(3)):
                            out[off + 144 * q + 12 * (3 * a + r) + 3 * b + c] = ch * ga[r] * gb[c]
        off2 = off + 144 * mh
        ti.loop_config(serialize=serial)
        for q in range(mf):
            Dv = D[free_sel[q]]
            for r in ti.static(range(3)):
                for c in ti.static(range(3)):
                    out[off2 + 9 * q + 3 * r + c] = Dv[r, c]

    @ti.kernel
    def galerkin_values(ms: ti.i32, mh: ti.i32, mf: ti.i32, spr_sel: If, hin_sel: If, free_sel: If, Hs: Mf,
                        hg: Vf, hc: Sf, D: Mf, out: Sf):
        """The element values the coarse (Galerkin) matrix sums, one write each (no atomics):
        the 9 entries of each selected spring block, then c g g^T (12 x 12) of each selected
        hinge, then the 9 entries of each listed vertex's diagonal block (after ``hessian``)."""
        galerkin_values_f(ms, mh, mf, spr_sel, hin_sel, free_sel, Hs, hg, hc, D, out)

    @ti.func
    def galerkin_sum_f(rows, rptr: ti.template(), ridx: ti.template(), rsign: ti.template(), values: ti.template(),
                       out: ti.template()):
        """out[i] = sum_k rsign[k] values[ridx[k]] over row i's entries k (CSR; f64 sums): the
        Galerkin matrix's band entries from the element values, one write per entry, no atomics."""
        ti.loop_config(serialize=serial)
        for i in range(rows):
            a = ti.cast(0.0, ti.f64)
            for k in range(rptr[i], rptr[i + 1]):
                a += ti.cast(rsign[k] * values[ridx[k]], ti.f64)
            out[i] = a

    @ti.func
    def band_factor_f(n, b, band: ti.template()):
        """Cholesky factor in place of the symmetric (n, n) matrix A of half-bandwidth b held in
        ``band`` (row i's entries A[i, j], i - b <= j <= i, at i * (b + 1) + i - j), f64, on one
        thread: n b^2 / 2 multiply-adds where a dense factor takes n^3 / 6. Returns 0 where a
        pivot is not positive (A not positive definite), else 1."""
        w = b + 1
        tr = ti.cast(0.0, ti.f64)
        for i in range(n):
            tr += band[i * w]
        reg = 1e-12 * tr / ti.max(n, 1)  # the dense path's guard against an exactly singular A
        ok = 1
        for i in range(n):
            if ok == 1:
                lo = ti.max(0, i - b)
                for j in range(lo, i + 1):
                    s = band[i * w + i - j]
                    for k in range(lo, j):
                        s -= band[i * w + i - k] * band[j * w + j - k]
                    if j == i:
                        s += reg
                        if s > 0.0:
                            band[i * w] = ti.sqrt(s)
                        else:
                            ok = 0
                    else:
                        band[i * w + i - j] = s / band[j * w]
        return ok

    @ti.func
    def band_solve_f(n, b, band: ti.template(), rhs: ti.template(), sol: ti.template()):
        """sol = A^-1 rhs from ``band_factor_f``'s factor of A (f64, one thread)."""
        w = b + 1
        for i in range(n):  # L y = rhs
            s = rhs[i]
            for k in range(ti.max(0, i - b), i):
                s -= band[i * w + i - k] * sol[k]
            sol[i] = s / band[i * w]
        for t in range(n):  # L^T sol = y
            i = n - 1 - t
            s = sol[i]
            for k in range(i + 1, ti.min(n, i + b + 1)):
                s -= band[k * w + k - i] * sol[k]
            sol[i] = s / band[i * w]

    @ti.kernel
    def coarse_factor(ms: ti.i32, mh: ti.i32, mf: ti.i32, spr_sel: If, hin_sel: If, free_sel: If, Hs: Mf, hg: Vf,
                      hc: Sf, D: Mf, values: Sf, slots: ti.i32, rptr: If, ridx: If, rsign: Sf, band: Df, n3: ti.i32,
                      bw: ti.i32):
        """The banded Galerkin matrix of the current Hessian (after ``hessian``), factored in
        place for the two-level preconditioner; red[1] = 1 if it was positive definite."""
        galerkin_values_f(ms, mh, mf, spr_sel, hin_sel, free_sel, Hs, hg, hc, D, values)
        galerkin_sum_f(slots, rptr, ridx, rsign, values, band)
        ti.loop_config(serialize=True)
        for _ in range(1):
            red[1][None] = ti.cast(band_factor_f(n3, bw, band), ti.f64)

    @ti.kernel
    def coarse_direction(ns: ti.i32, nh: ti.i32, n: ti.i32, par: Sf, spr: I2, spr_L: Sf, spr_k: Sf,
                         spr_kind: If, hin: I4, hin_rest: Sf, hin_k: Sf, mass: Sf, pinned: If, vptr: If, vslot: If,
                         slot_v: Vf, slot_m: Mf, Hs: Mf, hg: Vf, hc: Sf, D: Mf, Pinv: Mf, x: Vf, xt: Vf, xtil: Vf,
                         cp: Vf, cn: Vf, cw: Vf, cact: If, clam: Sf, grad: Vf, dx: Vf, x0: Vf, ms: ti.i32,
                         mh: ti.i32, mf: ti.i32, spr_sel: If, hin_sel: If, free_sel: If, values: Sf, slots: ti.i32,
                         rptr: If, ridx: If, rsign: Sf, band: Df, nc: ti.i32, bw: ti.i32, cpos: If, cstart: If,
                         cmem: If, cl: If, rhs: Df, sol: Df):
        """One coarse (Galerkin) Newton direction at x in one launch: the free gradient and the
        PSD Hessian, the banded Galerkin matrix P^T H P (clusters in ``cpos`` order, see
        :class:`GalerkinBand`), its Cholesky solve against -P^T grad, then dx = P d, x0 = x
        and the energy terms at x (in acc). red[0] = grad . dx, red[1] = 1 if the matrix was
        positive definite (else dx = 0)."""
        gradient_f(ns, nh, n, 1, par, spr, spr_L, spr_k, spr_kind, hin, hin_rest, hin_k, mass, pinned, vptr, vslot,
                   slot_v, x, xt, xtil, cp, cn, cw, cact, clam, grad)
        hessian_f(ns, nh, n, par, spr, spr_L, spr_k, spr_kind, hin, hin_k, mass, pinned, vptr, vslot, slot_m, Hs, hg,
                  hc, D, Pinv, x, xt, cp, cn, cw, cact, clam)
        galerkin_values_f(ms, mh, mf, spr_sel, hin_sel, free_sel, Hs, hg, hc, D, values)
        galerkin_sum_f(slots, rptr, ridx, rsign, values, band)
        ti.loop_config(serialize=True)
        for _ in range(1):  # the coarse system is small: one thread, no launches inside
            for c in range(nc):
                g = ti.Vector.zero(ti.f64, 3)
                for k in range(cstart[c], cstart[c + 1]):
                    g += ti.cast(grad[cmem[k]], ti.f64)
                for d in ti.static(range(3)):
                    rhs[3 * cpos[c] + d] = -g[d]
            ok = band_factor_f(3 * nc, bw, band)
            slope = ti.cast(0.0, ti.f64)
            if ok == 1:
                band_solve_f(3 * nc, bw, band, rhs, sol)
                for i in range(3 * nc):
                    slope -= rhs[i] * sol[i]
            red[0][None] = slope
            red[1][None] = ti.cast(ok, ti.f64)
        ti.loop_config(serialize=serial)
        for v in range(n):
            c = cl[v]
            step = ti.Vector.zero(real, 3)
            if c >= 0 and red[1][None] == 1.0:
                q = 3 * cpos[c]
                step = ti.Vector([sol[q], sol[q + 1], sol[q + 2]], dt=real)
            dx[v] = step
            x0[v] = x[v]
        energy_f(ns, nh, n, par, spr, spr_L, spr_k, spr_kind, hin, hin_rest, hin_k, mass, x, xt, xtil, cp, cn, cw,
                 cact, clam)

    @ti.func
    def matvec(ns, nh, n, spr: ti.template(), Hs: ti.template(), hin: ti.template(), hg: ti.template(),
               hc: ti.template(), pinned: ti.template(), vptr: ti.template(), vslot: ti.template(),
               slot_v: ti.template(), D: ti.template(), p: ti.template(), y: ti.template()):
        """y = H p over the element slots; red[0] = p . y."""
        ti.loop_config(serialize=serial)
        for e in range(ns):
            s = Hs[e] @ (p[spr[e][0]] - p[spr[e][1]])
            slot_v[2 * e] = s
            slot_v[2 * e + 1] = -s
        ti.loop_config(serialize=serial)
        for h in range(nh):
            ids = hin[h]
            c = hc[h] * (hg[4 * h].dot(p[ids[0]]) + hg[4 * h + 1].dot(p[ids[1]])
                         + hg[4 * h + 2].dot(p[ids[2]]) + hg[4 * h + 3].dot(p[ids[3]]))
            base = 2 * ns + 4 * h
            for w in ti.static(range(4)):
                slot_v[base + w] = c * hg[4 * h + w]
        red[0][None] = 0.0
        ti.loop_config(serialize=serial)
        for v in range(n):
            out = D[v] @ p[v]
            for k in range(vptr[v], vptr[v + 1]):
                out += slot_v[vslot[k]]
            if pinned[v] != 0:
                out = ti.Vector.zero(real, 3)
            y[v] = out
            red[0][None] += ti.cast(p[v].dot(out), ti.f64)

    @ti.kernel
    def matvec_k(ns: ti.i32, nh: ti.i32, n: ti.i32, spr: I2, Hs: Mf, hin: I4, hg: Vf, hc: Sf, pinned: If,
                 vptr: If, vslot: If, slot_v: Vf, D: Mf, p: Vf, y: Vf):
        matvec(ns, nh, n, spr, Hs, hin, hg, hc, pinned, vptr, vslot, slot_v, D, p, y)

    @ti.func
    def start_vertex(v, grad: ti.template(), Pinv: ti.template(), r: ti.template(), z: ti.template(),
                     p: ti.template(), dx: ti.template()):
        """PCG's start at vertex v: r = -grad, z = Pinv r, p = z, dx = 0; returns (r.z, r.r)."""
        rv = -grad[v]
        zv = Pinv[v] @ rv
        r[v] = rv
        z[v] = zv
        p[v] = zv
        dx[v] = ti.Vector.zero(real, 3)
        return ti.cast(rv.dot(zv), ti.f64), ti.cast(rv.dot(rv), ti.f64)

    @ti.kernel
    def pcg_start(n: ti.i32, grad: Vf, Pinv: Mf, r: Vf, z: Vf, p: Vf, dx: Vf):
        """r = -grad, z = Pinv r, p = z, dx = 0; red[1] = r.z, red[2] = r.r."""
        red[1][None] = 0.0
        red[2][None] = 0.0
        ti.loop_config(serialize=serial)
        for v in range(n):
            rz, rr = start_vertex(v, grad, Pinv, r, z, p, dx)
            red[1][None] += rz
            red[2][None] += rr

    @ti.kernel
    def pcg_block(ns: ti.i32, nh: ti.i32, n: ti.i32, tol2: ti.f64, spr: I2, Hs: Mf, hin: I4, hg: Vf, hc: Sf,
                  pinned: If, vptr: If, vslot: If, slot_v: Vf, D: Mf, Pinv: Mf, p: Vf, Ap: Vf, dx: Vf, r: Vf,
                  z: Vf, cg: Df):
        """CG_BLOCK iterations of PCG. cg = (r.z, r0.r0, done flag, iterations done)."""
        for _ in ti.static(range(CG_BLOCK)):
            matvec(ns, nh, n, spr, Hs, hin, hg, hc, pinned, vptr, vslot, slot_v, D, p, Ap)
            alpha = ti.cast(0.0, ti.f64)
            if cg[2] == 0.0 and red[0][None] > 0.0:
                alpha = cg[0] / red[0][None]
                cg[3] += 1.0
            else:
                cg[2] = 1.0
            red[1][None] = 0.0
            red[2][None] = 0.0
            ti.loop_config(serialize=serial)
            for v in range(n):
                dx[v] += ti.cast(alpha, real) * p[v]
                rv = r[v] - ti.cast(alpha, real) * Ap[v]
                zv = Pinv[v] @ rv
                r[v] = rv
                z[v] = zv
                red[1][None] += ti.cast(rv.dot(zv), ti.f64)
                red[2][None] += ti.cast(rv.dot(rv), ti.f64)
            beta = ti.cast(0.0, ti.f64)
            if cg[2] == 0.0:
                if red[2][None] <= tol2 * cg[1]:
                    cg[2] = 1.0
                elif cg[0] > 0.0:
                    beta = red[1][None] / cg[0]
                    cg[0] = red[1][None]
            ti.loop_config(serialize=serial)
            for v in range(n):
                p[v] = z[v] + ti.cast(beta, real) * p[v]

    @ti.func
    def matvec_nested(ns, nh, n, spr: ti.template(), Hs: ti.template(), hin: ti.template(), hg: ti.template(),
                      hc: ti.template(), pinned: ti.template(), D: ti.template(), p: ti.template(),
                      y: ti.template()):
        """``matvec`` for a caller that is already inside a serial loop: the same product,
        returning p . y (f64) instead of reducing into a field."""
        # serial, so each element adds into its vertices directly: no slots, no gather
        for v in range(n):
            y[v] = D[v] @ p[v]
        for e in range(ns):
            i, j = spr[e][0], spr[e][1]
            s = Hs[e] @ (p[i] - p[j])
            y[i] += s
            y[j] -= s
        for h in range(nh):
            ids = hin[h]
            c = hc[h] * (hg[4 * h].dot(p[ids[0]]) + hg[4 * h + 1].dot(p[ids[1]])
                         + hg[4 * h + 2].dot(p[ids[2]]) + hg[4 * h + 3].dot(p[ids[3]]))
            for w in ti.static(range(4)):
                y[ids[w]] += c * hg[4 * h + w]
        pAp = ti.cast(0.0, ti.f64)
        for v in range(n):
            if pinned[v] != 0:
                y[v] = ti.Vector.zero(real, 3)
            pAp += ti.cast(p[v].dot(y[v]), ti.f64)
        return pAp

    @ti.func
    def pcg_fused_f(ns, nh, n, max_iter, tol2, spr: ti.template(), Hs: ti.template(), hin: ti.template(),
                    hg: ti.template(), hc: ti.template(), pinned: ti.template(), D: ti.template(), Pinv: ti.template(),
                    grad: ti.template(), p: ti.template(), Ap: ti.template(), dx: ti.template(), r: ti.template(),
                    z: ti.template(), x: ti.template(), x0: ti.template(), cg: ti.template()):
        """The whole block-Jacobi PCG solve in one launch on one thread (pcg_start plus up
        to max_iter iterations of pcg_block's recurrences), then dir_stats and x0 = x.
        On a small garment a parallel loop's dispatch (150-250 us here) costs more than the
        loop, so one serial launch per solve beats ceil(max_iter / CG_BLOCK) launches of
        five parallel loops each. cg = (r.z, r0.r0, grad . dx, iterations, max |dx|)."""
        ti.loop_config(serialize=True)
        for _ in range(1):
            rz = ti.cast(0.0, ti.f64)
            rr0 = ti.cast(0.0, ti.f64)
            for v in range(n):
                a, b = start_vertex(v, grad, Pinv, r, z, p, dx)
                rz += a
                rr0 += b
            it = 0
            if rr0 > 0.0:
                while it < max_iter:
                    pAp = matvec_nested(ns, nh, n, spr, Hs, hin, hg, hc, pinned, D, p, Ap)
                    if pAp <= 0.0:
                        break
                    alpha = ti.cast(rz / pAp, real)
                    it += 1
                    rz_new = ti.cast(0.0, ti.f64)
                    rr = ti.cast(0.0, ti.f64)
                    for v in range(n):
                        dx[v] += alpha * p[v]
                        rv = r[v] - alpha * Ap[v]
                        zv = Pinv[v] @ rv
                        r[v] = rv
                        z[v] = zv
                        rz_new += ti.cast(rv.dot(zv), ti.f64)
                        rr += ti.cast(rv.dot(rv), ti.f64)
                    if rr <= tol2 * rr0:
                        break
                    beta = ti.cast(0.0, real)
                    if rz > 0.0:
                        beta = ti.cast(rz_new / rz, real)
                        rz = rz_new
                    for v in range(n):
                        p[v] = z[v] + beta * p[v]
            gdx = ti.cast(0.0, ti.f64)
            dmax = ti.cast(0.0, ti.f64)
            for v in range(n):
                gdx += ti.cast(grad[v].dot(dx[v]), ti.f64)
                dmax = ti.max(dmax, ti.cast(dx[v].norm(), ti.f64))
                x0[v] = x[v]
            cg[0] = rz
            cg[1] = rr0
            cg[2] = gdx
            cg[3] = ti.cast(it, ti.f64)
            cg[4] = dmax

    @ti.kernel
    def pcg_fused(ns: ti.i32, nh: ti.i32, n: ti.i32, max_iter: ti.i32, tol2: ti.f64, spr: I2, Hs: Mf, hin: I4,
                  hg: Vf, hc: Sf, pinned: If, D: Mf, Pinv: Mf, grad: Vf, p: Vf, Ap: Vf, dx: Vf, r: Vf, z: Vf, x: Vf,
                  x0: Vf, cg: Df):
        pcg_fused_f(ns, nh, n, max_iter, tol2, spr, Hs, hin, hg, hc, pinned, D, Pinv, grad, p, Ap, dx, r, z, x, x0, cg)

    @ti.kernel
    def newton_fused(ns: ti.i32, nh: ti.i32, n: ti.i32, max_iter: ti.i32, tol2: ti.f64, par: Sf, spr: I2,
                     spr_L: Sf, spr_k: Sf, spr_kind: If, hin: I4, hin_rest: Sf, hin_k: Sf, mass: Sf, pinned: If,
                     vptr: If, vslot: If, slot_v: Vf, slot_m: Mf, Hs: Mf, hg: Vf, hc: Sf, D: Mf, Pinv: Mf, x: Vf,
                     xt: Vf, xtil: Vf, cp: Vf, cn: Vf, cw: Vf, cact: If, clam: Sf, grad: Vf, p: Vf, Ap: Vf, dx: Vf,
                     r: Vf, z: Vf, x0: Vf, cg: Df):
        """One Newton direction in one launch: the free gradient, the PSD Hessian and its
        block-Jacobi inverse at x, then ``pcg_fused_f``. Kernel arguments cost about 10 us
        each to pass here, so one launch of 38 beats five of 4 to 28."""
        gradient_f(ns, nh, n, 1, par, spr, spr_L, spr_k, spr_kind, hin, hin_rest, hin_k, mass, pinned, vptr, vslot,
                   slot_v, x, xt, xtil, cp, cn, cw, cact, clam, grad)
        hessian_f(ns, nh, n, par, spr, spr_L, spr_k, spr_kind, hin, hin_k, mass, pinned, vptr, vslot, slot_m, Hs, hg,
                  hc, D, Pinv, x, xt, cp, cn, cw, cact, clam)
        pcg_fused_f(ns, nh, n, max_iter, tol2, spr, Hs, hin, hg, hc, pinned, D, Pinv, grad, p, Ap, dx, r, z, x, x0, cg)

    @ti.kernel
    def trial_energy(n: ti.i32, alpha: ti.f64, x0: Vf, dx: Vf, ns: ti.i32, nh: ti.i32, par: Sf, spr: I2,
                     spr_L: Sf, spr_k: Sf, spr_kind: If, hin: I4, hin_rest: Sf, hin_k: Sf, mass: Sf, x: Vf, xt: Vf,
                     xtil: Vf, cp: Vf, cn: Vf, cw: Vf, cact: If, clam: Sf):
        """x = x0 + alpha dx, then the energy terms at x into acc (``trial`` and ``energy``)."""
        ti.loop_config(serialize=serial)
        for v in range(n):
            x[v] = x0[v] + ti.cast(alpha, real) * dx[v]
        energy_f(ns, nh, n, par, spr, spr_L, spr_k, spr_kind, hin, hin_rest, hin_k, mass, x, xt, xtil, cp, cn, cw,
                 cact, clam)

    @ti.func
    def precondition_two_level(n, nc, Pinv: ti.template(), r: ti.template(), z: ti.template(), cl: ti.template(),
                               cstart: ti.template(), cmem: ti.template(), cpos: ti.template(), band: ti.template(),
                               bw, rc: ti.template(), yc: ti.template()):
        """z = Pinv r + P A_c^-1 P^T r: block Jacobi plus the cluster-space (Galerkin) solve
        through ``coarse_factor``'s banded factor, additive, so the preconditioner stays
        symmetric positive definite. Restriction runs over clusters and their member lists,
        prolongation over vertices: one write each, no atomics; the two triangular solves
        (about 2 (3C) (3b) multiply-adds) on one thread."""
        ti.loop_config(serialize=serial)
        for c in range(nc):
            acc3 = ti.Vector.zero(ti.f64, 3)
            for k in range(cstart[c], cstart[c + 1]):
                acc3 += ti.cast(r[cmem[k]], ti.f64)
            for d in ti.static(range(3)):
                rc[3 * cpos[c] + d] = acc3[d]
        ti.loop_config(serialize=True)
        for _ in range(1):
            band_solve_f(3 * nc, bw, band, rc, yc)
        ti.loop_config(serialize=serial)
        for v in range(n):
            zv = Pinv[v] @ r[v]
            c = cl[v]
            if c >= 0:
                q = 3 * cpos[c]
                zv += ti.Vector([yc[q], yc[q + 1], yc[q + 2]], dt=real)
            z[v] = zv

    @ti.kernel
    def pcg2_start(n: ti.i32, nc: ti.i32, grad: Vf, Pinv: Mf, r: Vf, z: Vf, p: Vf, dx: Vf, cl: If, cstart: If,
                   cmem: If, cpos: If, band: Df, bw: ti.i32, rc: Df, yc: Df):
        """pcg_start with the two-level preconditioner."""
        ti.loop_config(serialize=serial)
        for v in range(n):
            r[v] = -grad[v]
            dx[v] = ti.Vector.zero(real, 3)
        precondition_two_level(n, nc, Pinv, r, z, cl, cstart, cmem, cpos, band, bw, rc, yc)
        red[1][None] = 0.0
        red[2][None] = 0.0
        ti.loop_config(serialize=serial)
        for v in range(n):
            p[v] = z[v]
            red[1][None] += ti.cast(r[v].dot(z[v]), ti.f64)
            red[2][None] += ti.cast(r[v].dot(r[v]), ti.f64)

    @ti.kernel
    def pcg2_block(ns: ti.i32, nh: ti.i32, n: ti.i32, nc: ti.i32, tol2: ti.f64, spr: I2, Hs: Mf, hin: I4, hg: Vf,
                   hc: Sf, pinned: If, vptr: If, vslot: If, slot_v: Vf, D: Mf, Pinv: Mf, p: Vf, Ap: Vf, dx: Vf,
                   r: Vf, z: Vf, cg: Df, cl: If, cstart: If, cmem: If, cpos: If, band: Df, bw: ti.i32, rc: Df,
                   yc: Df):
        """pcg_block with the two-level preconditioner (the same recurrences)."""
        for _ in ti.static(range(CG_BLOCK)):
            matvec(ns, nh, n, spr, Hs, hin, hg, hc, pinned, vptr, vslot, slot_v, D, p, Ap)
            alpha = ti.cast(0.0, ti.f64)
            if cg[2] == 0.0 and red[0][None] > 0.0:
                alpha = cg[0] / red[0][None]
                cg[3] += 1.0
            else:
                cg[2] = 1.0
            ti.loop_config(serialize=serial)
            for v in range(n):
                dx[v] += ti.cast(alpha, real) * p[v]
                r[v] = r[v] - ti.cast(alpha, real) * Ap[v]
            precondition_two_level(n, nc, Pinv, r, z, cl, cstart, cmem, cpos, band, bw, rc, yc)
            red[1][None] = 0.0
            red[2][None] = 0.0
            ti.loop_config(serialize=serial)
            for v in range(n):
                red[1][None] += ti.cast(r[v].dot(z[v]), ti.f64)
                red[2][None] += ti.cast(r[v].dot(r[v]), ti.f64)
            beta = ti.cast(0.0, ti.f64)
            if cg[2] == 0.0:
                if red[2][None] <= tol2 * cg[1]:
                    cg[2] = 1.0
                elif cg[0] > 0.0:
                    beta = red[1][None] / cg[0]
                    cg[0] = red[1][None]
            ti.loop_config(serialize=serial)
            for v in range(n):
                p[v] = z[v] + ti.cast(beta, real) * p[v]

    @ti.kernel
    def trial(n: ti.i32, alpha: ti.f64, x0: Vf, dx: Vf, x: Vf):
        ti.loop_config(serialize=serial)
        for v in range(n):
            x[v] = x0[v] + ti.cast(alpha, real) * dx[v]

    @ti.kernel
    def copy(n: ti.i32, src: Vf, dst: Vf):
        ti.loop_config(serialize=serial)
        for v in range(n):
            dst[v] = src[v]

    @ti.kernel
    def pin(n: ti.i32, pinned: If, target: Vf, x: Vf):
        ti.loop_config(serialize=serial)
        for v in range(n):
            if pinned[v] != 0:
                x[v] = target[v]

    @ti.kernel
    def dir_stats(n: ti.i32, grad: Vf, dx: Vf):
        """red[0] = grad . dx, red[3] = max |dx|."""
        red[0][None] = 0.0
        red[3][None] = 0.0
        ti.loop_config(serialize=serial)
        for v in range(n):
            red[0][None] += ti.cast(grad[v].dot(dx[v]), ti.f64)
            ti.atomic_max(red[3][None], ti.cast(dx[v].norm(), ti.f64))

    @ti.kernel
    def assemble(A: ti.types.sparse_matrix_builder(), ns: ti.i32, nh: ti.i32, n: ti.i32, spr: I2, Hs: Mf,
                 hin: I4, hg: Vf, hc: Sf, pinned: If, D: Mf):
        """Triplets of the PSD Hessian on the free DOFs (identity rows for pinned ones). Serial
        whatever the build: the builder sums duplicate entries in the order the triplets
        arrive, and parallel loops would make that order, and so the factor's rounding, vary
        from run to run (a fit through the factor would then not resume bit-for-bit)."""
        ti.loop_config(serialize=True)
        for e in range(ns):
            i, j = spr[e][0], spr[e][1]
            wi = 1.0 - pinned[i]
            wj = 1.0 - pinned[j]
            H = Hs[e]
            for r in ti.static(range(3)):
                for c in ti.static(range(3)):
                    A[3 * i + r, 3 * i + c] += wi * H[r, c]
                    A[3 * j + r, 3 * j + c] += wj * H[r, c]
                    A[3 * i + r, 3 * j + c] += -wi * wj * H[r, c]
                    A[3 * j + r, 3 * i + c] += -wi * wj * H[r, c]
        ti.loop_config(serialize=True)
        for h in range(nh):
            ids = hin[h]
            for a in ti.static(range(4)):
                for b in ti.static(range(4)):
                    w = hc[h] * (1.0 - pinned[ids[a]]) * (1.0 - pinned[ids[b]])
                    ga = hg[4 * h + a]
                    gb = hg[4 * h + b]
                    for r in ti.static(range(3)):
                        for c in ti.static(range(3)):
                            A[3 * ids[a] + r, 3 * ids[b] + c] += w * ga[r] * gb[c]
        ti.loop_config(serialize=True)
        for v in range(n):
            p = ti.cast(pinned[v], real)
            for r in ti.static(range(3)):
                for c in ti.static(range(3)):
                    A[3 * v + r, 3 * v + c] += (1.0 - p) * D[v][r, c] + (p if r == c else 0.0)

    @ti.kernel
    def load_inputs(src: ti.types.ndarray(dtype=real, ndim=2), xt: Vf, xtil: Vf, pin_target: Vf, cp: Vf, cn: Vf,
                    cw: Vf, cact: If, clam: Sf):
        """One step's per-vertex inputs from one packed (N, INPUT_COLUMNS) host array: one
        launch where eight from_numpy copies were (each one a launch of its own)."""
        ti.loop_config(serialize=serial)
        for v in range(src.shape[0]):
            xt[v] = ti.Vector([src[v, 0], src[v, 1], src[v, 2]])
            xtil[v] = ti.Vector([src[v, 3], src[v, 4], src[v, 5]])
            pin_target[v] = ti.Vector([src[v, 6], src[v, 7], src[v, 8]])
            cp[v] = ti.Vector([src[v, 9], src[v, 10], src[v, 11]])
            cn[v] = ti.Vector([src[v, 12], src[v, 13], src[v, 14]])
            cw[v] = ti.Vector([src[v, 15], src[v, 16], src[v, 17]])
            cact[v] = ti.cast(src[v, 18] != 0.0, ti.i32)
            clam[v] = src[v, 19]

    kernels = dict(load_inputs=load_inputs, assemble=assemble, energy=energy, gradient=gradient, hessian=hessian,
                   jacobi_dir=jacobi_dir, jacobi_direction=jacobi_direction, galerkin_values=galerkin_values,
                   coarse_direction=coarse_direction, coarse_factor=coarse_factor, matvec=matvec_k,
                   pcg_start=pcg_start, pcg_block=pcg_block, pcg_fused=pcg_fused, newton_fused=newton_fused,
                   trial_energy=trial_energy, pcg2_start=pcg2_start, pcg2_block=pcg2_block, trial=trial, copy=copy,
                   pin=pin, dir_stats=dir_stats)
    # each kernel through a compiled graph (the same code, about a third of the call
    # overhead), but ``assemble``, which fills a sparse matrix builder, and ``load_inputs``,
    # which reads a numpy array in place: a graph takes only Taichi ndarrays and scalars
    out = {name: kern if name in ("assemble", "load_inputs") else graph_launcher(kern)
           for name, kern in kernels.items()}
    out.update(acc=acc, red=red, vec3=vec3, mat3=mat3)
    return out


def _slots(model) -> tuple[np.ndarray, np.ndarray]:
    """CSR (ptr (N+1,), slot list (T,)) of each vertex's slots. Slots: 2 per spring (stretch
    then shear springs), then 4 per hinge."""
    owners = np.concatenate([model.edges.reshape(-1), model.shear.reshape(-1), model.hinges.reshape(-1)])
    order = np.argsort(owners, kind="stable")
    counts = np.bincount(owners, minlength=model.num_vertices)
    ptr = np.concatenate([[0], np.cumsum(counts)])
    return ptr.astype(np.int32), order.astype(np.int32)


class GalerkinBand:
    """Taichi buffers of one garment's banded Galerkin plan, for :meth:`ClothKernels.coarse_direction`.

    The coarse matrix P^T H P (3C, 3C) is held as its lower band after the clusters are
    renumbered (``cpos[c]``: cluster c's position; a bandwidth-reducing order such as reverse
    Cuthill-McKee keeps ``bw``, the half-bandwidth in coarse unknowns, small). Its band
    entries are sums of element values: ``rptr``/``ridx``/``rsign`` (CSR over the band slots
    i * (bw + 1) + i - j) of the values ``galerkin_values`` writes into ``values`` for the
    ``ms`` springs ``spr_sel``, ``mh`` hinges ``hin_sel`` and ``mf`` vertices ``free_sel``
    (Taichi ndarrays the plan holds), each off-diagonal pair already averaged with its
    transpose. ``cstart``/``cmem``: the member lists of the clusters;
    ``labels`` (N,): each vertex's cluster, -1 for pinned. Built by
    :meth:`pica_ti.cloth.twogrid.GalerkinPlan.band`."""

    def __init__(self, labels, counts: tuple[int, int, int], spr_sel, hin_sel, free_sel, values, rptr, ridx, rsign,
                 bw: int, cpos):
        real = runtime.real()
        np_real = runtime.ensure().numpy_dtype
        labels = np.asarray(labels, np.int64)
        self.C = int(labels.max()) + 1 if len(labels) and labels.max() >= 0 else 0
        if self.C < 1:
            raise PicaError("coarse step: no free vertex to cluster")
        self.bw = int(bw)
        self.n = 3 * self.C
        self.slots = self.n * (self.bw + 1)
        if len(rptr) != self.slots + 1:
            raise PicaError(f"coarse step: the band plan has {len(rptr) - 1} rows, expected {self.slots}")

        def nd(dtype, a):
            a = np.ascontiguousarray(a)
            out = ti.ndarray(dtype, shape=max(len(a), 1))
            if len(a):
                out.from_numpy(a)
            return out

        self.ms, self.mh, self.mf = (int(c) for c in counts)
        self.spr_sel, self.hin_sel, self.free_sel, self.values = spr_sel, hin_sel, free_sel, values
        self.rptr = nd(ti.i32, np.asarray(rptr, np.int32))
        self.ridx = nd(ti.i32, np.asarray(ridx, np.int32))
        self.rsign = nd(real, np.asarray(rsign, np_real))
        self.band = ti.ndarray(ti.f64, shape=max(self.slots, 1))
        self.cpos = nd(ti.i32, np.asarray(cpos, np.int32))
        members = np.flatnonzero(labels >= 0)
        members = members[np.argsort(labels[members], kind="stable")]
        start = np.concatenate([[0], np.cumsum(np.bincount(labels[labels >= 0], minlength=self.C))])
        self.cstart = nd(ti.i32, start.astype(np.int32))
        self.cmem = nd(ti.i32, members.astype(np.int32))
        self.cl = nd(ti.i32, labels.astype(np.int32))
        self.rhs = ti.ndarray(ti.f64, shape=self.n)
        self.sol = ti.ndarray(ti.f64, shape=self.n)
        #: whether the band holds a Cholesky factor: of the matrix the last
        #: :meth:`ClothKernels.coarse_factor` or :meth:`ClothKernels.coarse_direction` assembled
        self.factored = False


class ClothKernels:
    """Taichi state of one garment: topology, step inputs, solver buffers (ndarrays).

    Build once per garment and reuse every step; kernels are shared by all garments.
    serial: run the kernels' loops on one thread (None: the runtime setting). fused: run each
    block-Jacobi PCG solve and Newton direction as one serial launch (None:
    :func:`pica_ti.runtime.fused_solve` for this garment's size)."""

    def __init__(self, model, serial: bool | None = None, fused: bool | None = None):
        cfg = runtime.ensure()
        self.k = _kernels(serial)
        self.np_real = cfg.numpy_dtype
        real = runtime.real()
        self.model = model
        #: the cluster-space Galerkin plan of this garment, kept here by pica_ti.cloth.twogrid
        self.galerkin_plan = None
        N = model.num_vertices
        E, S, H = len(model.edges), len(model.shear), len(model.hinges)
        self.N, self.NS, self.H = N, E + S, H
        vec3, mat3 = self.k["vec3"], self.k["mat3"]
        V = lambda n: ti.ndarray(vec3, shape=max(n, 1))  # noqa: E731
        M = lambda n: ti.ndarray(mat3, shape=max(n, 1))  # noqa: E731
        Sc = lambda n, t=real: ti.ndarray(t, shape=max(n, 1))  # noqa: E731

        def put(arr, data):
            if len(data):
                arr.from_numpy(np.ascontiguousarray(data))
            return arr

        nr = self.np_real
        self.spr = put(ti.ndarray(ti.types.vector(2, ti.i32), shape=max(E + S, 1)),
                       np.concatenate([model.edges, model.shear]).astype(np.int32))
        self.spr_L = put(Sc(E + S), np.concatenate([model.rest_lengths, model.shear_lengths]).astype(nr))
        self.spr_k = put(Sc(E + S), np.concatenate([model.k_edge, model.k_shear]).astype(nr))
        self.spr_kind = put(Sc(E + S, ti.i32), np.concatenate([np.zeros(E), np.ones(S)]).astype(np.int32))
        self.hin = put(ti.ndarray(ti.types.vector(4, ti.i32), shape=max(H, 1)), model.hinges.astype(np.int32))
        self.hin_rest = put(Sc(H), model.rest_angles.astype(nr))
        self.hin_k = put(Sc(H), model.k_hinge.astype(nr))
        self.mass = put(Sc(N), model.mass_unit.astype(nr))
        self.pinned = put(Sc(N, ti.i32), model.pinned.astype(np.int32))
        ptr, slots = _slots(model)
        self.T = len(slots)
        self.vptr = put(ti.ndarray(ti.i32, shape=N + 1), ptr)
        self.vslot = put(Sc(self.T, ti.i32), slots)
        self.slot_v, self.slot_m = V(self.T), M(self.T)
        self.x, self.x0, self.xt, self.xtil, self.pin_target = V(N), V(N), V(N), V(N), V(N)
        self.cp, self.cn, self.cw = V(N), V(N), V(N)
        self.cact, self.clam = Sc(N, ti.i32), Sc(N)
        self.par = Sc(16)
        self._par = np.zeros(16, nr)
        self.grad = V(N)
        self.Hs, self.hg, self.hc = M(E + S), V(4 * H), Sc(H)
        self.D, self.Pinv = M(N), M(N)
        self.r, self.z, self.p, self.Ap, self.dx = V(N), V(N), V(N), V(N), V(N)
        self.cg = ti.ndarray(ti.f64, shape=5)
        #: each PCG solve in one serial launch (runtime.fused_solve)
        self.fused = runtime.fused_solve(N) if fused is None else bool(fused)
        self._inputs = np.zeros((max(N, 1), INPUT_COLUMNS), nr)  # set_inputs' packed host buffer
        self.set_params(material_params(model))

    # ------------------------------------------------------------------ host-side setters
    def _vec(self, a) -> np.ndarray:
        a = np.ascontiguousarray(np.asarray(a, dtype=self.np_real))
        if a.shape != (self.N, 3):
            raise PicaError(f"cloth '{self.model.name}': expected an array of shape ({self.N}, 3), got {a.shape}")
        return a

    def _checked(self, a, tail=(3,)):
        a = np.asarray(a)
        if a.shape != (self.N, *tail):
            raise PicaError(f"cloth '{self.model.name}': expected an array of shape {(self.N, *tail)}, got {a.shape}")
        return a

    def set_params(self, params) -> None:
        """Set (density, stretch, shear, bending) — kg/m^2, N/m, N/m, N*m."""
        self._par[:4] = np.asarray(params, np.float64)[:4]
        self.par.from_numpy(self._par)

    def set_inputs(self, inputs: StepInputs, inertia: bool = True, friction: bool = True) -> None:
        """Load one step's inputs; ``inertia``/``friction`` switch those terms (the explicit
        stepper uses the forces of the potential without them)."""
        c = inputs.contacts
        buf = self._inputs
        for col, a in ((0, inputs.x_prev), (3, inputs.x_tilde), (6, inputs.pin_target), (9, c.point), (12, c.normal),
                       (15, c.motion)):
            buf[:, col:col + 3] = self._checked(a)
        buf[:, 18] = self._checked(c.active, ())
        buf[:, 19] = self._checked(c.lam, ())
        self.k["load_inputs"](buf[:self.N], self.xt, self.xtil, self.pin_target, self.cp, self.cn, self.cw, self.cact,
                              self.clam)
        for i, v in ((P_DT, inputs.dt), (P_KAPPA, inputs.kappa), (P_EPS, inputs.eps), (P_EPSU, inputs.eps_u),
                     (P_BETA, inputs.damping), (P_MU, inputs.friction), (P_WIN, 1.0 if inertia else 0.0),
                     (P_WFR, 1.0 if friction else 0.0)):
            self._par[i] = v
        self.par.from_numpy(self._par)

    def set_x(self, x) -> None:
        self.x.from_numpy(self._vec(x))

    def get_x(self) -> np.ndarray:
        return self.x.to_numpy().astype(np.float64)

    def as_held(self, x) -> np.ndarray:
        """``x`` (N,3) as :meth:`set_x` leaves it in the kernels (rounded to their precision),
        float64, without reading it back."""
        return self._vec(x).astype(np.float64)

    # ------------------------------------------------------------------ evaluations
    def energy_terms(self, x=None) -> np.ndarray:
        """The eight terms (8,) J at ``x`` (default: the current positions), order TERMS."""
        if x is not None:
            self.set_x(x)
        self.k["energy"](self.NS, self.H, self.N, self.par, self.spr, self.spr_L, self.spr_k, self.spr_kind,
                         self.hin, self.hin_rest, self.hin_k, self.mass, self.x, self.xt, self.xtil, self.cp,
                         self.cn, self.cw, self.cact, self.clam)
        return self._terms()

    def _terms(self) -> np.ndarray:
        """The eight terms (8,) J the last energy launch left in the accumulators."""
        return np.array([a[None] for a in self.k["acc"]])

    def energy(self, x=None) -> float:
        """Total potential, J."""
        return float(self.energy_terms(x).sum())

    def update_gradient(self, free_only: bool = True) -> None:
        """dE/dx at the current x into ``self.grad`` (pinned rows zero with ``free_only``)."""
        self.k["gradient"](self.NS, self.H, self.N, int(free_only), self.par, self.spr, self.spr_L, self.spr_k,
                           self.spr_kind, self.hin, self.hin_rest, self.hin_k, self.mass, self.pinned, self.vptr,
                           self.vslot, self.slot_v, self.x, self.xt, self.xtil, self.cp, self.cn, self.cw,
                           self.cact, self.clam, self.grad)

    def gradient(self, x=None, free_only: bool = False) -> np.ndarray:
        """dE/dx (N,3) at ``x``; with ``free_only`` the pinned rows are zero."""
        if x is not None:
            self.set_x(x)
        self.update_gradient(free_only)
        return self.grad.to_numpy().astype(np.float64)

    def update_hessian(self) -> None:
        """The PSD Hessian approximation at the current x into the Hessian buffers (``Hs``,
        ``hg``, ``hc``, ``D``) and its block-Jacobi inverse into ``Pinv``."""
        self.k["hessian"](self.NS, self.H, self.N, self.par, self.spr, self.spr_L, self.spr_k, self.spr_kind,
                          self.hin, self.hin_k, self.mass, self.pinned, self.vptr, self.vslot, self.slot_m, self.Hs,
                          self.hg, self.hc, self.D, self.Pinv, self.x, self.xt, self.cp, self.cn, self.cw,
                          self.cact, self.clam)

    def update_jacobi_dir(self) -> float:
        """dx = -Pinv grad at the current x (after ``update_gradient``) into ``self.dx``, from the
        diagonal blocks alone; returns grad . dx."""
        self.k["jacobi_dir"](self.NS, self.H, self.N, self.par, self.spr, self.spr_L, self.spr_k, self.spr_kind,
                             self.hin, self.hin_k, self.mass, self.pinned, self.vptr, self.vslot, self.slot_m, self.x,
                             self.xt, self.cp, self.cn, self.cw, self.cact, self.clam, self.grad, self.dx)
        return float(self.k["red"][0][None])

    def jacobi_direction(self) -> float:
        """:meth:`update_gradient` (free rows), :meth:`update_jacobi_dir` and :meth:`save_x0` at
        the current x in one launch; returns grad . dx (J)."""
        self.k["jacobi_direction"](self.NS, self.H, self.N, self.par, self.spr, self.spr_L, self.spr_k,
                                   self.spr_kind, self.hin, self.hin_rest, self.hin_k, self.mass, self.pinned,
                                   self.vptr, self.vslot, self.slot_v, self.slot_m, self.x, self.xt, self.xtil,
                                   self.cp, self.cn, self.cw, self.cact, self.clam, self.grad, self.dx, self.x0)
        return float(self.k["red"][0][None])

    def jacobi_step(self, x=None) -> np.ndarray:
        """One block-Jacobi preconditioned gradient step ``-P^-1 dE/dx`` (N,3) m at x (the
        classical solver's preconditioner: 3x3 diagonal Hessian blocks); pinned rows are zero.
        Leaves the free-only gradient in ``self.grad`` and the step in ``self.dx``; it does not
        refresh the Hessian buffers (``Hs``, ``hg``, ``hc``, ``D``, ``Pinv``): call ``update_hessian``
        before ``pcg``, ``direct`` or a matrix-free product."""
        if x is not None:
            self.set_x(x)
        self.update_gradient(True)
        self.update_jacobi_dir()
        return self.dx.to_numpy().astype(np.float64)

    def apply_hessian(self, p, y) -> float:
        """y = H p on the kernels' buffers (after ``update_hessian``); returns p . H p."""
        self.k["matvec"](self.NS, self.H, self.N, self.spr, self.Hs, self.hin, self.hg, self.hc, self.pinned,
                         self.vptr, self.vslot, self.slot_v, self.D, p, y)
        return float(self.k["red"][0][None])

    def hessian_matvec(self, p: np.ndarray, x=None) -> np.ndarray:
        """H(x) p (N,3) with the PSD Hessian approximation; pinned rows of the result are zero."""
        if x is not None:
            self.set_x(x)
        self.update_hessian()
        self.p.from_numpy(self._vec(p))
        self.apply_hessian(self.p, self.Ap)
        return self.Ap.to_numpy().astype(np.float64)

    def pcg(self, max_iter: int, rel_tol: float, coarse: "GalerkinBand | None" = None) -> int:
        """Solve H dx = -grad (both at the current x, after the gradient and Hessian kernels)
        by preconditioned CG; the result stays in ``self.dx``. The preconditioner is block
        Jacobi, plus the cluster-space solve of ``coarse`` (factored for this Hessian by
        :meth:`coarse_factor`) when given. Block Jacobi on a fused garment (``self.fused``) is
        one serial launch, otherwise launches of CG_BLOCK iterations. Returns the number of iterations used."""
        red = self.k["red"]
        if coarse is None and self.fused:
            self._pcg_fused(max_iter, rel_tol, self.x)  # x0 := x is then a copy onto itself
            return int(self.cg[3])
        if coarse is None:
            self.k["pcg_start"](self.N, self.grad, self.Pinv, self.r, self.z, self.p, self.dx)
        else:
            c = coarse
            if not c.factored:
                raise PicaError("pcg: the coarse space holds no factor of this Hessian (call coarse_factor first)")
            self.k["pcg2_start"](self.N, c.C, self.grad, self.Pinv, self.r, self.z, self.p, self.dx, c.cl, c.cstart,
                                 c.cmem, c.cpos, c.band, c.bw, c.rhs, c.sol)
        rz, rr0 = float(red[1][None]), float(red[2][None])
        if rr0 == 0.0:
            return 0
        self.cg.from_numpy(np.array([rz, rr0, 0.0, 0.0, 0.0]))
        done = 0
        while done < max_iter:
            if coarse is None:
                self.k["pcg_block"](self.NS, self.H, self.N, rel_tol * rel_tol, self.spr, self.Hs, self.hin, self.hg,
                                    self.hc, self.pinned, self.vptr, self.vslot, self.slot_v, self.D, self.Pinv,
                                    self.p, self.Ap, self.dx, self.r, self.z, self.cg)
            else:
                self.k["pcg2_block"](self.NS, self.H, self.N, c.C, rel_tol * rel_tol, self.spr, self.Hs, self.hin,
                                     self.hg, self.hc, self.pinned, self.vptr, self.vslot, self.slot_v, self.D,
                                     self.Pinv, self.p, self.Ap, self.dx, self.r, self.z, self.cg, c.cl, c.cstart,
                                     c.cmem, c.cpos, c.band, c.bw, c.rhs, c.sol)
            done += CG_BLOCK
            if self.cg[2] != 0.0:
                break
        return int(self.cg[3])

    def _pcg_fused(self, max_iter: int, rel_tol: float, x0) -> None:
        self.k["pcg_fused"](self.NS, self.H, self.N, int(max_iter), rel_tol * rel_tol, self.spr, self.Hs, self.hin,
                            self.hg, self.hc, self.pinned, self.D, self.Pinv, self.grad, self.p, self.Ap, self.dx,
                            self.r, self.z, self.x, x0, self.cg)

    def newton_direction(self, max_iter: int, rel_tol: float) -> tuple[int, float, float]:
        """One Newton direction at the current x: :meth:`update_gradient` (free rows),
        :meth:`update_hessian`, :meth:`pcg` (block Jacobi), :meth:`dir_stats` and
        :meth:`save_x0`, in one launch where the solve is fused (``self.fused``). Returns
        (CG iterations, grad . dx in J, max |dx| in m); ``self.dx`` holds the direction."""
        if not self.fused:
            self.update_gradient(free_only=True)
            self.update_hessian()
            its = self.pcg(max_iter, rel_tol)
            gdx, step_max = self.dir_stats()
            self.save_x0()
            return its, gdx, step_max
        self.k["newton_fused"](self.NS, self.H, self.N, int(max_iter), rel_tol * rel_tol, self.par, self.spr,
                               self.spr_L, self.spr_k, self.spr_kind, self.hin, self.hin_rest, self.hin_k, self.mass,
                               self.pinned, self.vptr, self.vslot, self.slot_v, self.slot_m, self.Hs, self.hg,
                               self.hc, self.D, self.Pinv, self.x, self.xt, self.xtil, self.cp, self.cn, self.cw,
                               self.cact, self.clam, self.grad, self.p, self.Ap, self.dx, self.r, self.z, self.x0,
                               self.cg)
        cg = self.cg.to_numpy()
        return int(cg[3]), float(cg[2]), float(cg[4])

    def coarse_factor(self, band: GalerkinBand) -> bool:
        """Assemble ``band``'s Galerkin matrix of the current Hessian (after :meth:`update_hessian`)
        and factor it in place, in one launch, for :meth:`pcg`'s two-level preconditioner.
        Returns whether it was positive definite (else the band must not be used)."""
        b = band
        self.k["coarse_factor"](b.ms, b.mh, b.mf, b.spr_sel, b.hin_sel, b.free_sel, self.Hs, self.hg, self.hc, self.D,
                                b.values, b.slots, b.rptr, b.ridx, b.rsign, b.band, b.n, b.bw)
        b.factored = float(self.k["red"][1][None]) == 1.0
        return b.factored

    def coarse_direction(self, band: GalerkinBand) -> tuple[bool, float, float]:
        """The Galerkin Newton direction over ``band``'s clusters at the current x, in one
        launch (gradient, Hessian, banded coarse matrix, its Cholesky solve, the energy at x);
        x0 := x, ``self.dx`` := the direction, so :meth:`trial_energy` runs its line search.
        Returns (positive definite, grad . dx in J, energy at x in J)."""
        b = band
        self.k["coarse_direction"](self.NS, self.H, self.N, self.par, self.spr, self.spr_L, self.spr_k,
                                   self.spr_kind, self.hin, self.hin_rest, self.hin_k, self.mass, self.pinned,
                                   self.vptr, self.vslot, self.slot_v, self.slot_m, self.Hs, self.hg, self.hc, self.D,
                                   self.Pinv, self.x, self.xt, self.xtil, self.cp, self.cn, self.cw, self.cact,
                                   self.clam, self.grad, self.dx, self.x0, b.ms, b.mh, b.mf, b.spr_sel, b.hin_sel,
                                   b.free_sel, b.values, b.slots, b.rptr, b.ridx, b.rsign, b.band, b.C, b.bw, b.cpos,
                                   b.cstart, b.cmem, b.cl, b.rhs, b.sol)
        red = self.k["red"]
        b.factored = float(red[1][None]) == 1.0
        return b.factored, float(red[0][None]), float(self._terms().sum())

    def trial_energy(self, alpha: float) -> float:
        """x = x0 + alpha dx (:meth:`trial`), then the total potential there in J, in one launch."""
        self.k["trial_energy"](self.N, float(alpha), self.x0, self.dx, self.NS, self.H, self.par, self.spr, self.spr_L,
                               self.spr_k, self.spr_kind, self.hin, self.hin_rest, self.hin_k, self.mass, self.x,
                               self.xt, self.xtil, self.cp, self.cn, self.cw, self.cact, self.clam)
        return float(self._terms().sum())  # summed as energy() sums them

    def direct(self) -> int:
        """Solve H dx = -grad by sparse Cholesky (Taichi's Eigen LLT); the pattern is analysed
        once per garment. Returns 1 (one 'iteration'), or 0 if the factorisation failed."""
        self.factor_hessian()
        dx = self.solve_factored(-self.grad.to_numpy().astype(np.float64))
        if not np.isfinite(dx).all():
            return 0
        self.dx.from_numpy(dx.astype(self.np_real))
        return 1

    def factor_hessian(self) -> None:
        """Assemble the PSD Hessian of the last :meth:`update_hessian` on the free DOFs (identity
        rows for pinned ones) and factor it by sparse Cholesky, for :meth:`solve_factored`."""
        n3 = 3 * self.N
        if getattr(self, "_builder", None) is None:
            cap = 36 * self.NS + 144 * self.H + 9 * self.N + 16
            self._builder = ti.linalg.SparseMatrixBuilder(n3, n3, max_num_triplets=cap, dtype=runtime.real())
            self._solver = None
            self._rhs = ti.ndarray(runtime.real(), shape=n3)
        self.k["assemble"](self._builder, self.NS, self.H, self.N, self.spr, self.Hs, self.hin, self.hg, self.hc,
                           self.pinned, self.D)
        A = self._builder.build()
        if self._solver is None:
            self._solver = ti.linalg.SparseSolver(solver_type="LLT", dtype=runtime.real())
            self._solver.analyze_pattern(A)
        self._solver.factorize(A)

    def solve_factored(self, rhs: np.ndarray) -> np.ndarray:
        """H^-1 rhs (N,3) with the factor of the last :meth:`factor_hessian` (non-finite where
        the factorisation failed); pinned rows return rhs's own (identity rows)."""
        self._rhs.from_numpy(np.ascontiguousarray(np.asarray(rhs, np.float64).reshape(-1), self.np_real))
        return self._solver.solve(self._rhs).to_numpy().reshape(self.N, 3).astype(np.float64)

    def save_x0(self) -> None:
        self.k["copy"](self.N, self.x, self.x0)

    def restore_x0(self) -> None:
        """x = x0 (the point ``save_x0`` kept)."""
        self.k["copy"](self.N, self.x0, self.x)

    def trial(self, alpha: float) -> None:
        """x = x0 + alpha dx."""
        self.k["trial"](self.N, float(alpha), self.x0, self.dx, self.x)

    def pin(self) -> None:
        """Put the pinned vertices at their targets."""
        self.k["pin"](self.N, self.pinned, self.pin_target, self.x)

    def dir_stats(self) -> tuple[float, float]:
        """(grad . dx, max |dx|)."""
        self.k["dir_stats"](self.N, self.grad, self.dx)
        red = self.k["red"]
        return float(red[0][None]), float(red[3][None])


class IncrementalPotential(torch.autograd.Function):
    """E(x; density, stretch, shear, bending) of one step as a torch function (Taichi inside).

    forward(x (N,3), params (4,), kernels: ClothKernels, inputs: StepInputs) -> scalar J.
    backward gives dE/dx (N,3) and dE/dparams (4,): the energy is linear in each parameter,
    so d/d(density) = inertia + gravity at unit parameters, d/d(stretch) = stretch + damping,
    d/d(shear) = shear, d/d(bending) = bending terms at unit parameters.
    """

    @staticmethod
    def forward(ctx, x, params, kernels: ClothKernels, inputs: StepInputs):
        kernels.set_inputs(inputs)
        p = params.detach().cpu().numpy().astype(np.float64)
        kernels.set_params(p)
        terms = kernels.energy_terms(x.detach().cpu().numpy())
        g = kernels.gradient(free_only=False)
        kernels.set_params(np.ones(4))
        unit = kernels.energy_terms()
        kernels.set_params(p)
        dparams = np.array([unit[0] + unit[1], unit[2] + unit[5], unit[3], unit[4]])
        ctx.save_for_backward(torch.as_tensor(g, dtype=x.dtype), torch.as_tensor(dparams, dtype=params.dtype))
        return torch.as_tensor(terms.sum(), dtype=x.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        g, dp = ctx.saved_tensors
        return grad_out * g, grad_out * dp, None, None
