"""tools/gpu_check.py: the CPU against itself end to end (the whole plumbing a GPU run goes
through), the comparison flagging a disagreement, and a backend that cannot start."""
import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pica_ti.bench import gpu_check as G
from pica_ti.errors import PicaError

ROOT = Path(__file__).resolve().parent.parent


def _tool():
    spec = importlib.util.spec_from_file_location("gpu_check_tool", ROOT / "tools" / "gpu_check.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """``--device cpu --quick``, the probes and inputs kept: (exit status, report, keep dir,
    out file) (about 40 s on 2 cores at one thread a probe)."""
    d = tmp_path_factory.mktemp("gpu_check")
    out, keep = d / "report.json", d / "keep"
    rc = _tool().main(["--out", str(out), "--quick", "--device", "cpu", "--keep", str(keep)])
    report = json.loads(out.read_text()) if out.is_file() else None
    return rc, report, keep, out


def test_cpu_against_cpu_quick_agrees_and_reports_everything(quick_run):
    rc, r, keep, out = quick_run
    assert rc == 0 and r is not None and r["pass"] is True
    assert (r["device"], r["baseline"], r["quick"], r["precision"]) == ("cpu", "cpu", True, "f32")
    assert "card" in r and "driver" in r  # null without a GPU
    assert r["taichi"] == "1.7.4"
    assert {"platform", "processor", "cpus", "python", "torch"} <= set(r["machine"])
    s = r["splat"]
    assert s["case"] == {"gaussians": 10_000, "width": 64, "height": 64, "faces": s["case"]["faces"]}
    assert s["inputs_identical"] and s["tolerance_rel"] == 1e-5
    assert set(s["outputs"]) == {"colour", "alpha", "label", "depth"}
    assert set(s["gradients"]) == {"means", "scales", "rotmats", "opacity_logits", "colours", "labels"}
    for e in (*s["outputs"].values(), *s["gradients"].values()):
        assert e["pass"] and e["max_rel_err"] < 1e-6 and e["max_abs"] > 0  # one backend, same inputs
        assert e["over_tolerance"] == 0
    assert s["blended_pixels_differing"] == 0
    assert all(e["max_rel_err_same_count"] < 1e-6 for e in s["outputs"].values())
    c = r["cloth_step"]
    assert (c["size"], c["vertices"], c["stepper"]) == ("1k", 984, "classical")
    assert c["pass"] and c["inputs_identical"] and c["max_mm"] < 1e-3 and c["mean_mm"] < 1e-3
    assert c["tolerance_mm"] == {"max": 1.0, "mean": 0.1}
    assert c["step_displacement_max_mm"] > 1.0  # the step moved the cloth: the agreement is not vacuous
    assert c["reports"]["device"]["newton"] >= 1
    for role in ("device", "baseline"):
        t = r["timings"][role]
        assert t["splat_row"]["forward_backward_ms"]["min"] > 0 and t["splat_target"] is None  # quick: no verdict
        rows = t["cloth"]["rows"]
        assert [x["setting"] for x in rows] == ["reference (tight tolerance)", "implicit n1 cg30"]
        assert all(x["size"] == "1k" and x["ms_per_frame"] > 0 for x in rows)
        assert t["cloth"]["frames"] == 4
    # what was kept: the inputs both probes read, and their arrays
    assert sorted(p.name for p in keep.iterdir()) == ["baseline_cpu.npz", "device_cpu.npz", "inputs.pkl.xz"]
    data = G.read_inputs(keep / "inputs.pkl.xz")
    assert data["quick"] and data["splat"] == (10_000, 64) and data["setup"].num_frames == 4


def test_real_probe_arrays_with_one_gradient_off_by_1e3_fail(quick_run):
    """The kept arrays of the run above: one gradient entry moved by 1e-3 of the gradient's
    largest value fails the splat check (and only it)."""
    _, _, keep, _ = quick_run
    _, dev = G.load_probe(keep / "device_cpu.npz")
    _, base = G.load_probe(keep / "baseline_cpu.npz")
    assert G.compare(dev, base)["pass"]
    g = dev["grad.scales"].copy()
    i = np.unravel_index(np.abs(g).argmax(), g.shape)
    g[i] += 1e-3 * np.abs(g).max()
    res = G.compare({**dev, "grad.scales": g}, base)
    assert not res["pass"] and not res["splat"]["pass"] and res["cloth_step"]["pass"]
    scales = res["splat"]["gradients"]["scales"]
    assert not scales["pass"] and scales["over_tolerance"] == 1
    assert scales["max_rel_err"] == pytest.approx(1e-3, rel=1e-3)
    assert all(e["pass"] for k, e in res["splat"]["gradients"].items() if k != "scales")


def _synthetic(rng, n=50, hw=8):
    """Probe-shaped arrays (see gpu_check.probe), random."""
    a = {f"splat.{k}": rng.random((1, hw, hw)).astype(np.float32) for k in ("alpha", "label", "depth")}
    a["splat.colour"] = rng.random((1, hw, hw, 3)).astype(np.float32)
    a["splat.blended"] = rng.integers(0, 9, (1, hw, hw)).astype(np.int32)
    for k, shape in (("means", (n, 3)), ("scales", (n, 3)), ("rotmats", (n, 3, 3)), ("opacity_logits", (n,)),
                     ("colours", (n, 3)), ("labels", (n,))):
        a[f"grad.{k}"] = rng.standard_normal(shape).astype(np.float32)
    a["cloth.x0"] = rng.random((40, 3))
    a["cloth.x"] = a["cloth.x0"] + 0.01
    a["hash.splat"], a["hash.cloth"] = np.array("s" * 64), np.array("c" * 64)
    return a


def test_compare_flags_each_kind_of_disagreement():
    rng = np.random.default_rng(0)
    base = _synthetic(rng)
    same = G.compare({k: v.copy() for k, v in base.items()}, base)
    assert same["pass"] and same["splat"]["blended_pixels_differing"] == 0
    # rounding-sized noise (1e-7 of the largest value) passes
    noisy = {k: (v + 1e-7 * np.abs(v).max() * rng.standard_normal(v.shape)).astype(v.dtype)
             if k.startswith("grad.") else v for k, v in base.items()}
    assert G.compare(noisy, base)["splat"]["pass"]
    # one gradient off by 1e-3 relative: that gradient fails, and so does the whole
    g = base["grad.means"].copy()
    g[3, 1] += 1e-3 * np.abs(g).max()
    r = G.compare({**base, "grad.means": g}, base)
    assert not r["pass"] and not r["splat"]["gradients"]["means"]["pass"]
    assert r["splat"]["gradients"]["means"]["max_rel_err"] == pytest.approx(1e-3, rel=1e-3)
    # an image off by 2e-5 relative at one pixel
    c = base["splat.colour"].copy()
    c[0, 2, 2, 0] += 2e-5 * np.abs(c).max()
    e = G.compare({**base, "splat.colour": c}, base)["splat"]["outputs"]["colour"]
    assert not e["pass"] and e["over_tolerance"] == 1 and e["max_rel_err_same_count"] > 1e-5
    # ... and the same pixel blending one Gaussian more (a threshold flip): still a failure,
    # but the report says the rest of the image agrees
    bl = base["splat.blended"].copy()
    bl[0, 2, 2] += 1
    r = G.compare({**base, "splat.colour": c, "splat.blended": bl}, base)["splat"]
    assert not r["pass"] and r["blended_pixels_differing"] == 1
    assert r["outputs"]["colour"]["max_rel_err_same_count"] == 0.0
    # a NaN gradient fails and is reported as null (JSON has no NaN)
    g = base["grad.labels"].copy()
    g[0] = np.nan
    r = G.compare({**base, "grad.labels": g}, base)
    assert not r["pass"] and r["splat"]["gradients"]["labels"]["max_rel_err"] is None
    json.dumps(r, allow_nan=False)
    # the cloth: one vertex 2 mm away fails on the max; every vertex 0.2 mm away on the mean
    x = base["cloth.x"].copy()
    x[5, 0] += 0.002
    r = G.compare({**base, "cloth.x": x}, base)["cloth_step"]
    assert not r["pass"] and r["max_mm"] == pytest.approx(2.0)
    r = G.compare({**base, "cloth.x": base["cloth.x"] + [0.0002, 0, 0]}, base)["cloth_step"]
    assert not r["pass"] and r["max_mm"] < 1.0 and r["mean_mm"] == pytest.approx(0.2)
    # probes that started from other inputs are not compared as if they agreed
    r = G.compare({**base, "hash.cloth": np.array("d" * 64)}, base)
    assert not r["pass"] and not r["cloth_step"]["inputs_identical"] and r["splat"]["pass"]


def test_unavailable_backend_is_one_error_line_and_no_report(tmp_path):
    """A real backend that cannot start here (cuda on a machine without it): exit 3, one
    line naming it and what Taichi said, no report. The inputs file is never read: the probe
    starts its backend first."""
    try:
        import torch

        has_cuda = torch.cuda.is_available()
    except Exception:  # noqa: BLE001
        has_cuda = False
    if has_cuda or shutil.which("nvidia-smi"):
        pytest.skip("cuda may start here; the simulated case below still runs")
    dummy = tmp_path / "inputs.pkl.xz"
    dummy.write_bytes(b"never read")
    out = tmp_path / "report.json"
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "gpu_check.py"), "--out", str(out), "--inputs",
                        str(dummy), "--device", "cuda"], capture_output=True, text=True, env=G.child_env(),
                       timeout=300)
    assert r.returncode == 3, r.stderr
    lines = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    assert len(lines) == 1, lines  # Taichi's banner and warnings folded into the one line
    assert lines[0].startswith("error: ") and "'cuda'" in lines[0] and "Taichi reported" in lines[0]
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["inputs.pkl.xz"]


def test_a_probe_that_fails_leaves_no_report(tmp_path, monkeypatch, capsys):
    """Simulated: the device probe cannot start (exit 3), or the baseline probe crashes after
    the device probe ran (exit 4); neither writes a report, and the probes' folder goes."""
    tool = _tool()
    dummy = tmp_path / "inputs.pkl.xz"
    dummy.write_bytes(b"never read")
    out = tmp_path / "report.json"
    folders = []

    def unavailable(arch, inputs, path, **kw):
        folders.append(path.parent)
        raise G.BackendUnavailable(f"Taichi backend {arch!r} was asked for but is not available here (simulated)")

    monkeypatch.setattr(G, "run_probe", unavailable)
    assert tool.main(["--out", str(out), "--inputs", str(dummy)]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: Taichi backend 'cuda' was asked for but is not available here (simulated)"]
    assert not out.exists() and not folders[0].exists()

    calls = []

    def baseline_crashes(arch, inputs, path, **kw):
        calls.append(arch)
        if len(calls) == 2:
            raise G.ProbeFailed(f"the {arch} probe failed (exit status 1; its output is above)")
        path.write_bytes(b"a device probe's file")
        return path

    monkeypatch.setattr(G, "run_probe", baseline_crashes)
    assert tool.main(["--out", str(out), "--inputs", str(dummy), "--device", "cpu"]) == 4
    assert calls == ["cpu", "cpu"] and not out.exists()
    assert capsys.readouterr().err.strip().startswith("error: the cpu probe failed")


def test_bad_options_and_inputs_are_refused_before_any_probe(tmp_path, monkeypatch, capsys):
    tool = _tool()
    monkeypatch.setattr(G, "run_probe", lambda *a, **k: pytest.fail("a probe started"))
    dummy = tmp_path / "inputs.pkl.xz"
    dummy.write_bytes(b"not an inputs file")
    out = tmp_path / "r.json"
    for argv, says in ((["--out", str(tmp_path)], "is a folder"),
                       (["--out", str(tmp_path / "no" / "r.json")], "does not exist"),
                       (["--out", str(out), "--inputs", str(dummy), "--quick"], "come from the inputs file"),
                       (["--out", str(out), "--inputs", str(tmp_path / "missing")], "is not a file"),
                       (["--out", str(out), "--cloth-frames", "3"], ">= 4"),
                       (["--out", str(out), "--cloth-settings", "nonesuch"], "no cloth benchmark setting"),
                       (["--quick"], "--out is required")):
        assert tool.main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and says in err, (argv, err)
    assert not out.exists()
    with pytest.raises(PicaError, match="not a gpu_check inputs file"):
        G.read_inputs(dummy)
