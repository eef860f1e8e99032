"""The committed neural stepper against the classical solver (issue 5 cross-checks).

(a) one step from identical states on motions not used in training (run, jump), against the
    converged classical implicit step at the same dt: mean and max vertex error and the
    energy gap (share of the solver's energy decrease the network leaves undone);
(b) 60-frame rollouts on the default scene and every hard scene: no NaN and bounded speed
    everywhere; penetration and stretch within the limits the classical solver meets
    (tests/test_hard_cases.py) on the scenes where the neural stepper (network, safeguards
    and two-grid cycle: its defaults) meets them, and a strict expected failure on the one
    where it does not, which fails outright if its figures get worse than recorded.

The network is held to what it must beat: its own base (the same stepper with the network's
answer zeroed, ``use_network=False``) and, where NOTES.md says it pays, the ablation
``jacobi+c128`` (one coarse step without it); a test shows those bounds fail with the network
zeroed. The stepper's default (network, then two two-grid sweeps) is held to the issue's
target itself.
"""
import warnings

import numpy as np
import pytest
import torch

from pica_ti.bench.compare import LIMITS, one_step_errors
from pica_ti.bench.methods import METHODS, make_method
from pica_ti.cloth.stepper import make_stepper
from pica_ti.sim.scene import SCENE_DIR, load_scene
from pica_ti.sim.rollout import prepare, rollout, run_scene

# Measured with the default checkpoint (gnn_small_jitter.pt) on 4 states each, torch seed 0
# and 1 thread, in float32 (the precision these tests run in) and, to show how far the
# figures move with rounding, with PICA_TI_PRECISION=f64. Mean / max mm, gap:
#   run   neural 7.28 / 54.2, 0.209 (f64 7.29 / 54.2, 0.211); its base ("neural-base", the
#         network zeroed) 8.76 / 65.3, 0.299 (f64 8.64 / 65.4, 0.300)
#         neural+c128 6.13 / 48.1, 0.149 (f64 6.02 / 47.0, 0.151); jacobi+c128 6.82 / 58.5,
#         0.146 (f64 6.58 / 58.9, 0.151)
#         neural+cycle 2.58 / 21.1, 0.022 (f64 2.69 / 22.3, 0.026); jacobi+cycle 2.60 / 27.7,
#         0.027 (f64 2.45 / 27.4, 0.026)
#   jump  neural 5.28 / 21.0, 0.376 (f64 the same to 0.01); its base 5.06 / 26.3, 0.429
#         neural+c128 3.41 / 19.7, 0.292; jacobi+c128 3.95 / 23.7, 0.333 (f64 the same)
#         neural+cycle 2.02 / 14.0, 0.048; jacobi+cycle 1.87 / 13.8, 0.047 (f64 the same)
#   skinned: run 49.3 / 303, gap 102 (f64 97); jump 37.5 / 253, gap 5.26
BASE = "neural-base"  # the registered "neural" with use_network=False: the network's answer zeroed

#: what the network must beat, per motion: (row with the network, the same row with it zeroed,
#: figure, largest allowed ratio), with the measured ratio float32 / f64. Only where the network
#: is better: on jump its mean error alone is 4% worse than its base's (1.043), and after one
#: coarse step its run energy gap equals jacobi+c128's (1.017 / 1.000); after the two-grid
#: cycle it is not ahead of jacobi+cycle (mean: run 0.989 / 1.095, jump 1.080), so no bound
#: there (docs/neural.md, "the network adds nothing once the correction runs").
BEATS = {
    "run": [("neural", BASE, "step_err_mean_mm", 0.90),  # 0.831 / 0.844
            ("neural", BASE, "step_err_max_mm", 0.90),  # 0.830 / 0.829
            ("neural", BASE, "energy_gap", 0.80),  # 0.699 / 0.701
            ("neural+c128", "jacobi+c128", "step_err_mean_mm", 0.95),  # 0.900 / 0.915
            ("neural+c128", "jacobi+c128", "step_err_max_mm", 0.90)],  # 0.822 / 0.797
    "jump": [("neural", BASE, "step_err_max_mm", 0.90),  # 0.797 / 0.797
             ("neural", BASE, "energy_gap", 0.95),  # 0.876 / 0.876
             ("neural+c128", "jacobi+c128", "step_err_mean_mm", 0.95),  # 0.862 / 0.863
             ("neural+c128", "jacobi+c128", "step_err_max_mm", 0.90),  # 0.835 / 0.832
             ("neural+c128", "jacobi+c128", "energy_gap", 0.95)],  # 0.877 / 0.878
}


def unmet(r: dict, motion: str) -> list:
    """The BEATS bounds of ``motion`` that the one-step figures ``r`` ({method: figures}) miss."""
    return [(net, base, key, round(r[net][key] / r[base][key], 3)) for net, base, key, bound in BEATS[motion]
            if not r[net][key] < bound * r[base][key]]


@pytest.fixture(scope="module")
def held_out():
    # one torch thread and a fixed seed, so that the jump's energy gap (0.048 against the
    # target's 0.05) cannot move with the thread count; both restored afterwards
    threads, rng = torch.get_num_threads(), torch.get_rng_state()
    torch.manual_seed(0)
    torch.set_num_threads(1)
    try:
        out = {}
        for motion in ("run", "jump"):
            sc = load_scene(SCENE_DIR / "default.yaml")
            sc.motion = {"name": motion, "speed": 1.0, "params": {}, "file": None}
            frames = 14
            setup = prepare(sc, frames)
            ref_roll = rollout(None, setup)
            methods = {name: make_method(name, 1) for name in ("reference", "neural", "neural+c128", "neural+cycle",
                                                               "jacobi+c128", "jacobi+cycle", "skinned")}
            methods[BASE] = make_stepper("neural", substeps=1, **dict(METHODS["neural"].options, use_network=False))
            out[motion] = one_step_errors(setup, ref_roll.x, methods, states=4)
    finally:
        torch.set_num_threads(threads)
        torch.set_rng_state(rng)
    return out


@pytest.mark.parametrize("motion", ["run", "jump"])
def test_neural_step_matches_the_classical_step_on_unseen_motions(held_out, motion):
    """The network beats its own base and, after one coarse step, that step without it, by
    the BEATS margins; and it is doing physics: far closer to the solver than skinning."""
    r = held_out[motion]
    nn, lbs = r["neural"], r["skinned"]
    print(motion, {k: {kk: round(vv, 4) for kk, vv in v.items()} for k, v in r.items()})
    assert unmet(r, motion) == []
    assert nn["step_err_mean_mm"] < 0.5 * lbs["step_err_mean_mm"]  # ratio: run 0.15, jump 0.14
    assert nn["energy_gap"] < 0.5 * lbs["energy_gap"]  # ratio: run 0.002, jump 0.07


@pytest.mark.parametrize("motion", ["run", "jump"])
def test_the_network_bounds_fail_with_the_network_zeroed(held_out, motion):
    """The same bounds on the measured rows of the steppers with the network's answer zeroed
    (use_network=False: the base for "neural", jacobi+c128 for "neural+c128"): every one fails."""
    r = held_out[motion]
    zeroed = dict(r, **{"neural": r[BASE], "neural+c128": r["jacobi+c128"]})
    assert len(unmet(zeroed, motion)) == len(BEATS[motion])
    assert all(ratio == 1.0 for *_, ratio in unmet(zeroed, motion))


@pytest.mark.parametrize("motion", ["run", "jump"])
def test_coarse_correction_removes_part_of_the_network_error(held_out, motion):
    """One Galerkin step over 128 clusters after the network (measured float32 / f64: run
    7.28 -> 6.13 / 6.02 mm, ratio 0.842 / 0.826, gap 0.209 -> 0.149, ratio 0.711 / 0.717; jump
    5.28 -> 3.41 mm, 0.646, gap 0.376 -> 0.292, 0.777 / 0.777)."""
    nn, c = held_out[motion]["neural"], held_out[motion]["neural+c128"]
    assert c["step_err_mean_mm"] < 0.85 * nn["step_err_mean_mm"]
    assert c["energy_gap"] < 0.8 * nn["energy_gap"]


@pytest.mark.parametrize("motion", ["run", "jump"])
def test_the_default_stepper_meets_the_issue_target_on_unseen_motions(held_out, motion):
    """The stepper's default, the network then two two-grid sweeps with friction lagged from
    the network's base, within the issue's target: mean error under 3 mm and energy gap
    under 5% (measured float32 / f64: run 2.58 / 2.69 mm, gap 0.022 / 0.026; jump 2.02 mm, gap
    0.048 / 0.048), and well ahead of one frictionless coarse step (mean ratio run 0.42 /
    0.45, jump 0.59; gap ratio run 0.15 / 0.17, jump 0.16). These bound the stepper's
    correction, not the network: the ablation jacobi+cycle meets them too (run 2.60 mm / 0.027,
    jump 1.87 mm / 0.047); the network's bounds are BEATS."""
    c, cyc = held_out[motion]["neural+c128"], held_out[motion]["neural+cycle"]
    assert cyc["step_err_mean_mm"] < 3.0
    assert cyc["energy_gap"] < 0.05
    assert cyc["step_err_mean_mm"] < 0.8 * c["step_err_mean_mm"]
    assert cyc["energy_gap"] < 0.5 * c["energy_gap"]


ROLLOUT_SCENES = [SCENE_DIR / "default.yaml"] + sorted((SCENE_DIR / "hard").glob("*.yaml"))

#: hard scenes where the neural stepper (its defaults: the default network, its two-grid
#: sweeps and safeguards) misses the limits over 60 frames, with what was measured
#: (penetration fraction max, stretch max; float32, torch's default threads; with
#: PICA_TI_PRECISION=f64 the same figures to every digit). Strict, so a better stepper that
#: passes one makes this list fail until it is updated; and a miss that grows beyond
#: MISS_MARGIN times a recorded figure fails outright. docs/neural.md has the table.
#: spin_3rps was recorded at penetration 1.07%, stretch 3.77 (commit a7cd7f9: the projection
#: out of the body stretches edges the limiter held at 1.47); measured now: penetration 0.92%
#: (under its 1% limit), stretch 4.09.
MISSES = {
    "spin_3rps": {"penetration_fraction_max": 0.0092, "stretch_max": 4.09},
}
#: how much worse than recorded an expected miss may get: 20% (spin_3rps: penetration up to
#: 1.10%, stretch up to 4.91)
MISS_MARGIN = 1.2


def _miss_reason(stem: str) -> str:
    rec = MISSES[stem]
    return (f"misses the limits: penetration {100 * rec['penetration_fraction_max']:.2f}%, "
            f"stretch {rec['stretch_max']:.2f} (recorded; up to x{MISS_MARGIN} allowed)")


def check_limits(stem: str, m: dict) -> None:
    """The rollout metrics ``m`` against LIMITS (AssertionError when over one). A scene in
    MISSES is first held to its recorded figures times MISS_MARGIN: pytest.fail, which its
    xfail mark (raises=AssertionError) does not count as the expected failure."""
    if stem in MISSES:
        worse = {k: (round(m[k], 4), round(MISS_MARGIN * v, 4)) for k, v in MISSES[stem].items()
                 if not m[k] <= MISS_MARGIN * v}
        if worse:
            pytest.fail(f"{stem}: the expected miss got worse than recorded x{MISS_MARGIN} "
                        f"(measured, allowed): {worse}")
    for key, limit in LIMITS.items():  # penetration fraction 0.01, stretch 1.5
        assert m[key] < limit, key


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


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.xfail(strict=True, raises=AssertionError,
                                                                         reason=_miss_reason(p.stem)))
                                  if p.stem in MISSES else p for p in ROLLOUT_SCENES], ids=lambda p: p.stem)
def test_neural_rollout_stays_within_the_classical_limits(path, rollouts):
    """Penetration under 1% and stretch under 1.5, the limits the classical solver meets (an
    expected miss: no worse than recorded)."""
    m = _rollout(path, rollouts).metrics
    print(path.stem, {k: m[k] for k in ("ms_per_frame", "penetration_fraction_max", "stretch_max", "max_speed")})
    check_limits(path.stem, m)
