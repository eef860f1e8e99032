"""Estimated inputs of synthetic subjects (issue 18): the pose and shape error model, the
linearised Anny shape the fit corrects, the off-ring cameras, and the error report against
the truth."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from pica_ti.body.estimates import (CORR_S, TRACKED_BONES, noisy_phenotype, noisy_pose, pose_error,
                                    rotation_error_deg, smooth_noise, tracked_indices)


def test_smooth_noise_has_the_stated_rms_and_is_smooth():
    """Every 3-vector's RMS length is the one asked for, and the error is smooth: its
    frame-to-frame change is well below that of white noise of the same RMS (for which the
    change's RMS is sqrt(2) times the RMS)."""
    rng = np.random.default_rng(3)
    e = smooth_noise(60, 3 * 7, 0.05, 30.0, rng)
    assert e.shape == (60, 7, 3)
    rms = np.sqrt((e ** 2).sum(-1).mean(0))
    np.testing.assert_allclose(rms, 0.05, rtol=1e-12)
    step = np.sqrt((np.diff(e, axis=0) ** 2).sum(-1).mean(0))
    assert (step < 0.35 * 0.05).all()         # white noise: sqrt(2) * 0.05
    white = smooth_noise(60, 3 * 7, 0.05, 30.0, np.random.default_rng(3), corr_s=1e-9)
    assert (np.sqrt((np.diff(white, axis=0) ** 2).sum(-1).mean(0)) > 0.9 * 0.05).all()  # the ablation fails it


def test_noisy_pose_moves_the_tracked_joints_by_the_stated_angle(body):
    """Each tracked joint is off by exactly 3 degrees RMS over the frames (the geodesic angle,
    computed independently with scipy), the other bones and the frames' count are untouched,
    and the root is 1 cm RMS off."""
    from pica_ti.body.motion import make_motion

    m = make_motion("walk", frames=40, fps=30.0, bone_names=list(body.bone_names))
    rv, tr = noisy_pose(m.rotvec, m.root_translation, m.bone_names, 30.0, 3.0, 0.01, np.random.default_rng(0))
    idx = tracked_indices(body.bone_names)
    assert len(idx) == len(TRACKED_BONES) == 20
    ang = np.degrees((Rotation.from_rotvec(rv[:, idx].reshape(-1, 3)).inv()
                      * Rotation.from_rotvec(m.rotvec[:, idx].reshape(-1, 3))).magnitude()).reshape(40, -1)
    np.testing.assert_allclose(np.sqrt((ang ** 2).mean(0)), 3.0, rtol=1e-6)
    np.testing.assert_allclose(rotation_error_deg(rv[:, idx], m.rotvec[:, idx]), ang, atol=1e-6)
    other = np.setdiff1d(np.arange(body.num_bones), idx)
    np.testing.assert_array_equal(rv[:, other], m.rotvec[:, other])
    assert math.isclose(np.sqrt(((tr - m.root_translation) ** 2).sum(-1).mean()), 0.01, rel_tol=1e-9)
    rep = pose_error(rv, tr, m.rotvec, m.root_translation, body.bone_names)
    assert math.isclose(rep["joint_deg_rms"], 3.0, rel_tol=1e-6) and 2.0 < rep["joint_deg_mean"] < 3.0
    assert pose_error(m.rotvec, m.root_translation, m.rotvec, m.root_translation, body.bone_names)["joint_deg_mean"] < 1e-4


def test_noisy_phenotype_stays_in_range_and_zero_noise_is_the_truth():
    rng = np.random.default_rng(1)
    ph = noisy_phenotype({"height": 0.99, "age": 0.0}, 0.05, rng)
    assert set(ph) == {"gender", "age", "muscle", "weight", "height", "proportions"}
    assert all(0.0 <= v <= 1.0 for v in ph.values())
    assert noisy_phenotype({"height": 0.7}, 0.0, rng)["height"] == 0.7


def test_linearised_shape_matches_anny_and_moves_the_skeleton(body):
    """The avatar's shape correction along the phenotype basis reproduces Anny's own mesh and
    bone heads at the corrected phenotype (independent evaluation) within 1 mm for a step in
    age and height together (the keys that move the body by centimetres; measured 0.52 mm at
    most, from their interaction: each alone is linear to 1e-3 mm), and its skinning
    transforms are Anny's rig at that phenotype."""
    from pica_ti.avatar.model import Avatar
    from pica_ti.body.rig import load_anny
    from pica_ti.body.shape import phenotype_basis

    basis = phenotype_basis({}, "notoes_collapse10pc")
    J = body.num_bones
    av = Avatar(body, np.zeros((3, 3)), np.array([[0, 1, 2]]), np.full((3, J), 1.0 / J), np.zeros((1, J, 3)),
                np.zeros((1, 3)), np.ones(body.faces.shape[0], np.int64), np.ones(1, np.int64))
    av.phenotype = dict(basis.base)
    av.set_shape_basis(basis.keys, basis.dv, basis.dh)
    d = torch.zeros(len(basis.keys))
    d[basis.keys.index("age")] = 0.04
    d[basis.keys.index("height")] = -0.03
    with torch.no_grad():
        av.shape_delta.copy_(d)
    ref = load_anny(av.fitted_phenotype(), "notoes_collapse10pc")
    v, h = (x.detach() for x in av.rest_shape())
    moved = 1e3 * float((ref.rest_vertices - body.rest_vertices).norm(dim=1).mean())
    assert moved > 10.0                          # the correction is a centimetre or more ...
    assert 1e3 * float((v - ref.rest_vertices).norm(dim=1).max()) < 1.0   # ... and right to 1 mm
    assert 1e3 * float((h - ref.bone_heads).norm(dim=1).max()) < 1.0
    rot = 0.3 * torch.randn(2, J, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    root = torch.tensor([[0.1, 0.0, 0.2], [0.0, 0.05, 0.0]], dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(av.body_transforms(rot, root), ref.transforms(rot, root), atol=2e-3, rtol=0)
    # without the basis (the ablation) the skeleton stays the estimate's, centimetres away
    assert float((body.bone_heads - ref.bone_heads).norm(dim=1).max()) > 0.01


def test_the_garment_follows_the_shape_correction(body):
    """The clothing template moves with the body's shape correction as the template maker
    places it on the corrected body (independent: the skirt rebuilt on Anny at that
    phenotype). A step in age and height moves the rebuilt skirt's waistband by 11.8 mm;
    the translation predicts it to 2.9 mm (the rebuilt top loop's own jitter, x), and a
    garment left where it was placed (the avatar before session 15) misses by all of it.
    A uniform body shift moves the garment by exactly that shift."""
    from pica_ti.avatar.model import Avatar, garment_shape_translation
    from pica_ti.body.rig import load_anny
    from pica_ti.body.shape import phenotype_basis
    from pica_ti.cloth.garment import make_template

    basis = phenotype_basis({}, "notoes_collapse10pc")
    bv, bf = body.rest_vertices.numpy(), body.faces.numpy()
    g0 = make_template("skirt", body, {})
    dc = garment_shape_translation(g0.rest_vertices, g0.pinned, bv, bf, basis.dv.numpy())
    d = np.zeros(len(basis.keys))
    d[basis.keys.index("age")] = 0.04
    d[basis.keys.index("height")] = -0.03
    g1 = make_template("skirt", load_anny({k: basis.base[k] + d[i] for i, k in enumerate(basis.keys)},
                                          "notoes_collapse10pc"), {})
    moved = g1.rest_vertices[g1.pinned].mean(0) - g0.rest_vertices[g0.pinned].mean(0)
    assert 1e3 * np.linalg.norm(moved) > 10.0
    assert 1e3 * np.linalg.norm(d @ dc - moved) < 4.0
    # the avatar applies it, through its shape parameters (differentiably)
    J = body.num_bones
    av = Avatar(body, g0.rest_vertices, g0.faces, g0.skin_weights, np.zeros((1, J, 3)), np.zeros((1, 3)),
                np.ones(body.faces.shape[0], np.int64), np.ones(len(g0.faces), np.int64))
    av.set_shape_basis(basis.keys, basis.dv, basis.dh, dc)
    with torch.no_grad():
        av.shape_delta.copy_(torch.as_tensor(d, dtype=torch.float32))
    got = (av.cloth_rest_shape() - av.cloth_rest).detach().numpy()
    np.testing.assert_allclose(got, np.broadcast_to(d @ dc, got.shape), atol=1e-6)
    # analytic: a body moved bodily by s moves any garment by s, anchored or not
    s = np.array([0.01, -0.02, 0.03])
    dv = np.broadcast_to(s, (1,) + bv.shape)
    np.testing.assert_allclose(garment_shape_translation(g0.rest_vertices, g0.pinned, bv, bf, dv)[0], s, atol=1e-12)
    np.testing.assert_allclose(garment_shape_translation(g0.rest_vertices, [], bv, bf, dv)[0], s, atol=1e-12)


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    """A 2-frame subject with the default estimate errors and 2 off-ring cameras."""
    from pica_ti.avatar.synth import make_subject
    from pica_ti.sim.scene import load_scene

    out = tmp_path_factory.mktemp("noisy") / "s"
    meta = make_subject(load_scene("default"), out, 4, 1, (32, 32), 2, supersample=1, progress=False, offring=2)
    return out, meta


def test_subject_declares_the_estimate_and_keeps_the_truth_in_gt(noisy):
    from pica_ti.avatar.subject import load_subject
    from pica_ti.avatar.synth import load_truth

    out, meta = noisy
    s = load_subject(out)
    truth = load_truth(out)
    rep = pose_error(s.rotvec, s.root_translation, truth["rotvec"], truth["root_translation"], s.bone_names)
    assert 1.0 < rep["joint_deg_mean"] < 3.0 and 3.0 < rep["root_mm_mean"] < 15.0
    assert meta["estimates"]["pose_noise_deg"] == 3.0 and meta["estimates"]["corr_s"] == CORR_S
    gt_body = json.loads((out / "gt" / "body.json").read_text())
    assert gt_body["phenotype"]["height"] == 0.5                    # the scene's
    assert meta["body"]["phenotype"] != gt_body["phenotype"]        # the estimate's
    assert max(abs(meta["body"]["phenotype"][k] - gt_body["phenotype"][k]) for k in gt_body["phenotype"]) < 0.25


def test_offring_cameras_sit_off_the_ring_and_are_held_out(noisy):
    """off00 is at least 15 degrees above the ring's elevation angle and 20% nearer the target,
    off01 at least 15 below and 20% farther; both are held out and listed as off-ring."""
    from pica_ti.avatar.subject import load_cameras

    out, meta = noisy
    assert meta["holdout_offring"] == ["off00", "off01"]
    assert set(meta["holdout_offring"]) <= set(meta["holdout"])
    names, cams = load_cameras(out)
    target = np.array([0.0, 0.9, 0.0])

    def elev_dist(c):
        d = c.center - target
        return math.degrees(math.atan2(d[1], math.hypot(d[0], d[2]))), float(np.linalg.norm(d))

    e_ring, r_ring = elev_dist(cams[names.index("cam00")])
    e0, r0 = elev_dist(cams[names.index("off00")])
    e1, r1 = elev_dist(cams[names.index("off01")])
    assert e0 - e_ring >= 15.0 - 1e-9 and r0 <= 0.8 * r_ring + 1e-9
    assert e_ring - e1 >= 15.0 - 1e-9 and r1 >= 1.2 * r_ring - 1e-9
    for c in (cams[names.index("off00")], cams[names.index("off01")]):   # they look at the person
        p = c.R @ target + c.t
        u = c.K @ p
        assert p[2] > 0 and abs(u[0] / u[2] - 16) < 1e-6 and abs(u[1] / u[2] - 16) < 1e-6


def test_estimate_report_against_the_truth(noisy):
    """estimate_errors: the declared pose's error before, and none after when the correction
    is set to the truth (rotvec0 + delta is the true pose); the shape error falls to the
    basis' linearisation error when the phenotype correction is set to the truth."""
    from pica_ti.avatar.fit import estimate_errors
    from pica_ti.avatar.model import build_avatar
    from pica_ti.avatar.subject import load_subject
    from pica_ti.avatar.synth import load_truth

    out, meta = noisy
    s = load_subject(out)
    av = build_avatar(s, fit_shape=True)
    rep0 = estimate_errors(av, s)
    assert rep0["pose"]["before"] == rep0["pose"]["after"]
    assert rep0["shape"]["before_mm"] > 3.0
    truth = load_truth(out)
    with torch.no_grad():
        av.pose_delta.copy_(torch.as_tensor(truth["rotvec"] - s.rotvec, dtype=torch.float32))
        av.root_delta.copy_(torch.as_tensor(truth["root_translation"] - s.root_translation, dtype=torch.float32))
        true_ph = json.loads((out / "gt" / "body.json").read_text())["phenotype"]
        av.shape_delta.copy_(torch.tensor([true_ph[k] - av.phenotype[k] for k in av.shape_keys]))
    rep = estimate_errors(av, s)
    assert rep["pose"]["after"]["joint_deg_mean"] < 0.01 and rep["pose"]["after"]["root_mm_mean"] < 0.01
    assert rep["pose"]["removed_fraction"]["joint_deg_mean"] > 0.99 and rep["pose"]["removed_fraction"]["joint_mm"] > 0.99
    assert rep["pose"]["before"]["joint_mm"] > 5.0 and rep["pose"]["after"]["vertex_mm"] < 0.05
    assert rep["shape"]["after_mm"] < 1.5 and rep["shape"]["phenotype_after"] < 1e-6   # linearisation: 0.6 mm
    assert rep["clothing_chamfer_mm"]["mean"] < 60.0 and len(rep["clothing_chamfer_mm"]["per_frame"]) == 2


def test_chamfer_of_a_shifted_sheet_is_the_shift():
    """chamfer_mm against an analytic case: a square sheet and its copy 5 mm along its
    normal are 5 mm apart both ways; a sheet against itself is 0."""
    from pica_ti.avatar.evaluate import chamfer_mm

    g = np.linspace(0.0, 0.2, 6)
    X, Y = np.meshgrid(g, g)
    v = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    f = []
    for i in range(5):
        for j in range(5):
            a = i * 6 + j
            f += [[a, a + 1, a + 7], [a, a + 7, a + 6]]
    f = np.array(f)
    assert chamfer_mm(v, f, v, f) < 1e-9
    assert math.isclose(chamfer_mm(v + [0, 0, 0.005], f, v, f), 5.0, rel_tol=1e-9)


def test_the_fit_removes_joint_position_error(tmp_path):
    """A 4-view 64x64 subject (the person about 25 px tall) whose declared pose is 15 degrees
    off per tracked joint (shape true): 200 steps of the fit bring the tracked joints'
    position error on the true body below 75% of the estimate's, and the skinned vertices'
    below 70%. With the pose correction's learning rate at zero (the ablation, a few steps
    suffice) both stay the estimate's, so the bounds fail. Measured here: joints 142.3 ->
    90.4 mm, vertices 200.6 -> 113.8 mm; the per-joint angle error stays at 14.8 degrees (a
    chain of bones reaches the same joints with other angles, and a bone's twist is barely
    visible)."""
    from pica_ti.avatar.fit import FitConfig, estimate_errors, fit
    from pica_ti.avatar.subject import load_subject
    from pica_ti.avatar.synth import make_subject
    from pica_ti.sim.scene import load_scene

    torch.set_num_threads(1)
    out = tmp_path / "s"
    make_subject(load_scene("default"), out, 4, 1, (64, 64), 2, supersample=1, progress=False, pose_noise=15.0,
                 root_noise=0.0, shape_noise=0.0)
    s = load_subject(out)
    reps = {}
    for name, lr, iters in (("fit", 3e-3, 200), ("ablation", 0.0, 5)):
        torch.manual_seed(0)
        av, _ = fit(s, tmp_path / name, FitConfig(iters=iters, minutes=1e4, lr_pose=lr, fit_shape=False),
                    progress=False)
        reps[name] = estimate_errors(av, s)["pose"]
    b = reps["fit"]["before"]
    assert b["joint_mm"] > 100.0
    assert reps["fit"]["after"]["joint_mm"] < 0.75 * b["joint_mm"]
    assert reps["fit"]["after"]["vertex_mm"] < 0.7 * b["vertex_mm"]
    assert reps["ablation"]["after"]["joint_mm"] > 0.99 * b["joint_mm"]
    assert reps["ablation"]["after"]["vertex_mm"] > 0.99 * b["vertex_mm"]


def test_fit_tool_reports_ring_and_offring_views_apart_from_a_rough_template(noisy, tmp_path):
    """tools/fit.py from a rough template (20% longer, 30% more flare than the truth): the
    clothing layer is that template, metrics.json leads with the masked protocol for the ring
    views and, apart, the off-ring ones, and reports the estimate's errors and the clothing's
    chamfer distance at the start and the end."""
    import importlib.util
    from pathlib import Path

    from pica_ti.avatar.model import avatar_from_checkpoint
    from pica_ti.cloth.garment import make_template
    from pica_ti.body.rig import load_anny

    out_s, meta = noisy
    spec = importlib.util.spec_from_file_location("fit_tool", Path(__file__).resolve().parent.parent / "tools" / "fit.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "run"
    assert mod.main([str(out_s), "--out", str(out), "--iters", "3", "--quiet", "--garment-template", "skirt",
                     "--garment-params", "length=0.54,flare=0.208"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert list(m)[:3] == ["protocol", "masked", "masked_offring"]
    assert m["masked"]["views"] == meta["holdout"][:1] and m["masked_offring"]["views"] == ["off00", "off01"]
    assert 0 < m["masked"]["ssim"] < 1 and m["masked"]["psnr"] < m["psnr"]   # the background flatters the full frame
    assert m["estimates"]["pose"]["before"]["joint_deg_mean"] > 1.0
    assert m["clothing_chamfer_mm_start"]["mean"] > 5.0 and len(m["estimates"]["clothing_chamfer_mm"]["per_frame"]) == 2
    av = avatar_from_checkpoint(out / "avatar.pt")
    body = load_anny(meta["body"]["phenotype"], "notoes_collapse10pc")
    rough = make_template("skirt", body, {"length": 0.54, "flare": 0.208})
    assert av.cloth_rest.shape[0] == len(rough.rest_vertices)
    assert av.shape_delta.numel() == 6 and av.fitted_phenotype() != av.phenotype
