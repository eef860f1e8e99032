"""Synthetic subjects with ground truth: simulate a scene, rasterize it from a ring of
cameras into the subject folder format (:mod:`pica_ti.avatar.subject`), save the true meshes in gt/.

The pose and body shape a subject declares are, by default, what an estimator would give a
real capture (:mod:`pica_ti.body.estimates`: 3 degrees per tracked joint, smooth over time;
1 cm on the root; 0.05 on each phenotype value); the truth is in gt/poses.npz and
gt/body.json. Off-ring cameras (``offring``) see the person from above and below the ring,
nearer and farther, for evaluation only.

Images come from :mod:`pica_ti.avatar.raster` (triangles, solid texture, Lambertian light), never from
the Gaussian splatter that fitting uses. Frames are written one at a time, atomically, and
subject.json last, so an interrupted run resumes where it stopped.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pica_ti.cameras import Camera, ring_cameras
from pica_ti.errors import PicaError
from pica_ti.io import atomic_write_json, write_xdmf_sequence
from pica_ti.avatar.raster import ShadedMesh, shade_meshes
from pica_ti.avatar.subject import FORMAT, VERSION, camera_to_json, frame_name
from pica_ti.interrupt import StepBoundaries
from pica_ti.io import atomic_path, write_png

BACKGROUND = (0.0, 0.0, 0.0)


def holdout_indices(views: int, holdout: int) -> list[int]:
    """``holdout`` view indices spread evenly around a ring of ``views`` (never view 0)."""
    if not 0 <= holdout < views:
        raise PicaError(f"--holdout: expected 0 <= holdout < views ({views}), got {holdout}")
    if holdout == 0:
        return []
    step = views / holdout
    return sorted({int(round(1 + k * step)) % views for k in range(holdout)})


def subject_cameras(scene, views: int, size: tuple[int, int]) -> list[Camera]:
    """``views`` ring cameras at the scene's ring radius, height, target and field of view
    (a 3 m ring at 1 m looking at (0, 0.9, 0), 45 deg, when the scene declares no ring)."""
    ring = (scene.cameras or {}).get("ring") or {"radius": 3.0, "elevation": 1.0, "target": [0.0, 0.9, 0.0],
                                                 "fov": 45.0}
    return ring_cameras(views, ring["radius"], ring["elevation"], tuple(ring["target"]), size[0], size[1], ring["fov"])


#: off-ring evaluation cameras: (elevation from the target in degrees above the ring's,
#: distance as a multiple of the ring radius), cycled
OFFRING = ((20.0, 0.8), (-15.0, 1.2))


def offring_cameras(scene, count: int, views: int, size: tuple[int, int]) -> list[Camera]:
    """``count`` evaluation cameras off the ring: alternately 20 degrees above the ring's
    elevation angle at 0.8 of its distance and 15 degrees below at 1.2 of it (seen from the
    target), at azimuths halfway between ring cameras. The focal length is the ring's scaled
    by the distance factor, so the person fills the image as in the ring views (a walking
    person left the frame of a nearer camera with the ring's lens); what changes is the
    height, the perspective and the side seen."""
    import math

    from pica_ti.cameras import look_at

    ring = (scene.cameras or {}).get("ring") or {"radius": 3.0, "elevation": 1.0, "target": [0.0, 0.9, 0.0],
                                                 "fov": 45.0}
    target = np.asarray(ring["target"], np.float64)
    base = math.degrees(math.atan2(ring["elevation"] - target[1], ring["radius"]))
    K = subject_cameras(scene, 1, size)[0].K
    cams = []
    for i in range(count):
        de, fr = OFFRING[i % len(OFFRING)]
        el = math.radians(base + de)
        r = fr * math.hypot(ring["radius"], ring["elevation"] - target[1])
        az = 2 * math.pi * (i * views / max(count, 1) + 0.5) / views
        eye = target + r * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        R, t = look_at(eye, target)
        Ki = K.copy()
        Ki[0, 0] *= fr
        Ki[1, 1] *= fr
        cams.append(Camera(Ki, R, t, int(size[0]), int(size[1])))
    return cams


def _key(scene, views: int, holdout: int, size, frames: int, supersample: int, test_motions=(), extra="") -> str:
    h = hashlib.sha256(Path(scene.file).read_bytes())
    h.update(f"|{views}|{holdout}|{size}|{frames}|{supersample}|{json.dumps(scene.motion, sort_keys=True)}"
             f"|{','.join(test_motions)}{extra}".encode())
    return h.hexdigest()[:16]


def load_truth(root) -> dict | None:
    """The true pose and body of a synthetic subject folder: {'rotvec' (T,J,3) rad,
    'root_translation' (T,3) m, 'phenotype', 'topology', 'rest_body' (V,3) m or None}, or
    None when the folder has no gt/poses.npz (a capture, or a subject made before poses
    were estimated)."""
    g = Path(root) / "gt"
    if not (g / "poses.npz").is_file():
        return None
    z = np.load(g / "poses.npz")
    body = json.loads((g / "body.json").read_text()) if (g / "body.json").is_file() else {}
    rest = None
    if (g / "canonical.npz").is_file():
        rest = np.load(g / "canonical.npz")["body"]
    return {"rotvec": z["rotvec"], "root_translation": z["root_translation"], "phenotype": body.get("phenotype"),
            "topology": body.get("topology"), "rest_body": rest}


def check_test_motions(scene, names) -> list[str]:
    """``names`` as a list of procedural motion names other than the scene's own; PicaError
    naming --test-motion otherwise."""
    from pica_ti.body.motion import MOTION_NAMES

    out = []
    for n in names:
        if n not in MOTION_NAMES:
            raise PicaError(f"--test-motion: unknown motion {n!r} (expected one of {', '.join(MOTION_NAMES)})")
        if n == scene.motion.get("name"):
            raise PicaError(f"--test-motion: {n!r} is the training motion of {scene.file}; a test motion must be "
                            "one the avatar never sees")
        if n in out:
            raise PicaError(f"--test-motion: {n!r} is named twice")
        out.append(n)
    return out


def material_record(garments) -> dict:
    """gt/material.json: the true material of every garment (density kg/m^2, stretch and shear
    N/m, bending N*m, damping s, friction)."""
    from dataclasses import asdict

    return {"garments": {g.name: asdict(g.material) for g in garments},
            "units": {"density": "kg/m^2", "stretch": "N/m", "shear": "N/m", "bending": "N*m", "damping": "s",
                      "friction": "-"}}


def _render_frame(out: Path, t: int, names, cams, body_x, bf, rest_b, garments, cloth_x, garment_hue: int,
                  supersample: int) -> None:
    """Rasterize frame t from every camera and write its image, mask and label PNGs."""
    ms = [ShadedMesh(body_x[t], bf, rest_b, 0, 0)]
    for k, g in enumerate(garments):
        ms.append(ShadedMesh(cloth_x[g.name][t], g.faces, g.rest_vertices, k + 1 + garment_hue, 1))
    for n, cam in zip(names, cams):
        rgb, mask, label = shade_meshes(ms, cam, supersample, BACKGROUND)
        # labels stored no larger than the mask so that 8-bit rounding keeps label <= mask
        label = np.minimum(label, mask)
        write_png(out / "images" / n / frame_name(t), rgb)
        write_png(out / "masks" / n / frame_name(t), mask)
        write_png(out / "labels" / n / frame_name(t), label)


def make_subject(scene, out, views: int, holdout: int, size: tuple[int, int], frames: int,
                 supersample: int = 2, resume: bool = False, progress: bool = True,
                 test_motions=(), garment_hue: int = 0, pose_noise: float = 3.0, root_noise: float = 0.01,
                 shape_noise: float = 0.05, noise_seed: int = 0, offring: int = 0) -> dict:
    """Simulate ``scene`` for ``frames`` frames and write a subject folder at ``out`` with
    ``views`` cameras (``holdout`` of them held out) at ``size`` = (W, H) pixels. Returns the
    subject.json contents. With ``resume``, frames already on disk from the same settings are
    kept; otherwise an existing subject folder is an error.

    ``test_motions``: procedural motion names also simulated and rendered, from the same
    cameras and start, into ``out/test/NAME/`` (each a subject folder of its own, with gt/),
    for evaluating novel motions the fit never sees. ``garment_hue``: the first garment's
    colour in the rasterizer's palette (0 blue, 1 red, 2 green; later garments take the next
    ones), so that two subjects' garments can be told apart (virtual try-on).

    ``pose_noise`` degrees, ``root_noise`` m and ``shape_noise`` phenotype units: the error of
    the declared pose and shape (pica_ti.body.estimates, seeded by ``noise_seed``; zeros declare
    the truth). The truth goes to gt/poses.npz and gt/body.json either way. Test motions
    declare their true poses: they are driving inputs, not estimates. ``offring``: evaluation
    cameras off the ring (:func:`offring_cameras`), named offNN, held out and listed in
    subject.json's 'holdout_offring'."""
    from dataclasses import replace

    from pica_ti.sim.rollout import run_scene

    out = Path(out)
    if views < 1 or frames < 1:
        raise PicaError(f"--views and --frames must be >= 1, got {views} and {frames}")
    test_motions = check_test_motions(scene, test_motions)
    if len(scene.garments) == 0:
        raise PicaError(f"{scene.file}: a subject needs at least one garment (the clothing layer)")
    hold = holdout_indices(views, holdout)
    if offring < 0:
        raise PicaError(f"--holdout-cameras: expected a count >= 0, got {offring}")
    est = {"pose_noise_deg": float(pose_noise), "root_noise_m": float(root_noise), "shape_noise": float(shape_noise),
           "seed": int(noise_seed)}
    key = _key(scene, views, holdout, tuple(size), frames, supersample, test_motions,
               f"|{json.dumps(est, sort_keys=True)}|{offring}") + (f"-hue{garment_hue}" if garment_hue else "")
    state_file = out / ".make_subject.json"
    if out.exists() and any(out.iterdir()):
        prev = json.loads(state_file.read_text()).get("key") if state_file.is_file() else None
        if not resume:
            raise PicaError(f"{out}: exists and is not empty; pass --resume to continue an interrupted run "
                            "or choose another --out")
        if prev != key:
            raise PicaError(f"{out}: holds a subject made with other settings; --resume needs the same "
                            "scene, --views, --holdout, --size, --frames and --test-motion")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(state_file, {"key": key})
    body = scene.build_body()
    garments = scene.build_garments()
    motion = scene.build_motion(frames)
    cams = subject_cameras(scene, views, size) + offring_cameras(scene, offring, views, size)
    ring_names = [f"cam{i:02d}" for i in range(views)]
    off_names = [f"off{i:02d}" for i in range(offring)]
    names = ring_names + off_names
    gt = out / "gt"
    gt.mkdir(exist_ok=True)
    traj_file = gt / "trajectory.npz"
    if traj_file.is_file():  # a resumed run: the simulation is done already
        z = np.load(traj_file)
        body_x = z["body"]
        cloth_x = {g.name: z[g.name] for g in garments}
        sim = json.loads(str(z["metrics"]))
    else:
        res = run_scene(scene, frames=frames, progress=progress, checkpoint=out / ".sim_checkpoint.pkl")
        body_x, cloth_x = res.body, res.garments
        sim = {k: res.metrics.get(k) for k in ("stepper", "ms_per_frame", "stretch_max", "penetration_fraction_max")}
        meshes = {"body": (body_x, res.body_faces)}
        for g in garments:
            meshes[g.name] = (cloth_x[g.name], res.garment_faces[g.name])
        write_xdmf_sequence(gt / "meshes.xdmf", meshes, res.times)
        with atomic_path(traj_file, ".npz") as tmp:
            np.savez(tmp, body=body_x, metrics=json.dumps(sim), **cloth_x)
    np.savez(gt / "canonical.npz", body=body.rest_vertices.numpy(), body_faces=body.faces.numpy(),
             **{f"{g.name}": g.rest_vertices for g in garments}, **{f"{g.name}_faces": g.faces for g in garments})
    from pica_ti.body.estimates import TRACKED_BONES, CORR_S, full_phenotype, noisy_phenotype, noisy_pose

    rv_true = motion.rotvec[:frames].astype(np.float64)
    tr_true = motion.root_translation[:frames].astype(np.float64)
    rng = np.random.default_rng(noise_seed)
    rv_est, tr_est = noisy_pose(rv_true, tr_true, motion.bone_names, scene.fps, pose_noise, root_noise, rng)
    true_ph = full_phenotype(scene.body.get("phenotype"))
    est_ph = noisy_phenotype(true_ph, shape_noise, rng)
    for f, (rv, tr) in ((out / "poses.npz", (rv_est, tr_est)), (gt / "poses.npz", (rv_true, tr_true))):
        with atomic_path(f, ".npz") as tmp:
            np.savez(tmp, rotvec=rv, root_translation=tr, bone_names=np.array(motion.bone_names))
    atomic_write_json(gt / "body.json", {"phenotype": true_ph, "topology": scene.body["topology"]})
    atomic_write_json(out / "cameras.json", {n: camera_to_json(c) for n, c in zip(names, cams)})
    for kind in ("images", "masks", "labels"):
        for n in names:
            (out / kind / n).mkdir(parents=True, exist_ok=True)
    todo = [t for t in range(frames)
            if not all((out / k / n / frame_name(t)).is_file() for k in ("images", "masks", "labels") for n in names)]
    bf = body.faces.numpy()
    rest_b = body.rest_vertices.numpy()
    for stale in (out.rglob(".*.tmp*") if resume else ()):  # a temporary file of a forced (second) Ctrl-C
        stale.unlink()
    with StepBoundaries() as at_boundary:  # a Ctrl-C waits for the frame's files to be written
        for t in tqdm(todo, desc="rasterize", unit="frame", disable=not progress):
            at_boundary()
            _render_frame(out, t, names, cams, body_x, bf, rest_b, garments, cloth_x, garment_hue, supersample)
    atomic_write_json(gt / "material.json", material_record(garments))
    for name in test_motions:
        test_scene = replace(scene, motion={"name": name, "file": None, "params": {}, "speed": 1.0})
        make_subject(test_scene, out / "test" / name, views, holdout, size, frames, supersample, resume=resume,
                     progress=progress, garment_hue=garment_hue, pose_noise=0.0, root_noise=0.0, shape_noise=0.0,
                     offring=offring)
    g0 = scene.garments[0]
    meta = {"format": FORMAT, "version": VERSION, "frames": frames, "fps": scene.fps, "views": names,
            "holdout": [names[i] for i in hold] + off_names, "holdout_offring": off_names,
            "background": list(BACKGROUND),
            "motion": scene.motion.get("name") or str(scene.motion.get("file")), "test_motions": test_motions,
            "body": {"model": "anny", "topology": scene.body["topology"], "phenotype": est_ph},
            "estimates": {**est, "tracked_bones": list(TRACKED_BONES), "corr_s": CORR_S,
                          "note": "poses.npz and body.phenotype are estimates with this error; the truth is in "
                                  "gt/poses.npz and gt/body.json" if (pose_noise or root_noise or shape_noise)
                          else "poses.npz and body.phenotype are the truth"},
            "garment": {"name": g0.name, "template": g0.template, "params": g0.params, "hue": garment_hue},
            "source": {"scene": str(scene.file), "renderer": "pica_ti.avatar.raster", "supersample": supersample,
                       "simulation": sim}}
    atomic_write_json(out / "subject.json", meta)
    return meta
