"""The cloth material: the physical parameters a garment's energy is built from."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

from pica_ti.errors import SceneError


@dataclass
class Material:
    """Cloth material. density kg/m^2; stretch and shear N/m (membrane stiffness);
    bending N*m (hinge stiffness); damping s (stiffness-proportional, Rayleigh beta);
    friction: Coulomb coefficient against the body (-)."""

    density: float = 0.2
    stretch: float = 50.0
    shear: float = 10.0
    bending: float = 2e-6
    damping: float = 0.005
    friction: float = 0.5

    @staticmethod
    def from_dict(d: dict | None, where: str) -> "Material":
        """Validated Material from a scene's ``material`` mapping."""
        d = dict(d or {})
        names = [f.name for f in fields(Material)]
        for k in d:
            if k not in names:
                raise SceneError(f"{where}: unknown key {k!r} (expected one of {', '.join(names)})")
        m = Material(**{k: d[k] for k in d})
        for k in names:
            v = getattr(m, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise SceneError(f"{where}.{k}: expected a finite number, got {v!r}")
            if k in ("density", "stretch") and v <= 0:
                raise SceneError(f"{where}.{k}: must be positive, got {v!r}")
            if v < 0:
                raise SceneError(f"{where}.{k}: must be non-negative, got {v!r}")
            setattr(m, k, float(v))
        return m
