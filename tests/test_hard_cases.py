"""Every hard-case scene under scenes/hard/ and scenes/placement/ with the classical (implicit)
stepper: no NaN or Inf, max speed under 20 m/s, under 1% of cloth vertices inside the body,
stretch under 1.5. One second each (the 15 fps case: its 23 frames), the spin its full 1.5 s."""
import math
import os


from pathlib import Path

import pytest

from pica_ti.bench.compare import LIMITS
from pica_ti.sim.scene import SCENE_DIR, load_scene
from pica_ti.sim.rollout import run_scene

HARD = sorted((SCENE_DIR / "hard").glob("*.yaml"))
PLACEMENT = sorted((SCENE_DIR / "placement").glob("*.yaml"))
FRAMES = 30  # one second at 30 fps (the 15 fps case: two seconds)


@pytest.mark.parametrize("path", HARD + PLACEMENT, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_hard_case_stays_stable(path):
    scene = load_scene(path)
    # the spin runs its full 1.5 s: after 1.3 s the hem swings onto the shins, far outside
    # the body proxy chosen from the skinned dress (before the proxy grew, 0.5% of the dress
    # ended up inside the legs and stretch reached 1.75)
    frames = scene.frames if path.stem == "spin_3rps" else min(FRAMES, scene.frames)
    res = run_scene(scene, "classical", frames, progress=False)
    m = res.metrics
    assert m["garments"], "a hard case has a garment"
    assert not m["any_nan"]
    for x in res.garments.values():
        assert all(math.isfinite(v) for v in x.ravel()[:: max(1, x.size // 1000)])
    assert m["max_speed"] < 20.0
    for key, limit in LIMITS.items():  # penetration fraction 0.01, stretch 1.5
        assert m[key] < limit, key


def test_hard_scenes_cover_the_issue_list():
    names = {p.stem for p in HARD}
    assert {"dt_15", "stiff_10x", "soft_10x", "spin_3rps", "jump_3g", "arms_through_skirt", "inside_5mm",
            "needles", "light_fabric", "heavy_fabric"} <= names
    from pica_ti.mesh import topology as mesh_ops
    import trimesh
    import numpy as np

    m = trimesh.load(SCENE_DIR / "hard" / "meshes" / "needle_skirt.obj", process=False, force="mesh")
    assert (mesh_ops.aspect_ratios(np.asarray(m.vertices), np.asarray(m.faces)) > 50).sum() >= 20
    s = load_scene(SCENE_DIR / "hard" / "spin_3rps.yaml")
    assert s.motion["params"]["rate"] == 3.0
    s = load_scene(SCENE_DIR / "hard" / "dt_15.yaml")
    assert s.fps == 15



def test_placement_scenes_cover_the_issue_list():
    assert {p.stem for p in PLACEMENT} >= {"inside_3cm", "thin_skirt_on_heavy", "heavy_skirt_on_thin", "tshirt_tpose",
                                          "defects", "no_pins", "pins_by_index", "units_cm"}


def test_tpose_garment_is_carried_to_the_rest_pose():
    """tshirt_tpose.obj is the default t-shirt posed into the T-pose: read with pose: tpose it
    comes back within 8 mm of the template (measured 5.4 mm); read as if authored at rest its
    sleeves stay up."""
    import numpy as np

    from pica_ti.cloth.garment import make_template, unpose_garment
    from pica_ti.mesh.repair import read_mesh

    scene = load_scene(SCENE_DIR / "placement" / "tshirt_tpose.yaml")
    body = scene.build_body()
    t = make_template("tshirt", body)
    v, f, _ = read_mesh(SCENE_DIR / "placement" / "meshes" / "tshirt_tpose.obj")
    assert np.array_equal(f, t.faces)
    assert np.abs(v - t.rest_vertices).max() > 0.1
    back = unpose_garment(v, body, "tpose", "test")
    assert np.abs(back - t.rest_vertices).max() < 0.008
