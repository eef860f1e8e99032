"""Scene loading: every shipped scene loads; every bad input gets a clear, located error."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from pica_ti.errors import MeshError, MotionError, SceneError
from pica_ti.sim.scene import SCENE_DIR, load_scene

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = sorted(SCENE_DIR.glob("*.yaml")) + sorted((SCENE_DIR / "hard").glob("*.yaml"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_scenes_load(path):
    s = load_scene(path)
    assert s.frames >= 1 and s.fps > 0


def test_default_by_name():
    s = load_scene("default")
    assert s.name == "default" and [g.template for g in s.garments] == ["skirt"]
    assert s.motion["name"] == "walk"


def write(tmp_path, doc, name="scene.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc))
    return p


BASE = {"body": {"topology": "notoes_collapse3pc"},
        "garments": [{"template": "skirt", "material": {"density": 0.2}}],
        "motion": {"name": "walk"}, "simulation": {"frames": 3}}


def variant(path, value):
    import copy

    d = copy.deepcopy(BASE)
    cur = d
    for k in path[:-1]:
        cur = cur[k]
    if value is KeyError:
        del cur[path[-1]]
    else:
        cur[path[-1]] = value
    return d


BAD = [
    (("colour",), "red", "unknown key 'colour'"),
    (("body", "shape"), 1, "unknown key 'body.shape'"),
    (("simulation", "frames"), 0, r"simulation.frames: expected an integer >= 1"),
    (("simulation", "frames"), -5, r"simulation.frames: expected an integer >= 1"),
    (("simulation", "frames"), "ten", r"simulation.frames: expected an integer"),
    (("simulation", "fps"), 0, r"simulation.fps: expected a number > 0"),
    (("simulation", "stepper"), "magic", r"simulation.stepper: 'magic' is not one of"),
    (("simulation", "substeps"), 0, r"simulation.substeps: expected an integer >= 1"),
    (("garments", 0, "material", "density"), -0.1, r"garments\[0\].material.density: must be positive"),
    (("garments", 0, "material", "bending"), -1.0, r"garments\[0\].material.bending: must be non-negative"),
    (("garments", 0, "material", "stretch"), "stiff", r"garments\[0\].material.stretch: expected a finite number"),
    (("garments", 0, "material", "silk"), 1, r"garments\[0\].material: unknown key 'silk'"),
    (("garments", 0, "template"), "cape", r"garments\[0\].template: 'cape' is not one of"),
    (("garments", 0, "params"), {"length": -1}, r"garments\[0\].params.length: expected a positive number"),
    (("garments",), {"template": "skirt"}, r"garments: expected a list"),
    (("motion", "name"), "moonwalk", r"motion.name: 'moonwalk' is not one of"),
    (("motion", "speed"), 0, r"motion.speed: expected a number > 0"),
    (("motion", "params"), {"rate": 1.0}, r"motion: .*rate"),
    (("body", "topology"), "ultra", r"body.topology: 'ultra' is not one of"),
    (("body", "phenotype"), {"height": 3}, r"phenotype 'height' must be a number in \[0, 1\]"),
    (("body", "phenotype"), {"wings": 1}, r"unknown phenotype key 'wings'"),
]


@pytest.mark.parametrize("path,value,message", BAD, ids=[m for _, _, m in BAD])
def test_bad_scene_values(tmp_path, path, value, message):
    p = write(tmp_path, variant(path, value))
    with pytest.raises(SceneError, match=message) as e:
        load_scene(p)
    assert str(p) in str(e.value)  # the message names the file


def test_missing_files_are_named(tmp_path):
    d = variant(("garments",), [{"mesh": "nowhere.obj"}])
    with pytest.raises(SceneError, match=r"garments\[0\].mesh: file .*nowhere.obj.* does not exist"):
        load_scene(write(tmp_path, d))
    d = variant(("motion",), {"file": "steps.npz"})
    with pytest.raises(SceneError, match=r"motion.file: file .*steps.npz.* does not exist"):
        load_scene(write(tmp_path, d))
    d = variant(("body",), {"mesh": "me.npz"})
    with pytest.raises(SceneError, match=r"body.mesh: file .*me.npz.* does not exist"):
        load_scene(write(tmp_path, d))
    with pytest.raises(SceneError, match="does not exist"):
        load_scene(tmp_path / "absent.yaml")
    (tmp_path / "broken.yaml").write_text("body: [unclosed")
    with pytest.raises(SceneError, match="not valid YAML"):
        load_scene(tmp_path / "broken.yaml")


def test_motion_file_with_wrong_bone_count(tmp_path):
    from pica_ti.body.motion import make_motion

    m = make_motion("walk", frames=5)
    short = type(m)(m.bone_names[:-1], m.rotvec[:, :-1], m.root_translation, m.fps)
    short.save(tmp_path / "short.npz")
    scene = load_scene(write(tmp_path, variant(("motion",), {"file": "short.npz"})))
    with pytest.raises(MotionError, match=r"short.npz.*103.*104|short.npz.*104.*103"):
        scene.build_motion()


def test_bad_garment_mesh_in_scene(tmp_path):
    v = np.array([[0, 1, 0], [1, 1, 0], [0, 1, 1], [0.5, 1, 0]], float)
    lines = "".join(f"v {a} {b} {c}\n" for a, b, c in v) + "f 1 2 3\nf 1 4 2\n"  # face 1 is degenerate
    (tmp_path / "flat.obj").write_text(lines)
    scene = load_scene(write(tmp_path, variant(("garments",), [{"mesh": "flat.obj"}])))
    with pytest.raises(MeshError, match=r"flat.obj.*face 1"):
        scene.build_garments()
    d = variant(("garments",), [{"mesh": "flat.obj", "pins": [0], "edge_length": 0.02}])
    with pytest.raises(SceneError, match="cannot be combined with pins"):
        load_scene(write(tmp_path, d))


def test_simulate_writes_nothing_on_bad_input(tmp_path):
    p = write(tmp_path, variant(("garments", 0, "material", "density"), -1.0))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "simulate.py"), str(p), "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "garments[0].material.density" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()


def test_shipped_scenes_resolve_by_name_and_by_their_old_checkout_path(tmp_path, monkeypatch):
    """The shipped scenes are package data; 'default', 'hard/jump_3g' and the old checkout
    paths 'scenes/...' (the README's commands before the move) all name them, and a file of
    that path that does exist still wins."""
    monkeypatch.chdir(tmp_path)
    for name, expect in (("default", SCENE_DIR / "default.yaml"), ("scenes/default.yaml", SCENE_DIR / "default.yaml"),
                         ("hard/jump_3g", SCENE_DIR / "hard" / "jump_3g.yaml"),
                         ("scenes/hard/jump_3g.yaml", SCENE_DIR / "hard" / "jump_3g.yaml")):
        assert Path(load_scene(name).file) == expect
    with pytest.raises(SceneError, match="scenes/nope.yaml"):
        load_scene("scenes/nope.yaml")
    own = tmp_path / "scenes" / "default.yaml"
    own.parent.mkdir()
    own.write_text((SCENE_DIR / "default.yaml").read_text().replace("name: default", "name: mine"))
    assert load_scene("scenes/default.yaml").name == "mine"
