#!/usr/bin/env python
"""Make a synthetic multi-view subject with ground truth from a scene.

    python tools/make_subject.py SCENE --views N [--holdout K] --size WxH --frames F --out DIR
                                 [--test-motion run,spin] [--holdout-cameras M]
                                 [--pose-noise DEG] [--root-noise M] [--shape-noise X] [--resume]

Simulates SCENE (body and garment), rasterizes it (triangles, solid texture, Lambertian
light; not the Gaussian splatter) from N ring cameras into DIR in the subject folder format
(see pica_ti/avatar/subject.py and docs/fitting.md), holds K views out for evaluation, and saves the true
meshes and material in DIR/gt/. The declared poses (poses.npz) and body shape
(subject.json) are an estimator's, with smooth errors of --pose-noise degrees per tracked
joint, --root-noise m on the root and --shape-noise on each Anny phenotype value (defaults 3,
0.01, 0.05; zeros declare the truth); the truth is in DIR/gt/poses.npz and gt/body.json.
--holdout-cameras adds M evaluation cameras off the ring (20 degrees above at 0.8x the
distance, 15 degrees below at 1.2x, alternately). Each --test-motion is simulated and rendered the same way into
DIR/test/NAME/ (a subject folder of its own). Interrupted runs continue with --resume.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", help="scene YAML file, or a name under scenes/ such as 'default'")
    ap.add_argument("--views", type=int, default=12, help="number of ring cameras (default 12)")
    ap.add_argument("--holdout", type=int, default=4, help="views held out for evaluation (default 4)")
    ap.add_argument("--size", default="256x256", help="image size WxH in pixels (default 256x256)")
    ap.add_argument("--frames", type=int, default=30, help="frames to simulate and render (default 30)")
    ap.add_argument("--supersample", type=int, default=2, help="samples per pixel side for anti-aliasing")
    ap.add_argument("--out", required=True, help="subject folder to write")
    ap.add_argument("--test-motion", default="", help="motions the fit never sees, comma-separated (e.g. "
                    "run,spin): also simulated and rendered into DIR/test/NAME/ with ground truth")
    ap.add_argument("--garment-hue", type=int, default=0, help="the garment's colour: 0 blue (default), 1 red, "
                    "2 green (to tell two subjects' garments apart in a try-on)")
    ap.add_argument("--holdout-cameras", type=int, default=0, help="evaluation cameras off the ring (default 0)")
    ap.add_argument("--pose-noise", type=float, default=3.0, help="RMS error of each tracked joint's declared "
                    "rotation, degrees, smooth over time (default 3; 0: the true pose)")
    ap.add_argument("--root-noise", type=float, default=0.01, help="RMS error of the declared root translation, m "
                    "(default 0.01)")
    ap.add_argument("--shape-noise", type=float, default=0.05, help="std of the error of each declared Anny "
                    "phenotype value (default 0.05)")
    ap.add_argument("--noise-seed", type=int, default=0, help="seed of the estimate's errors (default 0)")
    ap.add_argument("--resume", action="store_true", help="continue an interrupted run in DIR")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1: the CPU is shared)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)

    import torch

    from pica_ti.errors import PicaError
    from pica_ti.sim.scene import load_scene
    from pica_ti.avatar.synth import make_subject
    from pica_ti.cameras import parse_size
    from pica_ti.io import check_out_dir

    torch.set_num_threads(max(1, args.threads))
    try:
        if not 1 <= args.supersample <= 8:
            raise PicaError(f"--supersample: expected 1..8, got {args.supersample}")
        import math

        for flag, x, hi in (("--pose-noise", args.pose_noise, 30.0), ("--root-noise", args.root_noise, 0.5),
                            ("--shape-noise", args.shape_noise, 0.5)):
            if not math.isfinite(x) or not 0 <= x <= hi:
                raise PicaError(f"{flag}: expected a number in [0, {hi}], got {x}")
        check_out_dir(args.out)
        scene = load_scene(args.scene)
        meta = make_subject(scene, args.out, args.views, args.holdout, parse_size(args.size), args.frames,
                            args.supersample, resume=args.resume, progress=not args.quiet,
                            test_motions=[m.strip() for m in args.test_motion.split(",") if m.strip()],
                            garment_hue=args.garment_hue, pose_noise=args.pose_noise, root_noise=args.root_noise,
                            shape_noise=args.shape_noise, noise_seed=args.noise_seed, offring=args.holdout_cameras)
    except KeyboardInterrupt:
        print(f"interrupted: frames written so far are kept in {args.out}; run again with --resume", file=sys.stderr)
        return 130
    except PicaError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"subject {args.out}: {len(meta['views'])} views ({len(meta['holdout'])} held out: "
          f"{', '.join(meta['holdout'])}), {meta['frames']} frames at {args.size}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
