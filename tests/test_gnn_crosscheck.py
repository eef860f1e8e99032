"""The committed neural stepper against the classical solver (issue 5 cross-checks).

(a) one step from identical states on motions not used in training (run, jump), against the
    converged classical implicit step at the same dt: mean and max vertex error and the
    energy gap (share of the solver's energy decrease the network leaves undone);
(b) 60-frame rollouts on the default scene and every hard scene: no NaN and bounded speed
    everywhere; penetration and stretch within the limits the classical solver meets
    (tests/test_hard_cases.py) on the scenes where the neural stepper (network, safeguards
    and two-grid cycle: its defaults) meets them, and a strict expected failure, with the
    measured figure, on the one where it does not.

The network alone is held to its measured figures with a margin (README, "Neural stepper");
the stepper's default (network, then two two-grid sweeps) to the issue's target itself.
"""
import warnings

import numpy as np
import pytest

from pica_ti.bench.compare import LIMITS, one_step_errors
from pica_ti.bench.methods import make_method
from pica_ti.sim.scene import SCENE_DIR, load_scene
from pica_ti.sim.rollout import prepare, rollout, run_scene

# measured with the default checkpoint (gnn_small_jitter.pt; the network alone, method
# "neural") on 4 states each (README, "Neural stepper"): run 7.3 / 54 mm and gap 0.21, jump
# 5.3 / 21 mm and gap 0.38. The network alone misses the issue's target (3 mm, 0.05); these
# bounds hold it to what it does, with a margin.
STEP_ERR_MEAN_MM = 12.0
STEP_ERR_MAX_MM = 80.0
ENERGY_GAP = 0.7  # the inertial guess x_t + dt v_t has gap 1 by definition


@pytest.fixture(scope="module")
def held_out():
    out = {}
    for motion in ("run", "jump"):
        sc = load_scene(SCENE_DIR / "default.yaml")
        sc.motion = {"name": motion, "speed": 1.0, "params": {}, "file": None}
        frames = 14
        setup = prepare(sc, frames)
        ref_roll = rollout(None, setup)
        methods = {name: make_method(name, 1) for name in ("reference", "neural", "neural+c128", "neural+cycle",
                                                           "skinned")}
        out[motion] = one_step_errors(setup, ref_roll.x, methods, states=4)
    return out


@pytest.mark.parametrize("motion", ["run", "jump"])
def test_neural_step_matches_the_classical_step_on_unseen_motions(held_out, motion):
    r = held_out[motion]
    nn, lbs = r["neural"], r["skinned"]
    print(motion, {k: {kk: round(vv, 4) for kk, vv in v.items()} for k, v in r.items()})
    assert nn["step_err_mean_mm"] < STEP_ERR_MEAN_MM
    assert nn["step_err_max_mm"] < STEP_ERR_MAX_MM
    assert nn["energy_gap"] < ENERGY_GAP
    # and the network is doing physics: far closer to the solver than skinning alone
    assert nn["step_err_mean_mm"] < 0.5 * lbs["step_err_mean_mm"]
    assert nn["energy_gap"] < 0.5 * lbs["energy_gap"]


@pytest.mark.parametrize("motion", ["run", "jump"])
def test_coarse_correction_removes_part_of_the_network_error(held_out, motion):
    """One Galerkin step over 128 clusters after the network (measured: run 8.7 -> 5.7 mm,
    gap 0.25 -> 0.12; jump 5.1 -> 3.7 mm, gap 0.42 -> 0.27)."""
    nn, c = held_out[motion]["neural"], held_out[motion]["neural+c128"]
    assert c["step_err_mean_mm"] < 0.85 * nn["step_err_mean_mm"]
    assert c["energy_gap"] < 0.8 * nn["energy_gap"]


@pytest.mark.parametrize("motion", ["run", "jump"])
def test_the_default_stepper_meets_the_issue_target_on_unseen_motions(held_out, motion):
    """The stepper's default, the network then two two-grid sweeps with friction lagged from
    the network's base, within the issue's target: mean error under 3 mm and energy gap
    under 5% (measured: run 2.52 mm / 0.026, jump 2.03 mm / 0.048), and well ahead of one
    frictionless coarse step."""
    c, cyc = held_out[motion]["neural+c128"], held_out[motion]["neural+cycle"]
    assert cyc["step_err_mean_mm"] < 3.0
    assert cyc["energy_gap"] < 0.05
    assert cyc["step_err_mean_mm"] < 0.8 * c["step_err_mean_mm"]
    assert cyc["energy_gap"] < 0.5 * c["energy_gap"]


ROLLOUT_SCENES = [SCENE_DIR / "default.yaml"] + sorted((SCENE_DIR / "hard").glob("*.yaml"))

#: hard scenes where the neural stepper (its defaults: the default network, its two-grid
#: sweeps and safeguards) misses the limits over 60 frames, with what was measured
#: (penetration fraction max, stretch max); strict, so a better stepper that passes one makes
#: this list fail until it is updated. README "Neural stepper" has the table.
MISSES = {
    "spin_3rps": "penetration 1.07%, stretch 3.77 (the projection out of the body stretches edges the limiter held at 1.47)",
}


@pytest.fixture(scope="module")
def rollouts():
    return {}


def _rollout(path, cache):
    if path.stem not in cache:
        scene = load_scene(path)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # dt_15 runs the 1/30 s network in two substeps
            cache[path.stem] = run_scene(scene, "neural", 60, progress=False)
    return cache[path.stem]


@pytest.mark.parametrize("path", ROLLOUT_SCENES, ids=lambda p: p.stem)
def test_neural_rollout_is_stable(path, rollouts):
    """Every scene: 60 frames with no NaN or Inf and no vertex faster than 20 m/s."""
    res = _rollout(path, rollouts)
    m = res.metrics
    assert not m["any_nan"]
    for x in res.garments.values():
        assert np.isfinite(x).all()
    assert m["max_speed"] < 20.0


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.xfail(strict=True, reason=MISSES[p.stem]))
                                  if p.stem in MISSES else p for p in ROLLOUT_SCENES], ids=lambda p: p.stem)
def test_neural_rollout_stays_within_the_classical_limits(path, rollouts):
    """Penetration under 1% and stretch under 1.5, the limits the classical solver meets."""
    m = _rollout(path, rollouts).metrics
    print(path.stem, {k: m[k] for k in ("ms_per_frame", "penetration_fraction_max", "stretch_max", "max_speed")})
    for key, limit in LIMITS.items():  # penetration fraction 0.01, stretch 1.5
        assert m[key] < limit, key
