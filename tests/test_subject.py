"""Subject folders: make_subject writes a loadable subject whose masks and labels agree with
the ground-truth meshes; broken folders give SubjectError naming the file and what is wrong."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from pica_ti.avatar.raster import rasterize
from pica_ti.avatar.subject import SubjectError, load_subject

VIEWS, FRAMES, SIZE = 3, 3, (48, 40)


@pytest.fixture(scope="module")
def made(tiny_subject):
    """conftest's tiny subject: the default scene, 3 views (cam01 held out), 3 frames, 48x40."""
    return tiny_subject


@pytest.fixture
def copy(made, tmp_path):
    dst = tmp_path / "s"
    shutil.copytree(made, dst)
    return dst


def test_made_subject_loads_with_the_right_shapes(made):
    s = load_subject(made)
    W, H = SIZE
    assert s.images.shape == (VIEWS, FRAMES, H, W, 3)
    assert s.masks.shape == s.labels.shape == (VIEWS, FRAMES, H, W)
    assert s.split() == ([0, 2], [1])
    assert s.rotvec.shape[0] == FRAMES and s.rotvec.shape[2] == 3
    assert len(s.bone_names) == s.rotvec.shape[1]
    assert (s.masks > 0).any() and (s.labels > 0).any()
    assert (s.labels.astype(int) <= s.masks.astype(int) + 2).all()


def test_masks_agree_with_the_ground_truth_meshes(made):
    """A pixel whose centre a true mesh covers (checked with one sample per pixel) is in the mask,
    and clothing pixels are labelled."""
    from pica_ti.io import read_xdmf_sequence

    s = load_subject(made)
    _, X, _, part = read_xdmf_sequence(made / "gt" / "meshes.xdmf")
    can = np.load(made / "gt" / "canonical.npz")
    nb = len(can["body"])
    faces = np.concatenate([can["body_faces"], can["skirt_faces"] + nb])
    for v in range(VIEWS):
        fr = rasterize(X[FRAMES - 1], faces, s.cameras[v])
        hit = fr.face >= 0
        m = s.masks[v, FRAMES - 1]
        # full coverage at the sample point means at least a quarter of the 2x2 samples hit
        assert (m[hit] >= 255 // 4).all()
        assert (m[~hit] <= 255 * 3 // 4).all()
        cloth = fr.face >= len(can["body_faces"])
        assert (s.labels[v, FRAMES - 1][cloth] >= 255 // 4).all()


def test_missing_view_folder(copy):
    shutil.rmtree(copy / "images" / "cam02")
    with pytest.raises(SubjectError, match=r"images/cam02.*missing folder for view 'cam02'"):
        load_subject(copy)


def test_missing_frame(copy):
    (copy / "masks" / "cam00" / "0002.png").unlink()
    with pytest.raises(SubjectError, match=r"masks/cam00/0002.png: missing \(view 'cam00', frame 2\)"):
        load_subject(copy)


def test_view_without_camera(copy):
    cams = json.loads((copy / "cameras.json").read_text())
    del cams["cam01"]
    (copy / "cameras.json").write_text(json.dumps(cams))
    with pytest.raises(SubjectError, match=r"cameras.json: view 'cam01' is listed in subject.json but has no camera"):
        load_subject(copy)


def test_mismatched_image_size(copy):
    img = cv2.imread(str(copy / "images" / "cam01" / "0001.png"))
    cv2.imwrite(str(copy / "images" / "cam01" / "0001.png"), cv2.resize(img, (32, 32)))
    with pytest.raises(SubjectError, match=r"images/cam01/0001.png: image is 32x32, camera view 'cam01', frame 1 says 48x40"):
        load_subject(copy)


def test_label_outside_mask(copy):
    lab = np.zeros((SIZE[1], SIZE[0]), np.uint8)
    lab[0:3, 0:3] = 255          # the corner is background in every view
    cv2.imwrite(str(copy / "labels" / "cam00" / "0000.png"), lab)
    with pytest.raises(SubjectError, match=r"labels/cam00/0000.png: clothing label outside the foreground mask at 9 pixels"):
        load_subject(copy)


def test_mask_that_disagrees_with_its_image(copy):
    cv2.imwrite(str(copy / "masks" / "cam02" / "0001.png"), np.zeros((SIZE[1], SIZE[0]), np.uint8))
    cv2.imwrite(str(copy / "labels" / "cam02" / "0001.png"), np.zeros((SIZE[1], SIZE[0]), np.uint8))
    with pytest.raises(SubjectError, match=r"masks/cam02/0001.png: disagrees with images/cam02/0001.png"):
        load_subject(copy)


def test_bad_metadata(copy):
    meta = json.loads((copy / "subject.json").read_text())
    meta["holdout"] = ["cam09"]
    (copy / "subject.json").write_text(json.dumps(meta))
    with pytest.raises(SubjectError, match=r"subject.json: field 'holdout' must list names from 'views'"):
        load_subject(copy)
    meta["holdout"] = []
    meta["frames"] = 5
    (copy / "subject.json").write_text(json.dumps(meta))
    with pytest.raises(SubjectError, match=r"poses.npz: expected 5 frames"):
        load_subject(copy)


def test_make_subject_refuses_to_overwrite(made):
    from pica_ti.errors import PicaError
    from pica_ti.sim.scene import load_scene
    from pica_ti.avatar.synth import make_subject

    with pytest.raises(PicaError, match="exists and is not empty; pass --resume"):
        make_subject(load_scene("default"), made, VIEWS, 1, SIZE, FRAMES, progress=False)
    with pytest.raises(PicaError, match="other settings"):
        make_subject(load_scene("default"), made, VIEWS + 1, 1, SIZE, FRAMES, progress=False, resume=True)


def test_make_subject_resume_renders_only_what_is_missing(copy, monkeypatch):
    """An interrupted run (subject.json not yet written, a frame missing) resumes without
    simulating again and re-renders the missing frame to the same bytes."""
    import pica_ti.sim.rollout
    from pica_ti.sim.scene import load_scene
    from pica_ti.avatar.synth import make_subject

    want = (copy / "images" / "cam01" / "0002.png").read_bytes()
    (copy / "subject.json").unlink()
    for kind in ("images", "masks", "labels"):
        (copy / kind / "cam01" / "0002.png").unlink()

    def no_sim(*a, **k):
        raise AssertionError("the simulation ran again")

    monkeypatch.setattr(pica_ti.sim.rollout, "run_scene", no_sim)
    make_subject(load_scene("default"), copy, VIEWS, 1, SIZE, FRAMES, supersample=2, progress=False, resume=True,
                 test_motions=["spin"], pose_noise=0.0, root_noise=0.0, shape_noise=0.0)  # tiny_subject's settings
    assert (copy / "images" / "cam01" / "0002.png").read_bytes() == want
    assert load_subject(copy).frames == FRAMES
