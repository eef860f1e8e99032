"""Pinhole cameras (OpenCV convention: x right, y down, z forward; x_cam = R x_world + t)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pica_ti.errors import SceneError


@dataclass
class Camera:
    """K (3,3) intrinsics in pixels; R (3,3) world-to-camera rotation; t (3,) metres;
    width, height in pixels."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates (3,), metres."""
        return -self.R.T @ self.t

    def resized(self, width: int, height: int) -> "Camera":
        """The same camera with an image of width x height pixels (intrinsics scaled)."""
        K = np.array(self.K, np.float64)
        K[0] *= width / self.width
        K[1] *= height / self.height
        return Camera(K, self.R, self.t, int(width), int(height))

    def validate(self, where: str) -> None:
        """SceneError naming ``where`` and the field at fault."""
        for name, a, shape in (("K", self.K, (3, 3)), ("R", self.R, (3, 3)), ("t", self.t, (3,))):
            if a.shape != shape:
                raise SceneError(f"{where}.{name}: expected shape {shape}, got {a.shape}")
            if not np.isfinite(a).all():
                raise SceneError(f"{where}.{name}: has non-finite entries")
        if not (self.K[0, 0] > 0 and self.K[1, 1] > 0):
            raise SceneError(f"{where}.K: focal lengths must be positive, got fx={self.K[0, 0]}, fy={self.K[1, 1]}")
        if np.abs(self.R @ self.R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(self.R) < 0.999:
            raise SceneError(f"{where}.R: expected a rotation matrix (orthonormal, det +1), det={np.linalg.det(self.R):.4f}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise SceneError(f"{where}.{name}: expected a positive integer number of pixels, got {v!r}")


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) for a camera at ``eye`` looking at ``target`` (y up)."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)  # OpenCV: y points down, so x = forward x up
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


def ring_cameras(count: int, radius: float, elevation: float, target: tuple, width: int, height: int,
                 fov_deg: float) -> list[Camera]:
    """``count`` cameras evenly on a horizontal circle of ``radius`` m at height ``elevation``
    m, looking at ``target``; vertical field of view ``fov_deg``."""
    f = 0.5 * height / math.tan(math.radians(fov_deg) / 2)
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    cams = []
    for i in range(count):
        a = 2 * math.pi * i / count
        eye = np.array([target[0] + radius * math.sin(a), elevation, target[2] + radius * math.cos(a)])
        R, t = look_at(eye, np.asarray(target, np.float64))
        cams.append(Camera(K.copy(), R, t, int(width), int(height)))
    return cams


def parse_size(spec: str, flag: str = "--size", lo: int = 8, hi: int = 4096) -> tuple[int, int]:
    """(width, height) pixels from "WxH"; PicaError naming ``flag`` unless both are in lo..hi."""
    from pica_ti.errors import PicaError

    try:
        w, h = (int(x) for x in str(spec).lower().split("x"))
    except ValueError:
        raise PicaError(f"{flag}: expected WxH in pixels such as 256x256, got {spec!r}") from None
    if not (lo <= w <= hi and lo <= h <= hi):
        raise PicaError(f"{flag}: width and height must be in {lo}..{hi} pixels, got {spec!r}")
    return w, h
