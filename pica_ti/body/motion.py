"""Body motions: per-frame bone rotations and root translation for the Anny rig.

Conventions (shared with the rest of pica_ti):

* metres, seconds, radians; y up, the body faces +z, +x is the body's LEFT side
  (bones ending in ``.L`` sit at +x);
* a pose is, per bone j, a rotation vector ``rotvec[j]`` (axis * angle) EXPRESSED IN
  THE REST WORLD AXES and applied about that bone's rest head; forward kinematics
  composes parent-then-child, ``G_j = G_parent . T(h_j) R_j T(-h_j)``, and
  ``root_translation`` is added to every vertex;
* the rest pose is Anny's A-pose.

Sign cheat-sheet (rest-world x axis): forward leg swing (``upperleg01``) and forward
arm swing (``upperarm01``) are NEGATIVE about x; knee flexion (``lowerleg01``) is
POSITIVE about x; elbow flexion (``lowerarm01``) is NEGATIVE about x; forward lean of
the spine is POSITIVE about x; toes-up at the ankle (``foot``) is NEGATIVE about x.
Arm abduction (lifting the arm out) is +z for ``.L`` and -z for ``.R``. Rotating
``root`` about +y spins the whole body.

Every generated motion starts exactly at the rest pose with zero velocity and ramps
in with a quintic smoothstep over ``ramp`` seconds (C2 ramp; motions are at least C1
everywhere). ``speed`` scales time uniformly: ``make_motion(n, f, speed=k)`` at time
t equals ``make_motion(n, ...)`` at time ``k*t`` (cadences, ramp, forward speed and
spin rate all scale by k; accelerations by k**2).
"""

from __future__ import annotations

import math
import numbers
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from pica_ti.constants import GRAVITY  # noqa: F401  (the unit of peak_accel_g; re-exported)
from pica_ti.errors import MotionError

__all__ = [
    "ANNY_BONE_NAMES",
    "MOTION_NAMES",
    "ROTATION_LIMIT",
    "GRAVITY",
    "Motion",
    "make_motion",
    "motion_params",
    "STATIC_POSES",
    "static_pose",
    "rotvec_to_matrix",
    "matrix_to_rotvec",
]

#: The 104 bones of the Anny (MakeHuman) rig, in rig order (index = position).
ANNY_BONE_NAMES: list[str] = [
    'root', 'pelvis.L', 'upperleg01.L', 'upperleg02.L', 'lowerleg01.L', 'lowerleg02.L',
    'foot.L', 'toe1-1.L', 'toe1-2.L', 'toe2-1.L', 'toe2-2.L', 'toe2-3.L', 'toe3-1.L',
    'toe3-2.L', 'toe3-3.L', 'toe4-1.L', 'toe4-2.L', 'toe4-3.L', 'toe5-1.L', 'toe5-2.L',
    'toe5-3.L', 'pelvis.R', 'upperleg01.R', 'upperleg02.R', 'lowerleg01.R',
    'lowerleg02.R', 'foot.R', 'toe1-1.R', 'toe1-2.R', 'toe2-1.R', 'toe2-2.R',
    'toe2-3.R', 'toe3-1.R', 'toe3-2.R', 'toe3-3.R', 'toe4-1.R', 'toe4-2.R', 'toe4-3.R',
    'toe5-1.R', 'toe5-2.R', 'toe5-3.R', 'spine05', 'spine04', 'spine03', 'spine02',
    'spine01', 'clavicle.L', 'shoulder01.L', 'upperarm01.L', 'upperarm02.L',
    'lowerarm01.L', 'lowerarm02.L', 'wrist.L', 'finger1-1.L', 'finger1-2.L',
    'finger1-3.L', 'metacarpal1.L', 'finger2-1.L', 'finger2-2.L', 'finger2-3.L',
    'metacarpal2.L', 'finger3-1.L', 'finger3-2.L', 'finger3-3.L', 'metacarpal3.L',
    'finger4-1.L', 'finger4-2.L', 'finger4-3.L', 'metacarpal4.L', 'finger5-1.L',
    'finger5-2.L', 'finger5-3.L', 'clavicle.R', 'shoulder01.R', 'upperarm01.R',
    'upperarm02.R', 'lowerarm01.R', 'lowerarm02.R', 'wrist.R', 'finger1-1.R',
    'finger1-2.R', 'finger1-3.R', 'metacarpal1.R', 'finger2-1.R', 'finger2-2.R',
    'finger2-3.R', 'metacarpal2.R', 'finger3-1.R', 'finger3-2.R', 'finger3-3.R',
    'metacarpal3.R', 'finger4-1.R', 'finger4-2.R', 'finger4-3.R', 'metacarpal4.R',
    'finger5-1.R', 'finger5-2.R', 'finger5-3.R', 'neck01', 'neck02', 'neck03', 'head',
    'eye.L', 'eye.R',
]

MOTION_NAMES: tuple[str, ...] = ("rest", "walk", "run", "spin", "jump", "arm_swing", "squat")

#: Largest rotation angle (rad) a generated motion gives any bone other than ``root``.
ROTATION_LIMIT: float = 2.5


_REQUIRED_FIELDS = ("bone_names", "rotvec", "root_translation", "fps")


# --------------------------------------------------------------------------------------
# rotation helpers
# --------------------------------------------------------------------------------------

def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) [rad, axis*angle] -> rotation matrices (..., 3, 3), float64.

    The numpy face of :func:`pica_ti.body.rig.rotvec_to_matrix` (Rodrigues' formula, one
    implementation for skinning and motions)."""
    import torch

    from pica_ti.body.rig import rotvec_to_matrix as rodrigues

    r = np.asarray(rotvec, dtype=np.float64)
    if r.shape[-1:] != (3,):
        raise MotionError(f"rotvec_to_matrix: expected shape (..., 3), got {r.shape}")
    return rodrigues(torch.from_numpy(np.ascontiguousarray(r))).numpy()


def matrix_to_rotvec(matrix: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> rotation vectors (..., 3) [rad], angle in [0, pi], float64.

    Uses the skew part for angles below 120 degrees and the symmetric part (robust
    near pi) above.
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise MotionError(f"matrix_to_rotvec: expected shape (..., 3, 3), got {m.shape}")
    v = 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2],
                        m[..., 0, 2] - m[..., 2, 0],
                        m[..., 1, 0] - m[..., 0, 1]], -1)          # sin(th) * axis
    c = np.clip(0.5 * (np.trace(m, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    s = np.linalg.norm(v, axis=-1)
    th = np.arctan2(s, c)
    # branch 1: skew part (th / sin th) * v
    s_safe = np.where(s < 1e-12, 1.0, s)
    fac = np.where(s < 1e-6, 1.0 + th * th / 6.0, th / s_safe)
    rv1 = v * fac[..., None]
    # branch 2 (c < -0.5): axis from the symmetric part, aa^T = (S - c I) / (1 - c)
    sym = 0.5 * (m + np.swapaxes(m, -1, -2))
    one_m_c = np.maximum(1.0 - c, 1e-12)[..., None, None]
    aat = (sym - c[..., None, None] * np.eye(3)) / one_m_c
    diag = np.diagonal(aat, axis1=-2, axis2=-1)
    i = np.argmax(diag, axis=-1)
    col = np.take_along_axis(aat, i[..., None, None].repeat(3, -1), axis=-1)[..., 0]
    nrm = np.linalg.norm(col, axis=-1, keepdims=True)
    axis = col / np.maximum(nrm, 1e-12)
    sign = np.where(np.sum(axis * v, axis=-1) < 0.0, -1.0, 1.0)
    rv2 = axis * (sign * th)[..., None]
    return np.where((c < -0.5)[..., None], rv2, rv1)


def _slerp_rotvec(r0: np.ndarray, r1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Geodesic interpolation R0 exp(alpha log(R0^T R1)); r0, r1 (..., 3), alpha (...)."""
    m0 = rotvec_to_matrix(r0)
    m1 = rotvec_to_matrix(r1)
    rel = matrix_to_rotvec(np.swapaxes(m0, -1, -2) @ m1)
    step = rotvec_to_matrix(rel * np.asarray(alpha, dtype=np.float64)[..., None])
    return matrix_to_rotvec(m0 @ step)


# --------------------------------------------------------------------------------------
# Motion
# --------------------------------------------------------------------------------------

@dataclass(eq=False)
class Motion:
    """A body motion: T frames of J bone rotations plus a root translation.

    Fields:
      bone_names:        J bone names (the rig order the rotations refer to).
      rotvec:            (T, J, 3) float32, radians, axis*angle in the REST WORLD axes,
                         applied about each bone's rest head (see module docstring).
      root_translation:  (T, 3) float32, metres, added to every vertex.
      fps:               frames per second (> 0).
      name:              free-form label.
    Arrays are converted to contiguous float32 on construction; ``validate`` is run.
    """

    bone_names: list[str]
    rotvec: np.ndarray
    root_translation: np.ndarray
    fps: float
    name: str = "custom"

    def __post_init__(self) -> None:
        where = f"Motion '{self.name}'"
        try:
            self.bone_names = [str(b) for b in self.bone_names]
        except TypeError as exc:
            raise MotionError(f"{where}: bone_names must be a list of strings ({exc})") from None
        for field in ("rotvec", "root_translation"):
            try:
                arr = np.ascontiguousarray(getattr(self, field), dtype=np.float32)
            except (TypeError, ValueError) as exc:
                raise MotionError(f"{where}: field '{field}' is not a numeric array ({exc})") from None
            setattr(self, field, arr)
        try:
            self.fps = float(self.fps)
        except (TypeError, ValueError):
            raise MotionError(f"{where}: field 'fps' must be a number, got {self.fps!r}") from None
        self.validate(where)

    @property
    def frames(self) -> int:
        """Number of frames T."""
        return int(self.rotvec.shape[0])

    @property
    def duration(self) -> float:
        """Duration in seconds, (T - 1) / fps (0 for a single frame)."""
        return (self.frames - 1) / self.fps

    def validate(self, where: str) -> None:
        """Check shapes (T,J,3)/(T,3), T >= 1, finite values, fps > 0, J == len(bone_names).

        ``where`` (e.g. a file name) starts every error message. Raises MotionError.
        """
        _check_fields(self.bone_names, self.rotvec, self.root_translation, self.fps,
                      self.name, where)

    def rotation_matrices(self) -> np.ndarray:
        """Per-frame, per-bone rotation matrices, (T, J, 3, 3) float32 (rest-world axes)."""
        return rotvec_to_matrix(self.rotvec).astype(np.float32)

    def resampled(self, fps: float) -> "Motion":
        """The same motion sampled at ``fps`` frames per second.

        Frame k of the result is at time k/fps, for k = 0 .. floor(duration*fps); the
        duration is kept up to one new frame. Root translation is interpolated
        linearly; each bone's rotation by slerp (geodesic interpolation between the
        two neighbouring source frames, exact for rotation about a fixed axis at
        constant rate, and correct across rotation-vector wrap-around at pi).
        """
        fps = _check_positive_number(fps, "fps", f"Motion '{self.name}'.resampled")
        if fps == self.fps:
            return Motion(list(self.bone_names), self.rotvec.copy(),
                          self.root_translation.copy(), self.fps, self.name)
        n_new = int(math.floor(self.duration * fps + 1e-6)) + 1
        u = np.arange(n_new, dtype=np.float64) * (self.fps / fps)   # source frame coordinate
        i0 = np.clip(np.floor(u).astype(np.int64), 0, self.frames - 1)
        i1 = np.minimum(i0 + 1, self.frames - 1)
        alpha = np.where(i1 > i0, u - i0, 0.0)
        r0 = self.rotvec[i0].astype(np.float64)
        r1 = self.rotvec[i1].astype(np.float64)
        a_b = np.broadcast_to(alpha[:, None], r0.shape[:2])
        rv = _slerp_rotvec(r0, r1, a_b)
        t0 = self.root_translation[i0].astype(np.float64)
        t1 = self.root_translation[i1].astype(np.float64)
        tr = t0 + (t1 - t0) * alpha[:, None]
        return Motion(list(self.bone_names), rv.astype(np.float32), tr.astype(np.float32),
                      fps, self.name)

    def save(self, path) -> None:
        """Write an .npz (fields bone_names, rotvec, root_translation, fps, name) atomically.

        The data go to a temporary file in the destination folder, then os.replace.
        The file is written exactly at ``path`` (no '.npz' is appended).
        """
        path = Path(path)
        self.validate(f"Motion '{self.name}' (saving to {path})")
        folder = path.parent if str(path.parent) else Path(".")
        if not folder.is_dir():
            raise MotionError(f"motion file {path}: folder {folder} does not exist")
        from pica_ti.io import atomic_path

        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f,
                     bone_names=np.array(self.bone_names, dtype=np.str_),
                     rotvec=self.rotvec.astype(np.float32),
                     root_translation=self.root_translation.astype(np.float32),
                     fps=np.array(float(self.fps), dtype=np.float64),
                     name=np.array(str(self.name), dtype=np.str_))

    @staticmethod
    def load(path, expected_bone_names: list[str] | None = None) -> "Motion":
        """Read and validate a motion .npz written by ``save`` (or by hand).

        Required fields: bone_names (J strings), rotvec (T, J, 3), root_translation
        (T, 3), fps (scalar > 0); optional: name. If ``expected_bone_names`` is given
        the file's names must equal it (same count, same order). Raises MotionError
        naming the file and the field / index at fault.
        """
        path = Path(path)
        where = f"motion file {path}"
        if not path.is_file():
            raise MotionError(f"{where}: file does not exist")
        try:
            with np.load(path, allow_pickle=False) as data:
                present = set(data.files)
                missing = [f for f in _REQUIRED_FIELDS if f not in present]
                if missing:
                    raise MotionError(
                        f"{where}: missing field(s) {', '.join(repr(m) for m in missing)}; "
                        f"expected fields {', '.join(_REQUIRED_FIELDS)} (and optional 'name'); "
                        f"found {sorted(present)}")
                fields = {}
                for f in list(_REQUIRED_FIELDS) + (["name"] if "name" in present else []):
                    try:
                        fields[f] = data[f]
                    except ValueError as exc:
                        raise MotionError(
                            f"{where}: field '{f}' cannot be read without pickle "
                            f"(store plain strings / numbers): {exc}") from None
        except MotionError:
            raise
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise MotionError(f"{where}: not a readable .npz archive ({exc})") from None

        names = fields["bone_names"]
        if names.ndim != 1 or names.dtype.kind not in "US":
            raise MotionError(f"{where}: field 'bone_names' must be a 1-D array of strings, "
                              f"got dtype {names.dtype} shape {names.shape}")
        bone_names = [str(b) for b in names.tolist()]
        arrays = {}
        for f in ("rotvec", "root_translation"):
            a = fields[f]
            if a.dtype.kind not in "fiu":
                raise MotionError(f"{where}: field '{f}' must be numeric, got dtype {a.dtype}")
            arrays[f] = a
        fps_a = fields["fps"]
        if fps_a.size != 1 or fps_a.dtype.kind not in "fiu":
            raise MotionError(f"{where}: field 'fps' must be a single number, "
                              f"got dtype {fps_a.dtype} shape {fps_a.shape}")
        fps = float(fps_a.reshape(()))
        name = "custom"
        if "name" in fields:
            n = fields["name"]
            if n.size != 1 or n.dtype.kind not in "US":
                raise MotionError(f"{where}: field 'name' must be a single string, "
                                  f"got dtype {n.dtype} shape {n.shape}")
            name = str(n.reshape(()))
        _check_fields(bone_names, arrays["rotvec"], arrays["root_translation"], fps, name, where)
        if expected_bone_names is not None:
            _check_same_bones(bone_names, list(expected_bone_names), where)
        return Motion(bone_names, arrays["rotvec"], arrays["root_translation"], fps, name)


def _check_same_bones(got: list[str], expected: list[str], where: str) -> None:
    """Raise MotionError if ``got`` differs from ``expected`` (count, then first index)."""
    if got == expected:
        return
    n = min(len(got), len(expected))
    idx = next((i for i in range(n) if got[i] != expected[i]), n)
    g = repr(got[idx]) if idx < len(got) else "(none)"
    e = repr(expected[idx]) if idx < len(expected) else "(none)"
    raise MotionError(
        f"{where}: bone names do not match the body: the motion has {len(got)} bones, "
        f"the body has {len(expected)}; first mismatch at index {idx}: "
        f"motion {g} vs body {e}")


def _check_fields(bone_names, rotvec, root_translation, fps, name, where: str) -> None:
    if not isinstance(bone_names, (list, tuple)) or not all(isinstance(b, str) for b in bone_names):
        raise MotionError(f"{where}: field 'bone_names' must be a list of strings")
    if len(bone_names) == 0:
        raise MotionError(f"{where}: field 'bone_names' is empty; expected J >= 1 names")
    seen: dict[str, int] = {}
    for i, b in enumerate(bone_names):
        if b in seen:
            raise MotionError(f"{where}: field 'bone_names' has duplicate name {b!r} "
                              f"at indices {seen[b]} and {i}")
        seen[b] = i
    rotvec = np.asarray(rotvec)
    root_translation = np.asarray(root_translation)
    if rotvec.ndim != 3 or rotvec.shape[2] != 3:
        raise MotionError(f"{where}: field 'rotvec' has shape {rotvec.shape}; expected (T, J, 3)")
    t, j = rotvec.shape[:2]
    if t < 1:
        raise MotionError(f"{where}: field 'rotvec' has T={t} frames; expected T >= 1")
    if j != len(bone_names):
        raise MotionError(f"{where}: field 'rotvec' has J={j} bones but 'bone_names' has "
                          f"{len(bone_names)}; expected them equal")
    if root_translation.shape != (t, 3):
        raise MotionError(f"{where}: field 'root_translation' has shape {root_translation.shape}; "
                          f"expected (T, 3) = ({t}, 3)")
    for field, a in (("rotvec", rotvec), ("root_translation", root_translation)):
        bad = ~np.isfinite(a)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise MotionError(f"{where}: field '{field}' has a non-finite value {a[idx]} at index "
                              f"{idx} (frame {idx[0]}); expected finite numbers")
    if not isinstance(fps, numbers.Real) or not math.isfinite(float(fps)) or float(fps) <= 0:
        raise MotionError(f"{where}: field 'fps' is {fps!r}; expected a finite number > 0")
    if not isinstance(name, str):
        raise MotionError(f"{where}: field 'name' must be a string, got {type(name).__name__}")


def _check_positive_number(x, what: str, where: str) -> float:
    if isinstance(x, bool) or not isinstance(x, numbers.Real) or not math.isfinite(float(x)) \
            or float(x) <= 0:
        raise MotionError(f"{where}: {what} is {x!r}; expected a finite number > 0")
    return float(x)


# --------------------------------------------------------------------------------------
# parameters
# --------------------------------------------------------------------------------------

# name -> {param: (default, lo, hi, doc)}; bounds inclusive; default None = "not set".
_RAMP = (0.5, 1e-3, 10.0, "s (of scaled time) for the quintic blend from rest")
_PARAMS: dict[str, dict[str, tuple]] = {
    "rest": {"ramp": _RAMP},
    "walk": {
        "steps_per_second": (1.8, 0.05, 5.0, "steps/s (a stride is two steps)"),
        "hip_amplitude": (0.35, 0.0, 1.2, "rad, thigh swing amplitude about x"),
        "knee_amplitude": (0.65, 0.0, 2.0, "rad, peak knee flexion in swing"),
        "arm_amplitude": (0.3, 0.0, 1.2, "rad, counter arm swing amplitude about x"),
        "elbow_bend": (0.15, 0.0, 1.5, "rad, mean elbow flexion"),
        "bob": (0.02, 0.0, 0.2, "m, pelvis vertical bob (down at double support)"),
        "twist": (0.05, 0.0, 0.5, "rad, pelvis yaw amplitude (spine counter-twists)"),
        "forward_speed": (1.0, 0.0, 5.0, "m/s along +z; 0 = walk in place"),
        "ramp": _RAMP,
    },
    "run": {
        "steps_per_second": (2.8, 0.05, 6.0, "steps/s"),
        "hip_amplitude": (0.55, 0.0, 1.2, "rad, thigh swing amplitude about x"),
        "hip_flex": (0.15, 0.0, 0.8, "rad, mean forward thigh flexion"),
        "knee_amplitude": (1.2, 0.0, 2.0, "rad, extra knee flexion in swing"),
        "knee_stance": (0.25, 0.0, 0.8, "rad, knee flexion at stance"),
        "arm_amplitude": (0.5, 0.0, 1.2, "rad, counter arm swing amplitude about x"),
        "elbow_bend": (1.2, 0.0, 2.0, "rad, constant elbow flexion"),
        "arm_tuck": (0.25, 0.0, 0.8, "rad, arms brought in from the A-pose"),
        "lean": (0.2, 0.0, 0.8, "rad, forward lean of the spine (spine05)"),
        "bob": (0.05, 0.0, 0.3, "m, vertical bob (up in flight)"),
        "twist": (0.08, 0.0, 0.5, "rad, pelvis yaw amplitude"),
        "forward_speed": (3.0, 0.0, 10.0, "m/s along +z; 0 = run in place"),
        "ramp": _RAMP,
    },
    "spin": {
        "rate": (1.0, -10.0, 10.0, "rev/s about +y after the ramp (negative = clockwise from above)"),
        "arm_lift": (0.3, 0.0, 1.2, "rad, arm abduction at full spin rate (scales with angular speed)"),
        "ramp": _RAMP,
    },
    "jump": {
        "height": (0.15, 0.01, 1.0, "m, flight apex above standing height"),
        "period": (0.7, 0.1, 10.0, "s, one jump cycle (contact + flight); exclusive with peak_accel_g"),
        "peak_accel_g": (None, 1.0, 30.0, "g, if given: peak vertical root acceleration (sets the period)"),
        "thigh_length": (0.42, 0.1, 1.0, "m, hip-to-knee length used for the crouch angles"),
        "shin_length": (0.42, 0.1, 1.0, "m, knee-to-ankle length used for the crouch angles"),
        "arm_swing": (0.4, 0.0, 1.5, "rad, arms swing back at the bottom of the crouch"),
        "lean": (0.3, 0.0, 1.0, "spine forward lean as a fraction of the hip angle"),
        "ramp": (0.5, 1e-3, 10.0, "s, minimum time from rest to the first crouch bottom"),
    },
    "arm_swing": {
        "amplitude": (1.0, 0.0, 2.0, "rad, forward/back swing amplitude about x"),
        "frequency": (0.8, 0.01, 5.0, "Hz, swing cycles per second"),
        "inward": (0.5, 0.0, 1.2, "rad, adduction towards/across the body front at the forward extreme"),
        "elbow_bend": (0.3, 0.0, 1.5, "rad, elbow flexion at the forward extreme"),
        "phase_offset": (0.0, -math.pi, math.pi, "rad, phase of the right arm relative to the left"),
        "ramp": _RAMP,
    },
    "squat": {
        "depth": (0.25, 0.0, 0.6, "m, pelvis drop at the bottom"),
        "period": (2.5, 0.2, 20.0, "s, one squat (down and up)"),
        "thigh_length": (0.42, 0.1, 1.0, "m, hip-to-knee length"),
        "shin_length": (0.42, 0.1, 1.0, "m, knee-to-ankle length"),
        "arm_raise": (0.8, 0.0, 1.8, "rad, arms raised forward at the bottom"),
        "lean": (0.3, 0.0, 1.0, "spine forward lean as a fraction of the hip angle"),
        "ramp": _RAMP,
    },
}

_REQUIRED_BONES: dict[str, tuple[str, ...]] = {
    "rest": (),
    "walk": ("root", "upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R", "foot.L",
             "foot.R", "upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R", "spine03"),
    "run": ("root", "upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R", "foot.L",
            "foot.R", "upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R", "spine03",
            "spine05"),
    "spin": ("root", "upperarm01.L", "upperarm01.R"),
    "jump": ("upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R", "foot.L", "foot.R",
             "upperarm01.L", "upperarm01.R", "spine05"),
    "arm_swing": ("upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R"),
    "squat": ("upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R", "foot.L", "foot.R",
              "upperarm01.L", "upperarm01.R", "spine05"),
}


#: poses a garment may be authored in (``pose:`` of a scene's mesh garment)
STATIC_POSES: tuple[str, ...] = ("rest", "tpose")


def static_pose(name: str, bone_names, bone_heads) -> np.ndarray:
    """Rotation vectors (J,3) rad of a named static pose for a rig with ``bone_names`` (J,)
    and rest joint positions ``bone_heads`` (J,3) m: "rest" (all zero) or "tpose" (both
    upper arms abducted about z until the upper arm, head of upperarm01 to head of
    lowerarm01, is horizontal). MotionError for another name or a rig without arms."""
    if name not in STATIC_POSES:
        raise MotionError(f"pose: unknown pose {name!r} (expected one of {', '.join(STATIC_POSES)})")
    names = list(bone_names)
    heads = np.asarray(bone_heads, np.float64)
    rot = np.zeros((len(names), 3))
    if name == "tpose":
        for side, sign in (("L", 1.0), ("R", -1.0)):
            try:
                i, j = names.index(f"upperarm01.{side}"), names.index(f"lowerarm01.{side}")
            except ValueError:
                raise MotionError(f"pose: tpose needs the bones upperarm01.{side} and lowerarm01.{side}") from None
            d = heads[j] - heads[i]
            # abduction is +z for .L and -z for .R (module docstring); the angle below horizontal
            rot[i, 2] = sign * math.atan2(-d[1], abs(d[0]))
    return rot


def motion_params(name: str) -> dict[str, tuple]:
    """Parameters of motion ``name``: {param: (default, lo, hi, doc)} (bounds inclusive)."""
    if name not in _PARAMS:
        raise MotionError(f"unknown motion {name!r}; known motions: {', '.join(MOTION_NAMES)}")
    return dict(_PARAMS[name])


def _resolve_params(name: str, params: dict) -> tuple[dict, set]:
    spec = _PARAMS[name]
    unknown = [k for k in params if k not in spec]
    if unknown:
        raise MotionError(f"motion {name!r}: unknown parameter(s) {', '.join(map(repr, unknown))}; "
                          f"allowed: {', '.join(spec)}")
    out, given = {}, set()
    for k, (default, lo, hi, doc) in spec.items():
        if k in params and params[k] is not None:
            v = params[k]
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(float(v)):
                raise MotionError(f"motion {name!r}: parameter {k!r} is {v!r}; expected a finite "
                                  f"number in [{lo}, {hi}] ({doc})")
            v = float(v)
            if not lo <= v <= hi:
                raise MotionError(f"motion {name!r}: parameter {k!r} = {v} is out of range; "
                                  f"expected [{lo}, {hi}] ({doc})")
            out[k] = v
            given.add(k)
        else:
            out[k] = default
    return out, given


# --------------------------------------------------------------------------------------
# generators (all in scaled time s = speed * t, seconds)
# --------------------------------------------------------------------------------------

def _smoothstep(s: np.ndarray, ramp: float) -> np.ndarray:
    """Quintic blend w(s) = 10x^3 - 15x^4 + 6x^5, x = clip(s/ramp, 0, 1)."""
    x = np.clip(s / ramp, 0.0, 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def _smoothstep_integral(s: np.ndarray, ramp: float) -> np.ndarray:
    """Integral of _smoothstep from 0 to s (seconds): ramp*(x^6-3x^5+2.5x^4) then linear."""
    x = np.clip(s / ramp, 0.0, 1.0)
    return ramp * x ** 4 * (2.5 + x * (-3.0 + x)) + np.maximum(s - ramp, 0.0)


class _Pose:
    """Accumulates channel curves into (T, J, 3) rotvec and (T, 3) translation."""

    def __init__(self, frames: int, bone_names: list[str], motion: str):
        self.rv = np.zeros((frames, len(bone_names), 3))
        self.tr = np.zeros((frames, 3))
        self.index = {b: i for i, b in enumerate(bone_names)}
        missing = [b for b in _REQUIRED_BONES[motion] if b not in self.index]
        if missing:
            raise MotionError(f"motion {motion!r} needs bone(s) {', '.join(map(repr, missing))} "
                              f"which are not in bone_names ({len(bone_names)} bones)")

    def add(self, bone: str, axis: int, values) -> None:
        self.rv[:, self.index[bone], axis] += values


def _gen_rest(pose: _Pose, s: np.ndarray, p: dict, speed: float) -> None:
    """rest: all zeros (for settling cloth)."""


def _gen_gait(pose: _Pose, s: np.ndarray, p: dict, run: bool) -> None:
    w = _smoothstep(s, p["ramp"])
    phi = 2.0 * math.pi * (p["steps_per_second"] / 2.0) * s     # stride phase of the left leg
    hip_flex = p["hip_flex"] if run else 0.0
    knee_base = p["knee_stance"] if run else 0.0
    knee_shift = 0.5 if run else 0.3
    for side, ph in (("L", phi), ("R", phi + math.pi)):
        hip = -p["hip_amplitude"] * np.sin(ph) - hip_flex          # negative = forward
        knee = knee_base + p["knee_amplitude"] * (0.5 + 0.5 * np.cos(ph + knee_shift)) ** 2
        foot = -(0.4 if run else 0.5) * (hip + knee)                # partial foot levelling
        pose.add(f"upperleg01.{side}", 0, w * hip)
        pose.add(f"lowerleg01.{side}", 0, w * knee)
        pose.add(f"foot.{side}", 0, w * foot)
        # arm counter-swing: left arm goes back (+x) while the left leg goes forward
        pose.add(f"upperarm01.{side}", 0, w * p["arm_amplitude"] * np.sin(ph))
        if run:
            pose.add(f"lowerarm01.{side}", 0, -w * p["elbow_bend"])
            pose.add(f"upperarm01.{side}", 2, (-1.0 if side == "L" else 1.0) * w * p["arm_tuck"])
        else:
            pose.add(f"lowerarm01.{side}", 0, -w * p["elbow_bend"] * (1.0 - 0.5 * np.sin(ph)))
    # pelvis yaw puts the forward leg's hip forward; the chest counter-rotates
    pose.add("root", 1, -w * p["twist"] * np.sin(phi))
    pose.add("spine03", 1, w * p["twist"] * np.sin(phi))
    if run:
        pose.add("spine05", 0, w * p["lean"])
        pose.tr[:, 1] = w * p["bob"] * (0.5 - 0.5 * np.cos(2.0 * phi))
    else:
        pose.tr[:, 1] = -w * p["bob"] * (0.5 - 0.5 * np.cos(2.0 * phi))
    pose.tr[:, 2] = p["forward_speed"] * _smoothstep_integral(s, p["ramp"])


def _gen_walk(pose: _Pose, s: np.ndarray, p: dict, speed: float) -> None:
    _gen_gait(pose, s, p, run=False)


def _gen_run(pose: _Pose, s: np.ndarray, p: dict, speed: float) -> None:
    _gen_gait(pose, s, p, run=True)


def _gen_spin(pose: _Pose, s: np.ndarray, p: dict, speed: float) -> None:
    w = _smoothstep(s, p["ramp"])
    theta = 2.0 * math.pi * p["rate"] * _smoothstep_integral(s, p["ramp"])
    wrapped = np.mod(theta + math.pi, 2.0 * math.pi) - math.pi        # rotvec angle in [-pi, pi)
    pose.add("root", 1, wrapped)
    lift = p["arm_lift"] * w
    pose.add("upperarm01.L", 2, lift)
    pose.add("upperarm01.R", 2, -lift)


def _jump_design(p: dict, given: set, speed: float) -> dict:
    """Jump cycle constants in scaled time (see _gen_jump)."""
    g = GRAVITY
    h = p["height"]
    v0 = math.sqrt(2.0 * g * h)              # take-off speed
    t_flight = 2.0 * v0 / g
    if p["peak_accel_g"] is not None:
        if "period" in given:
            raise MotionError("motion 'jump': give either parameter 'period' or 'peak_accel_g', "
                              "not both (peak_accel_g determines the period)")
        a_peak = p["peak_accel_g"] * g / speed ** 2          # scaled-time target
        if a_peak <= g * 1.0001:
            raise MotionError(f"motion 'jump': parameter 'peak_accel_g' = {p['peak_accel_g']} is too "
                              f"small; expected > speed**2 = {speed ** 2:.4g} (the flight phase "
                              f"alone has speed**2 g)")
        t_contact = 4.0 * v0 / (a_peak - g)
        period = t_contact + t_flight
    else:
        period = p["period"]
        t_contact = period - t_flight
        if t_contact <= 0.02 * period:
            raise MotionError(f"motion 'jump': parameter 'period' = {period} s is too short for "
                              f"height {h} m (flight alone takes {t_flight:.3f} s); expected "
                              f"period > {t_flight / 0.98:.3f} s")
        a_peak = g + 4.0 * v0 / t_contact
    k = a_peak + g
    depth = (v0 * t_contact / 2.0 + g * t_contact ** 2 / 8.0
             - k * t_contact ** 2 * (1.0 / 16.0 - 1.0 / (4.0 * math.pi ** 2)))
    leg = p["thigh_length"] + p["shin_length"]
    if depth >= 0.9 * leg:
        raise MotionError(f"motion 'jump': the crouch would be {depth:.3f} m deep, more than 0.9 * "
                          f"(thigh_length + shin_length) = {0.9 * leg:.3f} m; use a larger "
                          f"'peak_accel_g', a shorter 'period' or a smaller 'height'")
    bend = math.acos(1.0 - depth / leg)
    t_fast = math.sqrt(12.0 * depth / a_peak)
    hold = max(p["ramp"] - t_fast, 0.0)
    return dict(v0=v0, t_flight=t_flight, t_contact=t_contact, period=period, a_peak=a_peak,
                k=k, depth=depth, bend=bend, t_fast=t_fast, hold=hold)


def _gen_jump(pose: _Pose, s: np.ndarray, p: dict, speed: float, given: set = frozenset()) -> None:
    d = _jump_design(p, given, speed)
    g, v0, tc, period, k = GRAVITY, d["v0"], d["t_contact"], d["period"], d["k"]
    depth, bmax, t_fast, hold = d["depth"], d["bend"], d["t_fast"], d["hold"]
    y = np.zeros_like(s)
    bend = np.zeros_like(s)
    # preparation: quartic crouch from rest to (y=-depth, v=0, a=a_peak) = contact centre
    prep = (s >= hold) & (s < hold + t_fast)
    x = (s[prep] - hold) / t_fast
    frac = x ** 3 * (4.0 - 3.0 * x)               # 0 -> 1, zero slope at both ends
    y[prep] = -depth * frac
    bend[prep] = bmax * frac
    # periodic part: contact (a = -g + k sin^2(pi tau/tc)) then ballistic flight
    cyc = s >= hold + t_fast
    c = np.mod(s[cyc] - (hold + t_fast) + tc / 2.0, period)
    yc = np.empty_like(c)
    bc = np.zeros_like(c)
    con = c < tc
    tau = c[con]
    yc[con] = (-v0 * tau - 0.5 * g * tau ** 2
               + k * (tau ** 2 / 4.0 + tc ** 2 * (np.cos(2.0 * math.pi * tau / tc) - 1.0)
                      / (8.0 * math.pi ** 2)))
    bc[con] = bmax * np.sin(math.pi * tau / tc) ** 2
    u = c[~con] - tc
    yc[~con] = v0 * u - 0.5 * g * u ** 2
    y[cyc] = yc
    bend[cyc] = bc
    pose.tr[:, 1] = y
    rel = bend / bmax if bmax > 0 else bend
    for side in ("L", "R"):
        pose.add(f"upperleg01.{side}", 0, -bend)
        pose.add(f"lowerleg01.{side}", 0, 2.0 * bend)
        pose.add(f"foot.{side}", 0, -bend)
        pose.add(f"upperarm01.{side}", 0, p["arm_swing"] * rel)
    pose.add("spine05", 0, p["lean"] * bend)


def _gen_arm_swing(pose: _Pose, s: np.ndarray, p: dict, speed: float) -> None:
    w = _smoothstep(s, p["ramp"])
    phi = 2.0 * math.pi * p["frequency"] * s
    for side, ph, sgn in (("L", phi, -1.0), ("R", phi + p["phase_offset"], 1.0)):
        fwd = 0.5 + 0.5 * np.sin(ph)                 # 1 at the forward extreme
        pose.add(f"upperarm01.{side}", 0, -w * p["amplitude"] * np.sin(ph))
        pose.add(f"upperarm01.{side}", 2, sgn * w * p["inward"] * fwd)
        pose.add(f"lowerarm01.{side}", 0, -w * p["elbow_bend"] * fwd)


def _gen_squat(pose: _Pose, s: np.ndarray, p: dict, speed: float) -> None:
    w = _smoothstep(s, p["ramp"])
    leg = p["thigh_length"] + p["shin_length"]
    if p["depth"] >= 0.9 * leg:
        raise MotionError(f"motion 'squat': parameter 'depth' = {p['depth']} m must be below 0.9 * "
                          f"(thigh_length + shin_length) = {0.9 * leg:.3f} m")
    amax = math.acos(1.0 - p["depth"] / leg)
    a = w * amax * np.sin(math.pi * s / p["period"]) ** 2
    rel = a / amax if amax > 0 else a
    for side in ("L", "R"):
        pose.add(f"upperleg01.{side}", 0, -a)          # thigh forward
        pose.add(f"lowerleg01.{side}", 0, 2.0 * a)     # shin tilts back by a: feet stay under hips
        pose.add(f"foot.{side}", 0, -a)                # foot flat
        pose.add(f"upperarm01.{side}", 0, -p["arm_raise"] * rel)
    pose.add("spine05", 0, p["lean"] * a)
    pose.tr[:, 1] = -leg * (1.0 - np.cos(a))


_GENERATORS: dict[str, Callable] = {
    "rest": _gen_rest, "walk": _gen_walk, "run": _gen_run, "spin": _gen_spin,
    "jump": _gen_jump, "arm_swing": _gen_arm_swing, "squat": _gen_squat,
}


def make_motion(name: str, frames: int, fps: float = 30.0, speed: float = 1.0,
                bone_names: list[str] | None = None, **params) -> Motion:
    """Generate a named procedural motion; returns Motion with rotvec (frames, J, 3) float32 [rad]
    and root_translation (frames, 3) float32 [m].

    Frame k is at time t = k / fps seconds; the motion is evaluated at scaled time
    s = speed * t (so speed=2 doubles cadence, forward speed and spin rate, halves the
    ramp). ``bone_names`` defaults to ANNY_BONE_NAMES; bones are looked up by name.
    Every motion starts exactly at rest (zero rotations and translation) with zero
    velocity. Non-root bones stay within ROTATION_LIMIT (2.5 rad).

    Parameters per motion (defaults; seconds below are scaled-time seconds;
    ``ramp`` = 0.5 s quintic blend-in for all):

    * rest: nothing moves.
    * walk: steps_per_second=1.8, hip_amplitude=0.35 rad, knee_amplitude=0.65 rad,
      arm_amplitude=0.3 rad (counter-swing), elbow_bend=0.15 rad, bob=0.02 m (down),
      twist=0.05 rad (pelvis yaw), forward_speed=1.0 m/s along +z (0 = in place; the
      velocity ramps in with the same blend).
    * run: steps_per_second=2.8, hip_amplitude=0.55, hip_flex=0.15, knee_amplitude=1.2,
      knee_stance=0.25, arm_amplitude=0.5, elbow_bend=1.2, arm_tuck=0.25, lean=0.2
      (rad), bob=0.05 m (up), twist=0.08 rad, forward_speed=3.0 m/s.
    * spin: rate=1.0 rev/s about +y (angular velocity ramps 0 -> rate), arm_lift=0.3
      rad abduction at full rate.
    * jump: height=0.15 m flight apex, period=0.7 s, or peak_accel_g (g units; sets the
      contact time so the peak vertical root acceleration is exactly that, in real
      time, including the speed**2 factor; exclusive with period). Flight is ballistic
      (-g); contact has a = -g + k sin^2 (C2), the crouch depth follows; knees/hips
      bend with squat geometry from thigh_length=0.42 m, shin_length=0.42 m;
      arm_swing=0.4 rad, lean=0.3 (fraction of hip angle). The motion holds rest for
      max(0, ramp - t_crouch), then crouches (C2) into the first contact centre.
    * arm_swing: amplitude=1.0 rad forward/back about x, frequency=0.8 Hz, inward=0.5
      rad adduction at the forward extreme (arms pass down and across the body
      front), elbow_bend=0.3 rad, phase_offset=0 rad (right vs left; 0 = together).
    * squat: depth=0.25 m pelvis drop, period=2.5 s, thigh_length=0.42 m,
      shin_length=0.42 m, arm_raise=0.8 rad, lean=0.3. Hip angle a(s) = amax sin^2;
      knee 2a, ankle -a, root y = -(thigh+shin)(1 - cos a) (feet stay planted for
      equal segment lengths).

    Raises MotionError for an unknown name, frames < 1, fps <= 0, speed <= 0, unknown
    or out-of-range parameters, and bones missing from ``bone_names``.
    """
    if name not in _GENERATORS:
        raise MotionError(f"unknown motion {name!r}; known motions: {', '.join(MOTION_NAMES)}")
    if isinstance(frames, bool) or not isinstance(frames, numbers.Integral) or int(frames) < 1:
        raise MotionError(f"motion {name!r}: frames is {frames!r}; expected an integer >= 1")
    frames = int(frames)
    fps = _check_positive_number(fps, "fps", f"motion {name!r}")
    speed = _check_positive_number(speed, "speed", f"motion {name!r}")
    names = list(ANNY_BONE_NAMES if bone_names is None else bone_names)
    if not all(isinstance(b, str) for b in names) or len(set(names)) != len(names) or not names:
        raise MotionError(f"motion {name!r}: bone_names must be a non-empty list of unique strings")
    p, given = _resolve_params(name, params)
    pose = _Pose(frames, names, name)
    s = np.arange(frames, dtype=np.float64) / fps * speed
    if name == "jump":
        _gen_jump(pose, s, p, speed, given)
    else:
        _GENERATORS[name](pose, s, p, speed)
    ang = np.linalg.norm(pose.rv, axis=-1)
    root = pose.index.get("root")
    if root is not None:
        ang[:, root] = 0.0
    if ang.size and ang.max() > ROTATION_LIMIT + 1e-9:
        t, j = np.unravel_index(int(np.argmax(ang)), ang.shape)
        raise MotionError(f"motion {name!r}: these parameters rotate bone {names[j]!r} by "
                          f"{ang[t, j]:.3f} rad at frame {t}; expected at most {ROTATION_LIMIT} rad")
    return Motion(names, pose.rv.astype(np.float32), pose.tr.astype(np.float32), fps, name)
