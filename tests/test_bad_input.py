"""Bad input found from outside, as a new user would give it: every case exits with status 2 and
one line naming the file, flag or key, never a traceback, never a half-written output folder,
never a silently wrong result."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pica_ti.errors import SceneError
from pica_ti.sim.scene import SCENE_DIR, load_scene

ROOT = Path(__file__).resolve().parent.parent


def tool(name, *args, timeout=600):
    return subprocess.run([sys.executable, str(ROOT / "tools" / f"{name}.py"), *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def refused(r, *words):
    """Exit status 2 with one error line that contains ``words``, no traceback."""
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    line = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(line) == 1, r.stderr
    for w in words:
        assert w in line[0], (w, line[0])


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    """Two skinned frames of the default scene (a few seconds)."""
    out = tmp_path_factory.mktemp("sim") / "out"
    r = tool("simulate", "default", "--out", out, "--frames", 2, "--stepper", "skinned", "--quiet")
    assert r.returncode == 0, r.stderr
    return out


@pytest.mark.parametrize("name,args", [
    ("simulate", ["default", "--frames", "2"]),
    ("render", ["SIM", "--scene", "default"]),
    ("fit", ["no_subject"]),
    ("make_subject", ["default"]),
    ("compare", ["--scene", "default"]),
    ("train_gnn", []),
])
def test_out_naming_a_file_is_refused_before_any_work(name, args, tmp_path, sim_dir):
    f = tmp_path / "taken.txt"
    f.write_text("not a folder")
    args = [str(sim_dir) if a == "SIM" else a for a in args]
    refused(tool(name, *args, "--out", f), "--out", "taken.txt", "is a file")
    refused(tool(name, *args, "--out", f / "below"), "--out", "taken.txt")
    assert f.read_text() == "not a folder"


def test_resume_from_a_truncated_checkpoint_names_it(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / ".checkpoint.pkl").write_bytes(b"\x80\x04\x95 truncated")
    refused(tool("simulate", "default", "--out", out, "--frames", 2, "--stepper", "skinned", "--resume", "--quiet"),
            ".checkpoint.pkl", "cannot be read")
    assert sorted(p.name for p in out.iterdir()) == [".checkpoint.pkl"]  # nothing else written


def test_render_with_a_malformed_parts_file_names_it(sim_dir, tmp_path):
    bad = tmp_path / "sim"
    shutil.copytree(sim_dir, bad)
    (bad / "meshes.parts.json").write_text('{"parts": ["body", ')
    refused(tool("render", bad, "--scene", "default", "--out", tmp_path / "r"), "meshes.parts.json")
    (bad / "meshes.parts.json").write_text('{"parts": {"body": 0}}')
    refused(tool("render", bad, "--scene", "default", "--out", tmp_path / "r"), "meshes.parts.json")
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("flag,value", [("--minutes", "nan"), ("--minutes", "-1"), ("--px-per-gaussian", "-1"),
                                        ("--px-per-gaussian", "nan"), ("--lambda-lpips", "inf"),
                                        ("--physics", "-1"), ("--physics", "nan")])
def test_fit_refuses_bad_numbers_and_leaves_no_folder(flag, value, tmp_path, tiny_subject):
    out = tmp_path / "fit"
    refused(tool("fit", tiny_subject, "--out", out, flag, value), flag)
    assert not out.exists()


@pytest.mark.parametrize("args,words", [
    (["--set", "lambda_mask"], ["--set", "NAME=NUMBER"]),
    (["--set", "no_such=1"], ["--set", "no_such"]),
    (["--set", "lambda_mask=abc"], ["--set", "not a number"]),
    (["--garment-params", "length=0.5"], ["--garment-params", "needs --garment-template"]),
    (["--garment-template", "skirt", "--garment-params", "length"], ["--garment-params", "name=number"]),
    (["--garment-template", "skirt", "--garment-params", "lenght=0.5"], ["lenght"]),
    (["--garment-template", "cape"], ["cape"]),
    (["--garment-template", "skirt", "--garment-mesh", "x.obj"], ["--garment-mesh and --garment-template"]),
])
def test_fit_refuses_bad_overrides_and_templates_naming_them(args, words, tmp_path, tiny_subject, capsys):
    """--set, --garment-template and --garment-params: a malformed or unknown name is one line
    naming the flag and the offending text, and no folder is left (in-process: main())."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("fit_tool", ROOT / "tools" / "fit.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "fit"
    rc = mod.main([str(tiny_subject), "--out", str(out), "--iters", "1", "--quiet", *args])
    err = capsys.readouterr().err
    r = subprocess.CompletedProcess([], rc, "", err)
    refused(r, *words)
    assert not out.exists()


def test_a_fit_that_fails_after_starting_leaves_no_folder(tmp_path, tiny_subject):
    """An error raised inside the fit (here: a garment template file that does not exist)
    removes the output folder the run created."""
    out = tmp_path / "fit"
    refused(tool("fit", tiny_subject, "--out", out, "--iters", "1", "--garment-mesh", tmp_path / "none.obj"),
            "none.obj")
    assert not out.exists()


def test_compare_with_a_truncated_checkpoint_writes_nothing(tmp_path):
    ck = tmp_path / "net.pt"
    ck.write_bytes(b"PK\x03\x04 truncated")
    out = tmp_path / "cmp"
    refused(tool("compare", "--scene", "default", "--methods", "neural", "--checkpoint", ck, "--out", out), "net.pt")
    assert not out.exists()


def test_compare_refuses_two_scenes_of_one_name(tmp_path):
    other = tmp_path / "copy.yaml"
    other.write_text((SCENE_DIR / "default.yaml").read_text())
    out = tmp_path / "cmp"
    refused(tool("compare", "--scene", "default", "--scene", other, "--out", out), "copy.yaml", "'default'")
    assert not out.exists()


def _scene_file(tmp_path, text_edit=lambda t: t):
    p = tmp_path / "s.yaml"
    p.write_text(text_edit((SCENE_DIR / "default.yaml").read_text()))
    return p


def test_nan_camera_target_is_refused_with_file_and_key(tmp_path):
    p = _scene_file(tmp_path, lambda t: t.replace("target: [0.0, 0.9, 0.0]", "target: [.nan, 0.9, 0.0]"))
    with pytest.raises(SceneError, match=r"s\.yaml: cameras\.ring\.target: expected a list of 3 finite"):
        load_scene(p)
    refused(tool("simulate", p, "--out", tmp_path / "o"), "s.yaml", "cameras.ring.target")
    assert not (tmp_path / "o").exists()


def test_duplicate_yaml_keys_are_refused_with_their_lines(tmp_path):
    p = _scene_file(tmp_path, lambda t: t + "simulation:\n  fps: 15\n")
    with pytest.raises(SceneError, match=r"s\.yaml: not valid YAML, line \d+: duplicate key 'simulation' "
                                         r"\(first at line \d+\)"):
        load_scene(p)
    nested = _scene_file(tmp_path, lambda t: t.replace("  fps: 30\n", "  fps: 30\n  fps: 15\n"))
    with pytest.raises(SceneError, match="duplicate key 'fps'"):
        load_scene(nested)


def test_one_frame_reports_no_timing_instead_of_zero(tmp_path):
    out = tmp_path / "o"
    r = tool("simulate", "default", "--out", out, "--frames", 1, "--stepper", "skinned", "--quiet")
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["ms_per_frame"] is None and m["timed_steps"] == 0 and "n/a ms/frame" in r.stdout
    r = tool("simulate", "default", "--out", tmp_path / "o3", "--frames", 3, "--stepper", "skinned", "--quiet")
    m = json.loads((tmp_path / "o3" / "metrics.json").read_text())
    assert m["timed_steps"] == 1 and m["ms_per_frame"] > 0  # the first (compiling) step is never timed


def test_resume_starts_afresh_when_an_input_file_changed(tmp_path):
    """A checkpoint resumes only a run of identical inputs: moving the garment's .obj by 10 cm
    between the interruption and the resume gives the fresh run of the moved garment (it used
    to splice the old frames with the new mesh)."""
    import trimesh

    from pica_ti.cloth.stepper import SkinnedStepper
    from pica_ti.sim.rollout import run_scene

    mesh = tmp_path / "skirt.obj"
    shutil.copy(SCENE_DIR / "hard" / "meshes" / "needle_skirt.obj", mesh)
    scene_file = tmp_path / "scene.yaml"
    scene_file.write_text("name: obj\ngarments:\n  - {name: skirt, mesh: skirt.obj, pins: top, stepper: skinned}\n"
                          "motion: {name: walk}\nsimulation: {fps: 30, frames: 6, stepper: skinned}\n")

    class Interrupting(SkinnedStepper):
        calls = 0

        def step(self, *a, **k):
            Interrupting.calls += 1
            if Interrupting.calls == 4:
                raise KeyboardInterrupt
            return super().step(*a, **k)

    ckpt = tmp_path / "ckpt.pkl"
    with pytest.raises(KeyboardInterrupt):
        run_scene(load_scene(scene_file), frames=6, progress=False, checkpoint=ckpt, checkpoint_every=1,
                  stepper_obj=Interrupting())
    assert ckpt.is_file()
    m = trimesh.load(mesh, process=False, force="mesh")
    m.vertices = np.asarray(m.vertices) + [0.0, 0.10, 0.0]
    m.export(mesh)
    resumed = run_scene(load_scene(scene_file), "skinned", 6, progress=False, checkpoint=ckpt, checkpoint_every=1)
    fresh = run_scene(load_scene(scene_file), "skinned", 6, progress=False)
    np.testing.assert_array_equal(resumed.garments["skirt"], fresh.garments["skirt"])
    # the same resume with the file left alone does continue the checkpoint (the key matches)
    from pica_ti.sim.rollout import scene_inputs_key

    sc = load_scene(scene_file)
    k1 = scene_inputs_key(sc, "skinned", 6)
    assert k1 == scene_inputs_key(load_scene(scene_file), "skinned", 6)
    mesh.write_bytes(mesh.read_bytes() + b"\n# edited\n")
    assert scene_inputs_key(sc, "skinned", 6) != k1
