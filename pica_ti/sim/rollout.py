"""Run a scene: body by skinning, each garment by the chosen stepper, metrics per frame."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from pica_ti.cloth.model import BodyFrame, ClothModel, ClothState, make_stepper
from pica_ti.errors import PicaError
from pica_ti.io import atomic_write_json, write_frame_meshes, write_xdmf_sequence
from pica_ti.sim.metrics import frame_metrics, summarise, worst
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


def _scene_key(scene: Scene, stepper: str, n: int) -> str:
    import hashlib

    return hashlib.sha256(Path(scene.file).read_bytes() + f"|{stepper}|{n}".encode()).hexdigest()


def _save_checkpoint(path: Path, key: str, t: int, states, traj, per_frame, step_times) -> None:
    """Everything computed up to frame t, atomically (temp file then rename)."""
    import json
    import pickle

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        pickle.dump({"key": key, "t": t, "x": [s.x for s in states], "v": [s.v for s in states],
                     "traj": traj, "per_frame": json.dumps(per_frame), "step_times": step_times}, fh)
    tmp.replace(path)


def run_scene(scene: Scene, stepper: str | None = None, frames: int | None = None,
              progress: bool = True, checkpoint: str | Path | None = None,
              checkpoint_every: int = 10, stepper_obj=None) -> SimulationResult:
    """Simulate ``scene`` for ``frames`` frames (frame 0 is the initial state). ``stepper_obj``
    (a configured Stepper) overrides the stepper names of every garment.

    With ``checkpoint`` (a file path), the state is saved every ``checkpoint_every`` frames
    and on an interrupt, and a matching checkpoint (same scene file, stepper and frame
    count) is resumed from; it is removed when the run completes."""
    stepper_name = stepper_obj.name if stepper_obj is not None else (stepper or scene.stepper)
    steppers = {} if stepper_obj is None else {stepper_name: stepper_obj}
    n = frames or scene.frames
    if n < 1:
        raise PicaError(f"frames must be >= 1, got {n}")
    body = scene.build_body()
    motion = scene.build_motion(n)
    garments = scene.build_garments()  # only what the scene declares; none -> no cloth work
    dt = 1.0 / scene.fps
    G, body_x, faces = body_motion(body, motion, n)
    frames_b = [BodyFrame(body_x[t], faces, G[t]) for t in range(n)]
    models = [ClothModel.from_garment(g) for g in garments]
    # a garment may name its own stepper (a tight shirt that LBS serves needs no simulation)
    names = [stepper_name if stepper_obj is not None else (spec.stepper or stepper_name) for spec in scene.garments]
    for m, name in zip(models, names):
        if name not in steppers:
            steppers[name] = make_stepper(name, substeps=scene.substeps)
        if name != "skinned":  # a collision proxy only for simulated cloth, only where it can reach
            m.body_proxy = body_proxy_faces(m, G, body_x, faces)
    states = []
    q0 = None
    for m, name in zip(models, names):
        x0 = m.skinned(G[0])
        if name != "skinned":
            # cloth that starts inside the body or within eps of it is pushed out first (a
            # motion file need not start at the rest pose the garment was fitted to)
            from pica_ti.cloth.garment import MIN_CLEARANCE, push_out_of_body
            from pica_ti.mesh.query import TriangleMeshQuery

            q0 = q0 or TriangleMeshQuery(body_x[0], faces)
            moved = push_out_of_body(x0, q0, MIN_CLEARANCE)
            x0 = np.where(m.pinned[:, None], x0, moved)
        states.append(ClothState(x0, np.zeros_like(x0)))
    traj = {m.name: [s.x.copy()] for m, s in zip(models, states)}
    per_frame = {m.name: [frame_metrics(s.x, s.x, dt, m.edges, m.rest_lengths, body_x[0], faces)]
                 for m, s in zip(models, states)}
    step_times = []
    start = 1
    ckpt = Path(checkpoint) if checkpoint else None
    key = _scene_key(scene, stepper_name, n) if ckpt else ""
    if ckpt is not None and ckpt.is_file():
        import json
        import pickle

        with open(ckpt, "rb") as fh:
            saved = pickle.load(fh)
        if saved.get("key") == key:
            states = [ClothState(x, v) for x, v in zip(saved["x"], saved["v"])]
            traj, per_frame, step_times = saved["traj"], json.loads(saved["per_frame"]), saved["step_times"]
            start = saved["t"] + 1
    bar = tqdm(range(start, n), desc=f"{scene.name} [{stepper_name}]", unit="frame",
               disable=not progress or n < 2, initial=start - 1, total=n - 1)
    _loop(bar, models, steppers, names, states, frames_b, dt, per_frame, traj, body_x, faces, step_times,
          ckpt, key, checkpoint_every)
    if ckpt is not None and ckpt.exists():
        ckpt.unlink()
    summary = _summary(scene, stepper_name, n, step_times, per_frame, models, names, body_x.shape[1])
    res = SimulationResult(np.arange(n) / scene.fps, body_x, faces,
                           {m.name: np.stack(traj[m.name]) for m in models},
                           {m.name: m.faces for m in models}, summary)
    return res


def _loop(bar, models, steppers, names, states, frames_b, dt, per_frame, traj, body_x, faces, step_times,
          ckpt, key, every):
    t = None
    try:
        for t in bar:
            frame_start = list(states)
            _frame(t, models, steppers, names, states, frames_b, dt, per_frame, traj, body_x, faces, step_times)
            if ckpt is not None and t % every == 0:
                _save_checkpoint(ckpt, key, t, states, traj, per_frame, step_times)
    except KeyboardInterrupt:
        if ckpt is not None and t is not None:
            # an interrupt mid-frame: keep frames 0..t-1, which every garment finished
            states[:] = frame_start
            for name in traj:
                del traj[name][t:]
                del per_frame[name][t:]
            del step_times[t - 1:]
            _save_checkpoint(ckpt, key, t - 1, states, traj, per_frame, step_times)
        raise


def _frame(t, models, steppers, names, states, frames_b, dt, per_frame, traj, body_x, faces, step_times):
    """Advance every garment from frame t-1 to t; time the stepping only."""
    spent = 0.0
    for i, m in enumerate(models):
        t0 = time.perf_counter()
        new = steppers[names[i]].step(m, states[i], frames_b[t - 1], frames_b[t], dt)
        spent += time.perf_counter() - t0
        per_frame[m.name].append(frame_metrics(states[i].x, new.x, dt, m.edges, m.rest_lengths, body_x[t], faces))
        states[i] = new
        traj[m.name].append(new.x.copy())
    step_times.append(spent)


def _summary(scene, stepper_name, n, step_times, per_frame, models, names, body_vertices) -> dict:
    # the first step compiles Taichi kernels (or loads them from the cache): reported apart
    timed = step_times[1:] if len(step_times) > 1 else step_times
    summary = {"scene": scene.name, "frames": n, "stepper": stepper_name, "fps": scene.fps,
               "ms_per_frame": 1000.0 * float(np.mean(timed)) if timed else 0.0,
               "first_step_ms": 1000.0 * step_times[0] if step_times else 0.0}
    all_frames = [d for name in per_frame for d in per_frame[name]]
    summary.update(summarise(all_frames))
    summary["garments"] = {}
    for m in models:
        s = summarise(per_frame[m.name])
        s.update(vertices=m.num_vertices, faces=int(len(m.faces)), pinned=int(m.pinned.sum()),
                 stepper=names[models.index(m)],
                 body_proxy_faces=None if m.body_proxy is None else int(len(m.body_proxy)),
                 per_frame=per_frame[m.name])
        summary["garments"][m.name] = s
    summary["body_vertices"] = int(body_vertices)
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


PROXY_MARGIN = 0.15  # m: how far cloth may stray from its skinned position towards the body


def body_proxy_faces(model: ClothModel, G: torch.Tensor, body_x: np.ndarray, faces: np.ndarray,
                     margin: float = PROXY_MARGIN, every: int = 3) -> np.ndarray:
    """Indices of the body faces the cloth can touch: those with a vertex within ``margin``
    of the garment's skinned position at any (sampled) frame. The collider only sees these.

    G (T,J,4,4) body transforms, body_x (T,V,3) body vertices, faces (F,3)."""
    from scipy.spatial import cKDTree

    near = np.zeros(body_x.shape[1], bool)
    for t in list(range(0, len(body_x), every)) + [len(body_x) - 1]:
        cloth = model.skinned(G[t])
        d, _ = cKDTree(cloth).query(body_x[t], distance_upper_bound=margin)
        near |= np.isfinite(d)
    return np.nonzero(near[faces].any(1))[0]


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
