"""Fit a double-layer avatar to a subject (PICA Sec. 3.3, Eq. 10-15) and evaluate held-out views.

:func:`fit` trains for a wall-clock budget (or an iteration count) with one random (frame,
training view) pair per step, checkpointing every ``checkpoint_s`` seconds and on Ctrl-C;
:func:`evaluate` renders every held-out view and frame and scores PSNR and SSIM against the
subject's images. Outputs are written by :func:`write_outputs`.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from pica_ti.avatar.model import Avatar, AvatarConfig, build_avatar
from pica_ti.errors import PicaError
from pica_ti.interrupt import ForcedInterrupt, StepBoundaries
from pica_ti.io import atomic_write_json, write_xdmf_sequence
from pica_ti.avatar.penalty import collision_penalty
from pica_ti.avatar.losses import (distance_loss, edge_length_loss, label_bce, laplacian_loss, load_perceptual, mse,
                                   normal_consistency, opacity_sparsity, perceptual, psnr, ssim)
from pica_ti.avatar.subject import Subject
from pica_ti.io import atomic_path, write_png


@dataclass
class FitConfig:
    """Loss weights (lambda of Eq. 10-15), learning rates and the budget. ``minutes`` of
    training (wall clock; evaluation not counted) or ``iters`` steps, whichever ends first."""

    minutes: float = 20.0
    iters: int | None = None
    seed: int = 0
    lambda_ssim: float = 0.2
    lambda_mask: float = 0.1
    lambda_seg: float = 0.01
    lambda_opac: float = 1e-3
    lambda_lap: float = 100.0
    lambda_normal: float = 1e-3
    lambda_collision: float = 1e4
    lambda_dist: float = 10.0
    lambda_edge: float = 0.0        # the clothing's edge lengths against its rest shape (losses.edge_length_loss)
    lambda_phys: float = 0.0        # the clothing's step residual, m^2 (pica_ti.avatar.physics_term; 0: off)
    physics_material: str = "joint"  # with lambda_phys: "joint" fits the stiffness/density ratios too, "fixed" holds
                                    # the default material's
    lr_material: float = 1e-2       # the physics term's log ratios
    physics_every: int = 1          # the physics term on every k-th step only (it costs about a render)
    physics_after: float = 0.0      # fraction of the budget before the physics term starts (the clothing is
                                    # first aligned to the images)
    lambda_pose: float = 1e-2       # prior pulling the pose corrections towards the estimate
    lambda_pose_smooth: float = 10.0  # temporal smoothness of the corrections (a tracker's error is smooth)
    lambda_shape: float = 1e-4      # prior on the phenotype correction, per (delta / shape_prior_std)^2
    shape_prior_std: float = 0.05   # the estimator's phenotype error the prior expects
    fit_shape: bool = True          # correct the Anny phenotype (linearised, pica_ti.body.shape)
    pose_basis: int = 0             # temporal cosines of a smooth pose correction (0: per-frame only)
    correct_bones: str = "tracked"  # which bones the pose correction turns: "tracked" (an estimator's,
                                    # pica_ti.body.estimates.TRACKED_BONES) or "all"
    pose_first: float = 0.0         # fraction of the budget during which the body's deformation MLP and
                                    # offsets stay fixed, so that pose and shape explain the misalignment
    lambda_lpips: float = 0.0
    lpips_model: str | None = None   # TorchScript LPIPS file (losses.load_perceptual); None: no LPIPS term
    collision_eps: float = 0.002
    lr_features: float = 1e-2
    lr_mlp: float = 2e-3
    lr_gauss: float = 1e-2     # log-scales
    lr_normal_offset: float = 1e-4  # m
    lr_opacity: float = 5e-2
    lr_offset: float = 2e-4
    lr_weights: float = 1e-2
    lr_pose: float = 1e-3
    lr_shape: float = 2e-3     # phenotype units
    lr_pose_smooth: float = 1e-3  # the smooth pose correction's coefficients (rad, m)
    lr_final: float = 0.1      # learning rates decay exponentially to this fraction at the end
    checkpoint_s: float = 60.0
    avatar: dict = field(default_factory=dict)
    body_topology: str | None = None   # Anny mesh for the body layer (default: subject.json's)
    garment_mesh: str | None = None    # clothing template file (default: subject.json's template hint)
    garment_template: str | None = None  # or a procedural template by name (a rough template) ...
    garment_params: dict | None = None   # ... with these parameters (length, flare, ...)


def _groups(av: Avatar, c: FitConfig) -> list[dict]:
    mlp = list(av.deform_cloth.parameters()) + list(av.colour.parameters())
    return [
        {"params": [av.features], "lr": c.lr_features, "name": "features"},
        {"params": mlp, "lr": c.lr_mlp, "name": "mlp"},
        {"params": list(av.deform_body.parameters()), "lr": c.lr_mlp, "name": "body_deform"},
        {"params": [av.log_s2, av.log_s3], "lr": c.lr_gauss, "name": "scales"},
        {"params": [av.offset_n], "lr": c.lr_normal_offset, "name": "normal_offset"},
        {"params": [av.opacity_logits], "lr": c.lr_opacity, "name": "opacity"},
        {"params": [av.body_offset], "lr": c.lr_offset, "name": "body_offset"},
        {"params": [av.cloth_offset], "lr": c.lr_offset, "name": "offset"},
        {"params": [av.cloth_logits], "lr": c.lr_weights, "name": "weights"},
        {"params": [av.pose_delta, av.root_delta], "lr": c.lr_pose, "name": "pose"},
        {"params": [av.pose_coef, av.root_coef], "lr": c.lr_pose_smooth, "name": "pose_smooth"},
        {"params": [av.shape_delta], "lr": c.lr_shape, "name": "shape"},
    ]


def step_losses(av: Avatar, subject: Subject, t: int, v: int, c: FitConfig, lpips_net=None, physics=None) -> dict:
    """All loss terms (weighted, scalar tensors) for frame t seen from view index v, plus
    'total'. Keys: mse, ssim, mask, opac, lap, normal, collision, dist, edge, pose, pose_smooth;
    seg when the subject has clothing labels; shape when the avatar corrects its shape; lpips
    when ``lpips_net`` (a :func:`pica_ti.avatar.losses.load_perceptual` module) is given; phys
    when ``physics`` (a :class:`pica_ti.avatar.physics_term.ClothPhysicsTerm`) is given."""
    geo = av.geometry(t)
    cam = subject.cameras[v]
    out = av.render(t, cam, background=target_background(subject), posed=(geo["body"], geo["cloth"]))
    img = out.colour[0]
    gt = torch.from_numpy(target_image(subject, v, t))
    mask = torch.from_numpy(subject.masks[v, t].astype(np.float32) / 255.0)
    rest_b = av.rest_shape()[0]
    L = {
        "mse": mse(img, gt),
        "ssim": c.lambda_ssim * (1.0 - ssim(img, gt)),
        "mask": c.lambda_mask * mse(out.alpha[0], mask),
        "opac": c.lambda_opac * opacity_sparsity(av.opacity_logits),
        "lap": c.lambda_lap * (laplacian_loss(geo["body_c"], av.body_faces, rest_b)
                               + laplacian_loss(geo["cloth_c"], av.cloth_faces, av.cloth_rest_shape())),
        "normal": c.lambda_normal * (normal_consistency(geo["body"], av.body_faces)
                                     + normal_consistency(geo["cloth"], av.cloth_faces)),
        "collision": c.lambda_collision * collision_penalty(geo["cloth"], geo["body"], av.body_faces,
                                                            eps=c.collision_eps, kappa=1.0, radius=0.05),
        "dist": c.lambda_dist * distance_loss(geo["body_c"], rest_b),
        # against the template's pattern (no learned offsets), so the rest shape cannot shrink to meet it
        "edge": (c.lambda_edge * edge_length_loss(geo["cloth_c"], av.cloth_faces, av.cloth_rest_shape().detach())
                 if c.lambda_edge else geo["cloth_c"].new_zeros(())),
        "pose": c.lambda_pose * (((av.pose(t) - av.rotvec0[t]) ** 2).mean() + ((av.root(t) - av.root0[t]) ** 2).mean()),
        "pose_smooth": c.lambda_pose_smooth * pose_smoothness(*av.pose_correction()),
    }
    if subject.labels is not None:  # an imported capture may have no clothing labels (Eq. 12 is then left out)
        label = torch.from_numpy(subject.labels[v, t].astype(np.float32) / 255.0)
        L["seg"] = c.lambda_seg * label_bce(out.label[0], label)
    if av.shape_delta.numel():
        L["shape"] = c.lambda_shape * ((av.shape_delta / c.shape_prior_std) ** 2).mean()
    if lpips_net is not None:
        L["lpips"] = c.lambda_lpips * perceptual(lpips_net, img, gt)
    if physics is not None:
        L["phys"] = c.lambda_phys * physics.loss(av, t)
    L["total"] = sum(L.values())
    return L


def target_background(subject: Subject) -> list:
    """The background [r,g,b] the avatar is rendered over: subject.json's, or black when the
    subject declares none (a real capture, whose images are then masked: target_image)."""
    bg = subject.meta.get("background")
    return [0.0, 0.0, 0.0] if bg is None else bg


def target_image(subject: Subject, v: int, t: int) -> np.ndarray:
    """(H,W,3) float32 in [0,1]: the image the fit matches for view index v, frame t. With no
    declared background (a real capture's is arbitrary) the image is composited over black
    by its mask, as ActorsHQ ships its images, so the avatar never fits the room."""
    img = subject.image(v, t)
    if subject.meta.get("background") is None:
        img = img * (subject.masks[v, t].astype(np.float32) / 255.0)[..., None]
    return img


def pose_smoothness(pose_delta: torch.Tensor, root_delta: torch.Tensor) -> torch.Tensor:
    """Mean squared frame-to-frame change of the pose corrections (T,J,3) rad and root
    corrections (T,3) m (zero for T = 1): a tracker's error, and so its correction, is smooth."""
    if pose_delta.shape[0] < 2:
        return pose_delta.sum() * 0.0
    return ((pose_delta[1:] - pose_delta[:-1]) ** 2).mean() + ((root_delta[1:] - root_delta[:-1]) ** 2).mean()


def _save(path: Path, obj) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def _subject_key(subject: Subject) -> str:
    return json.dumps({"root": str(Path(subject.root).resolve()), "views": subject.views,
                       "frames": subject.frames, "holdout": subject.holdout})


def start_avatar(subject: Subject, cfg: FitConfig, train: list[int]) -> Avatar:
    """The untrained avatar a fit with ``cfg`` starts from (training view indices ``train``)."""
    av = build_avatar(subject, AvatarConfig(**cfg.avatar), garment_mesh=cfg.garment_mesh, train_views=train,
                      topology=cfg.body_topology, fit_shape=cfg.fit_shape,
                      garment_template=(cfg.garment_template, cfg.garment_params) if cfg.garment_template else None)
    if cfg.pose_basis:
        av.set_pose_basis(cfg.pose_basis)
    if cfg.correct_bones == "tracked":
        from pica_ti.body.estimates import TRACKED_BONES

        tracked = (subject.meta.get("estimates") or {}).get("tracked_bones") or TRACKED_BONES
        av.set_corrected_bones([b for b in tracked if b in av.body.bone_names])
    elif cfg.correct_bones != "all":
        raise PicaError(f"correct_bones: expected 'tracked' or 'all', got {cfg.correct_bones!r}")
    return av


def fit(subject: Subject, out, cfg: FitConfig | None = None, resume: bool = False, progress: bool = True,
        log_every: int = 50, on_step=None) -> tuple[Avatar, dict]:
    """Train an avatar on the subject's training views; returns (avatar, training log dict
    with iterations, train_seconds, history). Checkpoints to out/checkpoint.pt (atomically,
    every cfg.checkpoint_s seconds and on KeyboardInterrupt, which is then re-raised).
    ``on_step(iteration)`` is called after every step."""
    cfg = cfg or FitConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    train, hold = subject.split()
    if not train:
        raise PicaError(f"{subject.root}: no training views (all are held out)")
    lpips_net = load_perceptual(cfg.lpips_model) if cfg.lpips_model and cfg.lambda_lpips > 0 else None
    torch.manual_seed(cfg.seed)
    av = start_avatar(subject, cfg, train)
    physics = physics_term(av, subject, cfg)
    groups = _groups(av, cfg)
    if physics is not None and cfg.physics_material == "joint":
        groups.append({"params": [physics.theta], "lr": cfg.lr_material, "name": "material"})
    opt = torch.optim.Adam(groups, eps=1e-15)
    base_lr = [g["lr"] for g in opt.param_groups]  # before a checkpoint's decayed rates are loaded
    rng = np.random.default_rng(cfg.seed)
    it, elapsed, history = 0, 0.0, []
    if ckpt_path.is_file():
        if not resume:
            raise PicaError(f"{ckpt_path}: a checkpoint from an earlier run is here; pass --resume to continue "
                            "it or choose another --out")
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if ck.get("subject") != _subject_key(subject) or ck["avatar"]["k_body"].shape != av.k_body.shape:
            raise PicaError(f"{ckpt_path}: was made for another subject or avatar layout; choose another --out")
        if (ck.get("physics") is None) != (physics is None):
            raise PicaError(f"{ckpt_path}: was made {'with' if physics is None else 'without'} the physics term "
                            "(lambda_phys); resume with the same settings or choose another --out")
        av.load_state_dict(ck["state"])
        opt.load_state_dict(ck["optimizer"])
        if physics is not None:
            physics.restore(ck["physics"])
        it, elapsed, history = ck["iteration"], ck["train_seconds"], ck["history"]
        rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])
    budget = cfg.minutes * 60.0
    start_it = it
    from pica_ti.avatar.synth import load_truth
    from pica_ti.body.estimates import pose_error

    truth = load_truth(subject.root)  # a synthetic subject's: the log follows the pose error

    def save():
        _save(ckpt_path, {"subject": _subject_key(subject), "avatar": av.init_args(), "state": av.state_dict(),
                          "optimizer": opt.state_dict(), "iteration": it, "train_seconds": elapsed,
                          "history": history, "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                          "fit": asdict(cfg), "physics": None if physics is None else physics.state()})

    def done():
        return elapsed >= budget or (cfg.iters is not None and it >= cfg.iters)

    bar = tqdm(total=cfg.iters if cfg.iters is not None else int(budget), initial=it if cfg.iters is not None
               else int(elapsed), unit="it" if cfg.iters is not None else "s", desc="fit", disable=not progress)
    last_ckpt = time.perf_counter()
    run = {}
    try:
        with StepBoundaries() as at_boundary:
            while not done():
                at_boundary()  # a Ctrl-C stops here, between steps, so the checkpoint resumes exactly
                t0 = time.perf_counter()
                frac = min(1.0, max(elapsed / budget if budget > 0 else 0.0,
                                    it / cfg.iters if cfg.iters else 0.0))
                for g, lr in zip(opt.param_groups, base_lr):
                    g["lr"] = lr * cfg.lr_final ** frac
                    if frac < cfg.pose_first and g["name"] in ("body_deform", "body_offset"):
                        g["lr"] = 0.0
                t = int(rng.integers(subject.frames))
                v = int(train[rng.integers(len(train))])
                L = step_losses(av, subject, t, v, cfg, lpips_net,
                                physics if physics is not None and it % cfg.physics_every == 0
                                and frac >= cfg.physics_after else None)
                opt.zero_grad(set_to_none=True)
                L["total"].backward()
                opt.step()
                if physics is not None:
                    physics.clamp()
                it += 1
                dt = time.perf_counter() - t0
                elapsed += dt
                for k, x in L.items():
                    run[k] = run.get(k, 0.0) + float(x.detach())
                if it % log_every == 0:
                    rec = {k: x / log_every for k, x in run.items()}
                    rec.update(iteration=it, seconds=round(elapsed, 2),
                               psnr_train=round(-10 * math.log10(max(rec["mse"], 1e-12)), 3))
                    if truth is not None:
                        with torch.no_grad():
                            rv_a, tr_a = av.corrected_poses()
                            pe = pose_error(rv_a.double().numpy(), tr_a.double().numpy(),
                                            truth["rotvec"][:subject.frames], truth["root_translation"][:subject.frames],
                                            subject.bone_names)
                        rec.update(pose_err_deg=round(pe["joint_deg_mean"], 4), root_err_mm=round(pe["root_mm_mean"], 3))
                    history.append(rec)
                    run = {}
                    bar.set_postfix(it=it, loss=f"{rec['total']:.4g}", psnr=f"{rec['psnr_train']:.2f}")
                bar.update(1 if cfg.iters is not None else int(elapsed) - bar.n)
                if on_step is not None:
                    on_step(it)
                if time.perf_counter() - last_ckpt > cfg.checkpoint_s:
                    save()
                    last_ckpt = time.perf_counter()
    except ForcedInterrupt:  # a second Ctrl-C inside a step: the last checkpoint stands
        bar.close()
        raise
    except KeyboardInterrupt:
        save()
        bar.close()
        raise
    bar.close()
    save()
    return av, {"iterations": it, "iterations_this_run": it - start_it, "train_seconds": elapsed,
                "history": history, "physics": None if physics is None else physics_report(physics)}


def physics_term(av: Avatar, subject: Subject, cfg: FitConfig):
    """The fit's :class:`pica_ti.avatar.physics_term.ClothPhysicsTerm`, or None when
    ``cfg.lambda_phys`` is 0."""
    if not cfg.lambda_phys:
        return None
    if not (math.isfinite(cfg.lambda_phys) and cfg.lambda_phys > 0):
        raise PicaError(f"lambda_phys: expected a finite weight >= 0, got {cfg.lambda_phys}")
    if not (isinstance(cfg.physics_every, int) and cfg.physics_every >= 1):
        raise PicaError(f"physics_every: expected an integer >= 1, got {cfg.physics_every!r}")
    from pica_ti.avatar.physics_term import ClothPhysicsTerm

    return ClothPhysicsTerm(av, float(subject.meta.get("fps", 30.0)), cfg.physics_material)


def physics_report(physics) -> dict:
    """What the fit's physics term ends with: {'mode', 'material' (the physics.material()
    fields), 'density_held'}."""
    return {"mode": physics.mode, "material": asdict(physics.material()), "density_held": physics.start.density}


@torch.no_grad()
def evaluate(av: Avatar, subject: Subject, views: list[int], frames=None, renders_dir=None,
             render_frames=(), lpips_net=None) -> dict:
    """Scores of every (view, frame) rendered against the subject's image. ``masked``: the
    ActorsHQ protocol (pica_ti.avatar.image_metrics.crop_metrics: PSNR over the true mask's
    pixels, SSIM on its bounding box, LPIPS there when ``lpips_net`` is given), means over
    all pairs. Secondary: PSNR (dB) and SSIM of the full frame ('psnr', 'ssim') and PSNR over
    the foreground (true mask or rendered alpha above 0.01, 'psnr_fg'). Returns {'masked',
    'per_view': {name: {...means}}, 'psnr', 'ssim', 'psnr_fg', 'pairs'}. Side-by-side PNGs
    (render | truth | 4x error) of ``render_frames`` go to ``renders_dir``."""
    from pica_ti.avatar.image_metrics import crop_metrics, mean_metrics

    frames = range(subject.frames) if frames is None else frames
    per_view = {}
    allp, alls, allf, allm = [], [], [], []
    if renders_dir is not None:
        Path(renders_dir).mkdir(parents=True, exist_ok=True)
    for v in views:
        ps, ss, fs, ms = [], [], [], []
        for t in frames:
            outr = av.render(t, subject.cameras[v], background=target_background(subject))
            img = outr.colour[0].clamp(0, 1).double()
            gt = torch.from_numpy(target_image(subject, v, t)).double()
            ps.append(psnr(img, gt))
            ss.append(float(ssim(img, gt)))
            fg = (torch.from_numpy(subject.masks[v, t] > 2) | (outr.alpha[0] > 0.01))
            fs.append(psnr(img[fg], gt[fg]) if fg.any() else math.inf)
            ms.append(crop_metrics(img, gt, subject.masks[v, t], lpips_net))
            if renders_dir is not None and t in render_frames:
                err = (4 * (img - gt).abs()).clamp(0, 1)
                write_png(Path(renders_dir) / f"{subject.views[v]}_{t:04d}.png",
                          torch.cat([img, gt, err], 1).numpy())
        mm = mean_metrics(ms)
        per_view[subject.views[v]] = {"masked": {k: mm[k] for k in ("psnr", "ssim", "lpips") if k in mm},
                                      "psnr": float(np.mean(ps)), "ssim": float(np.mean(ss)),
                                      "psnr_fg": float(np.mean(fs)), "psnr_per_frame": [round(x, 3) for x in ps],
                                      "masked_psnr_per_frame": [round(d["psnr"], 3) for d in ms]}
        allp += ps
        alls += ss
        allf += fs
        allm += ms
    return {"masked": mean_metrics(allm), "per_view": per_view, "psnr": float(np.mean(allp)),
            "ssim": float(np.mean(alls)), "psnr_fg": float(np.mean(allf)), "pairs": len(allp)}


@torch.no_grad()
def estimate_errors(av: Avatar, subject: Subject) -> dict | None:
    """How far the declared (estimated) and the fitted body pose, shape and clothing are from a
    synthetic subject's truth (gt/): {'pose': {'before', 'after'} pica_ti.body.estimates.pose_error
    dicts (deg, mm), 'shape': {'before_mm', 'after_mm' (mean rest-vertex distance, the fitted
    one with the per-vertex offsets), 'phenotype_before', 'phenotype_after' (max abs error)},
    'clothing_chamfer_mm': {'per_frame', 'mean', 'max'} (pica_ti.avatar.evaluate.chamfer_mm of
    the posed clothing against the true garment)}. None without gt/poses.npz; parts whose
    truth is missing or of another topology are None."""
    from pica_ti.avatar.synth import load_truth
    from pica_ti.body.estimates import full_phenotype, pose_error, posed_error_mm
    from pica_ti.body.rig import load_anny

    truth = load_truth(subject.root)
    if truth is None:
        return None
    T = subject.frames
    rv_t, tr_t = truth["rotvec"][:T], truth["root_translation"][:T]
    rv_b, tr_b = av.rotvec0.double().numpy(), av.root0.double().numpy()
    rv_a, tr_a = (x.double().numpy() for x in av.corrected_poses())
    before = pose_error(rv_b, tr_b, rv_t, tr_t, subject.bone_names)
    after = pose_error(rv_a, tr_a, rv_t, tr_t, subject.bone_names)
    if truth.get("phenotype") is not None and truth.get("topology"):
        true_body = load_anny(truth["phenotype"], truth["topology"])  # the pose alone, on the true body
        if list(true_body.bone_names) == list(subject.bone_names):
            before.update(posed_error_mm(true_body, rv_b, tr_b, rv_t, tr_t))
            after.update(posed_error_mm(true_body, rv_a, tr_a, rv_t, tr_t))
    rep = {"pose": {"before": before, "after": after,
                    "removed_fraction": {k: 1.0 - after[k] / max(before[k], 1e-12)
                                         for k in ("joint_deg_mean", "joint_mm", "vertex_mm", "root_mm_mean")
                                         if k in before}}}
    shape = None
    rest = truth.get("rest_body")
    if rest is not None and rest.shape == tuple(av.body_rest.shape):
        fitted = (av.rest_shape()[0] + av.body_offset).double().numpy()
        ph_t = full_phenotype(truth.get("phenotype"))
        ph_b, ph_a = full_phenotype(av.phenotype), full_phenotype(av.fitted_phenotype())
        shape = {"before_mm": 1e3 * float(np.linalg.norm(av.body_rest.double().numpy() - rest, axis=1).mean()),
                 "after_mm": 1e3 * float(np.linalg.norm(fitted - rest, axis=1).mean()),
                 "phenotype_only_after_mm": 1e3 * float(np.linalg.norm(av.rest_shape()[0].double().numpy() - rest,
                                                                       axis=1).mean()),
                 "phenotype_before": max(abs(ph_b[k] - ph_t[k]) for k in ph_t),
                 "phenotype_after": max(abs(ph_a[k] - ph_t[k]) for k in ph_t),
                 "phenotype_fitted": ph_a, "phenotype_true": ph_t}
    rep["shape"] = shape
    rep["clothing_chamfer_mm"] = clothing_chamfer(av, subject)
    return rep


@torch.no_grad()
def clothing_chamfer(av: Avatar, subject: Subject) -> dict | None:
    """{'per_frame', 'mean', 'max'}: chamfer distance in mm (pica_ti.avatar.evaluate.chamfer_mm)
    of the avatar's posed clothing at each frame against a synthetic subject's true garment
    (gt/trajectory.npz, gt/canonical.npz); None when the truth is missing."""
    from pica_ti.avatar.evaluate import chamfer_mm

    traj = Path(subject.root) / "gt" / "trajectory.npz"
    can = Path(subject.root) / "gt" / "canonical.npz"
    g = (subject.meta.get("garment") or {}).get("name")
    if not (traj.is_file() and can.is_file() and g):
        return None
    z, c = np.load(traj), np.load(can)
    if g not in z or f"{g}_faces" not in c:
        return None
    faces = av.cloth_faces.numpy()
    per = [chamfer_mm(av.posed(t)[1].double().numpy(), faces, z[g][t], c[f"{g}_faces"])
           for t in range(subject.frames)]
    return {"per_frame": [round(x, 3) for x in per], "mean": float(np.mean(per)), "max": float(np.max(per))}


def write_outputs(av: Avatar, subject: Subject, out, metrics: dict) -> None:
    """DIR/avatar.pt, DIR/metrics.json and the fitted meshes DIR/meshes.xdmf (body and
    clothing per frame), each atomically, avatar.pt last: its presence is what marks a
    finished fit (pica_ti.avatar.run_dir), so an interrupt before it leaves the folder
    unfinished rather than finished without its report."""
    out = Path(out)
    with torch.no_grad():
        geo = [av.posed(t) for t in range(subject.frames)]
    times = np.arange(subject.frames) / float(subject.meta.get("fps", 30.0))
    write_xdmf_sequence(out / "meshes.xdmf",
                        {"body": (np.stack([g[0].numpy() for g in geo]), av.body_faces.numpy()),
                         "clothing": (np.stack([g[1].numpy() for g in geo]), av.cloth_faces.numpy())}, times)
    atomic_write_json(out / "metrics.json", metrics)
    _save(out / "avatar.pt", {"avatar": av.init_args(), "state": av.state_dict()})
