"""The physics-integrated avatar: a fitted avatar driven through a motion it never saw
(tools/animate.py), scored against the truth (tools/evaluate.py), and the test motions of a
synthetic subject (tools/make_subject.py --test-motion)."""
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from pica_ti.avatar.animate import CLOTHING, avatar_layers, load_motion, simulate_avatar
from pica_ti.avatar.evaluate import masked_psnr, masked_ssim, oracle_geometry, psnr_of, region_errors, \
    surface_error_mm, union_mask
from pica_ti.avatar.run_dir import load_run
from pica_ti.avatar.subject import load_subject
from pica_ti.cloth.material import Material
from pica_ti.errors import PicaError
from pica_ti.mesh.query import TriangleMeshQuery

ROOT = Path(__file__).resolve().parent.parent


def tool(name):
    spec = importlib.util.spec_from_file_location(f"{name}_tool", ROOT / "tools" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


@pytest.fixture(scope="module")
def run(tiny_run):
    return load_run(tiny_run)


@pytest.fixture(scope="module")
def animations(run):
    """Four frames of 'run' (a motion the avatar never saw) with both steppers, from the
    reconstruction and, for the classical one, from the rest shape."""
    av = run.avatar
    motion = load_motion("run", av, 4, 30.0)
    out = {s: simulate_avatar(av, motion, Material(), s, 4) for s in ("classical", "neural")}
    for s in ("classical", "neural"):
        out[s + "-rest"] = simulate_avatar(av, motion, Material(), s, 4, layers=avatar_layers(av, "rest"))
    return out


# ----------------------------------------------------------------------------- animate
@pytest.mark.parametrize("stepper", ["classical", "neural"])
def test_the_clothing_is_simulated_and_pinned_to_the_lbs_body(animations, run, stepper):
    """The body is LBS of the fitted rest mesh (checked against a hand-written LBS), the pins
    sit exactly on their skinned targets, the free cloth moves by physics (not LBS) and
    stays out of the body."""
    sim = animations[stepper]
    av, L = run.avatar, avatar_layers(run.avatar)
    setup, x = sim["setup"], sim["cloth_x"]
    G = setup.transforms.numpy()
    W = L.body_weights
    A = np.einsum("vj,tjab->tvab", W, G)
    body_ref = np.einsum("tvab,vb->tva", A[..., :3, :3], L.body_rest) + A[..., :3, 3]
    assert np.abs(sim["body_x"] - body_ref).max() < 1e-9
    model = setup.models[0]
    assert model.pinned.sum() == len(av.cloth_pinned) > 0
    for t in range(len(x)):
        target = model.skinned(setup.transforms[t])
        assert np.abs(x[t][model.pinned] - target[model.pinned]).max() < 1e-5
    lbs = np.stack([model.skinned(setup.transforms[t]) for t in range(len(x))])
    free = ~model.pinned
    # physics, not skinning: the free vertices lag the body (several mm after 3 frames of running)
    assert np.linalg.norm(x[-1][free] - lbs[-1][free], axis=1).mean() > 2e-3
    assert np.isfinite(x).all()
    pen = [d["penetration_fraction"] for d in sim["rollout"].per_frame[CLOTHING]]
    assert max(pen[1:]) < 0.02, pen


def test_the_neural_stepper_agrees_with_the_classical_one_on_the_avatar(animations):
    """From the avatar's rest shape, three frames of running: the neural cloth is within 3 mm
    (mean) of the classical reference, under a quarter of how far the cloth moved (so neither a
    frozen cloth nor LBS meets the bound; measured 1.8 mm against 11 mm moved). From this
    40-step fit's reconstruction (edges stretched up to 2.2x by its deformation MLP) the
    network is out of its training range and barely moves: recorded, not bounded."""
    a, b = animations["classical-rest"]["cloth_x"], animations["neural-rest"]["cloth_x"]
    gap = np.linalg.norm(a[-1] - b[-1], axis=1).mean()
    moved = np.linalg.norm(a[-1] - a[0], axis=1).mean()
    assert gap < 3e-3 and gap < 0.25 * moved, (gap, moved)
    assert np.isfinite(animations["neural"]["cloth_x"]).all()


def test_the_gaussians_ride_on_both_meshes(animations, run):
    """Every Gaussian of an animated frame sits on its layer's triangle (within its learned
    normal offset), in the body and the clothing."""
    av = run.avatar
    sim = animations["classical"]
    t = len(sim["body_x"]) - 1
    with torch.no_grad():
        g = av.gaussians_at(sim["body_x"][t], sim["cloth_x"][t], sim["poses"][t], np.array([0.0, 1.0, 3.0]))
    means = g["means"].double().numpy()
    Gb = av.num_gaussians[0]
    off = av.offset_n.detach().abs().double().numpy()
    for sl, x, f in ((slice(0, Gb), sim["body_x"][t], av.body_faces.numpy()),
                     (slice(Gb, None), sim["cloth_x"][t], av.cloth_faces.numpy())):
        d = np.abs(TriangleMeshQuery(x, f).signed_distance(means[sl])[0])
        assert (d <= off[sl] + 2e-5).all(), (d - off[sl]).max()


def test_animate_tool_writes_frames_videos_meshes_and_metrics(tiny_run, tmp_path, run):
    out = tmp_path / "anim"
    assert tool("animate")([str(tiny_run), "--motion", "spin", "--frames", "3", "--out", str(out), "--views",
                            "cam00,cam02", "--size", "32x24", "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 3 and m["width"] == 32 and m["height"] == 24 and m["cameras"] == 2
    ms = m["ms_per_frame"]
    assert math.isclose(ms["total"], ms["body"] + ms["cloth"] + ms["gaussians"] + ms["render"])
    assert len(m["per_frame"]) == 3 and m["material_source"].startswith("default")
    for v in ("cam00", "cam02"):
        assert (out / f"{v}.mp4").stat().st_size > 0
        assert sorted(p.name for p in (out / "frames").glob(f"{v}_*.png")) == [f"{v}_{t:04d}.png" for t in range(3)]
    from pica_ti.io import read_xdmf_sequence

    times, X, _, part = read_xdmf_sequence(out / "meshes.xdmf")
    assert len(times) == 3 and X.shape[1] == run.avatar.body_rest.shape[0] + run.avatar.cloth_rest.shape[0]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left


# ----------------------------------------------------------------------------- test motions
def test_test_motion_is_a_subject_of_its_own_with_truth(tiny_subject):
    """make_subject --test-motion: test/spin loads as a subject with the same cameras, its
    truth starts where the training motion's does (both from rest) and then departs."""
    train = load_subject(tiny_subject)
    test = load_subject(tiny_subject / "test" / "spin")
    assert test.views == train.views and test.holdout == train.holdout
    for a, b in zip(test.cameras, train.cameras):
        assert np.allclose(a.K, b.K) and np.allclose(a.R, b.R)
    assert test.meta["motion"] == "spin" and train.meta["test_motions"] == ["spin"]
    g0 = np.load(tiny_subject / "gt" / "trajectory.npz")["skirt"]
    g1 = np.load(tiny_subject / "test" / "spin" / "gt" / "trajectory.npz")["skirt"]
    assert np.abs(g0[0] - g1[0]).max() < 1e-9
    assert np.abs(test.rotvec[-1] - train.rotvec[-1]).max() > 0.005
    assert np.abs(g0[-1] - g1[-1]).max() > 2e-4  # 0.67 mm by frame 2: both motions ramp in from rest
    mat = json.loads((tiny_subject / "gt" / "material.json").read_text())["garments"]["skirt"]
    assert mat == {"density": 0.2, "stretch": 50.0, "shear": 10.0, "bending": 2e-6, "damping": 0.005,
                   "friction": 0.5}


# ----------------------------------------------------------------------------- scores
def _ssim_brute(a, b, window=11, sigma=1.5):
    """SSIM by explicit windows (a 2-D Gaussian per pixel, no convolutions), one channel."""
    x = np.arange(window) - (window - 1) / 2
    g = np.exp(-x ** 2 / (2 * sigma ** 2))
    w = np.outer(g, g) / np.outer(g, g).sum()
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    H, W = a.shape
    out = np.empty((H - window + 1, W - window + 1))
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            pa, pb = a[i:i + window, j:j + window], b[i:i + window, j:j + window]
            ma, mb = (w * pa).sum(), (w * pb).sum()
            va, vb = (w * pa * pa).sum() - ma ** 2, (w * pb * pb).sum() - mb ** 2
            cov = (w * pa * pb).sum() - ma * mb
            out[i, j] = ((2 * ma * mb + c1) * (2 * cov + c2)) / ((ma ** 2 + mb ** 2 + c1) * (va + vb + c2))
    return out


def test_masked_scores_match_independent_computations():
    """Hand-made images: a constant error c inside the region gives PSNR -10 log10(c^2)
    whatever lies outside it; the masked SSIM equals a brute-force windowed SSIM averaged over
    the region's window centres."""
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.2, 0.8, (30, 34, 3))
    region = np.zeros((30, 34), bool)
    region[8:22, 5:25] = True
    img = gt.copy()
    img[region] += 0.05
    img[~region] = rng.uniform(0, 1, (int((~region).sum()), 3))  # outside: anything
    assert math.isclose(masked_psnr(img, gt, region), -10 * math.log10(0.05 ** 2), rel_tol=1e-9)
    assert masked_psnr(gt, gt, region) == math.inf
    ref = np.mean([_ssim_brute(img[..., c], gt[..., c]) for c in range(3)], axis=0)
    centres = region[5:5 + ref.shape[0], 5:5 + ref.shape[1]]
    assert math.isclose(masked_ssim(img, gt, region), ref[centres].mean(), rel_tol=1e-6)
    assert union_mask(np.eye(3), np.fliplr(np.eye(3)) * 0.4).sum() == 3  # alpha 0.4 is not in


def test_the_region_split_partitions_the_masked_error():
    """Hand-made images: clothing pixels off by 0.1, body pixels by 0.02, spill by 0.5; each
    region's PSNR is the analytic one and the regions add up to the union mask's error."""
    gt = np.full((20, 24, 3), 0.4)
    mask = np.zeros((20, 24))
    mask[4:16, 4:20] = 1.0
    label = np.zeros((20, 24))
    label[10:16, 4:20] = 1.0  # the lower half of the person is clothing
    alpha = mask.copy()
    alpha[4:16, 20:23] = 0.9  # rendered beyond the true mask: spill
    img = gt.copy()
    img[(mask > 0.5) & (label > 0.5)] += 0.1
    img[(mask > 0.5) & (label < 0.5)] += 0.02
    img[(alpha > 0.5) & (mask < 0.5)] += 0.5
    r = region_errors(img, gt, mask, label, alpha)
    assert {k: c for k, (_, c) in r.items()} == {"cloth": 6 * 16, "body": 6 * 16, "spill": 12 * 3}
    for k, d in (("cloth", 0.1), ("body", 0.02), ("spill", 0.5)):
        assert math.isclose(psnr_of(*r[k]), -10 * math.log10(d * d), rel_tol=1e-9), k
    union = union_mask(mask, alpha)
    total = sum(e for e, _ in r.values())
    assert math.isclose(psnr_of(total, int(union.sum())), masked_psnr(img, gt, union), rel_tol=1e-12)
    assert math.isnan(psnr_of(0.0, 0))


def test_the_oracle_carries_each_vertex_on_the_true_surface():
    """A true sheet that stretches along x, turns about z and translates (an affine motion,
    which keeps barycentric coordinates): vertices bound off its surface at frame 0 ride at
    their nearest points, so they follow the analytic motion of those points (on the surface,
    not where they started), and the binding distance is each one's height off the sheet."""
    n = 6
    u = np.linspace(0.0, 0.1, n)
    v0 = np.array([(a, b, 0.0) for b in u for a in u])
    f = [(i * n + j, i * n + j + 1, (i + 1) * n + j) for i in range(n - 1) for j in range(n - 1)]
    f += [(i * n + j + 1, (i + 1) * n + j + 1, (i + 1) * n + j) for i in range(n - 1) for j in range(n - 1)]
    f = np.array(f)

    def affine(x, t):
        c, s = math.cos(0.3 * t), math.sin(0.3 * t)
        stretch = np.diag([1.0 + 0.25 * t, 1.0, 1.0])
        return x @ stretch @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + [0.01 * t, 0.0, 0.02 * t]

    gt = np.stack([affine(v0, t) for t in range(4)])
    rng = np.random.default_rng(1)
    start = np.column_stack([rng.uniform(0.01, 0.09, (30, 2)), rng.uniform(-0.01, 0.01, 30)])
    ox, bind = oracle_geometry(start, gt, f)
    on_surface = start * [1, 1, 0]
    for t in range(4):
        assert np.abs(ox[t] - affine(on_surface, t)).max() < 1e-12, t
    assert np.allclose(bind, np.abs(start[:, 2]), atol=1e-12)


def test_clothing_error_matches_hand_made_meshes():
    """Same topology: a rigid shift by (3, 4, 0) mm is a 5 mm error. Other topology: a 4x4 and
    a 9x9 grid of the same square, 2 mm apart, are 2 mm apart both ways."""
    def grid(n, z):
        u = np.linspace(0, 0.1, n)
        v = np.array([(a, b, z) for b in u for a in u])
        f = [(i * n + j, i * n + j + 1, (i + 1) * n + j) for i in range(n - 1) for j in range(n - 1)]
        f += [(i * n + j + 1, (i + 1) * n + j + 1, (i + 1) * n + j) for i in range(n - 1) for j in range(n - 1)]
        return v, np.array(f)

    v, f = grid(5, 0.0)
    assert math.isclose(surface_error_mm(v + [0.003, 0.004, 0.0], f, v, f), 5.0, rel_tol=1e-9)
    a, fa = grid(4, 0.0)
    b, fb = grid(9, 0.002)
    assert math.isclose(surface_error_mm(a, fa, b, fb), 2.0, rel_tol=1e-6)


def test_evaluate_tool_reports_every_method_against_the_truth(tiny_run, tiny_subject, tmp_path, run):
    """The report's first-frame clothing error of the LBS baseline equals an independent
    computation from the avatar's start shape and the stored truth."""
    out = tmp_path / "ev"
    assert tool("evaluate")([str(tiny_run), "--test-motion", "spin", "--out", str(out), "--quiet"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["methods"]) == {"physics", "lbs", "nearest"} and rep["views"] == ["cam01"]
    for r in rep["methods"].values():
        assert len(r["per_frame"]) == 3 and all(math.isfinite(x["cloth_error_mm"]) for x in r["per_frame"])
    gt = np.load(tiny_subject / "test" / "spin" / "gt" / "trajectory.npz")["skirt"]
    L = avatar_layers(run.avatar)
    want = 1e3 * np.linalg.norm(L.cloth_start - gt[0], axis=1).mean()  # frame 0 is the rest pose
    assert math.isclose(rep["methods"]["lbs"]["per_frame"][0]["cloth_error_mm"], want, rel_tol=1e-4)
    assert (out / "curves.png").is_file() and (out / "strip.png").is_file()
    sub = load_subject(tiny_subject / "test" / "spin")
    i = sub.views.index("cam01")
    true_mask = sub.masks[i] > 127  # the frames' true person and clothing pixels, independently of any render
    true_cloth = true_mask & (sub.labels[i] > 127)
    for r in rep["methods"].values():  # the tiny subject has labels: the region split is there
        g = r["regions"]
        assert set(g) == {"cloth", "body", "spill"} and math.isfinite(r["mean"]["psnr_cloth"])
        assert g["cloth"]["pixels"] == int(true_cloth.sum())
        assert g["cloth"]["pixels"] + g["body"]["pixels"] == int(true_mask.sum())


def test_evaluate_tool_runs_the_oracle_when_asked(tiny_run, tmp_path):
    """--methods lbs,oracle: both are scored; the oracle's clothing (the true garment surface,
    scored by surface distance) is nearer the truth than LBS's in every frame."""
    out = tmp_path / "ev"
    assert tool("evaluate")([str(tiny_run), "--test-motion", "spin", "--out", str(out), "--methods", "lbs,oracle",
                             "--quiet"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["methods"]) == {"lbs", "oracle"} and rep["methods"]["oracle"]["binding_mm"]["max"] > 0
    assert all(math.isfinite(x["psnr_cloth"]) for x in rep["methods"]["oracle"]["per_frame"])
    for o, b in zip(rep["methods"]["oracle"]["per_frame"], rep["methods"]["lbs"]["per_frame"]):
        assert o["cloth_error_mm"] < 0.5 * b["cloth_error_mm"], (o, b)


# ----------------------------------------------------------------------------- bad input
def refused_in_process(main, argv, capsys, *words):
    """Exit status 2 with one 'error:' line naming ``words``."""
    assert main([str(a) for a in argv]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    assert len(err) == 1, err
    for w in words:
        assert w in err[0], (w, err[0])


def test_animate_takes_another_neural_checkpoint(tiny_run, tmp_path, capsys, run, animations):
    """--checkpoint (a fine-tune's weights) reaches the neural stepper: the shipped file gives
    the default animation exactly, other weights another one; misuse is refused by name."""
    from pica_ti.cloth.stepper import make_stepper
    from pica_ti.nn.stepper import DEFAULT_CHECKPOINT

    av = run.avatar
    motion = load_motion("run", av, 4, 30.0)
    same = simulate_avatar(av, motion, Material(), "neural", 4,
                           stepper=make_stepper("neural", substeps="auto", checkpoint=DEFAULT_CHECKPOINT))
    assert np.array_equal(same["cloth_x"], animations["neural"]["cloth_x"])
    ck = torch.load(DEFAULT_CHECKPOINT, map_location="cpu", weights_only=False)
    ck["state_dict"] = {k: v * 1.5 for k, v in ck["state_dict"].items()}
    torch.save(ck, tmp_path / "other.pt")
    other = simulate_avatar(av, motion, Material(), "neural", 4,
                            stepper=make_stepper("neural", substeps="auto", checkpoint=tmp_path / "other.pt"))
    assert np.abs(other["cloth_x"] - same["cloth_x"]).max() > 1e-4
    refused_in_process(tool("animate"), [tiny_run, "--motion", "spin", "--out", tmp_path / "a", "--checkpoint",
                                         tmp_path / "other.pt"], capsys, "--stepper neural")
    refused_in_process(tool("animate"), [tiny_run, "--motion", "spin", "--out", tmp_path / "a", "--stepper", "neural",
                                         "--checkpoint", tmp_path / "missing.pt"], capsys, "missing.pt")
    assert not (tmp_path / "a").exists()


def test_a_run_folder_without_a_finished_fit_is_refused(tiny_run, tmp_path, capsys):
    half = tmp_path / "half"
    half.mkdir()
    (half / "checkpoint.pt").write_bytes((tiny_run / "avatar.pt").read_bytes())
    for name, argv in (("animate", ["--motion", "run", "--out", tmp_path / "a"]),
                       ("evaluate", ["--test-motion", "spin", "--out", tmp_path / "e"]),
                       ("fit_material", [])):
        refused_in_process(tool(name), [half, *argv], capsys, "avatar.pt", "no finished fit", "--resume")
    assert not (tmp_path / "a").exists() and not (tmp_path / "e").exists()


def test_a_motion_with_other_bones_is_refused(tiny_run, tmp_path, capsys, run):
    from pica_ti.body.motion import make_motion

    bones = list(run.avatar.body.bone_names)
    m = make_motion("walk", 4, bone_names=bones)
    from pica_ti.body.motion import Motion

    Motion(bones[:-1], m.rotvec[:, :-1], m.root_translation, 30.0, "short").save(tmp_path / "short.npz")
    refused_in_process(tool("animate"), [tiny_run, "--motion", tmp_path / "short.npz", "--out", tmp_path / "a"],
                       capsys, "short.npz", "bones do not match", f"{len(bones) - 1} bones against {len(bones)}")
    refused_in_process(tool("animate"), [tiny_run, "--motion", "moonwalk", "--out", tmp_path / "a"], capsys,
                       "'moonwalk'", "neither a motion name")
    assert not (tmp_path / "a").exists()


def test_a_missing_test_motion_is_refused(tiny_run, tmp_path, capsys):
    refused_in_process(tool("evaluate"), [tiny_run, "--test-motion", "jump", "--out", tmp_path / "e"], capsys,
                       "no test motion 'jump'", "it has: spin", "--test-motion")
    assert not (tmp_path / "e").exists()


def test_a_material_fit_without_clothing_is_refused(tiny_run, tmp_path, capsys):
    bare = tmp_path / "bare"
    bare.mkdir()
    ck = torch.load(tiny_run / "avatar.pt", weights_only=False)
    ck["state"]["cloth_rest"] = ck["state"]["cloth_rest"][:0]
    ck["state"]["cloth_faces"] = ck["state"]["cloth_faces"][:0]
    torch.save(ck, bare / "avatar.pt")
    refused_in_process(tool("fit_material"), [bare], capsys, "avatar.pt", "no clothing layer")
    assert not (bare / "material.json").exists()


@pytest.mark.parametrize("extra, word", [(["--objective", "rollout", "--evals", "0"], "--evals"),
                                         (["--objective", "rollout", "--horizon", "0"], "--horizon"),
                                         (["--objective", "one-step", "--horizon", "2"], "only with --objective rollout")])
def test_a_bad_rollout_material_fit_is_refused(tiny_run, tmp_path, capsys, extra, word):
    out = tmp_path / "m.json"
    refused_in_process(tool("fit_material"), [tiny_run, "--out", out, "--quiet"] + extra, capsys, word)
    assert not out.exists()


def test_fit_material_tool_on_the_true_trajectory_starts_at_the_truth(tiny_run, tiny_subject, tmp_path):
    """tools/fit_material.py --trajectory truth: the subject's true garment, body and poses line
    up with the fit's cloth model, so one implicit step from the truth at the true (default)
    material lands within 0.5 mm RMS of the next true state (solver tolerance and the truth's
    substeps); with the stiffnesses x5 off it does not. The report names what it fitted."""
    out = tmp_path / "mat.json"
    assert tool("fit_material")([str(tiny_run), "--trajectory", "truth", "--iters", "0", "--out", str(out),
                                 "--quiet"]) == 0
    rep = json.loads(out.read_text())
    f = rep["fit"]
    assert rep["trajectory"] == "truth" and rep["density_held"] == 0.2 and f["steps"] == 1
    assert f["objective"]["initial_rms_mm"] < 0.5, f["objective"]
    assert set(f["relative_std_error"]) == {"stretch", "shear", "bending"} and "summary" in f
    from pica_ti.avatar.material import fit_run_material

    off = fit_run_material(run_obj := load_run(tiny_run), iters=0, source="truth",
                           init=Material(stretch=250.0, shear=50.0, bending=1e-5))
    assert off["fit"]["objective"]["initial_rms_mm"] > 4 * f["objective"]["initial_rms_mm"], off["fit"]["objective"]
    assert run_obj.material_file == tiny_run / "material.json" and not run_obj.material_file.exists()


def test_rollout_fit_on_the_true_trajectory_reproduces_the_truth(tiny_run, tmp_path):
    """--objective rollout --trajectory truth: the true garment simulated from its true state
    through the true body at the true (default) material is the subject's own motion (measured
    0.000 mm RMS: the same stepper made it), so the fit stays there; from stiffnesses x5 off
    the rollouts start millimetres away and the search moves them closer."""
    from pica_ti.avatar.material_rollout import fit_run_material_rollout

    out = tmp_path / "mat.json"
    assert tool("fit_material")([str(tiny_run), "--objective", "rollout", "--trajectory", "truth", "--evals", "2",
                                 "--out", str(out), "--quiet"]) == 0
    rep = json.loads(out.read_text())
    assert rep["trajectory"] == "truth" and rep["objective"] == "rollout"
    assert rep["fit"]["objective"]["initial_rms_mm"] < 0.05, rep["fit"]["objective"]
    truth = Material()
    assert all(abs(rep["material"][k] / getattr(truth, k) - 1) < 1e-9 for k in ("stretch", "shear", "bending"))
    off = fit_run_material_rollout(load_run(tiny_run), source="truth", evals=8,
                                   init=Material(stretch=250.0, shear=50.0, bending=1e-5))
    o = off["fit"]["objective"]
    assert o["initial_rms_mm"] > 0.1 and o["final_rms_mm"] < o["initial_rms_mm"], o
    # multiple shooting (one step a window here): restarted from the truth, still the truth exactly
    h1 = fit_run_material_rollout(load_run(tiny_run), source="truth", evals=2, horizon=1)
    assert h1["fit"]["horizon"] == 1 and h1["fit"]["objective"]["initial_rms_mm"] < 0.05
    with pytest.raises(PicaError, match="--horizon"):
        fit_run_material_rollout(load_run(tiny_run), source="truth", evals=2, horizon=0)


def test_multiple_shooting_stitches_windows_that_start_from_the_target():
    """multiple_shooting: frame 0 is the first window's own start, every later frame comes from the
    window that predicts it, each window starting at a multiple of the horizon."""
    from pica_ti.avatar.material_rollout import multiple_shooting

    calls = []

    def window(mat, s, e):  # frame t of a window starting at s reads 100 s + t
        calls.append((s, e))
        return np.array([100.0 * s + t for t in range(s, e + 1)])[:, None, None]

    x = multiple_shooting(window, 8, 3)(None)
    assert calls == [(0, 3), (3, 6), (6, 7)]
    assert x[:, 0, 0].tolist() == [0, 1, 2, 3, 304, 305, 306, 607]


def test_demo_runs_end_to_end_and_resumes_stage_by_stage(tmp_path, capsys):
    """tools/demo.py with a budget of seconds (its figures are not asserted): every stage's
    output is there, and a second run finds every stage done."""
    out = tmp_path / "demo"
    argv = ["--out", str(out), "--iters", "5", "--frames", "3", "--size", "32x32", "--views", "3",
            "--material-iters", "0", "--material-frames", "3", "--material-evals", "2", "--quiet"]
    assert tool("demo")(argv) == 0
    for f in ("subject/subject.json", "subject/test/spin/subject.json", "fit/avatar.pt", "fit/material.json",
              "animation/cam00.mp4", "animation/metrics.json", "evaluation/report.json", "evaluation/strip.png"):
        assert (out / f).is_file(), f
    capsys.readouterr()
    assert tool("demo")(argv) == 0
    assert capsys.readouterr().out.count("done already") == 5
