"""Classical cloth steppers over the one energy: implicit Euler (the reference) and explicit
symplectic Euler (a second opinion).

Implicit: Newton's method on the incremental potential with a matrix-free, block-Jacobi
preconditioned conjugate-gradient inner solve (Taichi kernels) and a backtracking line search
that never increases the energy. Contacts (nearest body points and normals) are taken at the
start of the step against the body at the end of the step, and re-taken once after Newton
converges if the solution moved into new contact. Pinned vertices follow their skinned
targets exactly.

Explicit: symplectic Euler with the substep count from the stability bound (the largest
eigenvalue of M^-1 H, by power iteration on the same Hessian kernels, with the collision
penalty's stiffness at a bounded depth), body motion interpolated within the frame.
"""
import math
import os
from dataclasses import dataclass

import numpy as np

from pica_ti.cloth.contacts import BodyContacts, ContactSettings
from pica_ti.cloth.energy import ContactSet, StepInputs
from pica_ti.cloth.model import BodyFrame, ClothModel, ClothState
from pica_ti.cloth.stepper import FrameMotion, GarmentCache, Stepper, Substep, check_substeps
from pica_ti.errors import PicaError
from pica_ti.kernels.energy import ClothKernels

DEBUG = bool(os.environ.get("PICA_TI_DEBUG_NEWTON"))


def garment_solver_data(model: ClothModel, body: BodyFrame) -> tuple[ClothKernels, BodyContacts]:
    """A garment's energy kernels and body contact tracker (what both classical steppers cache)."""
    return ClothKernels(model), BodyContacts(model, body.faces, len(body.vertices))


@dataclass
class StepReport:
    """What the last step did: Newton iterations, CG iterations, contact passes, final energy."""

    newton: int = 0
    cg: int = 0
    passes: int = 0
    energy: float = 0.0
    substeps: int = 1


class ImplicitEulerStepper(Stepper):
    """Implicit Euler by Newton-PCG on the incremental potential (the classical reference).

    newton_iters: at most this many Newton iterations per contact pass; tol: stop when the
    largest vertex update is below tol metres; cg_iters, cg_tol: inner solve limits (relative
    residual); substeps: implicit steps per frame, or "auto" (see :meth:`auto_substeps`);
    linear_solver: "direct" (sparse Cholesky, robust for stiff cloth), "pcg" (matrix-free,
    block Jacobi) or "pcg2" (matrix-free, block Jacobi plus a Galerkin solve over
    ``coarse_clusters`` vertex clusters: the two-level preconditioner, see :meth:`_coarse`).
    solver: "newton" (the above) or "twogrid": per contact pass, one two-grid cycle, a
    Galerkin Newton step over ``clusters`` vertex clusters (:mod:`pica_ti.cloth.twogrid`),
    block-Jacobi smoothing steps (1 in the first pass, ``smooth`` in the last) and a second
    Galerkin step: a fixed amount of work with another speed-error trade (the Newton
    settings are ignored).
    """

    name = "classical"

    def __init__(self, newton_iters: int = 8, tol: float = 1e-4, cg_iters: int = 128, cg_tol: float = 1e-3,
                 substeps: int | str = "auto", contact: ContactSettings | None = None, contact_passes: int = 2,
                 first_pass_iters: int | None = 2, linear_solver: str = "pcg", solver: str = "newton",
                 clusters: int = 128, smooth: int = 3, coarse_clusters: int = 64):
        for k, v in (("newton_iters", newton_iters), ("cg_iters", cg_iters), ("contact_passes", contact_passes),
                     ("clusters", clusters), ("smooth", smooth), ("coarse_clusters", coarse_clusters)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise PicaError(f"stepper '{self.name}': {k} must be an integer >= 1, got {v!r}")
        if not (isinstance(tol, (int, float)) and tol > 0) or not (isinstance(cg_tol, (int, float)) and 0 < cg_tol < 1):
            raise PicaError(f"stepper '{self.name}': tol must be > 0 and cg_tol in (0, 1), got {tol!r}, {cg_tol!r}")
        check_substeps(self.name, substeps)
        if linear_solver not in ("direct", "pcg", "pcg2"):
            raise PicaError(f"stepper '{self.name}': linear_solver must be 'direct', 'pcg' or 'pcg2', "
                            f"got {linear_solver!r}")
        if solver not in ("newton", "twogrid"):
            raise PicaError(f"stepper '{self.name}': solver must be 'newton' or 'twogrid', got {solver!r}")
        self.linear_solver = linear_solver
        self.coarse_clusters = coarse_clusters
        self.coarse_cache = GarmentCache(self._coarse_space)
        self.solver, self.clusters, self.smooth = solver, clusters, smooth
        self.newton_iters, self.tol, self.cg_iters, self.cg_tol = newton_iters, tol, cg_iters, cg_tol
        self.substeps = substeps
        self.contact = contact or ContactSettings()
        self.contact_passes = contact_passes
        # the first contact pass only predicts where the cloth goes; the last one converges
        self.first_pass_iters = newton_iters if first_pass_iters is None else min(first_pass_iters, newton_iters)
        self.cache = GarmentCache(garment_solver_data)
        self.cluster_cache = GarmentCache(self._cluster_labels)
        self.report = StepReport()
        self.last_inputs: StepInputs | None = None

    def kernels_for(self, model: ClothModel, body: BodyFrame) -> ClothKernels:
        """The garment's energy kernels (built on first use), e.g. to evaluate energy gaps."""
        return self.cache.get(model, body)[0]

    def refine(self, model: ClothModel, state: ClothState, body_now: BodyFrame, body_next: BodyFrame, dt: float,
               pin: np.ndarray, guess: np.ndarray) -> np.ndarray:
        """One implicit step (no substeps) started from ``guess`` (N,3) instead of the
        inertial guess; pin (N,3) the pinned targets at the end of the step."""
        K, contacts = self.cache.get(model, body_now)
        rep = StepReport()
        x = self._solve(K, contacts, model, state.x, state.v, dt, body_now.vertices, body_next.vertices, pin, rep,
                        guess)
        self.report = rep
        return x

    def contacts_for(self, model: ClothModel, body: BodyFrame) -> BodyContacts:
        return self.cache.get(model, body)[1]

    def substeps_for(self, model: ClothModel, frame: FrameMotion) -> int:
        if self.substeps == "auto":
            return self.auto_substeps(model, frame.target_now, frame.target_next)
        return self.substeps

    def begin_frame(self, model: ClothModel, frame: FrameMotion, n: int) -> None:
        self.report = StepReport(substeps=n)

    def substep(self, model: ClothModel, x: np.ndarray, v: np.ndarray, sub: Substep,
                frame: FrameMotion) -> tuple[np.ndarray, np.ndarray]:
        K, contacts = self.cache.get(model, frame.body_now)
        x_new = self._solve(K, contacts, model, x, v, sub.h, sub.body0, sub.body1, sub.pin, self.report)
        return x_new, (x_new - x) / sub.h

    MAX_AUTO_SUBSTEPS = 16

    @staticmethod
    def auto_substeps(model: ClothModel, target_now: np.ndarray, target_next: np.ndarray) -> int:
        """Implicit substeps per frame: Euler is stable at any dt, but a waistband that turns
        by more than half an edge within one step (a fast spin) can drag the cloth next to it
        into an inverted, folded local minimum. So the pinned vertices' motion relative to
        their mean (the rigid translation does not deform anything) is kept under half the
        shortest rest edge per substep."""
        if not model.pinned.any():
            return 1
        d = target_next[model.pinned] - target_now[model.pinned]
        rel = np.linalg.norm(d - d.mean(0), axis=1).max()
        n = int(math.ceil(rel / (0.5 * model.rest_lengths.min())))
        return max(1, min(n, ImplicitEulerStepper.MAX_AUTO_SUBSTEPS))

    def _solve(self, K: ClothKernels, contacts: BodyContacts, model, x_t, v_t, dt, body0, body1, pin, rep,
               guess: np.ndarray | None = None):
        """One implicit step. Pass 1 takes the contacts of x_t and no friction; pass 2 (if
        there is friction or the solution reached new contacts) re-takes the contacts at the
        pass-1 solution and lags the friction's normal force from there. Lagging it from x_t
        instead would charge friction with the penalty of a body that moved into the cloth
        during the frame (hundreds of newtons on a gram of cloth) and glue the cloth to it."""
        s = self.contact
        free = ~model.pinned
        x = x_t + dt * v_t if guess is None else guess.copy()  # a guess: e.g. the neural stepper's
        x[model.pinned] = pin[model.pinned]
        cset = contacts.contacts(x_t, body0, body1, s, free)
        mu = model.material.friction
        for p in range(self.contact_passes):
            lagged = p > 0 and mu > 0
            if not lagged:
                cset.lam[:] = 0.0
            inputs = StepInputs(x_t, v_t, dt, pin, cset, s.kappa, s.eps, s.eps_u, model.material.damping,
                                mu if lagged else 0.0)
            K.set_inputs(inputs)
            self.last_inputs = inputs  # the energy the final pass minimised (for energy gaps)
            last = p + 1 == self.contact_passes
            if self.solver == "twogrid":
                x = self._twogrid(K, model, inputs, x, rep, self.smooth if last else 1)
            else:
                x = self._newton(K, x, rep, self.newton_iters if last else self.first_pass_iters)
            rep.passes = p + 1
            if p + 1 == self.contact_passes:
                break
            new = contacts.contacts(x, body0, body1, s, free, track=False)
            gap = np.einsum("ij,ij->i", x - new.point, new.normal)
            fresh = new.active & ~cset.active & (gap < s.eps)
            if mu == 0 and not fresh.any():
                break
            cset = new  # its lam is the penalty force at the pass-1 solution
        return x

    def _cluster_labels(self, model: ClothModel, _body) -> np.ndarray:
        from pica_ti.cloth.twogrid import cluster_labels

        return cluster_labels(model.rest, model.faces, model.pinned, self.clusters)

    def _coarse_space(self, model: ClothModel, _body) -> np.ndarray:
        """The two-level preconditioner's cluster labels (N,), built once per garment."""
        from pica_ti.cloth.twogrid import cluster_labels

        return cluster_labels(model.rest, model.faces, model.pinned, self.coarse_clusters)

    def _coarse(self, K: ClothKernels):
        """The cluster space with this Hessian's coarse matrix factored, or None (no free
        vertex, or a matrix that is not positive definite): see
        :func:`pica_ti.cloth.twogrid.two_level_preconditioner`."""
        from pica_ti.cloth.twogrid import two_level_preconditioner

        return two_level_preconditioner(K, K.model, self.coarse_cache.get(K.model, None))

    def _twogrid(self, K: ClothKernels, model, inputs: StepInputs, x: np.ndarray, rep: StepReport,
                 smooth: int) -> np.ndarray:
        from pica_ti.cloth.twogrid import two_grid_cycle

        labels = self.cluster_cache.get(model, None)
        # x arrives pinned (_solve), and every stage keeps the pinned rows
        x = two_grid_cycle(K, model, inputs, x, labels, smooth)
        rep.energy = K.energy(x)
        return x

    def _newton(self, K: ClothKernels, x0: np.ndarray, rep: StepReport, iters: int) -> np.ndarray:
        K.set_x(x0)
        K.pin()
        E = K.energy()
        for it in range(iters):
            if self.linear_solver == "pcg":
                its, gdx, step_max = K.newton_direction(self.cg_iters, self.cg_tol)
                rep.cg += its
            else:
                K.update_gradient(free_only=True)
                K.update_hessian()
                if self.linear_solver == "direct":
                    ok = K.direct()
                    if not ok:  # a failed factorisation falls back to CG for this iteration
                        rep.cg += K.pcg(self.cg_iters, self.cg_tol)
                else:
                    # assembled for every Hessian: reusing the pass's first one (any fixed SPD
                    # preconditioner keeps CG exact) gave back most of the saved iterations
                    # (787-vertex skirt: 5800 CG iterations against 3419 fresh and 6390 without)
                    rep.cg += K.pcg(self.cg_iters, self.cg_tol, self._coarse(K))
                gdx, step_max = K.dir_stats()
                K.save_x0()
            rep.newton += 1
            if not gdx < 0:  # not a descent direction (should not happen with a PSD Hessian)
                break
            if DEBUG:
                print(f"  newton {it}: E={E:.6e} g.dx={gdx:.3e} |dx|max={step_max:.3e}")
            alpha = 1.0
            accepted = False
            for _ in range(30):
                E_new = K.trial_energy(alpha)
                if E_new <= E + 1e-4 * alpha * gdx:
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                if DEBUG:
                    print(f"  line search failed at Newton iteration {it}: E={E:.6e} g.dx={gdx:.3e}")
                K.trial(0.0)  # keep the last iterate: never increase the energy
                break
            E = E_new
            if DEBUG:
                print(f"    alpha={alpha} step={alpha*step_max:.2e} cg={rep.cg}")
            if alpha * step_max < self.tol:
                break
        rep.energy = E
        return K.get_x()


class SymplecticEulerStepper(Stepper):
    """Explicit symplectic Euler over the same forces (the potential without inertia), with
    the substep count from the stability bound unless given.

    safety: fraction of the stability limit 2/omega_max used; query_every: substeps between
    body-contact queries (contact planes move with the body in between)."""

    name = "explicit"

    def __init__(self, substeps: int | str = "auto", safety: float = 0.5, contact: ContactSettings | None = None,
                 query_every: int = 4, max_substeps: int = 5000):
        check_substeps(self.name, substeps)
        if not (0 < safety <= 1):
            raise PicaError(f"stepper '{self.name}': safety must be in (0, 1], got {safety!r}")
        self.substeps, self.safety = substeps, safety
        self.contact = contact or ContactSettings()
        self.query_every, self.max_substeps = query_every, max_substeps
        self.cache = GarmentCache(garment_solver_data)
        self._bounds = GarmentCache(self._stability_bound)
        self.report = StepReport()

    def stability_bound(self, model: ClothModel, K: ClothKernels) -> dict:
        """omega_max (rad/s) of M^-1 H at the rest shape plus the contact stiffness at the
        deepest violation we allow (eps + 1 cm), and the resulting largest stable substep
        dt_max (s); computed once per garment with its kernels K."""
        return self._bounds.get(model, K)

    def _stability_bound(self, model: ClothModel, K: ClothKernels) -> dict:
        s = self.contact
        n = model.num_vertices
        x = model.rest
        K.set_inputs(StepInputs(x, np.zeros_like(x), 1.0, x, ContactSet.empty(n), s.kappa, s.eps, s.eps_u,
                                0.0, 0.0), inertia=False, friction=False)
        K.set_x(x)
        K.update_hessian()
        m = model.masses()
        free = ~model.pinned
        rng = np.random.default_rng(0)
        p = rng.normal(size=(n, 3))
        p[~free] = 0
        lam = 0.0
        for _ in range(40):
            p /= np.sqrt((p * p * m[:, None]).sum())  # M-normalised
            K.p.from_numpy(p.astype(K.np_real))
            K.apply_hessian(K.p, K.Ap)
            q = K.Ap.to_numpy() / m[:, None]
            lam = float((q * p * m[:, None]).sum())
            p = q
        contact_k = 6.0 * s.kappa * (s.eps + 0.01)
        omega2 = 1.2 * lam + contact_k / m[free].min()
        dt_max = 2.0 / math.sqrt(omega2)
        # wave-speed (CFL) estimate for reference: c = sqrt(stiffness / areal density)
        mat = model.material
        c = math.sqrt(max(mat.stretch, mat.shear) * 2.0 / mat.density)
        out = {"omega_max": math.sqrt(omega2), "dt_max": dt_max, "dt_cfl": float(model.rest_lengths.min() / c)}
        return out

    def contacts_for(self, model: ClothModel, body: BodyFrame) -> BodyContacts:
        return self.cache.get(model, body)[1]

    def substeps_for(self, model: ClothModel, frame: FrameMotion) -> int:
        if self.substeps != "auto":
            return self.substeps
        K, _ = self.cache.get(model, frame.body_now)
        b = self.stability_bound(model, K)
        n = int(math.ceil(frame.dt / (self.safety * b["dt_max"])))
        if n > self.max_substeps:
            raise PicaError(f"stepper '{self.name}': the stability bound asks for {n} substeps per frame "
                            f"(max {self.max_substeps}); use the implicit stepper")
        return n

    def begin_frame(self, model: ClothModel, frame: FrameMotion, n: int) -> None:
        self.report = StepReport(substeps=n)
        self._cset = None  # contact planes, queried every query_every substeps

    def substep(self, model: ClothModel, x: np.ndarray, v: np.ndarray, sub: Substep,
                frame: FrameMotion) -> tuple[np.ndarray, np.ndarray]:
        K, contacts = self.cache.get(model, frame.body_now)
        k, h = sub.index, sub.h
        s = self.contact
        mat = model.material
        m = model.masses()[:, None]
        free = ~model.pinned
        cset = self._cset
        if cset is None or k % self.query_every == 0:
            cset = contacts.contacts(x, sub.body0, sub.body1, s, free, grow=k == 0)  # grow once a frame
            self._frame_motion = cset.motion
        else:
            cset.point = cset.point + self._frame_motion  # planes ride with the body
        self._cset = cset
        frame_motion = self._frame_motion
        K.set_inputs(StepInputs(x - v * h, np.zeros_like(x), h, frame.target_next, cset, s.kappa, s.eps, s.eps_u,
                                mat.damping, 0.0), inertia=False, friction=False)
        K.set_x(x)
        K.update_gradient(free_only=True)
        f = -K.grad.to_numpy().astype(np.float64)
        v_new = v + h * f / m
        if mat.friction > 0 and cset.active.any():
            a = cset.active
            nrm = cset.normal[a]
            gap = np.einsum("ij,ij->i", x[a] - cset.point[a], nrm)
            dvn = h * 3.0 * s.kappa * np.maximum(s.eps - gap, 0.0) ** 2 / m[a, 0]
            vb = frame_motion[a] / h
            rel = v_new[a] - vb
            rt = rel - np.einsum("ij,ij->i", rel, nrm)[:, None] * nrm
            rtn = np.linalg.norm(rt, axis=1)
            scale = np.where(rtn > 0, np.maximum(0.0, 1.0 - mat.friction * dvn / np.maximum(rtn, 1e-30)), 1.0)
            v_new[a] = v_new[a] - (1.0 - scale)[:, None] * rt
        x_new = x + h * v_new
        pin = sub.pin
        x_new[~free] = pin[~free]
        v_new[~free] = (pin[~free] - x[~free]) / h
        return x_new, v_new
