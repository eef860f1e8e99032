"""tools/compare.py on a tiny scene: report files, the reference's own rollout error is zero
and every other method's is not, the one-step errors and the rollout errors agree with an
independent recomputation from the reference's rollout, the classical default is close to it,
skinning alone is not, the front analysis puts a slower and worse row behind the classical
settings, and a rerun resumes."""
import json
import subprocess
import sys

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent

TINY = """name: tiny
body: {model: anny, topology: notoes_collapse10pc}
garments:
  - {name: skirt, template: skirt, params: {length: 0.3, edge_length: 0.06}, material: {density: 0.2, stretch: 50.0, shear: 10.0, bending: 2.0e-6, damping: 0.005, friction: 0.5}}
motion: {name: run}
simulation: {fps: 30, frames: 6, stepper: classical}
"""


def run(args):
    return subprocess.run([sys.executable, str(ROOT / "tools" / "compare.py"), *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    d = tmp_path_factory.mktemp("cmp")
    (d / "tiny.yaml").write_text(TINY)
    p = run(["--scene", str(d / "tiny.yaml"), "--out", str(d / "out"), "--frames", "5", "--states", "2",
             "--methods", "reference,classical,neural,skinned", "--quiet"])
    assert p.returncode == 0, p.stderr
    return d, json.loads((d / "out" / "report.json").read_text())


def test_report_contents(report):
    d, rep = report
    r = rep["scenes"]["tiny"]
    keys = {"ms_per_frame", "step_err_mean_mm", "step_err_max_mm", "rollout_err_mm", "energy_gap",
            "penetration_fraction_max", "stretch_max", "any_nan"}
    for m in ("reference", "classical", "neural", "skinned"):
        assert keys <= set(r[m]), m
        assert r[m]["any_nan"] is False
    # the reference's rollout against itself is exactly zero; every other method's rollout
    # differs from it, skinning alone the most (measured: classical 0.77 mm, neural 11.1 mm,
    # skinned 16.6 mm after 4 frames: 21 times classical's)
    assert r["reference"]["rollout_err_mm"] == 0.0
    for m in ("classical", "neural", "skinned"):
        assert r[m]["rollout_err_mm"] > 0.0, m
    assert r["skinned"]["rollout_err_mm"] > 10 * r["classical"]["rollout_err_mm"]
    # the reference's one-step figures are fills (compare_scene does not step it against
    # itself: zero states); every other method was measured on the two sampled states
    assert r["reference"]["states"] == 0
    assert all(r[m]["states"] == 2 for m in ("classical", "neural", "skinned"))
    # the default classical setting is within a millimetre of the converged step and leaves
    # almost none of its energy decrease undone; skinning alone leaves most of it
    assert r["classical"]["step_err_mean_mm"] < 1.0
    assert abs(r["classical"]["energy_gap"]) < 0.02
    assert r["skinned"]["energy_gap"] > 0.5
    assert r["skinned"]["step_err_mean_mm"] > 5 * r["classical"]["step_err_mean_mm"]
    md = (d / "out" / "report.md").read_text()
    assert all(f"| {m} |" in md for m in ("reference", "classical", "neural", "skinned"))
    for m in ("reference", "classical", "neural", "skinned"):  # the front analysis is in the report
        assert {"within_limits", "dominated_by", "dominated_by_within_limits"} <= set(r[m]), m
    # the front analysis of this report: a row made slower and less accurate than every
    # classical setting in it (reference and classical) is behind all of them, and behind
    # those within the limits; and every row's written fields are the brute-force reading
    from pica_ti.bench.compare import front_analysis, within_limits
    from pica_ti.bench.methods import classical_methods

    classical = sorted(k for k in r if k in classical_methods())
    assert classical == ["classical", "reference"]
    slow = dict(r["neural"], ms_per_frame=2.0 * max(r[c]["ms_per_frame"] for c in classical),
                step_err_mean_mm=2.0 * max(r[c]["step_err_mean_mm"] for c in classical) + 1.0)
    fa = front_analysis({**r, "slow": slow})
    assert sorted(fa["slow"]["dominated_by"]) == classical
    assert sorted(fa["slow"]["dominated_by_within_limits"]) == [c for c in classical if within_limits(r[c])]
    point = {k: (q["ms_per_frame"], q["step_err_mean_mm"]) for k, q in r.items() if not k.startswith("_")}
    for name, q in r.items():
        if name.startswith("_"):
            continue
        brute = sorted(c for c in classical if c != name and point[c] != point[name]
                       and point[c][0] <= point[name][0] and point[c][1] <= point[name][1])
        assert sorted(q["dominated_by"]) == brute, name
        assert q["within_limits"] == within_limits(q), name
    png = (d / "out" / "speed_vs_error.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_errors_match_an_independent_recomputation(report):
    """The report's one-step errors (mean, max, energy gap) and rollout errors, recomputed
    here from the reference's rollout with the steppers called directly: one step of each
    method and of the reference from the same sampled states (frames 1 and 3: --states 2 over
    5 frames), velocities as backward differences. Measured: bit-identical to the report."""
    from pica_ti.bench.methods import make_method
    from pica_ti.cloth.model import ClothState
    from pica_ti.sim.rollout import prepare, rollout
    from pica_ti.sim.scene import load_scene

    d, rep = report
    r = rep["scenes"]["tiny"]
    scene = load_scene(d / "tiny.yaml")
    setup = prepare(scene, 5, stepper="classical")
    (model,) = setup.models
    X = rollout(make_method("reference", scene.substeps), setup).x[model.name]
    dt = setup.dt
    ref = make_method("reference", 1)
    for name in ("classical", "neural", "skinned"):
        method = make_method(name, 1)
        means, maxes, gaps = [], [], []
        for t in (1, 3):
            x_t, v_t = X[t], (X[t] - X[t - 1]) / dt
            b0, b1 = setup.frames[t], setup.frames[t + 1]
            x_ref = ref.step(model, ClothState(x_t.copy(), v_t.copy()), b0, b1, dt).x
            inputs = ref.last_inputs
            x = method.step(model, ClothState(x_t.copy(), v_t.copy()), b0, b1, dt).x
            err = np.linalg.norm(x - x_ref, axis=1) * 1000.0
            means.append(err.mean())
            maxes.append(err.max())
            K = ref.kernels_for(model, b0)
            K.set_inputs(inputs)
            guess = x_t + dt * v_t
            guess[model.pinned] = model.skinned(b1.transforms)[model.pinned]
            gaps.append((K.energy(x) - K.energy(x_ref)) / (K.energy(guess) - K.energy(x_ref)))
        assert r[name]["step_err_mean_mm"] == pytest.approx(np.mean(means), rel=1e-6, abs=1e-9), name
        assert r[name]["step_err_max_mm"] == pytest.approx(np.max(maxes), rel=1e-6, abs=1e-9), name
        assert r[name]["energy_gap"] == pytest.approx(np.mean(gaps), rel=1e-6, abs=1e-9), name
    # rollout errors: mean vertex distance to the reference at the last frame
    for name in ("classical", "skinned"):
        Y = rollout(make_method(name, scene.substeps), setup).x[model.name]
        err = np.linalg.norm(Y[-1] - X[-1], axis=1).mean() * 1000.0
        assert r[name]["rollout_err_mm"] == pytest.approx(err, rel=1e-6, abs=1e-9), name


def test_rerun_reuses_finished_scenes(report):
    d, _ = report
    part = d / "out" / "scenes" / "tiny.json"
    saved = json.loads(part.read_text())
    saved["report"]["reference"]["ms_per_frame"] = -1.0  # a marker only a reuse can carry over
    part.write_text(json.dumps(saved))
    p = run(["--scene", str(d / "tiny.yaml"), "--out", str(d / "out"), "--frames", "5", "--states", "2",
             "--methods", "reference,classical,neural,skinned", "--quiet"])
    assert p.returncode == 0, p.stderr
    assert json.loads((d / "out" / "report.json").read_text())["scenes"]["tiny"]["reference"]["ms_per_frame"] == -1.0


def test_front_analysis_against_a_brute_force_reading():
    """A hand-built report: a row is behind a classical setting exactly when that setting is at
    least as fast and as accurate and strictly better in one; the within-limits list drops
    settings whose rollouts fail the limits; non-classical rows never dominate."""
    from pica_ti.bench.compare import LIMITS, front_analysis
    from pica_ti.bench.methods import classical_methods

    def row(ms, err, pen=0.0, stretch=1.1, nan=False):
        return {"ms_per_frame": ms, "step_err_mean_mm": err, "penetration_fraction_max": pen,
                "stretch_max": stretch, "any_nan": nan}

    rep = {"reference": row(1000, 0.0), "classical": row(100, 0.3), "classical-n3": row(50, 0.9, stretch=1.7),
           "classical-n1": row(10, 2.0, pen=0.2), "classical-2grid": row(50, 0.9),  # ties n3 exactly
           "neural": row(60, 1.0), "neural+cycle": row(40, 0.5), "jacobi+cycle": row(30, 0.4),
           "skinned": row(1, 50.0, stretch=9.0), "_scene": {"vertices": {}}}
    assert LIMITS == {"penetration_fraction_max": 0.01, "stretch_max": 1.5}  # what the rollout tests loop over
    fa = front_analysis(rep)
    assert "_scene" not in fa
    classical = [k for k in rep if k in classical_methods()]
    for name, r in rep.items():
        if name.startswith("_"):
            continue
        t, e = r["ms_per_frame"], r["step_err_mean_mm"]
        ok = lambda q: not q["any_nan"] and all(q[k] < v for k, v in LIMITS.items())  # noqa: E731
        point = {c: (rep[c]["ms_per_frame"], rep[c]["step_err_mean_mm"]) for c in classical}
        brute = sorted(c for c in classical if c != name and point[c] != (t, e)
                       and point[c][0] <= t and point[c][1] <= e)
        assert sorted(fa[name]["dominated_by"]) == brute, name
        assert sorted(fa[name]["dominated_by_within_limits"]) == [c for c in brute if ok(rep[c])], name
        assert fa[name]["within_limits"] == ok(r), name
    # the cases spelt out
    assert sorted(fa["neural"]["dominated_by"]) == ["classical-2grid", "classical-n3"]
    assert fa["neural"]["dominated_by_within_limits"] == ["classical-2grid"]
    assert fa["classical-n3"]["dominated_by"] == [] and fa["classical-2grid"]["dominated_by"] == []  # a tie
    assert fa["jacobi+cycle"]["dominated_by"] == [] and fa["neural+cycle"]["dominated_by"] == []
    assert fa["classical-n1"]["within_limits"] is False and fa["skinned"]["dominated_by"] == []
    # jacobi+cycle is faster and more accurate than neural, but it is not a classical setting
    assert not any(k in v["dominated_by"] for v in fa.values() for k in ("neural", "jacobi+cycle", "skinned"))


def test_bad_options_are_named(tmp_path):
    (tmp_path / "tiny.yaml").write_text(TINY)
    p = run(["--scene", str(tmp_path / "tiny.yaml"), "--out", str(tmp_path / "o"), "--methods", "reference,magic"])
    assert p.returncode == 2 and "unknown method 'magic'" in p.stderr
    p = run(["--scene", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "o")])
    assert p.returncode == 2 and "missing.yaml" in p.stderr
