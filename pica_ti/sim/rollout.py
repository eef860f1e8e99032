"""The rollout seam: ``prepare(scene, frames) -> Setup`` builds what a scene contains (body
frames, cloth models, collision proxies only for simulated cloth, initial states, dt), and
``rollout(stepper, setup)`` steps every garment through the frames with per-frame health
metrics, checkpoints and an ``on_frame`` hook. :func:`run_scene` (tools/simulate.py), the
comparison runner, the cloth benchmark and the GNN's training pool all stand on these two.
"""
from __future__ import annotations

import hashlib
import json
import pickle
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from pica_ti.cloth.contacts import body_proxy_faces
from pica_ti.cloth.model import BodyFrame, ClothModel, ClothState
from pica_ti.cloth.stepper import SkinnedStepper, Stepper, make_stepper
from pica_ti.errors import PicaError
from pica_ti.interrupt import StepBoundaries
from pica_ti.io import atomic_path, atomic_write_json, write_frame_meshes, write_xdmf_sequence
from pica_ti.sim.metrics import BodySignedDistance, frame_metrics, summarise, worst
from pica_ti.sim.scene import Scene


@dataclass
class SimulationResult:
    """body (T,V,3) and garments name -> (T,N,3) positions, metres; metrics dict."""

    times: np.ndarray
    body: np.ndarray
    body_faces: np.ndarray
    garments: dict = field(default_factory=dict)
    garment_faces: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)


@dataclass
class Setup:
    """What one scene contains over ``len(frames)`` frames, built once by :func:`prepare`.

    transforms (T,J,4,4) body skinning transforms; body_x (T,V,3) m body vertices;
    body_faces (F,3); frames: the T BodyFrames; models: one ClothModel per garment (a
    collision proxy only on simulated ones); steppers: per garment the stepper name it runs;
    initial: per garment the ClothState at frame 0; dt s; substeps: the scene's setting."""

    name: str
    dt: float
    transforms: torch.Tensor
    body_x: np.ndarray
    body_faces: np.ndarray
    frames: list
    models: list
    steppers: list
    initial: list
    substeps: int | str = "auto"

    @property
    def num_frames(self) -> int:
        return len(self.frames)


@dataclass
class Rollout:
    """Positions ``x`` and velocities ``v`` per garment name, (T,N,3) m and m/s; per garment the
    per-frame metrics; ``step_times`` s of stepping per frame (frames 1..T-1)."""

    x: dict
    v: dict
    per_frame: dict
    step_times: list

    def state(self, name: str, t: int) -> ClothState:
        """Garment ``name``'s state at frame t (copies)."""
        return ClothState(self.x[name][t].copy(), self.v[name][t].copy())


def prepare(scene: Scene, frames: int | None = None, stepper: str | None = None, force: str | None = None,
            garments: list | None = None) -> Setup:
    """Build ``scene`` for ``frames`` frames (default: the scene's). A garment runs ``force``
    if given (every garment the same stepper: comparisons, benchmarks), else its own
    ``stepper`` key, else ``stepper`` (e.g. tools/simulate.py --stepper), else the scene's.
    Only what the scene contains is built: no garments means no cloth; a garment that LBS
    serves gets no collision proxy and starts at its skinned position; simulated cloth that
    starts inside the body or within its clearance is pushed out first (a motion need not
    start at the rest pose the garment was fitted to). ``garments`` (Garments in the rest pose
    of the scene's body) replace the scene's own (virtual try-on: tools/tryon.py --scene); each
    runs ``force`` or ``stepper`` or the scene's stepper."""
    n = frames or scene.frames
    if n < 1:
        raise PicaError(f"frames must be >= 1, got {n}")
    body = scene.build_body()
    motion = scene.build_motion(n)
    if garments is None:
        garments = scene.build_garments()  # only what the scene declares; none -> no cloth work
        names = [force or spec.stepper or stepper or scene.stepper for spec in scene.garments]
    else:
        names = [force or stepper or scene.stepper for _ in garments]
    G, body_x, faces = body_motion(body, motion, n)
    models = [ClothModel.from_garment(g) for g in garments]
    initial = []
    query = None
    for m, name in zip(models, names):
        x0 = m.skinned(G[0])
        if name != "skinned":  # a collision proxy only for simulated cloth, only where it can reach
            m.body_proxy = body_proxy_faces(m, G, body_x, faces)
            x0, query = pushed_out(m, x0, body_x[0], faces, query)
        initial.append(ClothState(x0, np.zeros_like(x0)))
    return Setup(scene.name, 1.0 / scene.fps, G, body_x, faces, [BodyFrame(body_x[t], faces, G[t]) for t in range(n)],
                 models, names, initial, scene.substeps)


def pushed_out(model: ClothModel, x0: np.ndarray, body_x: np.ndarray, faces: np.ndarray, query=None):
    """x0 (N,3) with free vertices inside the body or nearer than the garment clearance moved
    out (pins stay), and the body query used (reused when given)."""
    from pica_ti.cloth.garment import MIN_CLEARANCE, push_out_of_body
    from pica_ti.mesh.query import TriangleMeshQuery

    query = query or TriangleMeshQuery(body_x, faces)
    moved = push_out_of_body(x0, query, MIN_CLEARANCE)
    return np.where(model.pinned[:, None], x0, moved), query


def rollout(stepper: Stepper | None, setup: Setup, on_frame: Callable | None = None, progress: bool = False,
            checkpoint: str | Path | None = None, checkpoint_every: int = 10, key: str = "",
            desc: str | None = None) -> Rollout:
    """Step every garment of ``setup`` through its frames.

    stepper: one configured Stepper for every garment, or None: each garment's registered
    stepper by name (one instance per name, with the scene's substeps). A skinned stepper
    given for a garment the setup simulates starts it at its skinned position.
    on_frame(t, states): called after frame t (0 included) with the list of ClothStates.
    checkpoint: a file; the state is saved every ``checkpoint_every`` frames and on an
    interrupt (frames that every garment finished), and a checkpoint with the same ``key`` is
    resumed from. The caller removes it when done."""
    n = setup.num_frames
    models = setup.models
    if stepper is None:
        steppers = {}
        for name in setup.steppers:
            if name not in steppers:
                steppers[name] = make_stepper(name, substeps=setup.substeps)
        per_garment = [steppers[name] for name in setup.steppers]
    else:
        per_garment = [stepper] * len(models)
    states = []
    for m, st, s0 in zip(models, per_garment, setup.initial):
        if isinstance(st, SkinnedStepper):
            x0 = m.skinned(setup.transforms[0])
            s0 = ClothState(x0, np.zeros_like(x0))
        states.append(ClothState(s0.x.copy(), s0.v.copy()))
    dt = setup.dt
    traj = {m.name: [s.x.copy()] for m, s in zip(models, states)}
    vel = {m.name: [s.v.copy()] for m, s in zip(models, states)}
    sdf = BodySignedDistance(setup.body_faces, len(setup.body_x[0]))
    per_frame = {m.name: [frame_metrics(s.x, s.x, dt, m.edges, m.rest_lengths, setup.body_x[0], setup.body_faces, sdf)]
                 for m, s in zip(models, states)}
    step_times: list = []
    start = 1
    ckpt = Path(checkpoint) if checkpoint else None
    if ckpt is not None and ckpt.is_file():
        try:
            with open(ckpt, "rb") as fh:
                saved = pickle.load(fh)
            if not isinstance(saved, dict):
                raise ValueError(f"holds a {type(saved).__name__}, not a checkpoint")
        except Exception as exc:  # noqa: BLE001 - a truncated or foreign file, whatever pickle says
            raise PicaError(f"{ckpt}: the checkpoint cannot be read ({type(exc).__name__}: {exc}); "
                            f"delete it, or run without --resume") from None
        if saved.get("key") == key and "vel" in saved:
            states = [ClothState(x, v) for x, v in zip(saved["x"], saved["v"])]
            traj, per_frame, step_times = saved["traj"], json.loads(saved["per_frame"]), saved["step_times"]
            vel = saved["vel"]
            start = saved["t"] + 1
            for m, st, rs in zip(models, per_garment, saved.get("run_state", [{}] * len(models))):
                st.restore_run_state(m, setup.frames[0], rs)
    if on_frame is not None and start == 1:
        on_frame(0, states)
    bar = tqdm(range(start, n), desc=desc or setup.name, unit="frame", disable=not progress or n < 2,
               initial=start - 1, total=n - 1)
    run = _Run(setup, per_garment, states, traj, vel, per_frame, step_times)
    run.sdf = sdf
    t = None
    try:
        with StepBoundaries() as at_boundary:
            for t in bar:
                frame_start = list(states)
                start_state = run.run_state() if ckpt is not None else None
                at_boundary()  # a Ctrl-C between frames; one inside a frame is undone below
                run.frame(t)
                if on_frame is not None:
                    on_frame(t, states)
                if ckpt is not None and t % checkpoint_every == 0:
                    run.save(ckpt, key, t)
    except KeyboardInterrupt:
        if ckpt is not None and t is not None:
            # an interrupt mid-frame: keep frames 0..t-1, which every garment finished
            states[:] = frame_start
            run.truncate(t)
            run.save(ckpt, key, t - 1, start_state)
        raise
    return Rollout({m.name: np.stack(traj[m.name]) for m in models}, {m.name: np.stack(vel[m.name]) for m in models},
                   per_frame, step_times)


class _Run:
    """The changing part of one rollout: states, trajectories, metrics, step times."""

    def __init__(self, setup, steppers, states, traj, vel, per_frame, step_times):
        self.setup, self.steppers, self.states = setup, steppers, states
        self.traj, self.vel, self.per_frame, self.step_times = traj, vel, per_frame, step_times
        self.sdf = None  # the rollout's BodySignedDistance, set by rollout()

    def frame(self, t: int) -> None:
        """Advance every garment from frame t-1 to t; time the stepping only."""
        s = self.setup
        spent = 0.0
        for i, m in enumerate(s.models):
            t0 = time.perf_counter()
            new = self.steppers[i].step(m, self.states[i], s.frames[t - 1], s.frames[t], s.dt)
            spent += time.perf_counter() - t0
            self.per_frame[m.name].append(frame_metrics(self.states[i].x, new.x, s.dt, m.edges, m.rest_lengths,
                                                        s.body_x[t], s.body_faces, self.sdf))
            self.states[i] = new
            self.traj[m.name].append(new.x.copy())
            self.vel[m.name].append(new.v.copy())
        self.step_times.append(spent)

    def truncate(self, t: int) -> None:
        """Drop frame t onwards."""
        for name in self.traj:
            del self.traj[name][t:]
            del self.vel[name][t:]
            del self.per_frame[name][t:]
        del self.step_times[t - 1:]

    def run_state(self) -> list:
        """Per garment what its stepper learned so far (see :meth:`Stepper.run_state`)."""
        return [st.run_state(m, self.setup.frames[0]) for m, st in zip(self.setup.models, self.steppers)]

    def save(self, path: Path, key: str, t: int, run_state: list | None = None) -> None:
        """Everything computed up to frame t, atomically (temp file then rename); ``run_state``
        (default: the steppers' now) as it was at the end of frame t."""
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            pickle.dump({"key": key, "t": t, "x": [s.x for s in self.states], "v": [s.v for s in self.states],
                         "traj": self.traj, "vel": self.vel, "per_frame": json.dumps(self.per_frame),
                         "run_state": self.run_state() if run_state is None else run_state,
                         "step_times": self.step_times}, fh)


def scene_inputs_key(scene: Scene, stepper: str, n: int, extra_files=()) -> str:
    """A digest of everything a run of ``scene`` depends on: the scene file's bytes, the content
    of every file it names (body mesh, garment meshes, motion file), ``extra_files`` (e.g. a
    network checkpoint), the stepper, the frame count and the package version. A checkpoint
    resumes only a run with the same key, so editing any input starts afresh."""
    from pica_ti import __version__

    h = hashlib.sha256()
    files = [Path(scene.file), scene.body.get("mesh"), scene.motion.get("file"),
             *(g.mesh for g in scene.garments), *extra_files]
    for f in files:
        if f is None:
            h.update(b"|-")
            continue
        h.update(f"|{Path(f).name}|".encode())
        h.update(Path(f).read_bytes() if Path(f).is_file() else b"<missing>")
    h.update(f"|{stepper}|{n}|{__version__}".encode())
    return h.hexdigest()


def run_scene(scene: Scene, stepper: str | None = None, frames: int | None = None,
              progress: bool = True, checkpoint: str | Path | None = None,
              checkpoint_every: int = 10, stepper_obj=None, garments: list | None = None,
              keep_checkpoint: bool = False) -> SimulationResult:
    """Simulate ``scene`` for ``frames`` frames (frame 0 is the initial state). ``stepper_obj``
    (a configured Stepper) overrides the stepper names of every garment.

    With ``checkpoint`` (a file path), the state is saved every ``checkpoint_every`` frames
    and on an interrupt, and a matching checkpoint (same scene file, stepper and frame
    count) is resumed from; it is removed when the run completes. ``garments`` replace the
    scene's own (see :func:`prepare`)."""
    stepper_name = stepper_obj.name if stepper_obj is not None else (stepper or scene.stepper)
    n = frames or scene.frames
    force = None
    if stepper_obj is not None:  # a configured stepper runs every garment
        force = "skinned" if isinstance(stepper_obj, SkinnedStepper) else stepper_name
    setup = prepare(scene, n, stepper, force, garments)
    key = ""
    if checkpoint:
        if stepper_obj is not None:
            weights = [getattr(stepper_obj, "checkpoint_path", None)]
        else:  # a neural garment runs the committed network
            from pica_ti.nn.stepper import DEFAULT_CHECKPOINT

            weights = [DEFAULT_CHECKPOINT] if "neural" in setup.steppers else []
        key = scene_inputs_key(scene, stepper_name, setup.num_frames, [w for w in weights if w])
    roll = rollout(stepper_obj, setup, progress=progress, checkpoint=checkpoint, checkpoint_every=checkpoint_every,
                   key=key, desc=f"{scene.name} [{stepper_name}]")
    ckpt = Path(checkpoint) if checkpoint else None
    # keep_checkpoint: the caller removes it once the results are written, so a kill while
    # they are written still leaves something to resume from
    if ckpt is not None and ckpt.exists() and not keep_checkpoint:
        ckpt.unlink()
    summary = summarise_rollout(scene, stepper_name, setup, roll)
    return SimulationResult(np.arange(setup.num_frames) / scene.fps, setup.body_x, setup.body_faces, roll.x,
                            {m.name: m.faces for m in setup.models}, summary)


def summarise_rollout(scene: Scene, stepper_name: str, setup: Setup, roll: Rollout) -> dict:
    """The metrics.json summary of a rollout: timing, health maxima, per garment and per frame."""
    n, step_times, per_frame, models = setup.num_frames, roll.step_times, roll.per_frame, setup.models
    # the first step compiles Taichi kernels (or loads them from the cache): reported apart, and
    # a run of fewer than two steps after it has no timing to report (null)
    timed = step_times[1:]
    summary = {"scene": scene.name, "frames": n, "stepper": stepper_name, "fps": scene.fps,
               "ms_per_frame": 1000.0 * float(np.mean(timed)) if timed else None,
               "timed_steps": len(timed),
               "first_step_ms": 1000.0 * step_times[0] if step_times else None}
    all_frames = [d for name in per_frame for d in per_frame[name]]
    summary.update(summarise(all_frames))
    summary["garments"] = {}
    for m, name in zip(models, setup.steppers):
        s = summarise(per_frame[m.name])
        s.update(vertices=m.num_vertices, faces=int(len(m.faces)), pinned=int(m.pinned.sum()),
                 stepper=name,
                 body_proxy_faces=None if m.body_proxy is None else int(len(m.body_proxy)),
                 per_frame=per_frame[m.name])
        summary["garments"][m.name] = s
    summary["body_vertices"] = int(setup.body_x.shape[1])
    # per-frame metrics over all garments (worst garment at each frame)
    summary["per_frame"] = [{"frame": t, **worst([per_frame[name][t] for name in per_frame])}
                            for t in range(n)] if models else []
    return summary


def body_motion(body, motion, n: int) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """The first ``n`` frames of ``motion`` on ``body``: skinning transforms G (n,J,4,4),
    body vertices (n,V,3) m and faces (F,3), in float64."""
    from pica_ti.body.rig import linear_blend_skinning

    rot = torch.from_numpy(np.ascontiguousarray(motion.rotvec[:n])).double()
    tr = torch.from_numpy(np.ascontiguousarray(motion.root_translation[:n])).double()
    with torch.no_grad():
        G = body.transforms(rot, tr)
        body_x = linear_blend_skinning(body.rest_vertices.double(), body.weights.double(), G).numpy()
    return G, body_x, body.faces.numpy()


def write_result(res: SimulationResult, out: str | Path, per_frame_format: str = "none") -> None:
    """Write ``out/meshes.xdmf`` (+ ``.h5``), ``out/metrics.json`` and, if asked, per-frame
    meshes under ``out/frames``; every file atomically."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meshes = {"body": (res.body, res.body_faces)}
    for name, x in res.garments.items():
        meshes[name] = (x, res.garment_faces[name])
    write_xdmf_sequence(out / "meshes.xdmf", meshes, res.times)
    if per_frame_format != "none":
        for name, (x, f) in meshes.items():
            write_frame_meshes(out / "frames", name, x, f, per_frame_format)
    atomic_write_json(out / "metrics.json", res.metrics)
