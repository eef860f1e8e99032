"""What a pose and shape estimator gives a real capture, and how far it is from the truth.

A multi-view capture gets its body from a tracker (an SMPL-X or Anny fit to keypoints and
silhouettes): joint angles a few degrees off, smoothly over time, a root a centimetre off,
a body shape a little off. Synthetic subjects (``tools/make_subject.py``) draw such an
estimate from their true motion with this error model, so that the fit starts where a real
capture starts; the truth goes to ``gt/``.

Error model (defaults are ``tools/make_subject.py``'s):

* **Joints:** only the :data:`TRACKED_BONES`, the Anny bones that correspond to SMPL's body
  joints (a tracker estimates those; fingers, toes, twist and face bones stay as the motion
  has them). Each gets a rotation error exp(e_j(t)) applied on the left, R_est = exp(e) R_true.
  e_j(t) is white noise filtered by a Gaussian of ``corr_s`` seconds (a tracker's error is
  smooth over time), rescaled so that its RMS angle over the sequence is exactly ``deg``
  for every joint.
* **Root translation:** the same smooth noise, 3-D, RMS length ``root_m``.
* **Phenotype:** every Anny phenotype value of :data:`SHAPE_KEYS` (absent ones are Anny's
  default 0.5) gets independent N(0, ``shape``) noise, clipped to [0, 1].
"""
from __future__ import annotations

import numpy as np

from pica_ti.body.motion import matrix_to_rotvec, rotvec_to_matrix
from pica_ti.body.rig import PHENOTYPE_KEYS
from pica_ti.errors import PicaError

#: Anny bones a body tracker estimates: the counterparts of SMPL's pelvis, hips, knees,
#: ankles, spine (3), neck, head, collars, shoulders, elbows and wrists
TRACKED_BONES = ("root", "upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R", "foot.L", "foot.R",
                 "spine05", "spine03", "spine01", "neck01", "head", "clavicle.L", "clavicle.R",
                 "upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R", "wrist.L", "wrist.R")
#: the phenotype values an estimate perturbs and a fit corrects: all that Anny takes
SHAPE_KEYS = PHENOTYPE_KEYS
#: Anny's value for a phenotype key a description leaves out
PHENOTYPE_DEFAULT = 0.5
#: correlation time of a tracker's error, seconds
CORR_S = 0.2


def tracked_indices(bone_names) -> np.ndarray:
    """Indices (K,) into ``bone_names`` of the :data:`TRACKED_BONES` the rig has."""
    names = list(bone_names)
    return np.array([names.index(b) for b in TRACKED_BONES if b in names], np.int64)


def smooth_noise(frames: int, dims: int, rms: float, fps: float, rng: np.random.Generator,
                 corr_s: float = CORR_S) -> np.ndarray:
    """(frames, dims//3, 3) smooth noise: white Gaussian noise low-passed by a Gaussian of
    ``corr_s`` seconds, each 3-vector's RMS length over the frames rescaled to ``rms``."""
    if dims % 3:
        raise PicaError(f"smooth_noise: dims must be a multiple of 3, got {dims}")
    sig = max(corr_s * fps, 1e-6)
    pad = int(np.ceil(3 * sig))
    w = np.exp(-0.5 * (np.arange(-pad, pad + 1) / sig) ** 2)
    raw = rng.standard_normal((frames + 2 * pad, dims))
    sm = np.stack([np.convolve(raw[:, k], w, mode="valid") for k in range(dims)], 1)[:frames]
    sm = sm.reshape(frames, dims // 3, 3)
    cur = np.sqrt((sm ** 2).sum(-1).mean(0))  # per 3-vector RMS length
    return sm * (rms / np.maximum(cur, 1e-12))[None, :, None]


def noisy_pose(rotvec: np.ndarray, root_translation: np.ndarray, bone_names, fps: float, deg: float,
               root_m: float, rng: np.random.Generator, corr_s: float = CORR_S) -> tuple[np.ndarray, np.ndarray]:
    """An estimate of the true pose rotvec (T,J,3) rad and root_translation (T,3) m: the
    :data:`TRACKED_BONES` rotated by smooth errors of RMS ``deg`` degrees each, the root
    moved by a smooth error of RMS ``root_m`` m. Returns new arrays (float64)."""
    if deg < 0 or root_m < 0:
        raise PicaError(f"--pose-noise and --root-noise must be >= 0, got {deg} and {root_m}")
    rv = np.array(rotvec, np.float64)
    tr = np.array(root_translation, np.float64)
    T = rv.shape[0]
    idx = tracked_indices(bone_names)
    if deg > 0 and len(idx):
        e = smooth_noise(T, 3 * len(idx), np.radians(deg), fps, rng, corr_s)
        rv[:, idx] = matrix_to_rotvec(rotvec_to_matrix(e) @ rotvec_to_matrix(rv[:, idx]))
    if root_m > 0:
        tr = tr + smooth_noise(T, 3, root_m, fps, rng, corr_s)[:, 0]
    return rv, tr


def full_phenotype(phenotype: dict | None) -> dict:
    """Every SHAPE_KEYS value, Anny's default for the absent ones."""
    ph = dict(phenotype or {})
    return {k: float(ph.get(k, PHENOTYPE_DEFAULT)) for k in SHAPE_KEYS}


def noisy_phenotype(phenotype: dict | None, sigma: float, rng: np.random.Generator) -> dict:
    """An estimate of ``phenotype``: each of the SHAPE_KEYS plus N(0, sigma), in [0, 1]."""
    if sigma < 0:
        raise PicaError(f"--shape-noise must be >= 0, got {sigma}")
    ph = full_phenotype(phenotype)
    if sigma == 0:
        return ph
    return {k: float(np.clip(v + sigma * rng.standard_normal(), 0.0, 1.0)) for k, v in ph.items()}


def rotation_error_deg(rv_a: np.ndarray, rv_b: np.ndarray) -> np.ndarray:
    """Geodesic angle (degrees) between rotations rv_a and rv_b (..., 3) rad, shape (...)."""
    Ra, Rb = rotvec_to_matrix(rv_a), rotvec_to_matrix(rv_b)
    c = (np.trace(np.swapaxes(Ra, -1, -2) @ Rb, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def pose_error(rotvec: np.ndarray, root_translation: np.ndarray, rotvec_gt: np.ndarray,
               root_gt: np.ndarray, bone_names) -> dict:
    """The error of a pose (T,J,3)/(T,3) against the truth: mean angle over frames and
    TRACKED_BONES (deg), its RMS, and the mean root translation error (mm)."""
    idx = tracked_indices(bone_names)
    ang = rotation_error_deg(np.asarray(rotvec)[:, idx], np.asarray(rotvec_gt)[:, idx])
    root = 1e3 * np.linalg.norm(np.asarray(root_translation) - np.asarray(root_gt), axis=-1)
    return {"joint_deg_mean": float(ang.mean()), "joint_deg_rms": float(np.sqrt((ang ** 2).mean())),
            "root_mm_mean": float(root.mean()), "joints": len(idx)}


def posed_error_mm(body, rotvec: np.ndarray, root_translation: np.ndarray, rotvec_gt: np.ndarray,
                   root_gt: np.ndarray) -> dict:
    """How far a pose (T,J,3) rad, (T,3) m puts the true ``body`` (a BodyModel) from where the
    true pose puts it, in mm: 'joint_mm' the mean distance of the TRACKED_BONES' joints
    (MPJPE, the field's pose measure), 'joint_root_aligned_mm' the same with both skeletons'
    root joints made to coincide, 'vertex_mm' the mean distance of the skinned vertices.
    Joint distances miss what turns no tracked joint (a bone's twist, the end bones: wrists,
    head, feet); the vertex distance does not."""
    import torch

    from pica_ti.body.rig import linear_blend_skinning

    idx = tracked_indices(body.bone_names)
    h = body.bone_heads.double()

    def pose(rv, tr):
        G = body.transforms(torch.as_tensor(np.asarray(rv)).double(), torch.as_tensor(np.asarray(tr)).double())
        j = (G[..., :3, :3] @ h[None, :, :, None])[..., 0] + G[..., :3, 3]
        v = linear_blend_skinning(body.rest_vertices.double(), body.weights.double(), G)
        return j.numpy(), v.numpy()

    ja, va = pose(rotvec, root_translation)
    jb, vb = pose(rotvec_gt, root_gt)
    d = np.linalg.norm(ja - jb, axis=-1)[:, idx]
    dr = np.linalg.norm((ja - ja[:, :1]) - (jb - jb[:, :1]), axis=-1)[:, idx]
    return {"joint_mm": 1e3 * float(d.mean()), "joint_root_aligned_mm": 1e3 * float(dr.mean()),
            "vertex_mm": 1e3 * float(np.linalg.norm(va - vb, axis=-1).mean())}
