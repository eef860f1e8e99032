"""Self-supervised training of the neural stepper on the one cloth energy.

No simulated targets are used as labels: the loss of a step is the incremental potential
(:mod:`pica_ti.cloth.energy`, the same terms and material mapping the classical solver minimises)
at the network's prediction, through :class:`~pica_ti.kernels.energy.IncrementalPotential`.

Start states come from a *pool* of classical-solver rollouts over the procedural motions,
the four garment templates, several mesh resolutions and physical parameters sampled
log-uniformly over :data:`pica_ti.nn.features.PARAM_RANGES` (so training sees states a worn
garment actually reaches). HOOD's curriculum: from a pool state the network rolls out on its
own for r steps, r growing from 1 to ``max_rollout``; every step has its own loss and Adam
step and the state is detached between steps (no backpropagation through time); the
collision penalty's weight is ramped from ``collision_w0`` to 1 late in training.

Held-out motions (``val_motions``, default material) are never used for training; their
one-step error against the classical step is logged as the validation curve.
"""
from __future__ import annotations

import json
import math
import os
import pickle
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from pica_ti.cloth.model import BodyFrame, ClothModel
from pica_ti.cloth.stepper import GarmentCache
from pica_ti.errors import PicaError
from pica_ti.interrupt import ForcedInterrupt, StepBoundaries
from pica_ti.io import atomic_path, atomic_write_text
from pica_ti.cloth.material import Material
from pica_ti.nn import features as F
from pica_ti.nn import split
from pica_ti.nn.distributed import SINGLE, Ranks, all_sum, any_rank, barrier, broadcast_parameters, sum_gradients



@dataclass
class TrainConfig:
    """Training settings (saved with the checkpoint). Times in seconds, lengths in metres."""

    seed: int = 0
    # the pool's draws (None: seed): several seeds on one pool measure the training's own
    # spread (tools/ablate_gnn.py)
    pool_seed: int | None = None
    iterations: int = 6000
    # training samples (curriculum rollouts) per iteration, summed over the ranks of a
    # data-parallel run: the global batch, so a run's result does not depend on how many
    # processes share it
    batch: int = 1
    minutes: float | None = None  # stop early when this wall-clock budget is spent
    lr: float = 5e-4
    lr_final: float = 3e-5
    clip: float = 1.0
    latent: int = 16
    steps: int = 4
    levels: int = 3
    max_rollout: int = 4
    collision_w0: float = 0.01
    collision_ramp: tuple = (0.3, 0.7)  # fractions of the run over which the weight rises to 1
    sequences: int = 24
    frames: int = 40
    templates: tuple = ("skirt", "skirt", "dress", "tshirt", "pants")
    edge_lengths: tuple = (0.02, 0.025, 0.03, 0.04)
    motions: tuple = ("walk", "spin", "arm_swing", "squat")
    val_motions: tuple = ("run", "jump")
    val_sequences: int = 2
    speed_range: tuple = (0.7, 1.4)
    # each motion parameter drawn in default * [1 - j, 1 + j] (within its bounds; 0: the
    # defaults, as gnn_latent32.pt's pool): that network learned its four training motions
    # but not run and jump, when only the speed was varied
    motion_jitter: float = 0.3
    # bodies and garment cuts (issue 21: the committed networks saw one body and the
    # templates' default cuts): each Anny phenotype value drawn in 0.5 +- phenotype_jitter
    # (within [0, 1]), each template parameter but the edge length in default * (1 +-
    # garment_jitter); 0: the default body and cuts, and the draws of the committed pools
    phenotype_jitter: float = 0.0
    garment_jitter: float = 0.0
    fps: float = 30.0
    body_topology: str = "notoes_collapse10pc"
    checkpoint_every: int = 200
    val_every: int = 200
    threads: int | None = None
    # fine-tuning: start from this checkpoint's weights (None: random initialisation)
    init: str | None = None
    # "energy": the incremental potential at the network's answer (HOOD's loss); "cycle": the
    # squared length of the energy-descent step that the stepper's two-grid correction
    # (correct_clusters, correct_smooth, correct_sweeps) takes from the network's answer (see
    # train_iteration)
    loss: str = "energy"
    correct_clusters: int = 128
    correct_smooth: int = 3
    correct_sweeps: int = 2
    # per-garment fine-tuning: the pool is this scene's garment, body and material moving
    # through ``motions`` (never the scene's own motion, which validates); None: the
    # general pool over templates, edges and materials
    finetune: str | None = None
    # a feature ablation: these groups of features.FEATURE_GROUPS read as zero in training and
    # at run time (the checkpoint carries them); (): every feature
    drop_features: tuple = ()

    def check(self) -> None:
        """PicaError naming the setting that is out of its range."""
        if not 0.0 <= self.motion_jitter < 1.0:
            raise PicaError(f"train: motion_jitter must be in [0, 1), got {self.motion_jitter!r}")
        if not 0.0 <= self.phenotype_jitter <= 0.5:
            raise PicaError(f"train: phenotype_jitter must be in [0, 0.5] (Anny's values lie in [0, 1]), "
                            f"got {self.phenotype_jitter!r}")
        if not 0.0 <= self.garment_jitter < 0.8:
            raise PicaError(f"train: garment_jitter must be in [0, 0.8), got {self.garment_jitter!r}")
        if self.loss not in ("energy", "cycle"):
            raise PicaError(f"train: loss must be 'energy' or 'cycle', got {self.loss!r}")
        split.check_training_motions(self.motions)
        if self.lr < 0 or (self.lr > 0 and not self.lr_final > 0):
            raise PicaError(f"train: lr must be >= 0 and, when positive, lr_final > 0 (the schedule is geometric); "
                            f"got lr {self.lr!r}, lr_final {self.lr_final!r}")
        unknown = [g for g in self.drop_features if g not in F.FEATURE_GROUPS]
        if unknown:
            raise PicaError(f"train: unknown feature group(s) {', '.join(map(repr, unknown))} in drop_features "
                            f"(groups: {', '.join(F.FEATURE_GROUPS)})")
        if not isinstance(self.batch, int) or self.batch < 1:
            raise PicaError(f"train: batch must be a positive integer (samples per iteration), got {self.batch!r}")

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    def identity(self) -> dict:
        """The settings that decide the weights: to_json() without the run's time budget and
        threads, which a resumed run may change."""
        return {k: v for k, v in self.to_json().items() if k not in RUNTIME_FIELDS}


RUNTIME_FIELDS = ("minutes", "threads")


def config_from_file(path: str) -> dict:
    """TrainConfig fields from a JSON file: a run's NAME.json (its "train_config") or a plain
    object of fields; PicaError naming the file and any field TrainConfig does not have."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise PicaError(f"{p}: cannot read a JSON training config ({exc})") from None
    data = data.get("train_config", data) if isinstance(data, dict) else data
    if not isinstance(data, dict):
        raise PicaError(f"{p}: expected a JSON object of TrainConfig fields")
    known = set(TrainConfig().to_json())
    bad = sorted(set(data) - known)
    if bad:
        raise PicaError(f"{p}: unknown training setting(s) {', '.join(bad)} (TrainConfig has {', '.join(sorted(known))})")
    d = TrainConfig()
    return {k: (tuple(v) if isinstance(getattr(d, k), tuple) and isinstance(v, list) else v) for k, v in data.items()}


def sample_material(rng: np.random.Generator) -> Material:
    """Physical parameters log-uniform over the trained ranges; damping and friction fixed
    near the scenes' values (they are not network inputs)."""
    lo = {k: math.log(v[0]) for k, v in F.PARAM_RANGES.items()}
    hi = {k: math.log(v[1]) for k, v in F.PARAM_RANGES.items()}
    p = {k: float(math.exp(rng.uniform(lo[k], hi[k]))) for k in F.PARAM_RANGES}
    return Material(density=p["density"], stretch=p["stretch"], shear=p["shear"], bending=p["bending"],
                    damping=0.005, friction=float(rng.uniform(0.3, 0.6)))


@dataclass
class Sequence:
    """One classical rollout: the garment model, body frames, cloth positions (T,N,3) m and
    velocities (T,N,3) m/s, and what it was made from."""

    model: ClothModel
    frames: list
    x: np.ndarray
    v: np.ndarray
    pins: np.ndarray
    spec: dict


def _default_scene(cfg: TrainConfig):
    from pica_ti.sim.scene import load_scene

    sc = load_scene("default")
    sc.body = dict(sc.body, topology=cfg.body_topology)
    sc.fps = cfg.fps
    return sc


def make_sequence(spec: dict, cfg: TrainConfig, progress: bool = False) -> Sequence:
    """Simulate one pool sequence with the classical solver (the physics of the scene)."""
    from pica_ti.sim.rollout import prepare
    from pica_ti.sim.scene import GarmentSpec

    run = finetune_run(cfg) if spec.get("finetune") else None
    if run is not None:
        return _avatar_sequence(run, spec, cfg)
    if spec.get("finetune"):
        sc = finetune_scene(cfg)
    else:
        sc = _default_scene(cfg)
        if spec.get("phenotype"):
            sc.body = dict(sc.body, phenotype=dict(spec["phenotype"]))
        mat = Material(**spec["material"])
        g = GarmentSpec(name=spec["template"], template=spec["template"],
                        params={"edge_length": spec["edge_length"], **spec.get("garment_params", {})},
                        mesh=None, pins="top", edge_length=None, material=mat, where=f"pool {spec['template']}")
        sc.garments = [g]
    sc.motion = {"name": spec["motion"], "speed": spec["speed"], "params": dict(spec.get("params", {})),
                 "file": None}
    sc.frames = cfg.frames
    sc.stepper = "classical"
    return _rollout_sequence(prepare(sc, cfg.frames), spec, cfg, progress, sc.name)


def _avatar_sequence(run, spec: dict, cfg: TrainConfig) -> Sequence:
    """A pool sequence of a fitted avatar: its LBS body through the spec's motion, its
    clothing layer simulated from the reconstruction (tools/animate.py's setup)."""
    from pica_ti.avatar.animate import avatar_setup
    from pica_ti.body.motion import make_motion

    av = run.avatar
    motion = make_motion(spec["motion"], frames=cfg.frames, fps=cfg.fps, speed=spec["speed"],
                         bone_names=list(av.body.bone_names), **dict(spec.get("params", {})))
    setup = avatar_setup(av, motion, Material(**spec["material"]), "classical", frames=cfg.frames, fps=cfg.fps)
    return _rollout_sequence(setup, spec, cfg, False, run.root.name)


def _rollout_sequence(setup, spec: dict, cfg: TrainConfig, progress: bool, name: str) -> Sequence:
    from pica_ti.sim.metrics import summarise
    from pica_ti.sim.rollout import rollout

    model = setup.models[0]
    roll = rollout(None, setup, progress=progress, desc=f"{name} [classical]")
    x = roll.x[model.name]
    dt = setup.dt
    v = np.zeros_like(x)
    v[1:] = (x[1:] - x[:-1]) / dt
    G = setup.transforms
    # clone: a view pickles all of G
    frames = [BodyFrame(setup.body_x[t], setup.body_faces, G[t].clone()) for t in range(cfg.frames)]
    pins = np.stack([model.skinned(G[t]) for t in range(cfg.frames)])
    health = summarise(roll.per_frame[model.name])
    spec = dict(spec, vertices=model.num_vertices, stretch_max=health["stretch_max"],
                penetration_fraction_max=health["penetration_fraction_max"])
    return Sequence(model, frames, x, v, pins, spec)


def simulate_spec(spec: dict, cfg: TrainConfig) -> Sequence:
    """:func:`make_sequence`, except that a drawn cut the garment builder refuses (a remesh
    at the drawn edge length with a degenerate face: a long t-shirt at 4 cm edges) is pulled
    halfway back to the template's default cut, up to three times; the sequence's spec keeps
    the drawn cut (so the pool cache recognises it) and records the one simulated."""
    from pica_ti.cloth.garment import TEMPLATE_DEFAULTS

    s = spec
    for attempt in range(4):
        try:
            seq = make_sequence(s, cfg)
        except PicaError:
            drawn = s.get("garment_params")
            if not drawn or attempt == 3:
                raise
            d = TEMPLATE_DEFAULTS[s["template"]]
            s = dict(s, garment_params={k: 0.5 * (v + d[k]) for k, v in drawn.items()})
            continue
        if s is not spec:
            seq.spec = dict(seq.spec, garment_params=spec["garment_params"], garment_params_used=s["garment_params"])
        return seq
    raise AssertionError("unreachable")


def sample_motion_params(rng: np.random.Generator, motion: str, jitter: float) -> dict:
    """Parameters of ``motion`` drawn in default * [1 - jitter, 1 + jitter], clipped to their
    bounds (:func:`pica_ti.body.motion.motion_params`); the blend-in ramp and unset or zero
    defaults are kept."""
    from pica_ti.body.motion import motion_params

    out = {}
    for k, (default, lo, hi, _doc) in motion_params(motion).items():
        if k == "ramp" or not default:
            continue
        out[k] = float(np.clip(default * rng.uniform(1.0 - jitter, 1.0 + jitter), lo, hi))
    return out


def finetune_run(cfg: TrainConfig):
    """The fitted avatar's run folder (:class:`pica_ti.avatar.run_dir.FittedRun`) when
    ``cfg.finetune`` is a folder (tools/fit.py's --out), else None (a scene). PicaError naming
    the folder when it holds no finished fit."""
    if not cfg.finetune or not Path(cfg.finetune).is_dir():
        return None
    from pica_ti.avatar.run_dir import load_run

    return load_run(cfg.finetune)


def finetune_run_motion(run) -> str:
    """The procedural motion the avatar was fitted on (its subject.json 'motion'): the one a
    fine-tune holds out to validate. PicaError when the subject's motion was a file."""
    from pica_ti.body.motion import MOTION_NAMES

    meta = run.subject_meta()
    m = meta.get("motion")
    if m not in MOTION_NAMES:
        raise PicaError(f"--finetune {run.root}: the subject's motion {m!r} (subject.json) is not a procedural "
                        f"motion ({', '.join(MOTION_NAMES)}), so the fine-tune has no held-out motion to validate on")
    return m


def finetune_scene(cfg: TrainConfig):
    """The fine-tuning scene of ``cfg.finetune``, loaded, with its one simulated garment
    (PicaError naming the scene otherwise)."""
    from pica_ti.sim.scene import load_scene

    sc = load_scene(cfg.finetune)
    if len(sc.garments) != 1:
        raise PicaError(f"--finetune {cfg.finetune}: fine-tuning adapts the network to one garment; this scene has "
                        f"{len(sc.garments)} (write a scene with the one garment to tune for)")
    sc.fps = cfg.fps
    return sc


def finetune_specs(cfg: TrainConfig, rng: np.random.Generator) -> tuple[list, list]:
    """Pool specs of a fine-tune: the scene's garment through the training motions at
    jittered speeds and parameters (never near the scene's own motion at its tempo, nor a
    held-out motion); the validation sequence is the scene's own motion."""
    run = finetune_run(cfg)
    if run is not None:  # a fitted avatar: its clothing layer, body and (fitted) material
        from pica_ti.avatar.animate import load_material

        mat, _ = load_material(run.material_file)
        own, own_speed, own_params = finetune_run_motion(run), 1.0, {}
        base = {"finetune": True, "template": "avatar", "edge_length": 0.0, "material": asdict(mat),
                "scene": run.root.name}
    else:
        sc = finetune_scene(cfg)
        g = sc.garments[0]
        own, own_speed, own_params = sc.motion["name"], float(sc.motion.get("speed", 1.0)), sc.motion.get("params")
        base = {"finetune": True, "template": g.template or "mesh",
                "edge_length": float(g.params.get("edge_length", 0.0)), "material": asdict(g.material),
                "scene": sc.name}
    own_tempo = split.tempo(own, own_speed, own_params)

    def draw():
        for _ in range(1000):
            m = str(rng.choice(cfg.motions))
            out = dict(base, motion=m, speed=float(rng.uniform(*cfg.speed_range)))
            if cfg.motion_jitter:
                out["params"] = sample_motion_params(rng, m, cfg.motion_jitter)
            t = split.tempo(m, out["speed"], out.get("params"))
            if m not in split.HELDOUT_MOTIONS and not (m == own and abs(math.log(t / own_tempo)) < split.TEMPO_BAND):
                return out
        raise PicaError(f"--finetune {cfg.finetune}: every draw came near the scene's own motion {own!r}; "
                        f"add other motions to train on")

    val = [dict(base, motion=own, speed=own_speed, params=dict(own_params or {})) for _ in range(cfg.val_sequences)]
    return [draw() for _ in range(cfg.sequences)], val


def pool_specs(cfg: TrainConfig) -> tuple[list, list]:
    """The (training, validation) sequence specs, drawn from the seed (validation motions
    keep their default parameters and material)."""
    cfg.check()
    rng = np.random.default_rng(cfg.seed if cfg.pool_seed is None else cfg.pool_seed)
    if cfg.finetune:
        return finetune_specs(cfg, rng)

    def spec(motions, default=False):
        m = Material() if default else sample_material(rng)
        out = {"template": str(rng.choice(cfg.templates)), "edge_length": float(rng.choice(cfg.edge_lengths)),
               "motion": str(rng.choice(motions)), "speed": float(rng.uniform(*cfg.speed_range)),
               "material": asdict(m)}
        if cfg.motion_jitter and not default:
            out["params"] = sample_motion_params(rng, out["motion"], cfg.motion_jitter)
        # drawn only when asked for, so the committed pools' draws stay as they were
        if cfg.phenotype_jitter and not default:
            from pica_ti.body.estimates import SHAPE_KEYS

            j = cfg.phenotype_jitter
            out["phenotype"] = {k: float(np.clip(0.5 + rng.uniform(-j, j), 0.0, 1.0)) for k in SHAPE_KEYS}
        if cfg.garment_jitter and not default:
            from pica_ti.cloth.garment import TEMPLATE_DEFAULTS

            j = cfg.garment_jitter
            out["garment_params"] = {k: float(v * rng.uniform(1 - j, 1 + j))
                                     for k, v in TEMPLATE_DEFAULTS[out["template"]].items() if k != "edge_length"}
        return out

    def training_spec():
        # a draw near the held-out suite along any axis is drawn again (pica_ti/nn/split.py);
        # the default pool never comes near it, so its draws are unchanged
        for _ in range(1000):
            s = spec(cfg.motions)
            if not split.conflicts(s):
                return s
        raise PicaError(f"train: 1000 draws in a row came near the held-out suite ({split.conflicts(s)[0]}); "
                        f"widen the training ranges away from it")

    return [training_spec() for _ in range(cfg.sequences)], [spec(cfg.val_motions, True) for _ in range(cfg.val_sequences)]


def _load_sequence(path: Path) -> "Sequence | None":
    """A cached pool sequence, or None when the file cannot be read (a truncated write, or a
    pickle of an older package layout): the caller simulates it again."""
    try:
        with open(path, "rb") as fh:
            seq = pickle.load(fh)
    except Exception:  # noqa: BLE001 - any unreadable cache is rebuilt
        return None
    return seq if isinstance(seq, Sequence) else None


def build_pool(cfg: TrainConfig, pool_dir: Path, progress: bool = True, ranks: Ranks = SINGLE) -> tuple[list, list]:
    """All pool sequences, simulated once and cached as pickles in ``pool_dir`` (a rerun or
    resumed run reuses them; each file is written atomically). In a data-parallel run rank r
    simulates the sequences j with j % world == r, then every rank loads them all."""
    pool_dir = Path(pool_dir)
    pool_dir.mkdir(parents=True, exist_ok=True)
    train, val = pool_specs(cfg)
    jobs = [("train", i, s) for i, s in enumerate(train)] + [("val", i, s) for i, s in enumerate(val)]

    def cached(kind, i, s):
        key = f"{kind}_{i:03d}_{s['template']}_{s['motion']}_{s['edge_length']:.3f}_{cfg.frames}.pkl"
        if s.get("finetune"):  # one pool folder may serve several fine-tunes
            key = f"ft-{s['scene']}_{key}"
        path = pool_dir / key
        seq = _load_sequence(path) if path.is_file() else None
        stale = seq is not None and (any(seq.spec.get(k) != s.get(k) for k in ("material", "speed", "phenotype",
                                                                               "garment_params"))
                                     or seq.spec.get("params", {}) != s.get("params", {}))
        if stale:
            seq = None
        return path, seq

    if ranks.active:
        for j, (kind, i, s) in enumerate(jobs):
            path, seq = cached(kind, i, s)
            if j % ranks.world == ranks.rank and seq is None:
                seq = simulate_spec(s, cfg)
                with atomic_path(path) as tmp, open(tmp, "wb") as fh:
                    pickle.dump(seq, fh)
        barrier(ranks)
    out = []
    for kind, i, s in tqdm(jobs, desc="pool (classical rollouts)", disable=not progress):
        path, seq = cached(kind, i, s)
        if seq is None:
            seq = simulate_spec(s, cfg)
            with atomic_path(path) as tmp, open(tmp, "wb") as fh:
                pickle.dump(seq, fh)
        out.append((kind, seq))
    return [s for k, s in out if k == "train"], [s for k, s in out if k == "val"]


class Trainer:
    """Owns the network, optimiser, pool and per-garment caches of one training run."""

    def __init__(self, cfg: TrainConfig, train_pool: list, val_pool: list, ranks: Ranks = SINGLE):
        from pica_ti.cloth.contacts import ContactSettings
        from pica_ti.nn.gnn import ClothGNN

        self.cfg = cfg
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed + 1)
        self.train_pool, self.val_pool = train_pool, val_pool
        self.net = ClothGNN(len(F.NODE_FEATURES), len(F.EDGE_FEATURES), len(F.BODY_FEATURES), cfg.latent,
                            cfg.steps, cfg.levels, drop=cfg.drop_features)
        cfg.check()
        if cfg.init:
            from pica_ti.nn.stepper import load_checkpoint

            init, _ = load_checkpoint(cfg.init)
            if init.config != self.net.config:
                raise PicaError(f"train: --init checkpoint {cfg.init!r} has network {init.config}, "
                                f"this run builds {self.net.config}")
            self.net.load_state_dict(init.state_dict())
            self.net.train()
        self.ranks = ranks
        broadcast_parameters(ranks, self.net)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr)
        self.contact = ContactSettings()
        self.dt = 1.0 / cfg.fps
        from pica_ti.nn.stepper import NeuralGarment

        self.caches = GarmentCache(lambda model, body: NeuralGarment(model, body, self.cfg.levels))
        self.it = 0
        self.log: list[dict] = []
        self.seconds = 0.0

    def cache(self, seq: Sequence):
        """The sequence's garment data (one per sequence model, built on first use)."""
        return self.caches.get(seq.model, seq.frames[0])

    def collision_weight(self, it: int) -> float:
        a, b = self.cfg.collision_ramp
        f = (it / max(self.cfg.iterations, 1) - a) / max(b - a, 1e-9)
        f = min(max(f, 0.0), 1.0)
        return math.exp((1 - f) * math.log(self.cfg.collision_w0))

    def rollout_length(self, it: int) -> int:
        return min(self.cfg.max_rollout, 1 + (it * 2 * self.cfg.max_rollout) // max(self.cfg.iterations, 1))

    def lr(self, it: int) -> float:
        if self.cfg.lr == 0.0:  # a frozen network (an ablation): no schedule
            return 0.0
        f = it / max(self.cfg.iterations, 1)
        return self.cfg.lr * (self.cfg.lr_final / self.cfg.lr) ** f

    def net_step(self, seq, cache, x, v, t, kappa_w: float | None = None):
        """One network step from frame t: (x_new tensor with grad, energy inputs, problem)."""
        from pica_ti.nn.stepper import friction_inputs, step_problem

        prob = step_problem(seq.model, cache, x, v, seq.frames[t].vertices, seq.frames[t + 1].vertices,
                            seq.pins[t], seq.pins[t + 1], self.dt, self.contact)
        a = self.net(prob.node, prob.edges, prob.senders, prob.receivers, prob.body, prob.mask).double()
        pinned = torch.from_numpy(seq.model.pinned)[:, None]
        x_new = torch.where(pinned, torch.from_numpy(seq.pins[t + 1]),
                            torch.from_numpy(prob.x_pred) + F.VEL_SCALE * a)
        kappa = None if kappa_w is None else self.contact.kappa * kappa_w
        inputs = friction_inputs(seq.model, prob.inputs, x_new.detach().numpy(), kappa)
        return x_new, inputs, prob

    @staticmethod
    def loss_scale(cache, seq: Sequence, t: int, E0: float) -> float:
        """J: the decrease the classical step from frame t achieves on the loaded energy (at
        least that of lifting the garment by 1 mm). The loss is then about -1 at the
        solver's answer whatever the material's stiffness, so stiff samples do not drown
        soft ones; the solution is a weight, not a target."""
        floor = float(cache.masses.sum()) * 9.81 * 0.001
        return max(E0 - cache.kernels.energy(seq.x[t + 1]), floor)

    def sample_batch(self, it: int) -> list[tuple[int, int]]:
        """The iteration's global batch: ``cfg.batch`` (pool index, start frame) pairs. Every
        rank draws all of them from the same generator, so the batch, and the generator's
        state a checkpoint saves, do not depend on the number of ranks."""
        r = self.rollout_length(it)
        out = []
        for _ in range(self.cfg.batch):
            i = int(self.rng.integers(len(self.train_pool)))
            out.append((i, int(self.rng.integers(1, len(self.train_pool[i].x) - r))))
        return out

    def step_loss(self, seq, cache, x, v, t: int, w: float, scale):
        """The loss of one network step from state (x, v) at frame t, collision weight w:
        (loss tensor, next state (N,3) m, the energy loss's scale)."""
        from pica_ti.kernels.energy import IncrementalPotential

        x_new, inputs, prob = self.net_step(seq, cache, x, v, t, w)
        if self.cfg.loss == "energy":
            E = IncrementalPotential.apply(x_new, torch.as_tensor(cache.params), cache.kernels, inputs)
            E0 = cache.kernels.energy(prob.x_pred)
            if scale is None:
                scale = self.loss_scale(cache, seq, t, E0)
            # a rollout state far from equilibrium (k > 0) can drop far more than that: its
            # weight is capped so one bad state does not swamp the batch (a positive
            # detached weight changes the step size, not the minimiser)
            return (E - E0) / max(scale, float(E0 - E.detach())), x_new.detach().numpy(), scale
        # the correction descends the energy from the network's answer; the loss is the
        # mass-weighted mean squared length of that descent (mm^2): zero only where the
        # answer needs no correction. Unlike the energy, it weighs the soft, smooth modes
        # (the whole skirt lagging) like the stiff ones, and its fixed point is a minimum.
        x1 = self.corrected(seq, cache, prob, x_new.detach().numpy().astype(np.float64))
        wm = torch.from_numpy(cache.masses * ~seq.model.pinned)
        d2 = ((x_new - torch.from_numpy(x1)) ** 2).sum(1)
        return (wm * d2).sum() / wm.sum() / 1e-6, x1, scale

    def train_iteration(self) -> dict:
        """One iteration: ``cfg.batch`` curriculum samples, each a rollout of r network steps,
        with one Adam step per rollout step on the batch's mean loss. In a data-parallel run
        rank k takes samples k, k + world, ...; the gradients are summed over ranks before the
        step, so every rank takes the same step as a single process with the whole batch."""
        it = self.it
        batch = self.sample_batch(it)
        mine = batch[self.ranks.rank::self.ranks.world]
        r = self.rollout_length(it)
        for g in self.opt.param_groups:
            g["lr"] = self.lr(it)
        w = self.collision_weight(it)
        states = []
        for i, t in mine:
            seq = self.train_pool[i]
            states.append([seq, self.cache(seq), t, seq.x[t].copy(), seq.v[t].copy(), None])
        losses = []
        for k in range(r):
            self.opt.zero_grad()
            total, bad = 0.0, 0
            nexts = []
            for st in states:
                seq, cache, t, x, v, scale = st
                loss, xn, st[5] = self.step_loss(seq, cache, x, v, t + k, w, scale)
                (loss / self.cfg.batch).backward()
                total += float(loss.detach())
                bad += int(not np.isfinite(xn).all())
                nexts.append(xn)
            stats = torch.tensor([total, float(bad)], dtype=torch.float64)
            all_sum(self.ranks, stats)
            if stats[1] > 0:  # every rank raises together
                raise PicaError(f"training diverged at iteration {it} (non-finite positions)")
            sum_gradients(self.ranks, list(self.net.parameters()))
            torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.cfg.clip)
            self.opt.step()
            for st, xn in zip(states, nexts):
                st[4] = (xn - st[3]) / self.dt
                st[3] = xn
            losses.append(float(stats[0]) / self.cfg.batch)
        self.it += 1
        return {"it": it, "loss": float(np.mean(losses)), "rollout": r, "w_collision": w, "lr": self.lr(it)}

    @torch.no_grad()
    def mean_loss(self, pool: list, states: int = 6) -> float:
        """Mean one-step training loss (full collision weight) over fixed states of ``pool``."""
        from pica_ti.kernels.energy import IncrementalPotential

        out = []
        for seq in pool:
            cache = self.cache(seq)
            for t in np.linspace(1, len(seq.x) - 2, min(states, len(seq.x) - 2)).astype(int):
                x_new, inputs, prob = self.net_step(seq, cache, seq.x[t], seq.v[t], t, 1.0)
                E = float(IncrementalPotential.apply(x_new, torch.as_tensor(cache.params), cache.kernels, inputs))
                E0 = cache.kernels.energy(prob.x_pred)
                out.append((E - E0) / self.loss_scale(cache, seq, t, E0))
        return float(np.mean(out))

    @torch.no_grad()
    def corrected(self, seq, cache, prob, x: np.ndarray) -> np.ndarray:
        """The stepper's correction (:func:`pica_ti.nn.stepper.correct`, friction lagged from
        the network's base as the stepper does) applied to a network answer x (N,3) m."""
        from pica_ti.nn.stepper import correct

        return correct(seq.model, cache, prob.inputs, x, self.cfg.correct_clusters, 1, self.cfg.correct_smooth,
                       self.cfg.correct_sweeps, friction_from=prob.x_pred)

    @torch.no_grad()
    def validate(self, max_states: int = 12) -> dict:
        """Mean one-step error (mm) against the pool's classical next states, held-out motions:
        the network's answer, and (loss "cycle") that answer after the two-grid correction."""
        errs, cyc = [], []
        for seq in self.val_pool:
            cache = self.cache(seq)
            ts = np.linspace(1, len(seq.x) - 2, min(max_states, len(seq.x) - 2)).astype(int)
            for t in ts:
                x_new, _, prob = self.net_step(seq, cache, seq.x[t], seq.v[t], t)
                x_new = x_new.numpy()
                errs.append(np.linalg.norm(x_new - seq.x[t + 1], axis=1).mean() * 1000)
                if self.cfg.loss == "cycle":
                    x1 = self.corrected(seq, cache, prob, x_new)
                    cyc.append(np.linalg.norm(x1 - seq.x[t + 1], axis=1).mean() * 1000)
        out = {"val_step_err_mm": float(np.mean(errs)) if errs else float("nan")}
        if cyc:
            out["val_cycle_err_mm"] = float(np.mean(cyc))
        return out

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict:
        return {"config": self.net.config, "layout": F.FEATURE_LAYOUT, "state_dict": self.net.state_dict(),
                "opt": self.opt.state_dict(), "it": self.it, "rng": self.rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(), "log": self.log, "train_config": self.cfg.to_json(),
                "seconds": self.seconds, "dt": self.dt, "contact": asdict(self.contact)}

    def load_state(self, st: dict) -> None:
        self.net.load_state_dict(st["state_dict"])
        self.opt.load_state_dict(st["opt"])
        self.it, self.log, self.seconds = st["it"], st["log"], st["seconds"]
        self.rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])


def atomic_torch_save(obj, path: Path) -> None:
    """torch.save ``obj`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def export_weights(trainer: Trainer, path: Path, extra: dict | None = None) -> None:
    """Write the inference checkpoint (float32 weights, config, layout, dt, training info)."""
    sd = {k: v.float() for k, v in trainer.net.state_dict().items()}
    info = {"iterations": trainer.it, "seconds": trainer.seconds, **(extra or {})}
    atomic_torch_save({"config": trainer.net.config, "layout": F.FEATURE_LAYOUT, "state_dict": sd,
                       "dt": trainer.dt, "contact": asdict(trainer.contact), "train_config": trainer.cfg.to_json(),
                       "train": info}, path)


def train(cfg: TrainConfig, out_dir: Path, pool_dir: Path | None = None, resume: bool = False,
          progress: bool = True, name: str = "gnn_small_jitter", ranks: Ranks = SINGLE) -> Trainer:
    """Run (or resume) a training run; writes ``out_dir/{name}.pt`` (weights),
    ``{name}.json`` (config and summary), ``{name}_log.jsonl`` (per-iteration log) and a
    resumable ``{name}_state.pt`` every ``checkpoint_every`` iterations and on Ctrl-C.

    Under ``torchrun`` pass :func:`pica_ti.nn.distributed.init_from_env`'s ranks: they share
    the pool's simulation and each iteration's batch; rank 0 alone validates, logs and writes.
    A checkpoint holds no trace of the number of ranks, so any number may resume it."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    cfg.check()
    if cfg.batch < ranks.world:
        raise PicaError(f"train: batch {cfg.batch} is smaller than the {ranks.world} ranks: every rank needs at "
                        f"least one sample per iteration (--batch {ranks.world} or more)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    pool_dir = Path(pool_dir) if pool_dir else out_dir / "pool"
    main = ranks.main
    train_pool, val_pool = build_pool(cfg, pool_dir, progress and main, ranks)
    tr = Trainer(cfg, train_pool, val_pool, ranks)
    state_path = out_dir / f"{name}_state.pt"
    if resume and state_path.is_file():
        st = torch.load(state_path, map_location="cpu", weights_only=False)
        # a setting the state predates was, by construction, at its default (new fields
        # default to the behaviour before them)
        defaults = TrainConfig().identity()
        saved = {**defaults, **{k: v for k, v in (st.get("train_config") or {}).items() if k not in RUNTIME_FIELDS}}
        if saved != cfg.identity():
            differ = sorted(k for k in set(saved) | set(cfg.identity()) if saved.get(k) != cfg.identity().get(k))
            raise PicaError(f"{state_path}: was written with another training config (differs in "
                            f"{', '.join(differ)}); resume with the same options or start afresh without --resume")
        tr.load_state(st)
    log_path = out_dir / f"{name}_log.jsonl"

    def save():
        if main:
            atomic_torch_save(tr.state(), state_path)
            atomic_write_text(log_path, "".join(json.dumps(r) + "\n" for r in tr.log))

    bar = tqdm(total=cfg.iterations, initial=tr.it, desc="train_gnn", unit="it", disable=not (progress and main))
    t_start = time.perf_counter() - tr.seconds
    boundaries = StepBoundaries()
    try:
        with boundaries as at_boundary:
            while tr.it < cfg.iterations:
                if ranks.active:
                    # every rank stops at the same boundary, or the others wait for it forever
                    if any_rank(ranks, boundaries.pending):
                        boundaries.pending = False
                        raise KeyboardInterrupt
                else:
                    at_boundary()  # a Ctrl-C stops between iterations: the saved state resumes exactly
                rec = tr.train_iteration()
                tr.seconds = time.perf_counter() - t_start
                rec["seconds"] = round(tr.seconds, 2)
                if main and (tr.it % cfg.val_every == 0 or tr.it == cfg.iterations):
                    rec.update(tr.validate())
                tr.log.append(rec)
                bar.update(1)
                bar.set_postfix(loss=f"{rec['loss']:.3f}", r=rec["rollout"],
                                val=f"{rec.get('val_step_err_mm', float('nan')):.2f}")
                if tr.it % cfg.checkpoint_every == 0:
                    save()
                if any_rank(ranks, cfg.minutes is not None and tr.seconds > 60 * cfg.minutes):
                    break
    except ForcedInterrupt:  # a second Ctrl-C inside an iteration: the last checkpoint stands
        raise
    except KeyboardInterrupt:
        save()
        raise
    bar.close()
    save()
    if main:
        summary = {"iterations": tr.it, "seconds": round(tr.seconds, 1), "parameters": tr.net.num_parameters(),
                   "final_val_step_err_mm": tr.validate().get("val_step_err_mm"),
                   "pool": [s.spec for s in train_pool], "val_pool": [s.spec for s in val_pool],
                   "machine": _machine(), "ranks": ranks.world}
        export_weights(tr, out_dir / f"{name}.pt", {"val_step_err_mm": summary["final_val_step_err_mm"]})
        atomic_write_text(out_dir / f"{name}.json", json.dumps({"train_config": cfg.to_json(),
                                                                "network": tr.net.config, "summary": summary},
                                                               indent=1))
    barrier(ranks)  # no rank returns before the outputs exist
    return tr


def _machine() -> str:
    import platform

    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"
