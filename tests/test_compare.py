"""tools/compare.py on a tiny scene: report files, the reference's own error is zero, the
classical default is close to it, skinning alone is not, and a rerun resumes."""
import json
import subprocess
import sys

from pathlib import Path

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
    assert r["reference"]["rollout_err_mm"] == 0.0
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
    assert r["reference"]["dominated_by"] == []  # nothing is more accurate than the reference
    png = (d / "out" / "speed_vs_error.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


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
