"""Importing captures (pica_ti/avatar/capture.py, tools/import_capture.py): the tiny synthetic
subject exported in the ActorsHQ layout and imported back, and imported as a generic capture,
comes back exactly; the calibration conversion agrees with ActorsHQ's own projection formula;
broken captures give one error naming the camera, frame and file and leave no folder; a
subject without labels loads with labels None. No real ActorsHQ capture was available here."""
from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from pica_ti.avatar.capture import (CaptureError, export_actorshq, import_actorshq, import_generic,
                                    labels_from_colour, read_calibration)
from pica_ti.avatar.subject import SubjectError, load_subject

ROOT = Path(__file__).resolve().parent.parent


def _tool():
    spec = importlib.util.spec_from_file_location("import_capture_tool", ROOT / "tools" / "import_capture.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _nothing_left(out: Path):
    """Neither ``out`` nor a hidden staging folder beside it."""
    assert not out.exists()
    assert not [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]


@pytest.fixture(scope="module")
def ahq(tiny_subject, tmp_path_factory):
    """conftest's tiny subject (3 views, 3 frames, 48x40, labels) in the ActorsHQ layout."""
    return export_actorshq(tiny_subject, tmp_path_factory.mktemp("ahq") / "4x")


@pytest.fixture
def ahq_copy(ahq, tmp_path):
    dst = tmp_path / "src"
    shutil.copytree(ahq, dst)
    return dst


def _same_subject(a, b, labels=True):
    assert a.views == b.views and a.frames == b.frames
    for ca, cb in zip(a.cameras, b.cameras):
        for k in ("K", "R", "t"):
            assert np.abs(getattr(ca, k) - getattr(cb, k)).max() <= 1e-9, k
        assert (ca.width, ca.height) == (cb.width, cb.height)
    assert np.array_equal(a.images, b.images) and np.array_equal(a.masks, b.masks)
    if labels:
        assert np.array_equal(a.labels, b.labels)
    assert np.array_equal(a.rotvec, b.rotvec) and np.array_equal(a.root_translation, b.root_translation)
    assert a.bone_names == b.bone_names


def _same_png_bytes(a: Path, b: Path, kinds=("images", "masks", "labels")):
    """Both folders' PNGs were written by pica_ti.io.write_png: identical files."""
    n = 0
    for kind in kinds:
        for f in sorted((a / kind).glob("*/*.png")):
            assert f.read_bytes() == (b / kind / f.parent.name / f.name).read_bytes(), f
            n += 1
    assert n > 0


def test_actorshq_round_trip(tiny_subject, ahq, tmp_path):
    """export_actorshq then import_actorshq: cameras to 1e-9, pixels and PNG bytes identical,
    labels (--labels-from) and poses carried, and the result loads."""
    names = sorted(p.name for p in (ahq / "rgbs" / "cam01").iterdir())
    assert names == ["cam01_rgb000000.png", "cam01_rgb000001.png", "cam01_rgb000002.png"]
    assert (ahq / "masks" / "cam02" / "cam02_mask000002.png").is_file()
    assert (ahq / "calibration.csv").read_text().splitlines()[0] == "name,w,h,rx,ry,rz,tx,ty,tz,fx,fy,px,py"
    out = tmp_path / "imp"
    meta = import_actorshq(ahq, out, labels_from=ahq / "labels", poses=ahq / "poses.npz", holdout=["cam01"],
                           progress=False)
    assert meta["labels"] is True and meta["background"] is None and meta["source"]["layout"] == "actorshq"
    assert meta["source"]["frames"] == ["000000", "000001", "000002"]
    a, b = load_subject(tiny_subject), load_subject(out)
    _same_subject(a, b)
    assert b.split() == a.split()
    _same_png_bytes(tiny_subject, out)


def test_calibration_agrees_with_actorshq_projection(tmp_path):
    """A calibration.csv row (the README's example among them, with its spaced header) gives the
    camera that projects points where ActorsHQ's CameraData.projection_matrix_world2pixel does
    (K @ inv(cam2world)[:3], re-implemented here from camera_data.py), and sits at (tx, ty, tz)."""
    from scipy.spatial.transform import Rotation

    rows = [("Cam001", 4112, 3008, 3.14159265359, 0.0, 0.0, 1.0, 0.0, 230.0, 1.773863, 1.773863, 0.5, 0.5),
            ("Cam002", 1028, 752, 0.3, -1.2, 0.4, 2.5, 1.1, -3.0, 1.1, 1.5, 0.48, 0.53)]
    f = tmp_path / "calibration.csv"
    f.write_text("name, w, h, rx, ry, rz, tx, ty, tz, fx, fy, px, py\n"
                 + "".join(", ".join(map(str, r)) + "\n" for r in rows))
    cams = read_calibration(f)
    assert list(cams) == ["Cam001", "Cam002"]
    rng = np.random.default_rng(0)
    for r in rows:
        _, w, h, rx, ry, rz, tx, ty, tz, fx, fy, px, py = r
        c2w = np.eye(4)
        c2w[:3, :3] = Rotation.from_rotvec([rx, ry, rz]).as_matrix()
        c2w[:3, 3] = [tx, ty, tz]
        K = np.array([[w * fx, 0, w * px], [0, h * fy, h * py], [0, 0, 1]])
        P = K @ np.linalg.inv(c2w)[:3]
        cam = cams[r[0]]
        assert np.allclose(cam.center, [tx, ty, tz], atol=1e-9)
        X = c2w[:3, :3] @ np.array([0.2, -0.1, 2.0]) + c2w[:3, 3] + rng.normal(0, 0.1, (20, 3))  # in front
        ref = (P @ np.c_[X, np.ones(len(X))].T).T
        ours = (cam.K @ (cam.R @ X.T + cam.t[:, None])).T
        assert np.allclose(ref[:, :2] / ref[:, 2:], ours[:, :2] / ours[:, 2:], atol=1e-6)
        assert (ours[:, 2] > 0).all()  # OpenCV: in front of the camera is +z


def test_generic_round_trip(tiny_subject, tmp_path):
    """A subject folder is a generic capture: imported with its labels and poses it comes back
    exactly; without them it has no labels and the rest pose with Anny's bones."""
    out = tmp_path / "gen"
    import_generic(tiny_subject, out, labels_from=tiny_subject / "labels", poses=tiny_subject / "poses.npz",
                   holdout=["cam01"], progress=False)
    a = load_subject(tiny_subject)
    _same_subject(a, load_subject(out))
    _same_png_bytes(tiny_subject, out)
    bare = tmp_path / "bare"
    meta = import_generic(tiny_subject, bare, frames=2, views=["cam02", "cam00"], progress=False)
    assert meta["labels"] is False and meta["poses"] == "rest (none given)" and meta["background"] is None
    s = load_subject(bare)
    assert s.labels is None and s.views == ["cam02", "cam00"] and s.frames == 2
    assert np.array_equal(s.images, a.images[[2, 0], :2]) and np.array_equal(s.masks, a.masks[[2, 0], :2])
    assert s.bone_names == a.bone_names and not s.rotvec.any() and not s.root_translation.any()
    assert not (bare / "labels").exists()


def test_label_colour_key(tiny_subject, tmp_path):
    img = np.zeros((2, 3, 3), np.uint8)
    img[0, 0] = (10, 20, 200)
    img[0, 1] = (40, 20, 200)
    img[1, 2] = (10, 20, 200)
    mask = np.array([[255, 255, 0], [0, 0, 128]], np.uint8)
    lab = labels_from_colour(img, mask, (12, 18, 205), 10)
    assert lab.tolist() == [[255, 0, 0], [0, 0, 128]]  # within tol and inside the mask, at the mask's value
    out = tmp_path / "col"
    import_generic(tiny_subject, out, label_colour=(40, 60, 150), label_tol=80, progress=False)
    s, a = load_subject(out), load_subject(tiny_subject)
    assert s.labels is not None and (s.labels > 0).any() and (s.labels <= s.masks).all()
    assert np.array_equal(s.labels[0, 0], labels_from_colour(a.images[0, 0], a.masks[0, 0], (40, 60, 150), 80))


def test_crop_square_and_cameras_of_two_sizes(tiny_subject, tmp_path):
    """A portrait camera among landscape ones is refused (one image size per subject) unless
    --crop-square takes centred squares; the crop shifts the principal point by its offset."""
    src = tmp_path / "src"
    for k in ("images", "masks"):
        shutil.copytree(tiny_subject / k, src / k)
    cams = json.loads((tiny_subject / "cameras.json").read_text())
    cams["cam02"].update(width=40, height=48)  # turned: the images below are transposed to match
    (src / "cameras.json").write_text(json.dumps(cams))
    for k in ("images", "masks"):
        for f in (src / k / "cam02").iterdir():
            a = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(f), np.ascontiguousarray(np.swapaxes(a, 0, 1)))
    out = tmp_path / "out"
    with pytest.raises(CaptureError, match=r"different image sizes \(48x40: cam00, cam01; 40x48: cam02\).*"
                                           "--crop-square"):
        import_generic(src, out, progress=False)
    _nothing_left(out)
    import_generic(src, out, crop_square=True, progress=False)
    s, a = load_subject(out), load_subject(tiny_subject)
    assert (s.cameras[0].width, s.cameras[0].height) == (40, 40)
    assert s.cameras[0].K[0, 2] == a.cameras[0].K[0, 2] - 4 and s.cameras[0].K[1, 2] == a.cameras[0].K[1, 2]
    assert np.array_equal(s.images[0], a.images[0][:, :, 4:44])


# ----------------------------------------------------------------------------- bad captures
def test_missing_mask_names_camera_and_frame(ahq_copy, tmp_path):
    (ahq_copy / "masks" / "cam02" / "cam02_mask000001.png").unlink()
    out = tmp_path / "out"
    with pytest.raises(CaptureError, match=r"masks/cam02/cam02_mask000001.png: missing: the mask of camera 'cam02', "
                                           r"frame 1 \(cam02_rgb000001.png\)"):
        import_actorshq(ahq_copy, out, progress=False)
    _nothing_left(out)


def test_camera_without_images(ahq_copy, tmp_path):
    out = tmp_path / "out"
    for f in (ahq_copy / "rgbs" / "cam01").iterdir():
        f.unlink()
    with pytest.raises(CaptureError, match=r"rgbs/cam01: camera 'cam01' has no images"):
        import_actorshq(ahq_copy, out, progress=False)
    shutil.rmtree(ahq_copy / "rgbs" / "cam01")
    with pytest.raises(CaptureError, match=r"rgbs/cam01: missing: camera 'cam01' of .*calibration.csv has no images; "
                                           "pass --views"):
        import_actorshq(ahq_copy, out, progress=False)
    _nothing_left(out)
    import_actorshq(ahq_copy, out, views=["cam00", "cam02"], progress=False)  # the others import
    assert load_subject(out).views == ["cam00", "cam02"]


def test_image_folder_without_camera(ahq_copy, tmp_path):
    (ahq_copy / "rgbs" / "cam07").mkdir()
    shutil.copy(ahq_copy / "rgbs" / "cam00" / "cam00_rgb000000.png",
                ahq_copy / "rgbs" / "cam07" / "cam07_rgb000000.png")
    out = tmp_path / "out"
    with pytest.raises(CaptureError, match=r"rgbs/cam07: image folder of camera 'cam07', which .*calibration.csv does "
                                           "not have"):
        import_actorshq(ahq_copy, out, progress=False)
    _nothing_left(out)


def test_frame_missing_in_one_camera(ahq_copy, tmp_path):
    (ahq_copy / "rgbs" / "cam01" / "cam01_rgb000002.png").unlink()
    out = tmp_path / "out"
    with pytest.raises(CaptureError, match=r"cam01_rgb000002.jpg: missing \(nor .png\): camera 'cam01' has no image of "
                                           r"frame 2 \(camera 'cam00' has cam00_rgb000002.png\)"):
        import_actorshq(ahq_copy, out, progress=False)
    import_actorshq(ahq_copy, out, frames=2, progress=False)
    assert load_subject(out).frames == 2


def test_images_of_mixed_sizes_leave_nothing(ahq_copy, tmp_path):
    """The bad image is the last frame: earlier frames were written when it is found, and the
    staging folder goes with them."""
    f = ahq_copy / "rgbs" / "cam00" / "cam00_rgb000002.png"
    cv2.imwrite(str(f), cv2.resize(cv2.imread(str(f)), (32, 32)))
    out = tmp_path / "out"
    with pytest.raises(CaptureError, match=r"rgbs/cam00/cam00_rgb000002.png: image is 32x32 but cam00_rgb000000.png "
                                           r"of the same camera is 48x40 \(camera 'cam00', frame 000002\); images of "
                                           "mixed sizes within a camera"):
        import_actorshq(ahq_copy, out, progress=False)
    _nothing_left(out)


def test_image_size_that_disagrees_with_the_calibration(ahq_copy, tmp_path):
    f = ahq_copy / "calibration.csv"
    f.write_text(f.read_text().replace(",48,40,", ",50,40,"))  # every camera, so they still share one size
    out = tmp_path / "out"
    with pytest.raises(CaptureError, match=r"rgbs/cam00/cam00_rgb000000.png: image is 48x40, the calibration says "
                                           r"camera 'cam00' is 50x40 \(camera 'cam00', frame 000000\)"):
        import_actorshq(ahq_copy, out, progress=False)
    _nothing_left(out)


def test_jpg_images_are_read(ahq_copy, tmp_path):
    """ActorsHQ ships its rgbs as JPG: decoded once (as cv2 decodes them) and stored as PNG; a
    frame given both as JPG and PNG is refused."""
    want = []
    for f in sorted((ahq_copy / "rgbs" / "cam01").iterdir()):
        j = f.with_suffix(".jpg")
        cv2.imwrite(str(j), cv2.imread(str(f)), [cv2.IMWRITE_JPEG_QUALITY, 95])
        want.append(cv2.imread(str(j))[..., ::-1])
        shutil.copy(f, tmp_path / f.name)
        f.unlink()
    out = tmp_path / "out"
    import_actorshq(ahq_copy, out, progress=False)
    assert np.array_equal(load_subject(out).images[1], np.stack(want))
    shutil.copy(tmp_path / "cam01_rgb000001.png", ahq_copy / "rgbs" / "cam01")
    with pytest.raises(CaptureError, match=r"cam01_rgb000001.png: frame 1 of camera 'cam01' is also in "
                                           r"cam01_rgb000001.jpg; keep one"):
        import_actorshq(ahq_copy, tmp_path / "out2", progress=False)


def test_malformed_calibration_number_through_the_tool(ahq_copy, tmp_path, capsys):
    f = ahq_copy / "calibration.csv"
    lines = f.read_text().splitlines()
    cells = lines[2].split(",")
    cells[9] = "1.0O59"  # fx of cam01, with a letter O
    lines[2] = ",".join(cells)
    f.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    assert _tool().main([str(ahq_copy), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")
    assert "calibration.csv: line 3 (camera 'cam01'): column 'fx' is not a number: '1.0O59'" in err[0]
    _nothing_left(out)


def test_tool_imports_and_refuses_bad_options(tiny_subject, tmp_path, capsys):
    tool = _tool()
    out = tmp_path / "out"
    assert tool.main([str(tiny_subject), "--out", str(out), "--frames", "2", "--views", "cam00,cam02",
                      "--holdout", "cam02", "--labels-from", str(tiny_subject / "labels"), "--quiet"]) == 0
    s = load_subject(out)
    assert s.views == ["cam00", "cam02"] and s.holdout == ["cam02"] and s.frames == 2 and s.labels is not None
    for args, words in ((["--label-colour", "1,2"], "--label-colour: expected 3 comma-separated numbers"),
                        (["--labels-from", "x", "--label-colour", "1,2,3"], "give one source of clothing labels"),
                        (["--views", "cam00,cam09"], "--views: no camera 'cam09'"),
                        (["--frames", "7"], "--frames: asked for 7 frames"),
                        (["--holdout", "cam00,cam01,cam02"], "--holdout: names must be distinct and leave a training"),
                        (["--background", "0,0,0", "--views", "cam00"], None)):
        o = tmp_path / "bad"
        rc = tool.main([str(tiny_subject), "--out", str(o), "--quiet", *args])
        err = capsys.readouterr().err
        if words is None:  # the synthetic background is black: accepted and checked
            assert rc == 0, err
            shutil.rmtree(o)
            continue
        assert rc == 2 and words in err and err.count("\n") == 1, (args, err)
        _nothing_left(o)
    # the output folder must be new or empty
    assert tool.main([str(tiny_subject), "--out", str(out), "--quiet"]) == 2
    assert "exists and is not empty" in capsys.readouterr().err


def test_interrupt_leaves_no_folder(tiny_subject, tmp_path, monkeypatch):
    import pica_ti.io

    calls = []
    real = pica_ti.io.write_png

    def stop(*a, **k):
        calls.append(1)
        if len(calls) == 5:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(pica_ti.io, "write_png", stop)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        import_generic(tiny_subject, out, progress=False)
    assert len(calls) == 5
    _nothing_left(out)


def test_distortion_poses_and_cameras_refused(tiny_subject, tmp_path):
    out = tmp_path / "out"
    cams = json.loads((tiny_subject / "cameras.json").read_text())
    cams["cam01"]["dist"] = [0.1, 0, 0, 0, 0]
    cf = tmp_path / "cams.json"
    cf.write_text(json.dumps(cams))
    with pytest.raises(CaptureError, match=r"cams.json: cam01.dist: distortion \[0.1, 0.0, 0.0, 0.0, 0.0\] is not "
                                           "zero; .*undistort"):
        import_generic(tiny_subject, out, cameras=cf, progress=False)
    cams["cam01"]["dist"] = [0, 0, 0, 0, 0]
    cams["cam01"]["rvec"] = [0, 0, 0]
    cf.write_text(json.dumps(cams))
    with pytest.raises(CaptureError, match=r"cam01: unknown field\(s\) 'rvec'"):
        import_generic(tiny_subject, out, cameras=cf, progress=False)
    smpl = tmp_path / "smplx.npz"
    np.savez(smpl, global_orient=np.zeros((3, 3)), body_pose=np.zeros((3, 63)), transl=np.zeros((3, 3)))
    with pytest.raises(CaptureError, match="SMPL/SMPL-X parameters .*only Anny-rig poses are accepted"):
        import_generic(tiny_subject, out, poses=smpl, progress=False)
    z = dict(np.load(tiny_subject / "poses.npz"))
    bad = tmp_path / "bones.npz"
    np.savez(bad, **{**z, "bone_names": np.array(["hip"] + list(z["bone_names"][1:]))})
    with pytest.raises(CaptureError, match=r"'bone_names' do not match the Anny rig .*index 0: 'hip'"):
        import_generic(tiny_subject, out, poses=bad, progress=False)
    np.savez(bad, **{**z, "rotvec": z["rotvec"][:2], "root_translation": z["root_translation"][:2]})
    with pytest.raises(CaptureError, match="2 frames, expected 3"):
        import_generic(tiny_subject, out, poses=bad, progress=False)
    _nothing_left(out)
    # a pose file of the whole capture serves a shorter import: its first frames are taken
    import_generic(tiny_subject, out, frames=2, poses=tiny_subject / "poses.npz", progress=False)
    assert np.array_equal(load_subject(out).rotvec, z["rotvec"][:2])


# ----------------------------------------------------------------------------- subject without labels
def test_subject_without_labels_loads_with_labels_none(tiny_subject, tmp_path):
    s = tmp_path / "s"
    shutil.copytree(tiny_subject, s)
    shutil.rmtree(s / "labels")
    sub = load_subject(s)
    assert sub.labels is None and sub.images.shape[:2] == (3, 3)
    meta = json.loads((s / "subject.json").read_text())
    meta["background"] = None
    meta["labels"] = False
    (s / "subject.json").write_text(json.dumps(meta))
    assert load_subject(s).labels is None
    meta["labels"] = True  # declared, so every label must be there
    (s / "subject.json").write_text(json.dumps(meta))
    with pytest.raises(SubjectError, match=r"labels/cam00: missing folder for view 'cam00' \(labels\)"):
        load_subject(s)
    shutil.copytree(tiny_subject / "labels", s / "labels")
    (s / "labels" / "cam01" / "0002.png").unlink()
    with pytest.raises(SubjectError, match=r"labels/cam01/0002.png: missing \(view 'cam01', frame 2\)"):
        load_subject(s)
    meta["labels"] = False  # says none, but has a folder
    (s / "subject.json").write_text(json.dumps(meta))
    with pytest.raises(SubjectError, match="field 'labels' is false but .*labels exists"):
        load_subject(s)
    meta["labels"] = "yes"
    (s / "subject.json").write_text(json.dumps(meta))
    with pytest.raises(SubjectError, match="field 'labels' must be true, false or absent"):
        load_subject(s)
