"""tools/render.py on a small synthetic simulation: PNG frames, MP4s, 3DGS PLY, bad input."""
import importlib.util
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from pica_ti.io import write_xdmf_sequence
from pica_ti.splat.gaussians import PLY_FIELDS, read_3dgs_ply

ROOT = Path(__file__).resolve().parent.parent


def _tool():
    spec = importlib.util.spec_from_file_location("render_tool", ROOT / "tools" / "render.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    """A 'body' (sphere over a box) and a 'skirt' (open tube) moving sideways for 4 frames."""
    d = tmp_path_factory.mktemp("sim")
    head = trimesh.creation.icosphere(subdivisions=2, radius=0.2)
    head.apply_translation([0, 1.5, 0])
    torso = trimesh.creation.box(extents=[0.5, 0.8, 0.3])
    torso.apply_translation([0, 0.9, 0])
    body = trimesh.util.concatenate([head, torso])
    tube = trimesh.creation.cylinder(radius=0.35, height=0.4, sections=24)       # axis along z
    tube.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))  # axis along y
    tube.apply_translation([0, 0.6, 0])
    keep = np.abs(tube.face_normals[:, 1]) < 0.5          # drop the caps (normals along the axis): an open tube
    skirt = trimesh.Trimesh(tube.vertices, tube.faces[keep], process=False)
    T = 4
    shift = np.linspace(0, 0.15, T)[:, None, None] * np.array([1.0, 0, 0])
    meshes = {"body": (body.vertices[None] + shift, body.faces), "skirt": (skirt.vertices[None] + 1.5 * shift, skirt.faces)}
    write_xdmf_sequence(d / "meshes.xdmf", meshes, np.arange(T) / 30.0)
    return d


def test_render_tool_writes_frames_videos_and_ply(sim_dir, tmp_path):
    out = tmp_path / "out"
    rc = _tool().main([str(sim_dir), "--scene", "default", "--out", str(out), "--frames", "1:4", "--ply-frame", "0",
                       "--size", "48x40", "--quiet"])
    assert rc == 0
    pngs = sorted(p.name for p in (out / "frames").glob("*.png"))
    assert pngs == [f"cam{c:02d}_{t:04d}.png" for c in range(8) for t in (1, 2, 3)]     # default scene: 8 views
    a, b = cv2.imread(str(out / "frames" / "cam00_0001.png")), cv2.imread(str(out / "frames" / "cam00_0003.png"))
    assert a.shape == (40, 48, 3)
    drawn = (a < 250).any(-1)                     # the background is white
    assert 0.03 < drawn.mean() < 0.8
    assert (a.astype(int) - b).__abs__().max() > 50       # the meshes moved between frames
    # the skirt is blue-dominant, the body skin-coloured (texture follows the labels)
    px = a[drawn].astype(float)
    assert (px[:, 0] > px[:, 2] + 40).any() and (px[:, 2] > px[:, 0] + 40).any()
    for c in range(8):
        cap = cv2.VideoCapture(str(out / f"cam{c:02d}.mp4"))
        assert cap.isOpened()
        n = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            assert frame.shape == (40, 48, 3)
            n += 1
        assert n == 3
    d = read_3dgs_ply(out / "gaussians_0000.ply")
    info = json.loads((out / "render.json").read_text())
    assert list(d) == PLY_FIELDS and len(d["x"]) == info["gaussians"]
    assert set(info["gaussians_per_part"]) == {"body", "skirt"} and min(info["gaussians_per_part"].values()) > 0
    assert np.isfinite(np.stack(list(d.values()))).all()
    assert not [p for p in out.rglob(".*") if p.is_file()]          # no temporary files left behind


def test_render_tool_default_ring_when_scene_has_no_cameras(sim_dir, tmp_path):
    out = tmp_path / "ring"
    assert _tool().main([str(sim_dir), "--scene", "pants_walk", "--out", str(out), "--frames", ":1",
                         "--size", "32x32", "--quiet"]) == 0
    pngs = sorted(p.name for p in (out / "frames").glob("*.png"))
    assert pngs == [f"cam{c:02d}_0000.png" for c in range(4)]
    for p in pngs:
        img = cv2.imread(str(out / "frames" / p))
        assert 0.03 < (img < 250).any(-1).mean() < 0.9          # the ring looks at the meshes


@pytest.mark.parametrize("args, message", [
    (["--frames", "3:2"], "--frames: '3:2' is not a non-empty range"),
    (["--frames", "x"], "--frames: expected a:b"),
    (["--size", "0x10"], "--size: width and height"),
    (["--size", "big"], "--size: expected WxH"),
    (["--ply-frame", "9"], "--ply-frame: 9 is not a frame index"),
    (["--scene", "no_such_scene"], "does not exist"),
])
def test_render_tool_bad_input(sim_dir, tmp_path, capsys, args, message):
    out = tmp_path / "bad"
    argv = [str(sim_dir), "--scene", "default", "--out", str(out), "--quiet"] + args
    if "--scene" in args:
        argv = [str(sim_dir), "--out", str(out), "--quiet"] + args
    assert _tool().main(argv) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_render_tool_missing_simulation(tmp_path, capsys):
    assert _tool().main([str(tmp_path), "--scene", "default", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "meshes.xdmf is missing" in capsys.readouterr().err
