#!/usr/bin/env python
"""Fit a double-layer avatar (body + clothing, mesh-aligned Gaussians) to a subject folder.

    python tools/fit.py SUBJECT --out DIR [--minutes M] [--iters N] [--resume] [--threads 1]
                        [--garment-template NAME --garment-params k=v,...] [--set NAME=VALUE]

Trains on the subject's training views for M minutes of wall clock (default 20) or N steps,
with a progress bar and DIR/checkpoint.pt every minute and on Ctrl-C (--resume continues,
also to extend a finished run with a larger --minutes). The declared poses and body shape
are corrected (per-frame pose corrections of the tracked bones, a temporal smoothness term,
the Anny phenotype along a linearised basis), and the clothing adapts from its template
(--garment-template for a rough one). Then renders every held-out view and frame and writes
DIR/metrics.json (led by the masked ActorsHQ protocol on the ring and off-ring held-out
views; full-frame figures second; pose, shape and clothing errors against gt/ when the
subject has it), DIR/heldout/VIEW_TTTT.png (render | truth | 4x error), DIR/meshes.xdmf and,
last, DIR/avatar.pt (its presence marks a finished fit). A Ctrl-C during that evaluation also
exits 130: training is already checkpointed, and --resume redoes only the evaluation.
"""
from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def parse_params(spec: str, flag: str) -> dict:
    """{name: float} from "a=1,b=2"; PicaError naming ``flag`` otherwise."""
    from pica_ti.errors import PicaError

    out = {}
    for part in [p.strip() for p in spec.split(",") if p.strip()]:
        k, eq, v = part.partition("=")
        try:
            if not eq or not k.strip():
                raise ValueError
            out[k.strip()] = float(v)
        except ValueError:
            raise PicaError(f"{flag}: expected name=number pairs separated by commas, got {part!r}") from None
    return out


def set_config(cfg, items) -> None:
    """Apply --set NAME=VALUE overrides to the FitConfig ``cfg`` (numeric fields only)."""
    import dataclasses

    from pica_ti.errors import PicaError

    fields = {f.name: f for f in dataclasses.fields(cfg)}
    for item in items:
        k, eq, v = item.partition("=")
        k = k.strip()
        cur = getattr(cfg, k, None) if k in fields else None
        if not eq or k not in fields or isinstance(cur, (dict, str)) or (cur is None and k != "iters"):
            names = ", ".join(n for n, f in fields.items() if isinstance(getattr(cfg, n), (int, float))
                              and not isinstance(getattr(cfg, n), bool))
            raise PicaError(f"--set {item!r}: expected NAME=NUMBER with NAME one of {names}")
        try:
            x = float(v)
        except ValueError:
            raise PicaError(f"--set {item!r}: {v!r} is not a number") from None
        if not math.isfinite(x):
            raise PicaError(f"--set {item!r}: expected a finite number")
        setattr(cfg, k, int(x) if isinstance(cur, int) and not isinstance(cur, bool) and x == int(x) else x)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("subject", help="subject folder (see tools/make_subject.py)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--minutes", type=float, default=20.0, help="training wall-clock budget (default 20)")
    ap.add_argument("--iters", type=int, help="stop after this many steps (whichever comes first)")
    ap.add_argument("--frames", type=int, help="use only the first N frames")
    ap.add_argument("--garment-mesh", help="clothing template (OBJ/PLY, rest pose) instead of subject.json's hint")
    ap.add_argument("--garment-template", help="a procedural clothing template (skirt, dress, tshirt, pants) to "
                    "start from instead of subject.json's hint: a rough template")
    ap.add_argument("--garment-params", default="", help="its parameters, e.g. length=0.54,flare=0.2 (metres; see "
                    "docs/scenes.md)")
    ap.add_argument("--no-shape", action="store_true", help="keep the declared body shape (no phenotype correction)")
    ap.add_argument("--correct-bones", choices=("tracked", "all"), default="tracked",
                    help="bones the pose correction turns: those a pose estimator gives (default) or all")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="override a FitConfig number (loss weight, learning rate, ...; see pica_ti/avatar/fit.py), "
                         "e.g. --set lambda_mask=0.2; repeatable")
    ap.add_argument("--physics", type=float, default=0.0, metavar="WEIGHT",
                    help="weight of the physics term (lambda_phys: the clothing's linearised one-step error, m^2; "
                         "pica_ti/avatar/physics_term.py); default 0, off")
    ap.add_argument("--physics-material", choices=("joint", "fixed"), default="joint",
                    help="with --physics: fit the stiffness/density ratios with the avatar (joint, default) or hold "
                         "the default material's (fixed)")
    ap.add_argument("--body-topology", help="Anny mesh for the body layer instead of subject.json's "
                    "(notoes_collapse3pc, notoes_collapse5pc, notoes_collapse10pc, notoes, anny)")
    ap.add_argument("--px-per-gaussian", type=float, default=3.0, help="face area in px^2 per Gaussian (default 3)")
    ap.add_argument("--lpips-model", help="LPIPS as a local TorchScript file (optional; nothing is downloaded)")
    ap.add_argument("--lambda-lpips", type=float, default=0.1, help="LPIPS weight when --lpips-model is given")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1: the CPU is shared)")
    ap.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.pt")
    ap.add_argument("--eval-only", action="store_true", help="evaluate DIR/checkpoint.pt without training")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)

    import torch

    from pica_ti.errors import PicaError
    from pica_ti.avatar.fit import FitConfig, fit
    from pica_ti.avatar.subject import load_subject
    from pica_ti.io import check_out_dir, new_out_dir

    torch.set_num_threads(max(1, args.threads))
    trained = False
    try:
        out = check_out_dir(args.out)
        if not math.isfinite(args.minutes) or args.minutes <= 0 or (args.iters is not None and args.iters < 1):
            raise PicaError(f"--minutes must be a finite number > 0 and --iters >= 1, got {args.minutes} and {args.iters}")
        if not math.isfinite(args.px_per_gaussian) or args.px_per_gaussian <= 0:
            raise PicaError(f"--px-per-gaussian: expected a positive area in pixels^2, got {args.px_per_gaussian}")
        if not math.isfinite(args.lambda_lpips) or args.lambda_lpips < 0:
            raise PicaError(f"--lambda-lpips: expected a finite weight >= 0, got {args.lambda_lpips}")
        if not math.isfinite(args.physics) or args.physics < 0:
            raise PicaError(f"--physics: expected a finite weight >= 0, got {args.physics}")
        if args.garment_mesh and args.garment_template:
            raise PicaError("--garment-mesh and --garment-template: give one clothing template, not both")
        if args.garment_params and not args.garment_template:
            raise PicaError("--garment-params: needs --garment-template")
        gparams = parse_params(args.garment_params, "--garment-params")
        subject = load_subject(args.subject, frames=args.frames)
        train, hold = subject.split()
        cfg = FitConfig(minutes=args.minutes, iters=args.iters, seed=args.seed,
                        avatar={"px_per_gaussian": args.px_per_gaussian}, lpips_model=args.lpips_model,
                        lambda_lpips=args.lambda_lpips if args.lpips_model else 0.0,
                        body_topology=args.body_topology, garment_mesh=args.garment_mesh,
                        garment_template=args.garment_template, garment_params=gparams, fit_shape=not args.no_shape,
                        correct_bones=args.correct_bones, lambda_phys=args.physics,
                        physics_material=args.physics_material)
        set_config(cfg, args.set)
        if args.eval_only:
            if not (out / "checkpoint.pt").is_file():
                raise PicaError(f"--eval-only: {out / 'checkpoint.pt'} does not exist; fit first")
            args.resume, cfg.iters = True, 0
        load0 = os.getloadavg()
        wall0 = time.time()
        try:
            with new_out_dir(out):  # a fit that fails before writing anything leaves no folder
                av, log = fit(subject, out, cfg, resume=args.resume, progress=not args.quiet)
        except KeyboardInterrupt:
            print(f"interrupted: progress saved in {out / 'checkpoint.pt'}; run again with --resume", file=sys.stderr)
            return 130
        trained = True  # and checkpointed: an interrupt from here on loses only the evaluation
        load1 = os.getloadavg()
        t_eval = time.time()
        return _evaluate_and_write(args, out, subject, cfg, train, hold, av, log, load0, load1, wall0, t_eval)
    except PicaError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if trained:
            print(f"interrupted while evaluating: the trained avatar is in {out / 'checkpoint.pt'}; "
                  f"run again with --resume to evaluate and write the outputs", file=sys.stderr)
        else:
            print("interrupted before the fit started: nothing was saved", file=sys.stderr)
        return 130


def _evaluate_and_write(args, out, subject, cfg, train, hold, av, log, load0, load1, wall0, t_eval) -> int:
    """The held-out evaluation, DIR/metrics.json, meshes and avatar.pt, and the summary line."""
    from pica_ti.avatar.fit import clothing_chamfer, estimate_errors, evaluate, start_avatar, write_outputs

    lpips_net = None
    if args.lpips_model:
        from pica_ti.avatar.losses import load_perceptual

        lpips_net = load_perceptual(args.lpips_model)
    off_names = set(subject.meta.get("holdout_offring") or [])
    ring = [i for i in hold if subject.views[i] not in off_names]
    off = [i for i in hold if subject.views[i] in off_names]
    ev_views = ring if ring else train
    mid = subject.frames // 2
    held = evaluate(av, subject, ev_views, renders_dir=out / "heldout",
                    render_frames=(0, mid, subject.frames - 1), lpips_net=lpips_net)
    offev = evaluate(av, subject, off, renders_dir=out / "heldout", render_frames=(0, mid, subject.frames - 1),
                     lpips_net=lpips_net) if off else None
    tr = evaluate(av, subject, train[:2], frames=range(0, subject.frames, max(1, subject.frames // 5)))
    gb, gc = av.num_gaussians

    def masked(ev):
        return None if ev is None else {**ev["masked"], "views": sorted(ev["per_view"])}

    metrics = {
        "protocol": "ActorsHQ masked: crop to the true mask's bounding box, PSNR over mask pixels, SSIM (and "
                    "LPIPS with --lpips-model) on the crop (docs/metrics.md); full-frame figures are secondary",
        "masked": masked(held), "masked_offring": masked(offev),
        "evaluated_on": ("held-out ring views" if ring else "training views (the subject holds no ring view out)"),
        "estimates": estimate_errors(av, subject),
        "clothing_chamfer_mm_start": clothing_chamfer(start_avatar(subject, cfg, train), subject),
        "psnr": held["psnr"], "ssim": held["ssim"], "psnr_fg": held["psnr_fg"],
        "offring_full_frame": None if offev is None else {k: offev[k] for k in ("psnr", "ssim", "psnr_fg")},
        "per_view": {**held["per_view"], **(offev["per_view"] if offev else {})},
        "train_views_check": {"psnr": tr["psnr"], "ssim": tr["ssim"], "views": [subject.views[i] for i in train[:2]]},
        "train_seconds": round(log["train_seconds"], 1), "iterations": log["iterations"],
        "eval_seconds": round(time.time() - t_eval, 1), "wall_seconds_this_run": round(time.time() - wall0, 1),
        "subject": {"path": str(Path(args.subject).resolve()), "frames": subject.frames,
                    "train_views": [subject.views[i] for i in train], "holdout_views": [subject.views[i] for i in hold],
                    "size": [subject.cameras[0].width, subject.cameras[0].height]},
        "gaussians": {"body": gb, "clothing": gc},
        "machine": {"cpus": os.cpu_count(), "threads": args.threads, "platform": platform.platform(),
                    "loadavg_start": [round(x, 2) for x in load0], "loadavg_end": [round(x, 2) for x in load1]},
        "config": {k: v for k, v in vars(cfg).items()},
        "physics": log.get("physics"),
        "history": log["history"],
    }
    write_outputs(av, subject, out, metrics)
    m = held["masked"]
    line = (f"{args.subject}: {log['iterations']} steps in {log['train_seconds'] / 60:.1f} min; held-out masked "
            f"PSNR {m['psnr']:.2f} dB, SSIM {m['ssim']:.4f} (full frame {held['psnr']:.2f} dB)")
    if offev is not None:
        line += f"; off the ring {offev['masked']['psnr']:.2f} dB, SSIM {offev['masked']['ssim']:.4f}"
    est = metrics["estimates"]
    if est is not None:
        p = est["pose"]
        line += (f"; pose error {p['before']['joint_deg_mean']:.2f} -> {p['after']['joint_deg_mean']:.2f} deg")
        if "joint_mm" in p["before"]:
            line += f" (joints {p['before']['joint_mm']:.1f} -> {p['after']['joint_mm']:.1f} mm)"
        if est["shape"]:
            line += f", shape {est['shape']['before_mm']:.1f} -> {est['shape']['after_mm']:.1f} mm"
        if est["clothing_chamfer_mm"]:
            line += f", clothing chamfer {est['clothing_chamfer_mm']['mean']:.1f} mm"
    print(line + f" -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
