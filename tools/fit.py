#!/usr/bin/env python
"""Fit a double-layer avatar (body + clothing, mesh-aligned Gaussians) to a subject folder.

    python tools/fit.py SUBJECT --out DIR [--minutes M] [--iters N] [--resume] [--threads 1]

Trains on the subject's training views for M minutes of wall clock (default 20) or N steps,
with a progress bar and DIR/checkpoint.pt every minute and on Ctrl-C (--resume continues,
also to extend a finished run with a larger --minutes). Then renders every held-out view and
frame and writes DIR/metrics.json (psnr, ssim per view and mean, training time),
DIR/heldout/VIEW_TTTT.png (render | truth | 4x error), DIR/avatar.pt and DIR/meshes.xdmf.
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("subject", help="subject folder (see tools/make_subject.py)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--minutes", type=float, default=20.0, help="training wall-clock budget (default 20)")
    ap.add_argument("--iters", type=int, help="stop after this many steps (whichever comes first)")
    ap.add_argument("--frames", type=int, help="use only the first N frames")
    ap.add_argument("--garment-mesh", help="clothing template (OBJ/PLY, rest pose) instead of subject.json's hint")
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
    from pica_ti.avatar.fit import FitConfig, evaluate, fit, write_outputs
    from pica_ti.avatar.subject import load_subject
    from pica_ti.io import check_out_dir, new_out_dir

    torch.set_num_threads(max(1, args.threads))
    try:
        out = check_out_dir(args.out)
        if not math.isfinite(args.minutes) or args.minutes <= 0 or (args.iters is not None and args.iters < 1):
            raise PicaError(f"--minutes must be a finite number > 0 and --iters >= 1, got {args.minutes} and {args.iters}")
        if not math.isfinite(args.px_per_gaussian) or args.px_per_gaussian <= 0:
            raise PicaError(f"--px-per-gaussian: expected a positive area in pixels^2, got {args.px_per_gaussian}")
        if not math.isfinite(args.lambda_lpips) or args.lambda_lpips < 0:
            raise PicaError(f"--lambda-lpips: expected a finite weight >= 0, got {args.lambda_lpips}")
        subject = load_subject(args.subject, frames=args.frames)
        train, hold = subject.split()
        cfg = FitConfig(minutes=args.minutes, iters=args.iters, seed=args.seed,
                        avatar={"px_per_gaussian": args.px_per_gaussian}, lpips_model=args.lpips_model,
                        lambda_lpips=args.lambda_lpips if args.lpips_model else 0.0,
                        body_topology=args.body_topology, garment_mesh=args.garment_mesh)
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
        load1 = os.getloadavg()
        t_eval = time.time()
        ev_views = hold if hold else train
        mid = subject.frames // 2
        held = evaluate(av, subject, ev_views, renders_dir=out / "heldout",
                        render_frames=(0, mid, subject.frames - 1))
        tr = evaluate(av, subject, train[:2], frames=range(0, subject.frames, max(1, subject.frames // 5)))
        gb, gc = av.num_gaussians
        metrics = {
            "psnr": held["psnr"], "ssim": held["ssim"], "psnr_fg": held["psnr_fg"],
            "evaluated_on": "held-out views" if hold else "training views (the subject holds none out)",
            "per_view": held["per_view"],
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
            "history": log["history"],
        }
        write_outputs(av, subject, out, metrics)
    except PicaError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{args.subject}: {log['iterations']} steps in {log['train_seconds'] / 60:.1f} min; held-out "
          f"PSNR {held['psnr']:.2f} dB, SSIM {held['ssim']:.4f} (foreground PSNR {held['psnr_fg']:.2f}) -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
