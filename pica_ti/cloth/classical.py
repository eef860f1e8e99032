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
from dataclasses import dataclass, field

import numpy as np

from pica_ti.cloth.model import BodyFrame, ClothModel, ClothState, Stepper
from pica_ti.cloth.energy import ContactSet, StepInputs
from pica_ti.errors import PicaError
import os

from pica_ti.kernels.energy import ClothKernels

DEBUG = bool(os.environ.get("PICA_TI_DEBUG_NEWTON"))


@dataclass
class ContactSettings:
    """Collision penalty constants: kappa J/m^3, eps m (offset of Eq. 15), radius m (query
    reach), eps_u m (friction smoothing width)."""

    kappa: float = 1.0e6
    eps: float = 0.003
    radius: float = 0.04
    eps_u: float = 1.0e-4


def _check_dt(name: str, dt) -> float:
    if not isinstance(dt, (int, float)) or isinstance(dt, bool) or not math.isfinite(dt) or dt <= 0:
        raise PicaError(f"stepper '{name}': dt must be a positive finite number of seconds, got {dt!r}")
    return float(dt)


class _BodyContacts:
    """Per-garment body collider over the garment's body proxy faces.

    The proxy (``ClothModel.body_proxy``, chosen before the run from the skinned garment) is
    a guess of where the cloth can touch the body. Cloth driven far from its skinned place
    (a spinning dress's hem swinging onto the shins) can reach faces outside it, which the
    collider would not see at all: so at the start of every step the body vertices outside
    the proxy that lie within ``radius + PROXY_GUARD`` of the cloth have their faces added
    and the collider is rebuilt (``grown`` counts the rebuilds). An empty proxy means no
    body contact at all and never grows."""

    #: m beyond the contact radius at which uncovered body parts are added to the proxy
    PROXY_GUARD = 0.10

    def __init__(self, model: ClothModel, body_faces: np.ndarray, num_body_vertices: int):
        self.all_faces = np.asarray(body_faces).reshape(-1, 3)
        self.num_body_vertices = num_body_vertices
        self.grown = 0
        self.in_proxy = None  # None: every face (nothing to grow)
        if model.body_proxy is not None and len(model.body_proxy) < len(self.all_faces):
            self.in_proxy = np.zeros(len(self.all_faces), bool)
            self.in_proxy[np.asarray(model.body_proxy, np.int64)] = True
        self._build()

    def _build(self) -> None:
        faces = self.all_faces if self.in_proxy is None else self.all_faces[self.in_proxy]
        self.faces = faces
        # body vertices no proxy face touches: the only candidates for growing it
        covered = np.zeros(self.num_body_vertices, bool)
        covered[faces.ravel()] = True
        self.uncovered = np.flatnonzero(~covered)
        self.collider = None
        if len(faces):  # no body within reach: no collider is allocated at all
            from pica_ti.kernels.collision import BodyCollider

            self.collider = BodyCollider(faces, self.num_body_vertices)

    def _grow(self, x: np.ndarray, body: np.ndarray, radius: float) -> None:
        """Add the faces of uncovered body vertices near the cloth x (N,3) to the proxy."""
        out = self.uncovered
        if self.in_proxy is None or not self.in_proxy.any() or not len(out):
            return
        from scipy.spatial import cKDTree

        d, _ = cKDTree(x).query(body[out], distance_upper_bound=radius + self.PROXY_GUARD)
        near = np.zeros(len(body), bool)
        near[out[np.isfinite(d)]] = True
        add = near[self.all_faces].any(1) & ~self.in_proxy
        if add.any():
            self.in_proxy |= add
            self.grown += 1
            self._build()

    def contacts(self, x: np.ndarray, body_now: np.ndarray, body_next: np.ndarray, s: ContactSettings,
                 free: np.ndarray, track: bool = True, grow: bool = True) -> ContactSet:
        """Contacts of points x (N,3) for a step that moves the body from ``body_now`` to
        ``body_next`` (V,3).

        track=True (start of a step): the nearest body point is found on ``body_now``, where
        x is known to be outside, and carried with the body surface to ``body_next`` (same
        face and barycentric coordinates; normal of the moved surface). A fast limb then
        pushes the cloth along with it instead of passing through it between two frames
        (HOOD's supplement reports the same: correspondences from time t).
        track=False: nearest points on ``body_next`` itself (for a solution at the end of
        the step). grow (with track): first extend the proxy where the cloth nears
        uncovered body parts (see the class docstring)."""
        from pica_ti.mesh import ops as mesh_ops

        if track and grow:
            self._grow(x, body_now, s.radius)
        if self.collider is None:
            return ContactSet.empty(len(x))
        self.collider.update(body_now if track else body_next)
        q = self.collider.query(x, s.radius)
        act = (q["face"] >= 0) & free
        tri = self.faces[np.maximum(q["face"], 0)]
        p0 = np.einsum("nk,nkj->nj", q["bary"], body_now[tri])
        p1 = np.einsum("nk,nkj->nj", q["bary"], body_next[tri])
        if track:
            vn = mesh_ops.vertex_normals(body_next, self.all_faces)
            normal = np.einsum("nk,nkj->nj", q["bary"], vn[tri])
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        else:
            normal = q["normal"]
        point = np.where(act[:, None], p1, 0.0)
        normal = np.where(act[:, None], normal, 0.0)
        motion = np.where(act[:, None], p1 - p0, 0.0)
        gap = np.einsum("ij,ij->i", x - point, normal)
        lam = np.where(act, 3.0 * s.kappa * np.maximum(s.eps - gap, 0.0) ** 2, 0.0)
        return ContactSet(point, normal, act, lam, motion)


class _Cache:
    """Per-model Taichi kernels and colliders, built on first use."""

    def __init__(self):
        self._k = {}

    def get(self, model: ClothModel, body: BodyFrame):
        key = id(model)
        if key not in self._k:
            self._k[key] = (ClothKernels(model), _BodyContacts(model, body.faces, len(body.vertices)))
        return self._k[key]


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
    linear_solver: "direct" (sparse Cholesky, robust for stiff cloth) or "pcg" (matrix-free).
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
                 clusters: int = 128, smooth: int = 3):
        for k, v in (("newton_iters", newton_iters), ("cg_iters", cg_iters), ("contact_passes", contact_passes),
                     ("clusters", clusters), ("smooth", smooth)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise PicaError(f"stepper '{self.name}': {k} must be an integer >= 1, got {v!r}")
        if not (isinstance(tol, (int, float)) and tol > 0) or not (isinstance(cg_tol, (int, float)) and 0 < cg_tol < 1):
            raise PicaError(f"stepper '{self.name}': tol must be > 0 and cg_tol in (0, 1), got {tol!r}, {cg_tol!r}")
        if substeps != "auto" and (isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1):
            raise PicaError(f"stepper '{self.name}': substeps must be an integer >= 1 or 'auto', got {substeps!r}")
        if linear_solver not in ("direct", "pcg"):
            raise PicaError(f"stepper '{self.name}': linear_solver must be 'direct' or 'pcg', got {linear_solver!r}")
        if solver not in ("newton", "twogrid"):
            raise PicaError(f"stepper '{self.name}': solver must be 'newton' or 'twogrid', got {solver!r}")
        self.linear_solver = linear_solver
        self.solver, self.clusters, self.smooth = solver, clusters, smooth
        self._labels: dict[int, np.ndarray] = {}
        self.newton_iters, self.tol, self.cg_iters, self.cg_tol = newton_iters, tol, cg_iters, cg_tol
        self.substeps = substeps
        self.contact = contact or ContactSettings()
        self.contact_passes = contact_passes
        # the first contact pass only predicts where the cloth goes; the last one converges
        self.first_pass_iters = newton_iters if first_pass_iters is None else min(first_pass_iters, newton_iters)
        self.cache = _Cache()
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

    def step(self, model: ClothModel, state: ClothState, body_now: BodyFrame, body_next: BodyFrame,
             dt: float) -> ClothState:
        dt = _check_dt(self.name, dt)
        state.check(f"stepper '{self.name}': input state of '{model.name}'")
        K, contacts = self.cache.get(model, body_now)
        target_now = model.skinned(body_now.transforms)
        target_next = model.skinned(body_next.transforms)
        n = self.auto_substeps(model, target_now, target_next) if self.substeps == "auto" else self.substeps
        h = dt / n
        x, v = state.x.copy(), state.v.copy()
        rep = StepReport(substeps=n)
        for k in range(n):
            a0, a1 = k / n, (k + 1) / n
            b0 = (1 - a0) * body_now.vertices + a0 * body_next.vertices
            b1 = (1 - a1) * body_now.vertices + a1 * body_next.vertices
            pin = (1 - a1) * target_now + a1 * target_next
            x_new = self._solve(K, contacts, model, x, v, h, b0, b1, pin, rep)
            v = (x_new - x) / h
            x = x_new
        self.report = rep
        out = ClothState(x, v)
        out.check(f"stepper '{self.name}': result for '{model.name}'")
        return out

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

    def _solve(self, K: ClothKernels, contacts: _BodyContacts, model, x_t, v_t, dt, body0, body1, pin, rep,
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

    def _twogrid(self, K: ClothKernels, model, inputs: StepInputs, x: np.ndarray, rep: StepReport,
                 smooth: int) -> np.ndarray:
        from pica_ti.cloth.twogrid import cluster_labels, two_grid_cycle

        if id(model) not in self._labels:
            self._labels[id(model)] = cluster_labels(model.rest, model.faces, model.pinned, self.clusters)
        # x arrives pinned (_solve), and every stage keeps the pinned rows
        x = two_grid_cycle(K, model, inputs, x, self._labels[id(model)], smooth)
        rep.energy = K.energy(x)
        return x

    def _newton(self, K: ClothKernels, x0: np.ndarray, rep: StepReport, iters: int) -> np.ndarray:
        K.set_x(x0)
        K.pin()
        E = K.energy()
        for it in range(iters):
            K._gradient(1)
            K._hessian()
            if self.linear_solver == "direct":
                ok = K.direct()
                if not ok:  # a failed factorisation falls back to CG for this iteration
                    rep.cg += K.pcg(self.cg_iters, self.cg_tol)
            else:
                rep.cg += K.pcg(self.cg_iters, self.cg_tol)
            gdx, step_max = K.dir_stats()
            rep.newton += 1
            if not gdx < 0:  # not a descent direction (should not happen with a PSD Hessian)
                break
            K.save_x0()
            if DEBUG:
                print(f"  newton {it}: E={E:.6e} g.dx={gdx:.3e} |dx|max={step_max:.3e}")
            alpha = 1.0
            accepted = False
            for _ in range(30):
                K.trial(alpha)
                E_new = K.energy()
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
                print(f"    alpha={alpha} step={alpha*step_max:.2e} cg={K.cg[3]}")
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
        if substeps != "auto" and (isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1):
            raise PicaError(f"stepper '{self.name}': substeps must be an integer >= 1 or 'auto', got {substeps!r}")
        if not (0 < safety <= 1):
            raise PicaError(f"stepper '{self.name}': safety must be in (0, 1], got {safety!r}")
        self.substeps, self.safety = substeps, safety
        self.contact = contact or ContactSettings()
        self.query_every, self.max_substeps = query_every, max_substeps
        self.cache = _Cache()
        self._bound = {}
        self.report = StepReport()

    def stability_bound(self, model: ClothModel, K: ClothKernels) -> dict:
        """omega_max (rad/s) of M^-1 H at the rest shape plus the contact stiffness at the
        deepest violation we allow (eps + 1 cm), and the resulting largest stable substep."""
        if id(model) in self._bound:
            return self._bound[id(model)]
        s = self.contact
        n = model.num_vertices
        x = model.rest
        K.set_inputs(StepInputs(x, np.zeros_like(x), 1.0, x, ContactSet.empty(n), s.kappa, s.eps, s.eps_u,
                                0.0, 0.0), inertia=False, friction=False)
        K.set_x(x)
        K._hessian()
        m = model.masses()
        free = ~model.pinned
        rng = np.random.default_rng(0)
        p = rng.normal(size=(n, 3))
        p[~free] = 0
        lam = 0.0
        for _ in range(40):
            p /= np.sqrt((p * p * m[:, None]).sum())  # M-normalised
            K.p.from_numpy(p.astype(K.np_real))
            K._matvec(K.p, K.Ap)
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
        self._bound[id(model)] = out
        return out

    def step(self, model, state, body_now, body_next, dt):
        dt = _check_dt(self.name, dt)
        state.check(f"stepper '{self.name}': input state of '{model.name}'")
        K, contacts = self.cache.get(model, body_now)
        if self.substeps == "auto":
            b = self.stability_bound(model, K)
            n = int(math.ceil(dt / (self.safety * b["dt_max"])))
            if n > self.max_substeps:
                raise PicaError(f"stepper '{self.name}': the stability bound asks for {n} substeps per frame "
                                f"(max {self.max_substeps}); use the implicit stepper")
        else:
            n = self.substeps
        h = dt / n
        s = self.contact
        mat = model.material
        m = model.masses()[:, None]
        free = ~model.pinned
        t_now = model.skinned(body_now.transforms)
        t_next = model.skinned(body_next.transforms)
        x, v = state.x.copy(), state.v.copy()
        cset = None
        for k in range(n):
            a0, a1 = k / n, (k + 1) / n
            b0 = (1 - a0) * body_now.vertices + a0 * body_next.vertices
            b1 = (1 - a1) * body_now.vertices + a1 * body_next.vertices
            if cset is None or k % self.query_every == 0:
                cset = contacts.contacts(x, b0, b1, s, free, grow=k == 0)  # grow once a frame
                frame_motion = cset.motion
            else:
                cset.point = cset.point + frame_motion  # planes ride with the body
            K.set_inputs(StepInputs(x - v * h, np.zeros_like(x), h, t_next, cset, s.kappa, s.eps, s.eps_u,
                                    mat.damping, 0.0), inertia=False, friction=False)
            K.set_x(x)
            K._gradient(1)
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
            pin = (1 - a1) * t_now + a1 * t_next
            x_new[~free] = pin[~free]
            v_new[~free] = (pin[~free] - x[~free]) / h
            x, v = x_new, v_new
        out = ClothState(x, v)
        self.report = StepReport(substeps=n)
        out.check(f"stepper '{self.name}': result for '{model.name}'")
        return out
