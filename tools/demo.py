#!/usr/bin/env python
"""The whole PICA loop on the embedded default, in one command (about 10 minutes on 2 cores):

    python tools/demo.py --out DIR [--scene default] [--minutes 4] [--frames 24] [--size 128x128]
                         [--views 6] [--test-motion spin] [--stepper classical]

1. make a synthetic subject of --scene (default: a skirt on a walking body) with ground
   truth, plus a test motion it never trains on   -> DIR/subject (tools/make_subject.py)
2. fit the double-layer avatar for --minutes      -> DIR/fit (tools/fit.py)
3. fit the clothing material (Eq. 18 by rollouts) -> DIR/fit/material.json (tools/fit_material.py)
4. animate the avatar in the test motion          -> DIR/animation (tools/animate.py)
5. score it against the truth, beside LBS and
   nearest-pose baselines                         -> DIR/evaluation (tools/evaluate.py)

Every stage writes its folder whole or not at all, so running the same command again after
an interrupt continues from the first unfinished stage (the fit from its checkpoint).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
sys.path.insert(0, str(TOOLS.parent))


def _tool(name: str):
    spec = importlib.util.spec_from_file_location(f"pica_ti_tool_{name}", TOOLS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="folder for every stage's output")
    ap.add_argument("--scene", default="default", help="the scene the subject is made of: an embedded name "
                    "(default, dress_spin, ...) or a YAML file (default: default, a skirt on a walking body)")
    ap.add_argument("--minutes", type=float, default=4.0, help="avatar fitting budget (default 4)")
    ap.add_argument("--iters", type=int, help="stop the fit after this many steps instead (tests)")
    ap.add_argument("--frames", type=int, default=24, help="frames of the training and test motions (default 24)")
    ap.add_argument("--size", default="128x128", help="image size of the subject (default 128x128)")
    ap.add_argument("--views", type=int, default=6, help="subject cameras (default 6, 2 held out)")
    ap.add_argument("--test-motion", default="spin", help="the novel motion (default spin)")
    ap.add_argument("--stepper", default="classical", choices=("classical", "neural"))
    ap.add_argument("--material-objective", default="rollout", choices=("rollout", "one-step"),
                    help="rollout: rollouts over every training frame, restarted every --material-horizon "
                         "steps (default; robust to a noisy reconstruction); one-step: Eq. 18 over the last "
                         "--material-frames (see tools/fit_material.py)")
    ap.add_argument("--material-evals", type=int, default=40, help="rollouts at most of the rollout material fit "
                    "(default 40)")
    ap.add_argument("--material-horizon", type=int, default=4, help="rollout material fit: steps between restarts "
                    "from the reconstruction (multiple shooting; default 4; 0: one rollout over every training "
                    "frame, the default before session 18)")
    ap.add_argument("--material-iters", type=int, default=3, help="Levenberg-Marquardt iterations of the material "
                    "fit (default 3)")
    ap.add_argument("--material-frames", type=int, default=8, help="frames of the material fit, the last of the "
                    "training motion (default 8: each iteration simulates every step of them)")
    ap.add_argument("--physics", type=float, default=0.0, metavar="WEIGHT",
                    help="the fit's physics term weight (tools/fit.py --physics; default 0, off)")
    ap.add_argument("--physics-material", choices=("joint", "fixed"), default="joint",
                    help="with --physics: fit the material with the avatar (joint) or hold the default's (fixed)")
    ap.add_argument("--fit-set", action="append", default=[], metavar="NAME=VALUE",
                    help="a FitConfig override passed to tools/fit.py --set (repeatable)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)

    from pica_ti.errors import PicaError
    from pica_ti.io import check_out_dir

    try:
        out = check_out_dir(args.out)
    except PicaError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    q = ["--quiet"] if args.quiet else []
    subject, fit, anim, ev = out / "subject", out / "fit", out / "animation", out / "evaluation"
    n_hold = max(1, args.views // 3)
    stages = [
        ("make the subject", subject / "subject.json", "make_subject",
         [args.scene, "--views", args.views, "--holdout", n_hold, "--size", args.size, "--frames", args.frames,
          "--test-motion", args.test_motion, "--out", subject] + (["--resume"] if subject.exists() else []) + q),
        ("fit the avatar", fit / "avatar.pt", "fit",
         [subject, "--out", fit, "--minutes", args.minutes] + (["--iters", args.iters] if args.iters else [])
         + (["--physics", args.physics, "--physics-material", args.physics_material] if args.physics else [])
         + [a for kv in args.fit_set for a in ("--set", kv)]
         + (["--resume"] if (fit / "checkpoint.pt").is_file() else []) + q),
        ("fit the material (Eq. 18)", fit / "material.json", "fit_material",
         ([fit, "--objective", "rollout", "--evals", args.material_evals]
          + (["--horizon", args.material_horizon] if args.material_horizon else [])
          if args.material_objective == "rollout" else
          [fit, "--iters", args.material_iters, "--frames", min(args.material_frames, args.frames),
           "--first-frame", max(0, args.frames - args.material_frames)]) + q),
        ("animate the test motion", anim / "metrics.json", "animate",
         [fit, "--motion", args.test_motion, "--frames", args.frames, "--out", anim,
          "--stepper", args.stepper, "--views", "all"] + q),
        ("evaluate against the truth", ev / "report.json", "evaluate",
         [fit, "--test-motion", args.test_motion, "--out", ev, "--stepper", args.stepper] + q),
    ]
    t_all = time.time()
    for k, (what, done, name, argv_) in enumerate(stages, 1):
        if done.is_file():
            print(f"[{k}/{len(stages)}] {what}: done already ({done})")
            continue
        print(f"[{k}/{len(stages)}] {what} ...", flush=True)
        t0 = time.time()
        argv_ = [str(a) for a in argv_]
        rc = _tool(name)(argv_)
        if rc != 0:
            print(f"error: stage {k} ({what}: tools/{name}.py {' '.join(argv_)}) exited with status {rc}; "
                  f"run the same command again to continue from it", file=sys.stderr)
            return rc
        print(f"[{k}/{len(stages)}] {what}: {time.time() - t0:.0f} s", flush=True)
    rep = json.loads((ev / "report.json").read_text())
    print(f"\ndone in {time.time() - t_all:.0f} s. Novel motion {args.test_motion!r}, {rep['frames']} frames:")
    for m, r in rep["methods"].items():
        x = r["mean"]
        cloth_db = f"   clothing-pixel PSNR {x['psnr_cloth']:6.2f} dB" if "psnr_cloth" in x else ""
        print(f"  {m:8s} clothing error {x['cloth_error_mm']:7.2f} mm   masked PSNR {x['psnr_masked']:6.2f} dB{cloth_db}")
    print(f"video:  {anim}/cam00.mp4 (one per camera)\nreport: {ev}/report.json, {ev}/curves.png, {ev}/strip.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
