"""The neural stepper's train/held-out split: the held-out suite (``pica_ti/scenes/heldout``)
and the rule that keeps training away from it.

Each held-out scene is unseen along every axis at once: its body (phenotype), its garment
(template parameters), its motion (a motion never trained on, or a tempo outside the
training pool's) and its material. A training sequence may not come near a held-out scene
along *any* axis (:func:`conflicts`): the suite then measures generalisation to each, not
interpolation between neighbours the pool happened to hold.

"Near" is per axis: a phenotype within 0.1 on every Anny key; the same template with every
parameter within 5%; the same motion at an effective tempo within 10% (the scene's speed
times what the motion's tempo parameter adds: a squat's period, a walk's steps per second,
so a jittered period cannot sneak a held-out tempo in); a material within 15% on each of
density, stretch, shear and bending. Motions in :data:`HELDOUT_MOTIONS` are held out at
every tempo.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from pica_ti.errors import PicaError

HELDOUT_DIR = Path(__file__).resolve().parents[1] / "scenes" / "heldout"
#: motions no training sequence may use (at any tempo); the trainer validates on them
HELDOUT_MOTIONS = ("run", "jump")
#: each motion's tempo parameter and whether it scales the tempo up (+1) or down (-1, a period)
TEMPO = {"walk": ("steps_per_second", 1), "spin": ("rate", 1), "arm_swing": ("frequency", 1),
         "squat": ("period", -1), "run": ("steps_per_second", 1), "jump": ("period", -1)}
PHENOTYPE_BAND = 0.1
PARAM_BAND = 0.05
TEMPO_BAND = math.log(1.1)
MATERIAL_BAND = math.log(1.15)
MATERIAL_KEYS = ("density", "stretch", "shear", "bending")


@dataclass(frozen=True)
class HeldOutCase:
    """One held-out scene along the four axes (full phenotype, full template parameters)."""

    name: str
    path: Path
    phenotype: dict
    template: str
    params: dict
    motion: str
    tempo: float
    material: dict


def heldout_scenes() -> list[Path]:
    """The held-out suite's scene files (sorted)."""
    return sorted(HELDOUT_DIR.glob("*.yaml"))


def tempo(motion: str, speed: float, params: dict | None) -> float:
    """Effective tempo of ``motion`` at ``speed`` with motion ``params``, relative to its
    defaults at speed 1 (a squat with half the period at speed 1 has tempo 2)."""
    from pica_ti.body.motion import motion_params

    if motion not in TEMPO:
        return float(speed)
    key, sign = TEMPO[motion]
    default = motion_params(motion)[key][0]
    value = (params or {}).get(key, default)
    return float(speed) * (value / default) ** sign


@lru_cache(maxsize=1)
def heldout_cases() -> tuple[HeldOutCase, ...]:
    """The suite's scenes as :class:`HeldOutCase` (one per garment)."""
    from pica_ti.body.estimates import full_phenotype
    from pica_ti.cloth.garment import template_params
    from pica_ti.sim.scene import load_scene

    out = []
    for path in heldout_scenes():
        sc = load_scene(path)
        for g in sc.garments:
            out.append(HeldOutCase(sc.name, path, full_phenotype(sc.body.get("phenotype")), g.template,
                                   template_params(g.template, g.params, str(path)), sc.motion["name"],
                                   tempo(sc.motion["name"], sc.motion.get("speed", 1.0), sc.motion.get("params")),
                                   {k: getattr(g.material, k) for k in MATERIAL_KEYS}))
    return tuple(out)


def conflicts(spec: dict, phenotype: dict | None = None) -> list[str]:
    """Why the training sequence ``spec`` (a pool spec: template, edge_length, garment_params,
    motion, speed, params, material, phenotype) comes near a held-out scene; empty when it
    does not. ``phenotype`` overrides the spec's (None: the spec's, else the default body's)."""
    from pica_ti.body.estimates import full_phenotype
    from pica_ti.cloth.garment import template_params

    why = []
    if spec["motion"] in HELDOUT_MOTIONS:
        why.append(f"motion {spec['motion']!r} is held out")
    ph = full_phenotype(phenotype if phenotype is not None else spec.get("phenotype"))
    t = tempo(spec["motion"], spec.get("speed", 1.0), spec.get("params"))
    gp = template_params(spec["template"], {"edge_length": spec["edge_length"], **spec.get("garment_params", {})},
                         "training spec")
    mat = spec["material"]
    for c in heldout_cases():
        if max(abs(ph[k] - c.phenotype[k]) for k in ph) < PHENOTYPE_BAND:
            why.append(f"body near {c.name}'s")
        if spec["template"] == c.template and all(abs(gp[k] - c.params[k]) <= PARAM_BAND * abs(c.params[k])
                                                  for k in c.params):
            why.append(f"garment near {c.name}'s {c.template}")
        if spec["motion"] == c.motion and abs(math.log(t / c.tempo)) < TEMPO_BAND:
            why.append(f"motion near {c.name}'s ({c.motion} at tempo {c.tempo:.2f}, this one {t:.2f})")
        if all(abs(math.log(mat[k] / c.material[k])) < MATERIAL_BAND for k in MATERIAL_KEYS):
            why.append(f"material near {c.name}'s")
    return why


def check_training_motions(motions) -> None:
    """PicaError naming a held-out motion among the training ``motions``."""
    bad = [m for m in motions if m in HELDOUT_MOTIONS]
    if bad:
        raise PicaError(f"train: motion(s) {', '.join(bad)} are held out for evaluation (pica_ti/nn/split.py, "
                        f"scenes in {HELDOUT_DIR.relative_to(HELDOUT_DIR.parents[2])}); train on "
                        f"{', '.join(m for m in TEMPO if m not in HELDOUT_MOTIONS)}")
