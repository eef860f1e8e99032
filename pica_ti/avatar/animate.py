"""The physics-integrated avatar (PICA Sec. 3.4): a fitted avatar driven through a motion it
never saw. The body follows the motion by LBS, the clothing layer is simulated from its
reconstructed state by a cloth stepper, the Gaussians ride on both meshes (Eq. 4-6) and the
colour MLP gets the new pose (Eq. 8-9).

What a novel frame keeps of the fit, and what it leaves out:

* body: the template plus the learned rest offsets, Anny's skinning weights; the frame-tied
  deformation MLP (Eq. 7's f_part(p, t), which takes a training frame index) is left out;
* clothing: the springs' rest shape is the template plus the learned rest offsets; the
  cloth starts from the reconstruction of training frame 0 (Eq. 7 with that frame's
  deformation), re-posed to the motion's first pose by the learned skinning weights and
  pushed out of the body; its pins (the template's) sit on their skinned rest positions
  from the first frame on; from there only the stepper moves it;
* colour: the pose input is the motion's pose; the frame embedding h_t is the mean of the
  training frames' embeddings (:class:`pica_ti.avatar.colour.ColourMLP`).

:func:`avatar_setup` turns an avatar and a motion into a :class:`pica_ti.sim.rollout.Setup`,
so the same rollout seam that runs scenes runs avatars; :func:`animate` adds the rendering.
"""
from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from pica_ti.avatar.model import Avatar
from pica_ti.body.motion import Motion, MotionError
from pica_ti.body.rig import linear_blend_skinning
from pica_ti.cameras import Camera
from pica_ti.cloth.contacts import body_proxy_faces
from pica_ti.cloth.material import Material
from pica_ti.cloth.model import BodyFrame, ClothModel, ClothState
from pica_ti.errors import PicaError
from pica_ti.sim.metrics import summarise
from pica_ti.sim.rollout import Setup, pushed_out, rollout

#: the name of the avatar's clothing layer in meshes, metrics and setups
CLOTHING = "clothing"
#: what the clothing of a novel motion starts from (see :func:`avatar_layers`)
START_SHAPES = ("reconstruction", "rest")


@dataclass
class AvatarLayers:
    """The physical side of a fitted avatar, float64 numpy. body_rest (V,3) m and body_faces
    (F,3); body_weights (V,J); cloth_rest (Nc,3) m the springs' rest shape; cloth_start
    (Nc,3) m the canonical clothing the animation starts from; cloth_faces (Fc,3);
    cloth_weights (Nc,J) rows summing to 1; pinned (P,) clothing vertex indices."""

    body_rest: np.ndarray
    body_faces: np.ndarray
    body_weights: np.ndarray
    cloth_rest: np.ndarray
    cloth_start: np.ndarray
    cloth_faces: np.ndarray
    cloth_weights: np.ndarray
    pinned: np.ndarray


@torch.no_grad()
def avatar_layers(av: Avatar, start: str = "reconstruction", start_frame: int = 0) -> AvatarLayers:
    """The meshes, weights and pins of ``av`` that a novel motion uses (module docstring).
    start: "reconstruction" (the clothing of training frame ``start_frame``, Eq. 7 with its
    frame-tied deformation) or "rest" (the springs' rest shape, the deformation left out)."""
    if start not in START_SHAPES:
        raise PicaError(f"--start: expected one of {', '.join(START_SHAPES)}, got {start!r}")
    if not 0 <= start_frame < av.frames:
        raise PicaError(f"start frame {start_frame}: the avatar was fitted on frames 0..{av.frames - 1}")
    d = lambda a: a.detach().double().numpy().copy()  # noqa: E731
    rest = av.cloth_rest_shape() + av.cloth_offset
    cloth_start = av.canonical(start_frame)[1] if start == "reconstruction" else rest
    return AvatarLayers(d(av.rest_shape()[0] + av.body_offset), av.body_faces.numpy().copy(), d(av.body_weights),
                        d(rest), d(cloth_start), av.cloth_faces.numpy().copy(),
                        d(av.cloth_weights()), np.asarray(av.cloth_pinned, np.int64).copy())


def check_motion(motion: Motion, av: Avatar, where: str) -> None:
    """PicaError naming ``where`` unless ``motion`` drives ``av``'s rig (same bones, same order)."""
    want = list(av.body.bone_names)
    if list(motion.bone_names) != want:
        got = list(motion.bone_names)
        n = min(len(got), len(want))
        i = next((k for k in range(n) if got[k] != want[k]), n)
        g = repr(got[i]) if i < len(got) else "(none)"
        w = repr(want[i]) if i < len(want) else "(none)"
        raise PicaError(f"{where}: the motion's bones do not match the avatar's body: {len(got)} bones "
                        f"against {len(want)}; first mismatch at index {i}: motion {g} vs body {w}")


def load_motion(spec: str, av: Avatar, frames: int, fps: float) -> Motion:
    """The motion ``spec`` names for ``av``: a procedural motion name (pica_ti.body.motion)
    made at ``fps`` for ``frames`` frames, or a motion .npz file (resampled to ``fps``, cut
    to ``frames``). PicaError naming the file or name otherwise."""
    from pica_ti.body.motion import MOTION_NAMES, make_motion

    if spec in MOTION_NAMES:
        return make_motion(spec, frames=frames, fps=fps, bone_names=list(av.body.bone_names))
    p = Path(spec)
    if p.suffix.lower() != ".npz" and not p.is_file():
        raise PicaError(f"--motion: {spec!r} is neither a motion name ({', '.join(MOTION_NAMES)}) nor a .npz file")
    try:
        m = Motion.load(p)
    except MotionError as e:
        raise PicaError(str(e)) from None
    check_motion(m, av, f"motion file {p}")
    if abs(m.fps - fps) > 1e-9:
        m = m.resampled(fps)
    if m.frames < frames:
        raise PicaError(f"motion file {p}: has {m.frames} frames at {fps} fps, {frames} were asked for")
    return m


def body_frames(layers: AvatarLayers, av: Avatar, motion: Motion, n: int) -> tuple[torch.Tensor, np.ndarray]:
    """Skinning transforms (n,J,4,4) and LBS body vertices (n,V,3) m of the first n motion frames."""
    rot = torch.from_numpy(np.ascontiguousarray(motion.rotvec[:n])).double()
    tr = torch.from_numpy(np.ascontiguousarray(motion.root_translation[:n])).double()
    with torch.no_grad():
        G = av.body_transforms(rot, tr)
        X = linear_blend_skinning(torch.from_numpy(layers.body_rest), torch.from_numpy(layers.body_weights), G)
    return G, X.numpy()


def avatar_setup(av: Avatar, motion: Motion, material: Material, stepper: str = "classical",
                 frames: int | None = None, fps: float = 30.0, substeps: int | str = "auto",
                 layers: AvatarLayers | None = None, body=None) -> Setup:
    """A rollout Setup for ``av`` driven by ``motion``: the LBS body of every frame, the
    clothing layer as one ClothModel with ``material`` and the avatar's pins, a collision
    proxy where it can reach (none for ``stepper`` "skinned"), starting from the
    reconstruction (module docstring). ``frames`` defaults to the motion's; ``body``: the
    (transforms, vertices) of :func:`body_frames` when already computed."""
    n = frames or motion.frames
    if n < 2 or n > motion.frames:
        raise PicaError(f"frames: expected 2..{motion.frames} (the motion's length), got {n}")
    check_motion(motion, av, f"motion '{motion.name}'")
    L = layers or avatar_layers(av)
    G, body_x = body if body is not None else body_frames(L, av, motion, n)
    model = ClothModel.from_mesh(CLOTHING, L.cloth_rest, L.cloth_faces, L.pinned, L.cloth_weights, material)
    start = linear_blend_skinning(torch.from_numpy(L.cloth_start), torch.from_numpy(L.cloth_weights), G[:1])[0].numpy()
    # pins follow the skinned rest shape from the first frame on (not the frame-0 deformation)
    start[model.pinned] = model.skinned(G[0])[model.pinned]
    if stepper != "skinned":
        model.body_proxy = body_proxy_faces(model, G, body_x, L.body_faces)
        start, _ = pushed_out(model, start, body_x[0], L.body_faces)
    frames_ = [BodyFrame(body_x[t], L.body_faces, G[t]) for t in range(n)]
    return Setup(f"avatar[{motion.name}]", 1.0 / fps, G, body_x, L.body_faces, frames_, [model], [stepper],
                 [ClothState(start, np.zeros_like(start))], substeps)


def load_material(path) -> tuple[Material, str]:
    """The clothing material of a run folder: RUN/material.json's 'material' (written by
    tools/fit_material.py) or the default Material; returns it and where it came from."""
    import json

    p = Path(path)
    if not p.is_file():
        return Material(), "default (no material.json: run tools/fit_material.py for a fitted one)"
    try:
        d = json.loads(p.read_text())
        return Material.from_dict(d["material"], f"{p}: material"), str(p)
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise PicaError(f"{p}: expected a JSON object with a 'material' mapping ({type(e).__name__}: {e})") from None


def render_frames(av: Avatar, body_x: np.ndarray, cloth_x: np.ndarray, poses: np.ndarray, cams: list[Camera],
                  background=None, frame_of=None, progress: bool = False, desc: str = "render"):
    """Render every frame t of body_x (T,V,3), cloth_x (T,Nc,3) m with pose poses[t] (J,3)
    rad into every camera. ``frame_of(t)``: the training frame whose colour embedding frame
    t gets (default None: the mean embedding). Yields (t, images (C,H,W,3), alpha (C,H,W),
    seconds in Gaussians, seconds in splatting)."""
    for t in tqdm(range(len(body_x)), desc=desc, unit="frame", disable=not progress):
        imgs, alphas, tg, tr = [], [], 0.0, 0.0
        for cam in cams:
            with torch.no_grad():
                t0 = time.perf_counter()
                g = av.gaussians_at(body_x[t], cloth_x[t], poses[t], cam.center,
                                    None if frame_of is None else frame_of(t))
                t1 = time.perf_counter()
                out = av.render_gaussians(g, cam, background)
                tr += time.perf_counter() - t1
                tg += t1 - t0
            imgs.append(out.colour[0].clamp(0, 1).numpy())
            alphas.append(out.alpha[0].numpy())
        yield t, np.stack(imgs), np.stack(alphas), tg, tr


class VideoWriters:
    """One MP4 per camera written beside ``folder`` under temporary names and moved to
    ``folder/NAME.mp4`` by :meth:`close` (removed on error)."""

    def __init__(self, folder: Path, names: list[str], fps: float, size: tuple[int, int]):
        import cv2

        self.folder, self.names, self.writers, self.tmp = Path(folder), names, [], []
        for n in names:
            fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{n}.", suffix=".mp4")
            os.close(fd)
            w = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), size)
            if not w.isOpened():
                raise PicaError("OpenCV could not open an MP4 writer (mp4v)")
            self.writers.append(w)
            self.tmp.append(tmp)

    def write(self, images: np.ndarray) -> None:
        """images (C,H,W,3) in [0,1], one per camera."""
        for w, img in zip(self.writers, images):
            w.write(np.ascontiguousarray((img[..., ::-1] * 255 + 0.5).astype(np.uint8)))

    def close(self, keep: bool = True) -> None:
        for w, tmp, n in zip(self.writers, self.tmp, self.names):
            w.release()
            if keep:
                os.replace(tmp, self.folder / f"{n}.mp4")
            elif os.path.exists(tmp):
                os.remove(tmp)


def simulate_avatar(av: Avatar, motion: Motion, material: Material, stepper_name: str = "classical",
                    frames: int | None = None, fps: float = 30.0, stepper=None, progress: bool = False,
                    layers: AvatarLayers | None = None) -> dict:
    """Body by LBS and clothing by ``stepper_name`` (or a configured ``stepper``) through
    ``motion``. Returns {'setup', 'rollout', 'body_x' (T,V,3), 'cloth_x' (T,Nc,3) m,
    'poses' (T,J,3) rad, 'body_seconds', 'cloth_seconds' (per frame, list)}."""
    from pica_ti.cloth.stepper import make_stepper

    layers = layers or avatar_layers(av)
    n = frames or motion.frames
    check_motion(motion, av, f"motion '{motion.name}'")
    t0 = time.perf_counter()
    body = body_frames(layers, av, motion, min(max(n, 2), motion.frames))
    body_s = (time.perf_counter() - t0) / n  # LBS of the whole motion at once, shared out per frame
    setup = avatar_setup(av, motion, material, stepper_name, frames, fps, layers=layers, body=body)
    st = stepper or make_stepper(stepper_name, substeps=setup.substeps)
    roll = rollout(st, setup, progress=progress, desc=f"animate [{stepper_name}]")
    return {"setup": setup, "rollout": roll, "body_x": setup.body_x, "cloth_x": roll.x[CLOTHING],
            "poses": motion.rotvec[:setup.num_frames].astype(np.float64), "body_seconds": body_s,
            "cloth_seconds": list(roll.step_times)}


def animate(av: Avatar, motion: Motion, material: Material, cams: list[Camera], out, *args, **kwargs) -> dict:
    """Animate ``av`` through ``motion`` into the folder ``out`` (:func:`animate_sim`, whose
    arguments it takes); returns the metrics dict."""
    return animate_sim(av, motion, material, cams, out, *args, **kwargs)[0]


def animate_sim(av: Avatar, motion: Motion, material: Material, cams: list[Camera], out, stepper_name: str = "classical",
            frames: int | None = None, fps: float = 30.0, view_names: list[str] | None = None, background=None,
            progress: bool = True, extra_metrics: dict | None = None, start: str = "reconstruction",
            layers: AvatarLayers | None = None, renderer=None, stepper=None) -> dict:
    """Animate ``av`` through ``motion`` and write into the folder ``out`` (which must exist):
    frames/VIEW_TTTT.png, VIEW.mp4 per camera, meshes.xdmf (body and clothing per frame)
    and metrics.json (ms per frame split into body, cloth, gaussians and render; per-frame
    penetration and stretch of the clothing). Returns the metrics dict and the
    :func:`simulate_avatar` dict (trajectories). ``layers`` (default
    :func:`avatar_layers` of ``av`` from ``start``) and ``renderer`` (default ``av``: anything
    with ``gaussians_at`` and ``render_gaussians``) are what virtual try-on replaces;
    ``stepper``: a configured stepper instead of ``stepper_name``'s default (e.g. a neural
    stepper with a fine-tuned checkpoint)."""
    from pica_ti.io import atomic_write_json, write_png, write_xdmf_sequence

    out = Path(out)
    names = view_names or [f"cam{i:02d}" for i in range(len(cams))]
    sim = simulate_avatar(av, motion, material, stepper_name, frames, fps, progress=progress,
                          layers=layers or avatar_layers(av, start), stepper=stepper)
    n = len(sim["body_x"])
    (out / "frames").mkdir(parents=True, exist_ok=True)
    W, H = cams[0].width, cams[0].height
    videos = VideoWriters(out, names, fps, (W, H))
    tg, tr = [], []
    try:
        for t, imgs, _, sg, sr in render_frames(renderer or av, sim["body_x"], sim["cloth_x"], sim["poses"], cams, background,
                                                progress=progress):
            tg.append(sg)
            tr.append(sr)
            for name, img in zip(names, imgs):
                write_png(out / "frames" / f"{name}_{t:04d}.png", img)
            videos.write(imgs)
        videos.close()
    except BaseException:
        videos.close(keep=False)
        raise
    setup = sim["setup"]
    times = np.arange(n) / fps
    write_xdmf_sequence(out / "meshes.xdmf", {"body": (sim["body_x"], setup.body_faces),
                                              CLOTHING: (sim["cloth_x"], setup.models[0].faces)}, times)
    metrics = animation_metrics(sim, tg, tr, cams, stepper_name, material)
    metrics["start"] = start
    metrics.update(extra_metrics or {})
    atomic_write_json(out / "metrics.json", metrics)
    return metrics, sim


def _ms(xs) -> float | None:
    # the first frame compiles Taichi kernels (or loads them from the cache): left out when there are others
    xs = list(xs)
    if not xs:
        return None
    return 1e3 * float(np.mean(xs[1:] if len(xs) > 1 else xs))


def animation_metrics(sim: dict, gauss_s: list, render_s: list, cams: list[Camera], stepper_name: str,
                      material: Material) -> dict:
    """metrics.json of one animation: timing split (ms per frame, all cameras), clothing
    health per frame and over the sequence, sizes."""
    from dataclasses import asdict

    setup, roll = sim["setup"], sim["rollout"]
    per = roll.per_frame[CLOTHING]
    split = {"body": 1e3 * sim["body_seconds"], "cloth": _ms(sim["cloth_seconds"]), "gaussians": _ms(gauss_s),
             "render": _ms(render_s)}
    total = sum(v for v in split.values() if v is not None)
    m = setup.models[0]
    return {"frames": setup.num_frames, "fps": 1.0 / setup.dt, "stepper": stepper_name,
            "cameras": len(cams), "width": cams[0].width, "height": cams[0].height,
            "ms_per_frame": {**split, "total": total}, "frames_per_second": 1e3 / total if total > 0 else None,
            "material": asdict(material), "clothing": {"vertices": m.num_vertices, "faces": int(len(m.faces)),
                                                       "pinned": int(m.pinned.sum()),
                                                       "body_proxy_faces": None if m.body_proxy is None else
                                                       int(len(m.body_proxy))},
            **{k: v for k, v in summarise(per).items()},
            "per_frame": [{"frame": t, "penetration_fraction": d["penetration_fraction"],
                           "stretch_max": d["stretch_max"]} for t, d in enumerate(per)]}
