#!/usr/bin/env python
"""Score a fitted avatar on a test motion it never saw, against the synthetic subject's truth.

    python tools/evaluate.py RUN_DIR --test-motion NAME --out DIR [--stepper classical|neural]
                             [--frames N] [--views cam01,cam04] [--methods physics,lbs,nearest]

The subject (made with tools/make_subject.py --test-motion NAME) holds test/NAME/ with its
images and true garment meshes. The clothing is simulated from its reconstruction with the
material of RUN_DIR/material.json (else the default) and, side by side, moved by LBS alone
and by the avatar's own deformation at the training frame of the nearest pose (and, with
--methods ...,oracle, by the true garment surface: the bound on what clothing geometry buys).
Writes DIR/report.json (masked PSNR and SSIM, clothing vertex error in mm, penetration,
stretch: per frame and mean; with clothing labels also the PSNR over the true clothing pixels
and the masked error split into clothing, body and spill pixels), DIR/curves.png and
DIR/strip.png. DIR appears only when complete.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="the --out folder of tools/fit.py")
    ap.add_argument("--test-motion", required=True, help="a motion under SUBJECT/test/")
    ap.add_argument("--out", required=True, help="output folder (must not exist or be empty)")
    ap.add_argument("--stepper", default="classical", choices=("classical", "neural"))
    ap.add_argument("--frames", type=int, help="score only the first N frames")
    ap.add_argument("--views", help="test views, comma-separated (default: the subject's held-out views)")
    ap.add_argument("--methods", default="physics,lbs,nearest",
                    help="which of physics, lbs, nearest, oracle to run (oracle: the true garment surface carrying "
                         "the avatar's Gaussians, a bound on what clothing geometry buys in the image scores)")
    ap.add_argument("--start", default="reconstruction", choices=("reconstruction", "rest"),
                    help="what the clothing starts from (see tools/animate.py)")
    ap.add_argument("--material", help="a material.json to use instead of RUN_DIR/material.json")
    ap.add_argument("--subject", help="the subject folder, if it moved since the fit")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)

    import torch

    from pica_ti.avatar.animate import load_material
    from pica_ti.avatar.evaluate import METHODS, evaluate_motion
    from pica_ti.avatar.run_dir import load_run
    from pica_ti.errors import PicaError
    from pica_ti.io import atomic_write_json, staged_out_dir

    torch.set_num_threads(max(1, args.threads))
    try:
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        bad = [m for m in methods if m not in METHODS]
        if bad or not methods:
            raise PicaError(f"--methods: expected some of {', '.join(METHODS)}, got {args.methods!r}")
        if args.frames is not None and args.frames < 2:
            raise PicaError(f"--frames: expected at least 2, got {args.frames}")
        if args.material and not Path(args.material).is_file():
            raise PicaError(f"--material: {args.material!r} does not exist")
        run = load_run(args.run, args.subject)
        run.subject_meta()  # the subject folder must exist
        material, source = load_material(args.material or run.material_file)
        views = [v.strip() for v in args.views.split(",")] if args.views else None
        with staged_out_dir(args.out) as tmp:
            rep = evaluate_motion(run.avatar, run.subject_root, args.test_motion, material, args.stepper, args.frames,
                                  views, methods, out=tmp, progress=not args.quiet, start=args.start)
            rep["material_source"] = source
            rep["run"] = str(Path(args.run).resolve())
            atomic_write_json(Path(tmp) / "report.json", rep)
    except KeyboardInterrupt:
        print(f"interrupted: nothing was written to {args.out}", file=sys.stderr)
        return 130
    except PicaError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"test motion {args.test_motion!r}, {rep['frames']} frames, views {', '.join(rep['views'])} "
          f"(material: {source}):")
    for m, r in rep["methods"].items():
        x = r["mean"]
        cloth_db = f"(clothing pixels {x['psnr_cloth']:6.2f})   " if "psnr_cloth" in x else ""
        print(f"  {m:8s} clothing error {x['cloth_error_mm']:7.2f} mm   masked PSNR {x['psnr_masked']:6.2f} dB {cloth_db}  "
              f"SSIM {x['ssim_masked']:.4f}   penetration {100 * x['penetration_fraction']:.2f}%   "
              f"stretch max {r['stretch_max']:.3f}")
    print(f"-> {args.out}/report.json, curves.png, strip.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
