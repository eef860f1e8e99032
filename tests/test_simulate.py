"""tools/simulate.py end to end, metrics recomputed independently from what it wrote."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from pica_ti.io import read_xdmf_sequence
from pica_ti.mesh import topology as mesh_ops

ROOT = Path(__file__).resolve().parent.parent
KEYS = ("frames", "stepper", "ms_per_frame", "any_nan", "max_speed", "penetration_fraction_max", "stretch_max")


def ray_parity_inside(p, v, f, direction=(0.5773, 0.5774, 0.5775)):
    """Points inside a closed mesh: odd number of crossings of a ray (Moller-Trumbore, dense)."""
    d = np.asarray(direction) / np.linalg.norm(direction)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e1, e2 = b - a, c - a
    h = np.cross(d, e2)
    det = np.einsum("fi,fi->f", e1, h)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = p[:, None, :] - a[None]
    u = np.einsum("nfi,fi->nf", s, h) * inv
    q = np.cross(s, e1[None])
    w = np.einsum("i,nfi->nf", d, q) * inv
    t = np.einsum("fi,nfi->nf", e2, q) * inv
    hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 0)
    return hit.sum(1) % 2 == 1


def run(*args):
    return subprocess.run([sys.executable, str(ROOT / "tools" / "simulate.py"), *map(str, args), "--quiet"],
                          capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "out"
    r = run("default", "--out", out, "--frames", 6, "--per-frame", "obj", "--stepper", "skinned")
    assert r.returncode == 0, r.stderr
    return out, r


def test_outputs_and_summary(default_run):
    out, r = default_run
    assert (out / "meshes.xdmf").is_file() and (out / "meshes.h5").is_file()
    m = json.loads((out / "metrics.json").read_text())
    for k in KEYS:
        assert k in m
    assert m["frames"] == 6 and m["stepper"] == "skinned" and len(m["per_frame"]) == 6
    assert "default: 6 frames, stepper skinned" in r.stdout
    assert len(list((out / "frames").glob("skirt_*.obj"))) == 6
    assert len(list((out / "frames").glob("body_*.obj"))) == 6


def test_metrics_match_an_independent_recomputation(default_run):
    out, _ = default_run
    m = json.loads((out / "metrics.json").read_text())
    t, X, F, part = read_xdmf_sequence(out / "meshes.xdmf")
    parts = json.loads((out / "meshes.parts.json").read_text())["parts"]
    assert parts == ["body", "skirt"]
    nb = F[part == 0].max() + 1
    fc = F[part == 1] - nb
    cloth = X[:, nb:]
    edges = mesh_ops.unique_edges(fc)
    rest = cloth[0]  # skinned stepper: frame 0 is the skinned rest shape (root at rest)
    L0 = np.linalg.norm(rest[edges[:, 0]] - rest[edges[:, 1]], axis=1)
    stretch = max((np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1) / L0).max() for x in cloth)
    assert m["stretch_max"] == pytest.approx(stretch, rel=1e-4)
    speed = (np.linalg.norm(np.diff(cloth, axis=0), axis=2).max()) * 30.0
    assert m["max_speed"] == pytest.approx(speed, rel=1e-4)
    # this run never penetrates (the skinned skirt stays outside in its first 6 frames), so
    # penetration is checked on one that does: test_penetration_matches_an_independent_count


#: pants_walk's pants on a squat at 3x speed, skinned: LBS drives the pants' seat and thighs
#: into the body (measured: 0 vertices inside at frames 0-3, then 4, 10, 29, 35, 46 of 746 at
#: frames 4-8, 6.2% at the last), and the two counts agree exactly. Stopped at frame 8: from
#: frame 10 on two body faces (313 and 815, one per leg) turn inside out under LBS, the body
#: mesh folds, and there the signed distance pica_ti counts by (pseudo-normals, exact only for
#: a manifold surface that does not fold) and a ray parity disagree: 64 against 60 of 746
#: vertices at frame 11, where a winding number agrees with the ray parity
SQUAT = {"name": "pants_squat", "body": {"model": "anny", "topology": "notoes_collapse10pc"},
         "garments": [{"name": "pants", "template": "pants", "params": {"ease": 0.015, "edge_length": 0.03},
                       "material": {"density": 0.3, "stretch": 80.0, "shear": 15.0, "bending": 5.0e-6,
                                    "damping": 0.005, "friction": 0.6}}],
         "motion": {"name": "squat", "speed": 3.0}, "simulation": {"fps": 30, "frames": 9, "stepper": "skinned"}}


@pytest.fixture(scope="module")
def penetrating_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("squat")
    (d / "squat.yaml").write_text(yaml.safe_dump(SQUAT))
    r = run(d / "squat.yaml", "--out", d / "out")
    assert r.returncode == 0, r.stderr
    return d / "out"


def test_penetration_matches_an_independent_count(penetrating_run):
    """Per frame, the reported share of cloth vertices inside the body equals a brute-force
    ray-parity count over the written meshes, vertex for vertex, on a run where it is not zero."""
    out = penetrating_run
    m = json.loads((out / "metrics.json").read_text())
    t, X, F, part = read_xdmf_sequence(out / "meshes.xdmf")
    assert json.loads((out / "meshes.parts.json").read_text())["parts"] == ["body", "pants"]
    nb = F[part == 0].max() + 1
    fb = F[part == 0]
    cloth = X[:, nb:]
    assert len(X) == m["frames"] == 9
    inside = np.array([ray_parity_inside(cloth[k], X[k, :nb], fb).mean() for k in range(len(X))])
    reported = np.array([f["penetration_fraction"] for f in m["per_frame"]])
    one = 1.0 / cloth.shape[1]  # one vertex
    assert inside.max() > 0.02  # it does penetrate: 35 of 746 vertices (4.7%) at the last frame
    assert inside[0] == 0.0
    assert reported == pytest.approx(inside, abs=0.5 * one)
    assert m["penetration_fraction_max"] == pytest.approx(inside.max(), abs=0.5 * one)
    assert m["garments"]["pants"]["penetration_fraction_max"] == pytest.approx(inside.max(), abs=0.5 * one)


def test_scene_without_garments_allocates_no_cloth(tmp_path):
    p = tmp_path / "bare.yaml"
    p.write_text(yaml.safe_dump({"body": {"topology": "notoes_collapse3pc"}, "motion": {"name": "squat"},
                                 "simulation": {"frames": 3}}))
    r = run(p, "--out", tmp_path / "o")
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["garments"] == {} and m["frames"] == 3 and "no garments" in r.stdout


def test_cli_rejects_bad_arguments(tmp_path):
    r = run("default", "--out", tmp_path / "x", "--frames", 0)
    assert r.returncode == 2 and "--frames" in r.stderr and not (tmp_path / "x").exists()
    r = run("default", "--out", tmp_path / "x", "--stepper", "warp")
    assert r.returncode == 2 and "unknown stepper 'warp'" in r.stderr


def test_checkpoint_resume_gives_the_same_result(tmp_path):
    """An interrupted run resumes from its checkpoint and ends where an uninterrupted run ends."""
    from pica_ti.sim.scene import load_scene
    from pica_ti.sim import rollout as simulate

    scene = load_scene("default")
    full = simulate.run_scene(scene, "classical", 7, progress=False)
    ckpt = tmp_path / "ckpt.pkl"
    from pica_ti.cloth.classical import ImplicitEulerStepper

    class Interrupting(ImplicitEulerStepper):
        """The scene's classical stepper, interrupted in its fifth frame (as Ctrl-C would)."""

        calls = 0

        def step(self, *a, **k):
            Interrupting.calls += 1
            if Interrupting.calls == 5:
                raise KeyboardInterrupt
            return super().step(*a, **k)

    with pytest.raises(KeyboardInterrupt):
        simulate.run_scene(scene, frames=7, progress=False, checkpoint=ckpt, checkpoint_every=2,
                           stepper_obj=Interrupting(substeps=scene.substeps))
    assert ckpt.is_file()
    res = simulate.run_scene(scene, "classical", 7, progress=False, checkpoint=ckpt, checkpoint_every=2)
    assert not ckpt.exists()  # removed once complete
    for name in full.garments:
        assert np.allclose(res.garments[name], full.garments[name], atol=1e-6)
    assert len(res.metrics["per_frame"]) == 7


def test_a_garments_own_stepper_wins_over_the_command_line_default(tmp_path):
    """A garment that sets ``stepper: skinned`` stays skinned under --stepper classical (the
    CLI name is the default for garments without their own), and no collider is built for it."""
    from pica_ti.sim.rollout import run_scene
    from pica_ti.sim.scene import SCENE_DIR, load_scene

    p = tmp_path / "s.yaml"
    p.write_text((SCENE_DIR / "default.yaml").read_text().replace("    template: skirt\n",
                                                                  "    template: skirt\n    stepper: skinned\n"))
    res = run_scene(load_scene(p), "classical", 2, progress=False)
    g = res.metrics["garments"]["skirt"]
    assert g["stepper"] == "skinned" and g["body_proxy_faces"] is None


def _simulate_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("simulate_tool", ROOT / "tools" / "simulate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("presses", [1, 2])
def test_ctrl_c_while_the_results_are_written(tmp_path, monkeypatch, capsys, presses):
    """One Ctrl-C while simulate.py writes its results waits for them: exit 0, the results
    whole, the checkpoint gone. A second one stops at once: exit 130 with the checkpoint
    kept to resume from. After the run a Ctrl-C is ignored."""
    import os
    import signal

    from pica_ti.sim import rollout

    p = tmp_path / "bare.yaml"
    # 12 frames: one checkpoint (frame 10) to keep
    p.write_text(yaml.safe_dump({"body": {"topology": "notoes_collapse3pc"}, "motion": {"name": "squat"},
                                 "simulation": {"frames": 12}}))
    real = rollout.write_result

    def interrupted_write(res, out, fmt):
        for _ in range(presses):
            os.kill(os.getpid(), signal.SIGINT)  # as Ctrl-C would, in the middle of the writing
        real(res, out, fmt)

    monkeypatch.setattr(rollout, "write_result", interrupted_write)
    old = signal.getsignal(signal.SIGINT)
    try:
        try:
            rc = _simulate_module().main([str(p), "--out", str(tmp_path / "o"), "--quiet"])
        except KeyboardInterrupt:  # escaping here would stop the whole test session
            pytest.fail("a Ctrl-C while the results were written escaped simulate.py")
        after = signal.getsignal(signal.SIGINT)
    finally:
        signal.signal(signal.SIGINT, old)
    err = capsys.readouterr().err
    if presses == 1:
        assert rc == 0 and "is complete" in err
        assert json.loads((tmp_path / "o" / "metrics.json").read_text())["frames"] == 12
        assert not (tmp_path / "o" / ".checkpoint.pkl").exists()
        assert after is signal.SIG_IGN
    else:
        assert rc == 130 and "--resume" in err
        assert (tmp_path / "o" / ".checkpoint.pkl").exists()
        assert not (tmp_path / "o" / "metrics.json").exists()


def test_a_frame_reuses_the_previous_end_targets_only_when_the_transforms_match(tiny_setup):
    """A rollout's frames chain (one frame's end is the next one's start), so the stepper skins
    the start targets only when they differ from the last frame's end: a frame that does not
    chain, or a body whose transforms were edited in place since, is skinned afresh."""
    from pica_ti.cloth.model import BodyFrame, ClothState
    from pica_ti.cloth.stepper import Stepper

    class StartTargets(Stepper):
        name = "start-targets"

        def substep(self, model, x, v, sub, frame):
            return sub.skin0.copy(), np.zeros_like(x)

    model, frames = tiny_setup
    st = StartTargets()
    s = ClothState(model.rest.copy(), np.zeros_like(model.rest))
    expect = [model.skinned(f.transforms) for f in frames]
    np.testing.assert_array_equal(st.step(model, s, frames[0], frames[1], 1 / 30).x, expect[0])
    np.testing.assert_array_equal(st.step(model, s, frames[1], frames[2], 1 / 30).x, expect[1])  # chained
    np.testing.assert_array_equal(st.step(model, s, frames[0], frames[2], 1 / 30).x, expect[0])  # not chained
    edited = BodyFrame(frames[2].vertices, frames[2].faces, frames[2].transforms.clone())
    st.step(model, s, frames[0], edited, 1 / 30)
    edited.transforms[:, :3, 3] += 0.1  # in place, after it was the last frame's end
    np.testing.assert_array_equal(st.step(model, s, edited, frames[1], 1 / 30).x,
                                  model.skinned(edited.transforms))
    assert np.abs(model.skinned(edited.transforms) - expect[2]).max() > 0.05
