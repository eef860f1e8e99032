"""The neural cloth stepper: a trained :class:`~pica_ti.nn.gnn.ClothGNN` behind the same
``step(model, state, body_now, body_next, dt)`` interface as the classical solver.

One step (HOOD's Eq. 17 in per-frame units, dt the network's step):
``x_{t+1} = x_t + v_t dt + j + a``, ``a`` the network's per-vertex acceleration (m/frame^2)
and ``j`` one block-Jacobi step of the energy at ``x_t + v_t dt`` (see features.py);
pinned vertices are set to their skinned targets; ``v_{t+1} = (x_{t+1} - x_t) / dt``.

Body edges come from the same tracked contacts the classical solver uses (nearest point on
the body at t carried with the surface to t+1, within BODY_RADIUS). With
``project_collisions`` (default) a vertex that ends a step closer than ``eps/2`` to the body
along its contact normal is moved out to ``eps/2`` (a position-level projection, the cheap
classical safeguard HOOD does without), and edges stretched beyond ``strain_limit`` times
their rest length are shortened by strain limiting (Provot 1995; up to 50 passes). Both are
on by default because the network alone drifts in long rollouts (NOTES.md, "Safeguards");
compare.py reports the raw network too.

:func:`step_problem` builds the features and the energy inputs of one step; the stepper and
the trainer share it, so the network is trained on exactly what it sees at run time.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from pica_ti.cloth.contacts import ContactSettings
from pica_ti.cloth.model import BodyFrame, ClothModel, ClothState
from pica_ti.cloth.stepper import FrameMotion, GarmentCache, Stepper, Substep, check_substeps
from pica_ti.cloth.energy import StepInputs, material_params
from pica_ti.errors import PicaError
from pica_ti.kernels.contact_track import VertexNormals
from pica_ti.kernels.strain import StrainLimiter
from pica_ti.nn import features as F
from pica_ti.cloth.twogrid import cluster_labels, coarse_correction, two_grid_cycle
from pica_ti.nn.gnn import ClothGNN, aggregation_matrix
from pica_ti.nn.graph import build_graph

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_CHECKPOINT = WEIGHTS_DIR / "gnn_small_jitter.pt"


@dataclass
class StepProblem:
    """Network inputs and energy inputs of one step of one garment (see :func:`step_problem`)."""

    node: torch.Tensor | None  # None: built without features (features=False)
    edges: list
    senders: list
    receivers: list
    body: torch.Tensor | None
    mask: torch.Tensor | None
    x_pred: np.ndarray  # (N,3) inertial guess plus one block-Jacobi step, pins at their targets, m
    inputs: StepInputs  # energy inputs (contacts tracked from x_t; friction lam not yet set)


class NeuralGarment:
    """What the neural stepper keeps per garment: graph, rest edges, Taichi energy kernels
    (for the force feature and training loss) and the body contact tracker of its proxy faces
    (the same kernels and tracker the classical steppers cache)."""

    def __init__(self, model: ClothModel, body: BodyFrame, levels: int):
        from pica_ti.cloth.classical import garment_solver_data

        self.graph = build_graph(model.faces, model.num_vertices, max_levels=levels, name=f"garment '{model.name}'")
        self.static = F.StaticEdges.of(self.graph, model.rest)
        self.kernels, self.contacts = garment_solver_data(model, body)
        self.params = material_params(model)
        self.normals = VertexNormals(model.faces, model.num_vertices)  # a node feature, every step
        self.params_norm = F.normalise_params(self.params)
        self.masses = model.masses()
        self._limiter = None
        self._aggregators = None
        self.first = True
        self.clusters = None  # coarse-correction clusters (N,), built on first use
        self.cluster_count = 0
        self.num_vertices = model.num_vertices
        self._strain_args = (model.edges, model.rest_lengths, ~model.pinned)

    @property
    def limiter(self) -> StrainLimiter:
        """The garment's strain limiter (built on first use: training never limits)."""
        if self._limiter is None:
            self._limiter = StrainLimiter(*self._strain_args)
        return self._limiter

    @property
    def aggregators(self) -> list:
        """Per graph level the network's inference message-sum matrix (built on first use)."""
        if self._aggregators is None:
            self._aggregators = [aggregation_matrix(r, self.num_vertices) for r in self.static.receivers]
        return self._aggregators


def step_problem(model: ClothModel, cache: NeuralGarment, x_t: np.ndarray, v_t: np.ndarray, b0: np.ndarray,
                 b1: np.ndarray, skin0: np.ndarray, pin: np.ndarray, dt: float, contact,
                 features: bool = True) -> StepProblem:
    """Features and energy inputs of one step from x_t, v_t (N,3) (m, m/s), body vertices
    b0 -> b1 (V,3), skinned cloth positions at the start (skin0) and end (pin) of the step
    (N,3; the pinned rows of ``pin`` are the pin targets), dt s, ContactSettings.
    features=False leaves the network inputs None (the ablation, which does not run it)."""
    free = ~model.pinned
    cset = cache.contacts.contacts(x_t, b0, b1, contact, free)
    cset.lam[:] = 0.0
    p0 = cset.point - cset.motion
    x_pred = x_t + dt * v_t
    x_pred[model.pinned] = pin[model.pinned]
    inputs = StepInputs(x_t, v_t, dt, pin, cset, contact.kappa, contact.eps, contact.eps_u,
                        model.material.damping, 0.0)
    K = cache.kernels
    K.set_inputs(inputs)
    jac = K.jacobi_step(x_pred)
    x_pred = x_pred + jac  # the base the network's acceleration is added to
    if not features:
        return StepProblem(None, [], cache.static.senders, cache.static.receivers, None, None, x_pred, inputs)
    lbs = pin - skin0 - dt * v_t
    normals = cache.normals(x_t)
    node = F.node_features(v_t * dt, normals, model.pinned, cache.params_norm, jac, lbs)
    edges = F.edge_features(cache.static, x_t, x_pred)
    body = F.body_features(x_t, x_pred, cset, p0)
    return StepProblem(torch.from_numpy(node), [torch.from_numpy(e) for e in edges], cache.static.senders,
                       cache.static.receivers, torch.from_numpy(body),
                       torch.from_numpy(cset.active.astype(np.float32)[:, None]), x_pred, inputs)


def friction_inputs(model: ClothModel, inputs: StepInputs, x_solved: np.ndarray, kappa: float | None = None) -> StepInputs:
    """The energy inputs with friction on, its normal force lagged from ``x_solved`` (N,3)
    (as the classical solver's second pass does) and optionally another penalty kappa."""
    c = inputs.contacts
    kap = inputs.kappa if kappa is None else kappa
    gap = np.einsum("ij,ij->i", x_solved - c.point, c.normal)
    lam = np.where(c.active, 3.0 * kap * np.maximum(inputs.eps - gap, 0.0) ** 2, 0.0)
    return replace(inputs, contacts=replace(c, lam=lam), kappa=kap, friction=model.material.friction)


def load_checkpoint(path: str | Path | None = None) -> tuple[ClothGNN, dict]:
    """The network and metadata of a checkpoint (default: the committed one). PicaError if the
    file is missing or its architecture or feature layout does not match this code."""
    path = Path(path) if path is not None else DEFAULT_CHECKPOINT
    if not path.is_file():
        raise PicaError(f"neural stepper: checkpoint {str(path)!r} does not exist "
                        f"(train one with tools/train_gnn.py)")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # a truncated or foreign file
        raise PicaError(f"neural stepper: cannot read checkpoint {str(path)!r}: {exc}") from None
    if not isinstance(ck, dict) or "config" not in ck or "state_dict" not in ck or "layout" not in ck:
        raise PicaError(f"neural stepper: {str(path)!r} is not a pica_ti GNN checkpoint "
                        f"(expected keys config, layout, state_dict)")
    layout = ck["layout"]
    for key in ("node", "edge", "body"):
        if list(layout.get(key, [])) != list(F.FEATURE_LAYOUT[key]):
            raise PicaError(f"neural stepper: checkpoint {str(path)!r} has {key} features "
                            f"{layout.get(key)} but this code builds {F.FEATURE_LAYOUT[key]}")
    for key in ("vel_scale", "body_radius", "param_ranges"):
        if layout.get(key) != F.FEATURE_LAYOUT[key]:
            raise PicaError(f"neural stepper: checkpoint {str(path)!r} was trained with {key} = "
                            f"{layout.get(key)!r}, this code uses {F.FEATURE_LAYOUT[key]!r}")
    cfg = dict(ck["config"])
    try:
        net = ClothGNN(**cfg)
        net.load_state_dict(ck["state_dict"])
    except (TypeError, RuntimeError) as exc:
        raise PicaError(f"neural stepper: checkpoint {str(path)!r} does not match the network "
                        f"architecture (config {cfg}): {str(exc).splitlines()[0]}") from None
    net.eval()
    return net, ck


class NeuralStepper(Stepper):
    """The trained GNN as a stepper.

    checkpoint: path (default: the committed ``weights/gnn_small_jitter.pt``); substeps: "auto"
    (frames longer than the network's dt are split into steps of that dt) or an integer;
    project_collisions, strain_limit (edge length over rest length, None: off): the
    position-level safeguards of the module docstring; threads: torch threads (None: unchanged);
    refine: 0 (pure network) or k > 0: the network's answer is the starting guess of k Newton
    iterations of the classical solver (one contact pass, CG capped at ``refine_cg``: the
    work of the classical ``n1 cg30`` setting), a hybrid compare.py reports beside both;
    coarse: clusters of the Galerkin correction applied to the network's answer (0: off;
    see :mod:`pica_ti.cloth.twogrid`), coarse_iters: its Newton steps when smooth = 0; smooth: 0 (one
    frictionless coarse step) or k > 0 (default 3: a two-grid cycle with friction, see :func:`correct`);
    sweeps: its smoothing sweeps, each followed by a coarse step (default 2); use_network:
    False replaces the network's answer by its base (the inertial guess plus one Jacobi step),
    the ablation compare.py reports as ``jacobi+cycle``; compile: run the network through
    ``torch.compile`` (dynamic shapes; compiled on the first step, whose wall time is kept in
    ``compile_seconds``; if compiling fails, e.g. with no C++ compiler, it warns once, keeps
    the reason in ``compile_error`` and runs eager)."""

    name = "neural"

    def __init__(self, checkpoint: str | Path | None = None, substeps: int | str = "auto",
                 project_collisions: bool = True, threads: int | None = None, refine: int = 0,
                 refine_cg: int = 30, strain_limit: float | None = 1.25, coarse: int = 128, coarse_iters: int = 1,
                 smooth: int = 3, sweeps: int = 2, use_network: bool = True, compile: bool = False):
        from pica_ti.cloth.classical import ImplicitEulerStepper

        self.net, meta = load_checkpoint(checkpoint)
        self.checkpoint_path = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
        self.dt_train = float(meta.get("dt", 1.0 / 30.0))
        self.contact = ContactSettings(**meta.get("contact", {}))
        check_substeps(self.name, substeps)
        self.substeps = substeps
        self.project = project_collisions
        if strain_limit is not None and not (isinstance(strain_limit, (int, float)) and strain_limit > 1.0):
            raise PicaError(f"stepper 'neural': strain_limit must be a number > 1 or None, got {strain_limit!r}")
        self.strain_limit = strain_limit
        for k, v in (("coarse", coarse), ("coarse_iters", coarse_iters), ("smooth", smooth), ("sweeps", sweeps)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise PicaError(f"stepper 'neural': {k} must be an integer >= 0, got {v!r}")
        self.coarse, self.coarse_iters, self.smooth, self.sweeps = coarse, coarse_iters, smooth, sweeps
        if not isinstance(use_network, bool):
            raise PicaError(f"stepper 'neural': use_network must be true or false, got {use_network!r}")
        self.use_network = use_network
        if not isinstance(compile, bool):
            raise PicaError(f"stepper 'neural': compile must be true or false, got {compile!r}")
        self.compile = compile
        self._forward = None  # the compiled network, once built
        self.compile_seconds: float | None = None
        self.compile_error: str | None = None
        if threads is not None:
            torch.set_num_threads(threads)
        self._cache = GarmentCache(self._build_garment)
        self._warned: set = set()
        if isinstance(refine, bool) or not isinstance(refine, int) or refine < 0:
            raise PicaError(f"stepper 'neural': refine must be an integer >= 0, got {refine!r}")
        self.refiner = None
        if refine:
            self.refiner = ImplicitEulerStepper(newton_iters=refine, cg_iters=refine_cg, contact_passes=1,
                                                substeps=1, contact=self.contact)

    def cache_for(self, model: ClothModel, body: BodyFrame) -> NeuralGarment:
        """The garment's data (built on first use; warns once on untrained parameters)."""
        return self._cache.get(model, body)

    def _build_garment(self, model: ClothModel, body: BodyFrame) -> NeuralGarment:
        data = NeuralGarment(model, body, self.net.levels)
        notes = F.out_of_range(data.params)
        if notes:
            warnings.warn(f"stepper 'neural', garment '{model.name}': " + "; ".join(notes)
                          + " (the network extrapolates there)", stacklevel=6)
        return data

    def contacts_for(self, model: ClothModel, body: BodyFrame):
        return self.cache_for(model, body).contacts

    def substeps_for(self, model: ClothModel, frame: FrameMotion) -> int:
        dt = frame.dt
        n = max(1, round(dt / self.dt_train)) if self.substeps == "auto" else self.substeps
        h = dt / n
        if abs(h - self.dt_train) > 0.01 * self.dt_train and ("dt", h) not in self._warned:
            self._warned.add(("dt", h))
            warnings.warn(f"stepper 'neural': steps of {h:.5f} s, but the network was trained at "
                          f"{self.dt_train:.5f} s; expect larger errors", stacklevel=3)
        return n

    def substep(self, model: ClothModel, x: np.ndarray, v: np.ndarray, sub: Substep,
                frame: FrameMotion) -> tuple[np.ndarray, np.ndarray]:
        cache = self.cache_for(model, frame.body_now)
        x_new = self.predict(model, cache, x, v, sub.body0, sub.body1, sub.skin0, sub.pin, sub.h)
        if self.refiner is not None:
            now, nxt = frame.body_now, frame.body_next
            x_new = self.refiner.refine(model, ClothState(x, v), BodyFrame(sub.body0, now.faces, now.transforms),
                                        BodyFrame(sub.body1, nxt.faces, nxt.transforms), sub.h, sub.pin, x_new)
        return x_new, (x_new - x) / sub.h

    def forward(self, *args) -> torch.Tensor:
        """The network's acceleration (N,3) for ClothGNN.forward's arguments: eager, or
        compiled when ``compile`` (see the class docstring)."""
        if not self.compile:
            return self.net(*args)
        if self._forward is None:
            t0 = time.perf_counter()
            try:
                fn = torch.compile(self.net, dynamic=True)
                out = fn(*args)
            except Exception as exc:  # noqa: BLE001 - no compiler, an unsupported op: run eager
                first = (str(exc).strip().splitlines() or [""])[0][:300]
                self.compile_error = f"{type(exc).__name__}: {first}"
                warnings.warn(f"stepper 'neural': torch.compile failed ({self.compile_error}); running eager",
                              stacklevel=4)
                self._forward = self.net
                return self.net(*args)
            self.compile_seconds = time.perf_counter() - t0
            self._forward = fn
            return out
        return self._forward(*args)

    def predict(self, model, cache, x, v, b0, b1, skin0, pin, h) -> np.ndarray:
        """Positions (N,3) after one network step of h seconds."""
        prob = step_problem(model, cache, x, v, b0, b1, skin0, pin, h, self.contact, features=self.use_network)
        if cache.first:
            cache.first = False
            if not prob.inputs.contacts.active.any():
                raise PicaError(f"stepper 'neural': garment '{model.name}' has no vertex within "
                                f"{F.BODY_RADIUS} m of the body at its first step, so the network has no "
                                f"body edges; it was trained on worn garments (use the classical stepper)")
        x_new = prob.x_pred.copy()
        if self.use_network:
            with torch.no_grad():
                a = self.forward(prob.node, prob.edges, prob.senders, prob.receivers, prob.body, prob.mask,
                                 cache.aggregators)
            x_new += F.VEL_SCALE * a.double().numpy()
        x_new[model.pinned] = pin[model.pinned]
        if self.coarse:
            x_new = correct(model, cache, prob.inputs, x_new, self.coarse, self.coarse_iters, self.smooth,
                            self.sweeps, friction_from=prob.x_pred, loaded=True)  # step_problem loaded them
        if self.strain_limit:
            x_new = cache.limiter(x_new, self.strain_limit)
        if self.project:
            x_new = project_out(x_new, prob.inputs, 0.5 * self.contact.eps)
        return x_new


def correct(model: ClothModel, cache: NeuralGarment, inputs: StepInputs, x: np.ndarray, clusters: int,
            iterations: int = 1, smooth: int = 0, sweeps: int = 1,
            friction_from: np.ndarray | None = None, loaded: bool = False) -> np.ndarray:
    """The correction applied to a network answer ``x`` (N,3) m (stepper and trainer share it).

    smooth = 0: ``iterations`` coarse Galerkin steps over ``clusters`` clusters, frictionless,
    as the network is stepped (friction lagged from the raw network answer, which may sit
    inside the body, glued the jump's skirt to the legs in this form).
    smooth = k > 0: a two-grid cycle (:func:`pica_ti.cloth.twogrid.two_grid_cycle`: coarse step,
    then ``sweeps`` times k Jacobi steps and a coarse step) on the energy with friction, its
    normal force lagged from ``friction_from`` (N,3) (default: ``x``), as the classical
    solver's second pass lags it from its first. The stepper lags it from the network's
    base (the inertial guess plus one Jacobi step), more accurate on held-out motions than the
    network's answer, whose contact depths are its least trained output (NOTES.md).
    Every stage only lowers its energy. loaded: the garment's kernels hold ``inputs`` already
    (the frictionless step then skips loading them again)."""
    if cache.clusters is None or cache.cluster_count != clusters:
        cache.clusters = cluster_labels(model.rest, model.faces, model.pinned, clusters)
        cache.cluster_count = clusters
    K = cache.kernels
    if not smooth:
        return coarse_correction(K, model, inputs, x, cache.clusters, iterations, loaded=loaded)
    inputs = friction_inputs(model, inputs, x if friction_from is None else friction_from)
    return two_grid_cycle(K, model, inputs, x, cache.clusters, smooth, sweeps)


def limit_strain(x: np.ndarray, edges: np.ndarray, rest_lengths: np.ndarray, free: np.ndarray, limit: float,
                 iterations: int = 50) -> np.ndarray:
    """Positions (N,3) m with edges (E,2) longer than ``limit`` x rest length shortened
    (Provot-style strain limiting, up to ``iterations`` passes; free (N,) bool, pinned rows
    never move; see :mod:`pica_ti.kernels.strain`). The stepper keeps one
    :class:`~pica_ti.kernels.strain.StrainLimiter` per garment instead of building one per
    call; this one builds its Taichi buffers every call and needs at least one edge. The mean
    pass converges slowly where edges pull a vertex apart: 10 passes left jump_3g's worst
    edge at 1.49 of its rest length, 50 take it to 1.35."""
    return StrainLimiter(edges, rest_lengths, free)(x, limit, iterations)


def project_out(x: np.ndarray, inputs: StepInputs, margin: float) -> np.ndarray:
    """Move vertices (N,3) closer than ``margin`` m to their contact plane out to it."""
    c = inputs.contacts
    gap = np.einsum("ij,ij->i", x - c.point, c.normal)
    push = np.where(c.active, np.maximum(margin - gap, 0.0), 0.0)
    return x + push[:, None] * c.normal
