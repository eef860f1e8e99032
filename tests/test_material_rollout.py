"""The rollout material fit (pica_ti/avatar/material_rollout.py) on the swung sheet of
tests/test_material_fit.py, against its known material: from a start at stretch x0.3 and
bending x3, with 1 mm of noise per coordinate in the target and the rollout starting from the
noisy first frame, as an avatar's rollout starts from its reconstruction."""
import math

import numpy as np
import pytest

from pica_ti.avatar.material_rollout import effective_frames, fit_ratios_by_rollout
from pica_ti.cloth.material import Material
from pica_ti.cloth.material_fit import fit_stepper
from pica_ti.cloth.model import ClothState
from pica_ti.errors import PicaError
from test_material_fit import DT, TRUTH, frames, simulate, swung_sheet

T = 8


def sheet_problem(noise: float = 1e-3):
    fr = frames(T)
    clean = simulate(swung_sheet(), fr, fit_stepper())
    target = clean + noise * np.random.default_rng(0).normal(size=clean.shape)
    stepper = fit_stepper()

    def sim(mat: Material) -> np.ndarray:
        m = swung_sheet(**{k: getattr(mat, k) for k in ("density", "stretch", "shear", "bending")})
        x0 = target[0].copy()
        x0[m.pinned] = m.skinned(fr[0].transforms)[m.pinned]
        s = ClothState(x0, np.zeros_like(x0))
        xs = [s.x]
        for t in range(T - 1):
            s = stepper.step(m, s, fr[t], fr[t + 1], DT)
            xs.append(s.x)
        return np.stack(xs)

    return sim, target


def test_the_rollout_fit_recovers_stretch_and_bending():
    """Measured: stretch -4.6%, bending -3.9% of the truth in 46 rollouts (21 s); the rollout
    error 18.9 -> 1.7 mm RMS, the noise's own being 1.7 mm. Shear (+33%) is not asserted: the
    swing barely shears the sheet. A fit that ignored the material would stay at x0.3 / x3."""
    sim, target = sheet_problem()
    init = Material(**{**TRUTH, "stretch": 0.3 * TRUTH["stretch"], "bending": 3 * TRUTH["bending"]})
    r = fit_ratios_by_rollout(sim, target, init, evals=40, prior_std=None)
    truth = {k: TRUTH[k] / TRUTH["density"] for k in ("stretch", "bending")}
    for k in truth:
        assert abs(r["ratios"][f"{k}/density"] / truth[k] - 1) < 0.1, r["ratios"]
        assert r["status"][k] == "determined" and r["data_weight"][k] == 1.0
    o = r["objective"]
    assert o["final_rms_mm"] < 0.2 * o["initial_rms_mm"]
    assert o["final_rms_mm"] < 2.5  # about the noise: 1 mm per coordinate is 1.73 mm per vertex
    assert r["material"]["density"] == TRUTH["density"] and r["prior"]["std_log"]["stretch"] is None
    assert r["evaluations"] <= 40 + 7  # the budget plus the curvature's six and the start
    assert r["effective_frames"] > 0.5 * T  # at the optimum the residual is the target's i.i.d. noise


def test_effective_frames_of_known_residuals():
    """Independent noise counts every frame (within sampling error), one error carried
    through every frame counts once, and an AR(1) residual of correlation a counts about
    T (1 - a) / (1 + a), the large-T value of T / (1 + 2 sum a^k)."""
    rng = np.random.default_rng(3)
    T_, N = 200, 400
    iid = rng.normal(size=(T_, N, 3))
    assert 0.8 * T_ < effective_frames(iid) <= T_
    assert effective_frames(np.repeat(rng.normal(size=(1, N, 3)), T_, 0)) == 1.0
    a = 0.8
    ar = np.empty((T_, N, 3))
    ar[0] = rng.normal(size=(N, 3)) / math.sqrt(1 - a * a)
    for t in range(1, T_):
        ar[t] = a * ar[t - 1] + rng.normal(size=(N, 3))
    assert effective_frames(ar) == pytest.approx(T_ * (1 - a) / (1 + a), rel=0.2)


def test_a_correlated_residual_is_not_reported_as_determined():
    """The same error in every frame (a model that cannot follow the target): the rollouts
    still tell the ratios apart, but the report counts one frame, not eight, so a ratio that
    counting the frames as independent would call determined (data weight 0.83) is not."""
    base = np.random.default_rng(4).normal(size=(T, 10, 3))
    offset = np.ones((1, 10, 3))  # carried through every frame

    def sim(mat: Material) -> np.ndarray:  # the MSE grows with the log stiffness ratio's distance
        return base + offset * (1.0 + 0.1 * abs(math.log(mat.stretch / 50.0)))

    r = fit_ratios_by_rollout(sim, base, Material(stretch=50.0), evals=8)
    assert r["effective_frames"] == 1.0
    c, p = r["curvature"]["stretch"], r["prior_curvature"]["stretch"]
    assert r["data_weight"]["stretch"] == pytest.approx(c / (c + p))
    assert r["status"]["stretch"] != "determined", r["data_weight"]
    c_iid = c * T / r["effective_frames"]  # the ablation: every frame counted
    assert c_iid / (c_iid + p) > 0.5


def test_the_prior_holds_a_ratio_the_rollouts_do_not_see():
    """A prior of 1e-3 in log units pins every ratio at the start: the data weight falls below
    0.1 for all three and the fit reports them held."""
    sim, target = sheet_problem()
    init = Material(**{**TRUTH, "stretch": 0.3 * TRUTH["stretch"]})
    r = fit_ratios_by_rollout(sim, target, init, evals=8, prior_std=1e-3)
    assert r["ratios"]["stretch/density"] == pytest.approx(0.3 * TRUTH["stretch"] / TRUTH["density"], rel=0.01)
    assert all(r["data_weight"][k] < 0.1 and r["status"][k] == "held at the prior" for k in r["status"]), r
    assert "NOT determined" in r["summary"]


@pytest.mark.parametrize("kw, field", [({"evals": 0}, "--evals"), ({"prior_std": -1.0}, "--prior-std"),
                                       ({"prior_std": math.nan}, "--prior-std")])
def test_bad_arguments_are_refused_naming_the_field(kw, field):
    with pytest.raises(PicaError, match=field):
        fit_ratios_by_rollout(lambda m: np.zeros((3, 1, 3)), np.zeros((3, 1, 3)), Material(), **kw)
