"""Anny's body shape, linearised about an estimate, so that a fit can correct it by gradient.

Anny builds its rest mesh and skeleton from phenotype values through piecewise-linear
blend-shape weights; within an estimator's error (a few hundredths) that is close to
linear. :func:`phenotype_basis` takes central differences of the rest vertices and bone
heads per phenotype value once (two Anny evaluations each, about 0.03 s apiece), and a fit
moves ``rest + dv . d`` and ``heads + dh . d`` with a small correction d (K,).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pica_ti.body.estimates import SHAPE_KEYS, full_phenotype
from pica_ti.body.rig import load_anny

#: central-difference half-step in phenotype units
STEP = 0.02


@dataclass
class PhenotypeBasis:
    """keys (K,) phenotype names; base {key: value} the expansion point; dv (K,V,3) and
    dh (K,J,3) metres per phenotype unit: the rest vertices' and bone heads' derivatives."""

    keys: list[str]
    base: dict
    dv: torch.Tensor
    dh: torch.Tensor

    def phenotype(self, delta) -> dict:
        """The phenotype {key: value} of a correction ``delta`` (K,), clipped to [0, 1]."""
        d = np.asarray(torch.as_tensor(delta).detach().cpu(), np.float64)
        return {k: float(np.clip(self.base[k] + x, 0.0, 1.0)) for k, x in zip(self.keys, d)}


def phenotype_basis(phenotype: dict | None, topology: str, keys=SHAPE_KEYS, step: float = STEP,
                    where: str = "body") -> PhenotypeBasis:
    """The linearisation of Anny at ``phenotype`` (absent keys: Anny's 0.5) and ``topology``
    for the phenotype ``keys``; one-sided differences at the ends of [0, 1]."""
    base = full_phenotype(phenotype)
    ref = load_anny(base, topology, where=where)
    V, J = ref.rest_vertices.shape[0], ref.bone_heads.shape[0]
    dv = torch.zeros(len(keys), V, 3)
    dh = torch.zeros(len(keys), J, 3)
    for i, k in enumerate(keys):
        lo, hi = max(0.0, base[k] - step), min(1.0, base[k] + step)
        a = load_anny({**base, k: lo}, topology, where=where)
        b = load_anny({**base, k: hi}, topology, where=where)
        if a.rest_vertices.shape != ref.rest_vertices.shape or b.rest_vertices.shape != ref.rest_vertices.shape:
            raise RuntimeError(f"phenotype {k!r} changes Anny's vertex count")  # not expected: blend shapes only
        dv[i] = (b.rest_vertices - a.rest_vertices) / (hi - lo)
        dh[i] = (b.bone_heads - a.bone_heads) / (hi - lo)
    return PhenotypeBasis(list(keys), base, dv, dh)
