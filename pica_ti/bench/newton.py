"""Optional benchmark: pica_ti's implicit solver side by side with Newton's cloth solvers.

Newton (the ``newton`` package, NVIDIA/Warp; the ``bench`` extra, ``pip install -e .[bench]``)
has two particle cloth solvers, VBD (vertex block descent) and XPBD. This module builds the
same skirt as :mod:`pica_ti.bench.cloth` in Newton, drives the same pinned waist, steps both
solvers on Warp's ``cpu`` device and compares them with pica_ti's settings in the same run.

The scene: the cloth benchmark's skirt (:mod:`pica_ti.bench.cloth`, ``SIZES``) on the walking Anny body, gravity, dt = 1/30 s,
pinned waist vertices following the body by linear blend skinning,
**without body collision, in every solver**. Newton's particle-shape contact collides
particles with rigid shapes (a mesh shape is rigid, moved by a body transform); it has no
contact against a deforming (skinned) triangle mesh. Rebuilding and refitting a mesh shape
every frame and feeding it zero body velocity would not be like-for-like, so the comparison
drops the body in pica_ti as well: ``ClothModel.body_proxy`` is set to an empty index array,
for which the classical stepper allocates no collider and takes no contacts (no flag needed).
No self-collision either (pica_ti has none). The legs therefore pass through the skirt; the
garment still swings, stretches and folds under the moving waist.

Parameter mapping (pica_ti's ``ClothModel``, docs/cloth.md; rest lengths L, areas A)
-------------------------------------------------------------------------------------------
Newton can hold pica_ti's mass-spring model term for term, so the mapping is exact except
where noted; both solvers get the same model:

* particles: pica_ti's rest mesh (Newton takes rest lengths and rest angles from the
  positions it is built with); the start state is set afterwards. Mass
  ``m_v = density * sum(A_t)/3`` (identical to what ``add_cloth_mesh`` would lump), and mass 0
  (inverse mass 0, Newton's kinematic particle) on the pinned waist vertices. Particle
  radius 0, so XPBD's particle-particle contact pass is off (pica_ti has no self-contact).
* stretch springs on the mesh edges: ``spring_ke = k_e = stretch * sum(A_t)/L^2`` (N/m). Both
  Newton solvers use the energy ``ke/2 (|xi-xj| - L)^2``, the same as pica_ti.
* shear springs between the two opposite vertices of every interior edge:
  ``spring_ke = k_s = shear * (A1+A2)/(2 Ls^2)``, ``spring_kd = 0``.
* damping (pica_ti: Rayleigh, ``beta = damping`` s, along the stretch springs only):
  ``spring_kd = beta * k_e``. VBD's damping force is ``kd/dt * (l - l_start)`` along the spring,
  pica_ti's ``beta k_e/dt * (dx_i - dx_j).u_start``, the same to first order. XPBD's is its
  compliance form (gamma = kd/(ke dt)), the same coefficient in XPBD's own scheme.
  Difference: VBD keeps a kinematic particle where the state has it during the whole step,
  so its pins are moved to the end-of-step target before the step and the damping of a
  spring on a pinned vertex does not see the pin's motion within the step.
* bending: one dihedral hinge per interior edge (pica_ti hinge (a, b, c, d), faces (a,b,c) and
  (b,a,d) -> Newton edge (i, j, k, l) = (c, d, a, b), faces (i,k,l), (j,l,k)), energy
  ``k/2 (theta - theta_rest)^2`` with ``k_h = bending * 3 L_e^2/(A1+A2)`` (N*m) in all three.
  XPBD's edge stiffness is k itself (``edge_ke = k_h``); VBD multiplies ``edge_ke`` by the rest
  edge length, so ``edge_ke = k_h / L_e``. ``edge_kd = 0`` (pica_ti has no bending damping).
  Rest angles are each code's own (taken from the rest mesh in its own sign convention).
* gravity 9.81 m/s^2 along -y (Newton's builder with ``up_axis=Y``).
* not used: Newton's triangle FEM (``tri_ke``/``tri_ka``, a StVK membrane in VBD, ignored by
  XPBD), lift/drag, ground plane, friction (there is no contact).

Where the models and schemes differ: pica_ti solves the implicit-Euler incremental potential
with Newton's method (PSD-projected springs, Gauss-Newton hinges) and a line search. VBD
minimises the *same* incremental potential, by Gauss-Seidel over a vertex colouring, one
3x3 block per vertex; a fully converged VBD step should be the same implicit-Euler step.
Converged, the two agree closely, and most of the remaining gap is the damping difference
above (the measured figures are in docs/cloth.md and NOTES.md). The "fixed point check" row (VBD, one substep, 400
iterations) shows this gap plus VBD's remaining error at 400 iterations. XPBD solves the springs and hinges as compliant constraints (Jacobi, per
constraint, Newton's kernels add the corrections without averaging); its converged answer
is close to, but not exactly, implicit Euler on the same energy, and it discretises the
damping differently. Warp runs in f32; pica_ti's Taichi kernels run at the runtime's
precision (f32 by default).

Timing: Warp runs its cpu kernels on one thread. Each row's ms per frame is the wall time of
``frame()`` (substeps, pin updates, and the host copies), the first frame dropped (the
first Warp/Taichi launch compiles or loads kernels).

Errors (all in mm, mean / max over vertices):

* ``self_step_err``: one frame from identical states of the solver's own converged run
  (same solver, 8 substeps and many iterations), against that run's next frame;
* ``self_rollout_err_05s``/``_1s``: rollout against the same run after 0.5 s and 1 s;
* ``ref_step_err``, ``ref_rollout_err_*``: the same against pica_ti's converged reference
  (the registered method ``reference``); for Newton's solvers this mixes
  model/scheme mismatch with solver error, so it is reported separately;
* ``stretch_max``: the largest edge length over rest length over the rollout; ``any_nan``.
"""
from __future__ import annotations

import time

import numpy as np
import torch
from tqdm import tqdm

from pica_ti.bench.cloth import SIZES, machine, skirt_walk_setup
from pica_ti.bench.methods import METHODS, NEWTON_PICA, REFERENCE, make_method
from pica_ti.cloth.model import ClothModel, ClothState
from pica_ti.constants import GRAVITY

#: pica_ti rows, run on the same body-free scene: registered methods (pica_ti.bench.methods)
PICA_SETTINGS = {f"pica_ti {METHODS[k].label}": k for k in NEWTON_PICA}
#: Newton solver -> (iterations, substeps) settings timed against error. Newton's XPBD adds
#: the constraint corrections without averaging (Jacobi); on this mesh and material it diverges
#: at few substeps (and, at 64 substeps, already with 2 iterations), so its rows use many
#: substeps; the 1-substep row is kept to show the divergence.
NEWTON_SETTINGS = {
    "vbd": [(10, 1), (20, 1), (10, 4), (10, 8), (20, 8)],
    "xpbd": [(10, 1), (1, 64), (2, 128), (1, 256), (5, 128)],
}
QUICK_NEWTON_SETTINGS = {
    "vbd": [(10, 1), (20, 1), (10, 4), (10, 8), (20, 8)],
    "xpbd": [(10, 1), (1, 64), (2, 128), (1, 256), (5, 128)],
}
#: each solver's own converged run: (iterations, substeps). For XPBD, 8 substeps diverge
#: at any iteration count tried, so its self-reference is 5 iterations x 256 substeps.
NEWTON_CONVERGED = {"vbd": (64, 8), "xpbd": (5, 256)}
#: VBD at pica_ti's own dt, iterated to (near) convergence: the model-match check
VBD_FIXED_POINT = (400, 1)


def newton_import_error() -> str | None:
    """None when newton and warp import, else the reason (for a clear message)."""
    try:
        import newton  # noqa: F401
        import warp  # noqa: F401
    except Exception as e:  # ImportError, or a broken warp build
        return f"{type(e).__name__}: {e}"
    return None


def _warp():
    import warp as wp

    wp.config.quiet = True
    wp.init()
    return wp


def body_free(m: ClothModel) -> ClothModel:
    """The model with an empty body proxy: the classical stepper builds no collider."""
    m.body_proxy = np.zeros(0, np.int64)
    return m


def newton_arrays(m: ClothModel, solver: str) -> dict:
    """Newton's per-particle, per-spring and per-edge numbers for ``m`` (numpy, float64), as
    :func:`build_newton_model` hands them to ``newton.ModelBuilder``; see the module docstring."""
    if solver not in ("vbd", "xpbd"):
        raise ValueError(f"solver must be 'vbd' or 'xpbd', got {solver!r}")
    mat = m.material
    mass = m.masses().astype(np.float64).copy()
    mass[m.pinned] = 0.0
    ke_stretch = m.k_edge * mat.stretch
    springs = np.concatenate([m.edges, m.shear]).astype(np.int64)
    ke = np.concatenate([ke_stretch, m.k_shear * mat.shear])
    kd = np.concatenate([mat.damping * ke_stretch, np.zeros(len(m.shear))])
    rest = np.concatenate([m.rest_lengths, m.shear_lengths])
    h = m.hinges
    edges = np.stack([h[:, 2], h[:, 3], h[:, 0], h[:, 1]], 1).astype(np.int64)  # (c, d, a, b)
    kh = m.k_hinge * mat.bending
    hinge_len = np.linalg.norm(m.rest[h[:, 1]] - m.rest[h[:, 0]], axis=1)
    edge_ke = kh / hinge_len if solver == "vbd" else kh
    return {"mass": mass, "springs": springs, "spring_ke": ke, "spring_kd": kd, "spring_rest": rest,
            "edges": edges, "edge_ke": edge_ke, "edge_kd": np.zeros(len(h)), "hinge_len": hinge_len}


def build_newton_model(m: ClothModel, solver: str, device: str = "cpu"):
    """A finalized ``newton.Model`` holding ``m``'s mass-spring model (at its rest shape)."""
    _warp()
    import newton
    import warp as wp
    from newton.utils import color_graph

    a = newton_arrays(m, solver)
    b = newton.ModelBuilder(up_axis=newton.Axis.Y, gravity=(0.0, -GRAVITY, 0.0))
    n = m.num_vertices
    b.add_particles(m.rest.tolist(), [(0.0, 0.0, 0.0)] * n, mass=a["mass"].tolist(), radius=[0.0] * n)
    for (i, j), ke, kd in zip(a["springs"], a["spring_ke"], a["spring_kd"]):
        b.add_spring(int(i), int(j), float(ke), float(kd), 0.0)
    e = a["edges"]
    b.add_edges(e[:, 0].tolist(), e[:, 1].tolist(), e[:, 2].tolist(), e[:, 3].tolist(),
                edge_ke=a["edge_ke"].tolist(), edge_kd=a["edge_kd"].tolist())
    if solver == "vbd":
        # ModelBuilder.color() builds its graph from triangles and bending edges only, not from
        # springs; this model's couplings are exactly the springs (mesh edges and the opposite
        # vertex pairs that the hinges also join), so colour that graph directly
        graph = wp.array(np.sort(a["springs"], 1).astype(np.int32), dtype=int, device="cpu")
        b.set_coloring(color_graph(n, graph))
    return b.finalize(device=device)


class NewtonCloth:
    """One Newton solver over one ClothModel: ``frame(x, v, pin_now, pin_next, dt)`` steps one
    frame in ``substeps`` steps with the pinned vertices moved linearly between the targets
    (as pica_ti's classical stepper does), and returns the new (x, v) as float64 numpy."""

    def __init__(self, m: ClothModel, solver: str, iterations: int, substeps: int = 1, device: str = "cpu"):
        import newton

        self.solver_name, self.iterations, self.substeps = solver, int(iterations), int(substeps)
        self.model = build_newton_model(m, solver, device)
        if solver == "vbd":
            self.solver = newton.solvers.SolverVBD(self.model, iterations=self.iterations)
        else:
            self.solver = newton.solvers.SolverXPBD(self.model, iterations=self.iterations)
        self.s0, self.s1 = self.model.state(), self.model.state()
        self.control = self.model.control()
        self.pinned = np.nonzero(m.pinned)[0]

    def frame(self, x: np.ndarray, v: np.ndarray, pin_now: np.ndarray, pin_next: np.ndarray, dt: float):
        n = self.substeps
        h = dt / n
        x = np.asarray(x, np.float32).copy()
        v = np.asarray(v, np.float32).copy()
        p = self.pinned
        for k in range(n):
            a0, a1 = k / n, (k + 1) / n
            p0 = ((1 - a0) * pin_now[p] + a0 * pin_next[p]).astype(np.float32)
            p1 = ((1 - a1) * pin_now[p] + a1 * pin_next[p]).astype(np.float32)
            if self.solver_name == "vbd":
                x[p] = p1  # VBD holds a kinematic particle where the state puts it
                v[p] = 0.0
            else:
                x[p] = p0  # XPBD moves it by its velocity in the prediction
                v[p] = (p1 - p0) / h
            for s in (self.s0, self.s1):  # both: the solvers write into state_in too
                s.particle_q.assign(x)
                s.particle_qd.assign(v)
            self.solver.step(self.s0, self.s1, self.control, None, h)
            x = self.s1.particle_q.numpy().copy()
            v = self.s1.particle_qd.numpy().copy()
            x[p] = p1
        v[p] = (pin_next[p] - pin_now[p]) / dt
        return x.astype(np.float64), v.astype(np.float64)


def _stretch(x, m):
    return float((np.linalg.norm(x[m.edges[:, 1]] - x[m.edges[:, 0]], axis=1) / m.rest_lengths).max())


class _PicaRunner:
    def __init__(self, method: str):
        self.st = make_method(method)

    def step(self, m, s, fb0, fb1, pin0, pin1, dt):
        return self.st.step(m, s, fb0, fb1, dt)


class _NewtonRunner:
    def __init__(self, m, solver, iterations, substeps):
        self.sim = NewtonCloth(m, solver, iterations, substeps)

    def step(self, m, s, fb0, fb1, pin0, pin1, dt):
        x, v = self.sim.frame(s.x, s.v, pin0, pin1, dt)
        return ClothState(x, v)


def _rollout(runner, m, fb, pins, dt, bar=None):
    s = ClothState(pins[0].copy(), np.zeros_like(pins[0]))
    states, times, stretch = [s], [], [1.0]
    for t in range(1, len(fb)):
        t0 = time.perf_counter()
        s = runner.step(m, s, fb[t - 1], fb[t], pins[t - 1], pins[t], dt)
        times.append(time.perf_counter() - t0)
        states.append(s)
        stretch.append(_stretch(s.x, m) if np.isfinite(s.x).all() else float("inf"))
        if bar is not None:
            bar.update(1)
    return states, times, stretch


def _one_frame(runner, m, fb, pins, ref, dt):
    """One-frame error (N*k,) from the states of ``ref`` at frames 2, 5, 8, ..."""
    errs = []
    for t in range(2, len(fb) - 1, 3):
        o = runner.step(m, ref[t], fb[t], fb[t + 1], pins[t], pins[t + 1], dt)
        errs.append(np.linalg.norm(o.x - ref[t + 1].x, axis=1))
    return np.concatenate(errs)


def _finite(v):
    return float(v) if np.isfinite(v) else None


def _err(a, b):
    d = np.linalg.norm(a - b, axis=1)
    if not np.isfinite(d).all():
        return None
    return [float(1000 * d.mean()), float(1000 * d.max())]


def _row(name, m, solver, iters, substeps, times, states, stretch, self_ref, pica_ref, self_step, ref_step, fps):
    t = np.asarray(times[1:] if len(times) > 1 else times)
    row = {"setting": name, "solver": solver, "iterations": iters, "substeps": substeps,
           "vertices": int(m.num_vertices), "ms_per_frame": float(1000 * t.mean()), "fps": float(1 / t.mean()),
           "vertex_steps_per_s": float(m.num_vertices / t.mean()),
           "stretch_max": _finite(max(stretch)), "any_nan": bool(not all(np.isfinite(s.x).all() for s in states))}
    frames = len(states)
    for key, ref in (("self", self_ref), ("ref", pica_ref)):
        for label, k in (("05s", int(round(0.5 * fps))), ("1s", int(round(1.0 * fps)))):
            if ref is not None and k < frames:
                row[f"{key}_rollout_err_{label}_mm"] = _err(states[k].x, ref[k].x)
    for key, e in (("self", self_step), ("ref", ref_step)):
        if e is not None:
            row[f"{key}_step_err_mm"] = [float(1000 * e.mean()), float(1000 * e.max())] if np.isfinite(e).all() else None
    return row


def run_newton_benchmark(quick: bool = False, sizes: list[str] | None = None) -> dict:
    """pica_ti's settings against Newton's VBD and XPBD on the body-free skirt scene (see the
    module docstring); returns a JSON-able dict with ``rows`` and ``machine``."""
    import warp as wp
    import newton

    torch.set_num_threads(1)
    _warp()
    fps = 30.0
    dt = 1.0 / fps
    frames = 16 if quick else 31  # frame 15 is 0.5 s in, frame 30 one second
    sizes = sizes or ["1k"]
    nsets = QUICK_NEWTON_SETTINGS if quick else NEWTON_SETTINGS
    out = {"scene": "skirt on walking Anny body (notoes_collapse10pc), dt = 1/30 s, pinned waist follows LBS, "
                    "NO body collision in any solver (Newton has no particle contact against a deforming mesh)",
           "body_collision": False, "frames": frames, "pica_reference": REFERENCE,
           "newton_converged": {k: {"iterations": v[0], "substeps": v[1]} for k, v in NEWTON_CONVERGED.items()},
           "rows": []}
    for size in sizes:
        setup = skirt_walk_setup(SIZES[size], frames, fps)
        m, fb = body_free(setup.models[0]), setup.frames
        pins = [m.skinned(f.transforms) for f in fb]
        n_runs = 1 + len(PICA_SETTINGS) + 1 + sum(1 + len(v) for v in nsets.values())
        bar = tqdm(total=(frames - 1) * n_runs, desc=f"newton {size} ({m.num_vertices} verts)")
        pref, pt, pstr = _rollout(_PicaRunner("reference"), m, fb, pins, dt, bar)
        out["rows"].append(_row("pica_ti reference (tight tolerance)", m, "pica_ti", REFERENCE["newton_iters"], 1,
                                pt, pref, pstr, pref, pref, None, None, fps) | {"size": size})
        for name, key in PICA_SETTINGS.items():
            r = _PicaRunner(key)
            st, tt, sx = _rollout(r, m, fb, pins, dt, bar)
            e = _one_frame(r, m, fb, pins, pref, dt)
            out["rows"].append(_row(name, m, "pica_ti", METHODS[key].options.get("newton_iters", 8), 1, tt, st, sx,
                                    pref, pref, e,
                                    e, fps) | {"size": size})
        # model-match check: VBD at pica_ti's dt, iterated far
        it, sub = VBD_FIXED_POINT
        r = _NewtonRunner(m, "vbd", it, sub)
        st, tt, sx = _rollout(r, m, fb, pins, dt, bar)
        e = _one_frame(r, m, fb, pins, pref, dt)
        out["rows"].append(_row(f"newton VBD it{it} sub{sub} (fixed point check)", m, "vbd", it, sub, tt, st, sx,
                                None, pref, None, e, fps) | {"size": size})
        for solver, settings in nsets.items():
            it, sub = NEWTON_CONVERGED[solver]
            cr = _NewtonRunner(m, solver, it, sub)
            cref, ct, cs = _rollout(cr, m, fb, pins, dt, bar)
            ce = _one_frame(cr, m, fb, pins, pref, dt)
            out["rows"].append(_row(f"newton {solver.upper()} it{it} sub{sub} (converged)", m, solver, it, sub, ct,
                                    cref, cs, cref, pref, None, ce, fps) | {"size": size})
            for it, sub in settings:
                r = _NewtonRunner(m, solver, it, sub)
                st, tt, sx = _rollout(r, m, fb, pins, dt, bar)
                es = _one_frame(r, m, fb, pins, cref, dt)
                er = _one_frame(r, m, fb, pins, pref, dt)
                out["rows"].append(_row(f"newton {solver.upper()} it{it} sub{sub}", m, solver, it, sub, tt, st, sx,
                                        cref, pref, es, er, fps) | {"size": size})
        bar.close()
    out["machine"] = machine() | {"warp": wp.__version__, "newton": newton.__version__,
                                  "warp_device": "cpu", "cpu_affinity": _affinity()}
    return out


def _affinity():
    import os

    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


__all__ = ["run_newton_benchmark", "build_newton_model", "newton_arrays", "NewtonCloth", "body_free",
           "newton_import_error"]
