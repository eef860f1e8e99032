"""Virtual try-on (tools/tryon.py, pica_ti.avatar.tryon): avatar B's clothing layer on avatar
A's body, against the two avatars' own renders."""
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent


def tool(name):
    spec = importlib.util.spec_from_file_location(f"{name}_tool", ROOT / "tools" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def run_b(tmp_path_factory):
    """Subject B: a heavier, shorter body than the tiny subject's (tiny_run, avatar A) in a red
    skirt (A's is blue); fitted for 120 steps, enough for its colour MLP to turn the skirt red
    (about 30 s with the subject)."""
    from pica_ti.avatar.synth import make_subject
    from pica_ti.sim.scene import SCENE_DIR, load_scene

    d = tmp_path_factory.mktemp("subject_b")
    text = (SCENE_DIR / "default.yaml").read_text()
    default = "phenotype: {gender: 0.5, age: 0.5, weight: 0.5, height: 0.5}"
    assert default in text
    scene = d / "b.yaml"
    scene.write_text(text.replace(default, "phenotype: {gender: 0.0, age: 0.5, weight: 0.9, height: 0.3}"))
    make_subject(load_scene(scene), d / "B", 3, 1, (48, 40), 3, supersample=2, progress=False, garment_hue=1,
                 pose_noise=0.0, root_noise=0.0, shape_noise=0.0)  # the truth, as tiny_subject
    out = d / "runB"
    assert tool("fit").main([str(d / "B"), "--out", str(out), "--iters", "120", "--quiet"]) == 0
    return out


def own_meshes(av, motion):
    """A fitted avatar's own body and clothing by LBS from their rest shapes, frame 0."""
    from pica_ti.avatar.animate import avatar_layers, body_frames
    from pica_ti.body.rig import linear_blend_skinning

    L = avatar_layers(av, "rest")
    G, bx = body_frames(L, av, motion, 2)
    cx = linear_blend_skinning(torch.from_numpy(L.cloth_rest), torch.from_numpy(L.cloth_weights), G).numpy()
    return bx[0], cx[0]


def clothing_histogram(out, bins=6):
    """Normalised joint RGB histogram (bins^3,) of the pixels labelled clothing."""
    a = out.alpha[0]
    m = (a > 0.5) & (out.label[0] / a.clamp_min(1e-6) > 0.5)
    c = out.colour[0][m].numpy()
    q = np.clip((c * bins).astype(int), 0, bins - 1)
    h = np.bincount(q[:, 0] * bins * bins + q[:, 1] * bins + q[:, 2], minlength=bins ** 3).astype(float)
    return h / max(h.sum(), 1), c.mean(0)


@torch.no_grad()
def test_tryon_swaps_the_clothing_layer_and_its_colours(tiny_run, run_b, tmp_path):
    from pica_ti.avatar.run_dir import load_run
    from pica_ti.avatar.tryon import try_on
    from pica_ti.body.motion import make_motion
    from pica_ti.body.rig import linear_blend_skinning
    from pica_ti.mesh.query import TriangleMeshQuery

    out = tmp_path / "ab"
    assert tool("tryon").main([str(tiny_run), "--garment", str(run_b), "--motion", "walk", "--frames", "3",
                               "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    A, B = load_run(tiny_run), load_run(run_b)
    assert m["clothing"]["vertices"] == B.avatar.cloth_rest.shape[0]  # B's garment ...
    assert m["tryon"]["carried_with_body"] and m["penetration_fraction_max"] < 0.01
    assert (out / "cam00.mp4").is_file() and len(list((out / "frames").glob("cam00_*.png"))) == 3

    mo = make_motion("walk", frames=2, fps=30, bone_names=list(A.avatar.body.bone_names))
    _, cams = A.cameras(["cam00"])
    cam = cams[0]
    t = try_on(A.avatar, B.avatar)
    bx, _ = own_meshes(A.avatar, mo)  # ... on A's body
    la = t.layers
    sd, _ = TriangleMeshQuery(la.body_rest, la.body_faces).signed_distance(la.cloth_rest)
    assert sd.min() > 0, "B's garment placed inside A's body"
    G = A.avatar.body.transforms(torch.from_numpy(mo.rotvec[:1]).float(), torch.from_numpy(mo.root_translation[:1]).float())
    cx = linear_blend_skinning(torch.from_numpy(la.cloth_rest).float(), torch.from_numpy(la.cloth_weights).float(),
                               G)[0].numpy()
    h_ab, mean_ab = clothing_histogram(t.render_gaussians(t.gaussians_at(bx, cx, mo.rotvec[0], cam.center), cam))
    hists = {}
    for name, av in (("A", A.avatar), ("B", B.avatar)):
        b, c = own_meshes(av, mo)
        hists[name] = clothing_histogram(av.render_gaussians(av.gaussians_at(b, c, mo.rotvec[0], cam.center, None), cam))
    d_b = np.abs(h_ab - hists["B"][0]).sum()
    d_a = np.abs(h_ab - hists["A"][0]).sum()
    assert d_b < 0.5 * d_a, f"try-on clothing colours: L1 {d_b:.3f} from B's, {d_a:.3f} from A's"
    red_b = hists["B"][1][0] - hists["B"][1][2]
    assert red_b > 0.05 and mean_ab[0] - mean_ab[2] > 0.05  # B's skirt is red, and so is the swapped one
    assert hists["A"][1][0] - hists["A"][1][2] < 0  # A's own is blue


@torch.no_grad()
def test_exposed_body_is_where_a_shorter_garment_uncovers_the_legs(tiny_run):
    """A's own skirt swapped for itself exposes nothing; for itself cut 40% shorter, the
    exposed pixels lie below the shorter hem (in the image: further down)."""
    from pica_ti.avatar.run_dir import load_run
    from pica_ti.avatar.tryon import exposed_body, try_on
    from pica_ti.body.motion import make_motion

    A = load_run(tiny_run)
    av = A.avatar
    mo = make_motion("rest", frames=2, fps=30, bone_names=list(av.body.bone_names))
    _, cams = A.cameras(["cam00"])
    cam = cams[0].resized(96, 80)
    bx, cx = own_meshes(av, mo)
    t = try_on(av, av)
    same = exposed_body(av, t, bx, cx, cx, mo.rotvec[0], cam)
    assert same["exposed_pixels"] == 0 and same["foreground_pixels"] > 100
    # the shorter skirt: its lower 40% pulled up onto the upper part's bottom ring height
    y = cx[:, 1]
    top, hem = y.max(), y.min()
    cut = top - 0.6 * (top - hem)
    short = cx.copy()
    short[:, 1] = np.maximum(y, cut)
    e = exposed_body(av, t, bx, cx, short, mo.rotvec[0], cam)
    assert e["exposed_pixels"] > 20
    rows = np.nonzero(e["mask"])[0]
    # the new hem's image row, by the pinhole model (the skirt's front, nearest the camera)
    front = short[np.argmin(np.linalg.norm(short - cam.center, axis=1))]
    pc = cam.R @ np.array([front[0], cut, front[2]]) + cam.t
    hem_row = (cam.K @ pc)[1] / pc[2]
    assert rows.min() >= hem_row - 3, f"exposed pixels from row {rows.min()}, the hem is at row {hem_row:.1f}"


def test_scene_tryon_places_a_garment_cut_for_a_thin_body_on_a_heavy_one(tmp_path):
    """tools/tryon.py --scene: the default skirt made for a weight-0.1 body worn by a weight-0.9
    body in that scene's motion; outside the body (independent winding numbers) and healthy."""
    from pica_ti.io import read_xdmf_sequence
    from tests.test_placement import winding_numbers

    for name, w in (("thin", 0.1), ("heavy", 0.9)):
        (tmp_path / f"{name}.yaml").write_text(
            f"name: {name}\nbody: {{model: anny, topology: notoes_collapse10pc, phenotype: {{weight: {w}}}}}\n"
            "garments:\n  - {name: skirt, template: skirt}\nmotion: {name: walk}\n"
            "simulation: {fps: 30, frames: 3, stepper: classical}\n")
    out = tmp_path / "out"
    assert tool("tryon").main(["--scene", str(tmp_path / "heavy.yaml"), "--garment", str(tmp_path / "thin.yaml"),
                               "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["penetration_fraction_max"] < 0.01 and m["stretch_max"] < 1.5
    _, X, faces, part = read_xdmf_sequence(out / "meshes.xdmf")
    names = json.loads((out / "meshes.parts.json").read_text())["parts"]
    bf = faces[part == names.index("body")]
    sf = faces[part == names.index("skirt")]
    nb = bf.max() + 1
    w = winding_numbers(X[0][sf.min():sf.max() + 1], X[0][:nb], bf)
    assert (w > 0.5).sum() == 0


def test_tryon_bad_input_names_what_is_wrong(tiny_run, tmp_path, capsys):
    t = tool("tryon")
    assert t.main([str(tiny_run), "--garment", str(tmp_path / "nope"), "--motion", "walk",
                   "--out", str(tmp_path / "o")]) == 2
    assert "neither a fit's run folder nor a mesh file" in capsys.readouterr().err
    assert t.main([str(tiny_run), "--garment", str(tiny_run), "--out", str(tmp_path / "o")]) == 2
    assert "--motion is required" in capsys.readouterr().err
    assert t.main(["--garment", str(tiny_run), "--out", str(tmp_path / "o")]) == 2
    assert "exactly one of RUN_A" in capsys.readouterr().err
    mesh = str(ROOT / "pica_ti" / "scenes" / "placement" / "meshes" / "skirt_cm_zup.obj")
    assert t.main([str(tiny_run), "--garment", mesh, "--colour", "red", "--motion", "walk",
                   "--out", str(tmp_path / "o")]) == 2
    assert "--colour: expected three numbers in [0, 1]" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@torch.no_grad()
def test_tryon_with_a_mesh_garment_renders_it_in_its_colour(tiny_run, tmp_path):
    """A bare mesh (the placement case in centimetres, z up) in one colour on avatar A: the
    tool runs, and A's render shows that colour where the labels say clothing."""
    from pica_ti.avatar.run_dir import load_run
    from pica_ti.avatar.tryon import try_on_mesh
    from pica_ti.body.motion import make_motion
    from pica_ti.sim.scene import SCENE_DIR

    mesh = SCENE_DIR / "placement" / "meshes" / "skirt_cm_zup.obj"
    out = tmp_path / "m"
    assert tool("tryon").main([str(tiny_run), "--garment", str(mesh), "--units", "cm", "--up", "z", "--colour",
                               "0.1,0.8,0.2", "--motion", "walk", "--frames", "2", "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["tryon"]["garment_kind"] == "mesh" and m["penetration_fraction_max"] < 0.01
    A = load_run(tiny_run)
    _, cams = A.cameras(["cam00"])
    t = try_on_mesh(A.avatar, mesh, (0.1, 0.8, 0.2), cams, units="cm", up="z")
    mo = make_motion("rest", frames=2, fps=30, bone_names=list(A.avatar.body.bone_names))
    bx, _ = own_meshes(A.avatar, mo)
    from pica_ti.body.rig import linear_blend_skinning

    G = A.avatar.body.transforms(torch.from_numpy(mo.rotvec[:1]).float())
    cx = linear_blend_skinning(torch.from_numpy(t.layers.cloth_rest).float(),
                               torch.from_numpy(t.layers.cloth_weights).float(), G)[0].numpy()
    _, mean = clothing_histogram(t.render_gaussians(t.gaussians_at(bx, cx, mo.rotvec[0], cams[0].center), cams[0]))
    assert np.abs(mean - [0.1, 0.8, 0.2]).max() < 0.08, mean
