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
SHIPPED = (sorted(SCENE_DIR.glob("*.yaml")) + sorted((SCENE_DIR / "hard").glob("*.yaml"))
           + sorted((SCENE_DIR / "heldout").glob("*.yaml")))


def check_declared(path, build_garments=False):
    """What the scene file declares (read here with yaml alone, the schema's defaults spelt
    out) against the loaded scene and the objects it builds: name; fps, frames, stepper and
    substeps; garment count, names, templates, params, meshes and materials (and, with
    ``build_garments``, the built garments'); the built motion against ``make_motion`` of
    the declared name, speed and parameters at the declared fps and frames; the built
    cameras: count and, for a ring, size, focal length, radius and height."""
    import math

    from pica_ti.body.motion import make_motion

    d = yaml.safe_load(Path(path).read_text())
    s = load_scene(path)
    assert s.name == d.get("name", Path(path).stem)
    sim = d.get("simulation") or {}
    fps, frames = sim.get("fps", 30), sim.get("frames", 60)
    assert (s.fps, s.frames, s.stepper, s.substeps) == (fps, frames, sim.get("stepper", "skinned"),
                                                       sim.get("substeps", "auto"))
    gd = d.get("garments") or []
    names = [g.get("name", g.get("template", f"garment{i}")) for i, g in enumerate(gd)]
    assert [g.name for g in s.garments] == names
    assert [g.template for g in s.garments] == [g.get("template") for g in gd]
    for spec, g in zip(s.garments, gd):
        assert spec.params == g.get("params", {}), spec.name
        assert spec.mesh == (None if "mesh" not in g else Path(path).resolve().parent / g["mesh"]), spec.name
        assert {k: getattr(spec.material, k) for k in g["material"]} == g["material"], spec.name
    md = d.get("motion") or {"name": "rest"}
    speed, params = md.get("speed", 1.0), md.get("params", {})
    assert (s.motion["name"], s.motion["speed"], s.motion["params"]) == (md["name"], speed, params)
    mo = s.build_motion()
    assert (mo.frames, mo.fps) == (frames, fps)
    want = make_motion(md["name"], frames=frames, fps=fps, speed=speed, bone_names=s.build_body().bone_names, **params)
    assert np.array_equal(mo.rotvec, want.rotvec) and np.array_equal(mo.root_translation, want.root_translation)
    cd = d.get("cameras") or {}
    cams = s.build_cameras()
    if "ring" in cd:
        ring = cd["ring"]
        assert len(cams) == ring.get("count", 8)
        target = np.asarray(ring.get("target", [0.0, 1.0, 0.0]))
        for c in cams:
            assert (c.width, c.height) == (ring.get("width", 256), ring.get("height", 256))
            assert c.K[1, 1] == pytest.approx(0.5 * c.height / math.tan(math.radians(ring.get("fov", 40.0)) / 2))
            assert np.hypot(*(c.center - target)[[0, 2]]) == pytest.approx(ring.get("radius", 3.0))
            assert c.center[1] == pytest.approx(ring.get("elevation", 1.0))
    else:
        views = cd.get("views", [])
        assert len(cams) == len(views)
        for c, v in zip(cams, views):
            assert np.array_equal(c.K, v["K"]) and np.array_equal(c.R, v["R"]) and np.array_equal(c.t, v["t"])
            assert (c.width, c.height) == (v["width"], v["height"])
    if build_garments:
        built = s.build_garments()
        assert [g.name for g in built] == names
        assert [g.template for g in built] == [g.get("template", "mesh") for g in gd]
        for b, g in zip(built, gd):
            assert {k: getattr(b.material, k) for k in g["material"]} == g["material"], b.name
            assert b.edge_length == g.get("params", {}).get("edge_length", b.edge_length), b.name
    return s


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_scenes_build_what_they_declare(path):
    check_declared(path)


def test_declared_values_reach_the_built_objects(tmp_path):
    """A scene whose every value differs from the schema's defaults (two garments, one of
    them unnamed; a spin at speed 1.7 and rate 2; 24 fps; two explicit camera views; classical
    with 2 substeps), garments built too: the shipped scenes all have speed 1 and either a
    ring or no cameras."""
    mat = {"density": 0.25, "stretch": 45.0, "shear": 9.0, "bending": 3.0e-6, "damping": 0.004, "friction": 0.45}
    view = {"K": [[100.0, 0.0, 32.0], [0.0, 100.0, 24.0], [0.0, 0.0, 1.0]],
            "R": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "width": 64, "height": 48}
    doc = {"name": "varied", "body": {"model": "anny", "topology": "notoes_collapse10pc"},
           "garments": [{"template": "skirt", "params": {"length": 0.3, "edge_length": 0.06}, "material": mat},
                        {"name": "over", "template": "dress", "params": {"edge_length": 0.07},
                         "material": dict(mat, density=0.15)}],
           "motion": {"name": "spin", "speed": 1.7, "params": {"rate": 2.0}},
           "simulation": {"fps": 24, "frames": 7, "stepper": "classical", "substeps": 2},
           "cameras": {"views": [dict(view, t=[0.0, -1.0, 3.0]), dict(view, t=[0.1, -0.9, 2.5])]}}
    s = check_declared(write(tmp_path, doc), build_garments=True)
    assert [g.name for g in s.garments] == ["skirt", "over"] and len(s.build_cameras()) == 2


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
    v = np.array([[0, 1, 0], [1, 1, 0], [0, 1, 1], [0.5, 2, 0], [0.5, 0, 0]], float)
    # edge 1-2 (file numbering) is shared by three faces: no repair can make that a surface
    lines = "".join(f"v {a} {b} {c}\n" for a, b, c in v) + "f 1 2 3\nf 2 1 4\nf 1 2 5\n"
    (tmp_path / "flat.obj").write_text(lines)
    scene = load_scene(write(tmp_path, variant(("garments",), [{"mesh": "flat.obj"}])))
    with pytest.raises(MeshError, match=r"garments\[0\]: .*flat.obj: edge between input vertices 0 and 1 is used by 3 faces"):
        scene.build_garments()
    with pytest.raises(SceneError, match=r"garments\[0\].units: expected one of m, cm"):
        load_scene(write(tmp_path, variant(("garments",), [{"mesh": "flat.obj", "units": "furlong"}])))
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
