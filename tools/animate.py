#!/usr/bin/env python
"""Animate a fitted avatar in a motion it never saw: LBS body, simulated clothing, Gaussians
following both meshes.

    python tools/animate.py RUN_DIR --motion NAME|FILE.npz --out DIR [--stepper classical|neural|skinned]
                            [--frames N] [--views cam00,cam03|all] [--size WxH] [--material FILE]

RUN_DIR is the --out folder of tools/fit.py; the clothing material is RUN_DIR/material.json
(tools/fit_material.py) unless --material names another, else the default material. Writes
DIR/frames/VIEW_TTTT.png, DIR/VIEW.mp4 per camera, DIR/meshes.xdmf (body and clothing per
frame) and DIR/metrics.json (ms per frame split into body, cloth, Gaussians and render;
penetration; stretch). DIR appears only when complete. See docs/avatar.md.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="the --out folder of tools/fit.py")
    ap.add_argument("--motion", required=True, help="a procedural motion name (walk, run, spin, jump, arm_swing, "
                    "squat, rest) or a motion .npz file (tools: pica_ti.body.motion.Motion.save)")
    ap.add_argument("--out", required=True, help="output folder (must not exist or be empty)")
    ap.add_argument("--stepper", default="classical", choices=("classical", "neural", "skinned"),
                    help="what moves the clothing (default classical; skinned = LBS only, no physics)")
    ap.add_argument("--frames", type=int, default=60, help="frames to animate (default 60)")
    ap.add_argument("--fps", type=float, help="frame rate (default: the subject's)")
    ap.add_argument("--views", default=None, help="subject camera names, comma-separated, or 'all' "
                    "(default: the first view)")
    ap.add_argument("--size", help="image size WxH (default: the subject's)")
    ap.add_argument("--start", default="reconstruction", choices=("reconstruction", "rest"),
                    help="what the clothing starts from: the fit's training frame 0 (default) or its rest shape "
                    "(the frame-tied deformation left out)")
    ap.add_argument("--material", help="a material.json to use instead of RUN_DIR/material.json")
    ap.add_argument("--subject", help="the subject folder, if it moved since the fit")
    ap.add_argument("--checkpoint", default=None,
                    help="neural stepper weights (default: the shipped ones), e.g. a tools/train_gnn.py --finetune result")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)

    import torch

    from pica_ti.avatar.animate import animate, load_material, load_motion
    from pica_ti.avatar.run_dir import load_run
    from pica_ti.errors import PicaError
    from pica_ti.io import staged_out_dir

    torch.set_num_threads(max(1, args.threads))
    try:
        if args.frames < 2:
            raise PicaError(f"--frames: expected at least 2 frames, got {args.frames}")
        run = load_run(args.run, args.subject)
        names, cams = run.views(args.views, args.size)
        meta = run.subject_meta()
        fps = args.fps or float(meta.get("fps", 30.0))
        motion = load_motion(args.motion, run.avatar, args.frames, fps)
        stepper = None
        if args.checkpoint is not None:
            if args.stepper != "neural":
                raise PicaError(f"--checkpoint: weights are for the neural stepper; add --stepper neural "
                                f"(got --stepper {args.stepper})")
            from pica_ti.cloth.stepper import make_stepper

            stepper = make_stepper("neural", substeps="auto", checkpoint=args.checkpoint)  # a bad file fails here
        material, source = load_material(args.material or run.material_file)
        if args.material and not Path(args.material).is_file():
            raise PicaError(f"--material: {args.material!r} does not exist")
        with staged_out_dir(args.out) as tmp:
            m = animate(run.avatar, motion, material, cams, tmp, args.stepper, args.frames, fps, names,
                        meta.get("background"), progress=not args.quiet,
                        extra_metrics={"run": str(Path(args.run).resolve()), "motion": args.motion,
                                       "material_source": source,
                                       "checkpoint": args.checkpoint}, start=args.start, stepper=stepper)
    except KeyboardInterrupt:
        print(f"interrupted: nothing was written to {args.out}", file=sys.stderr)
        return 130
    except PicaError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    ms = m["ms_per_frame"]
    print(f"{args.run}: {m['frames']} frames of {args.motion!r} with the {args.stepper} stepper "
          f"({len(cams)} camera(s) at {cams[0].width}x{cams[0].height}): {ms['total']:.0f} ms/frame "
          f"(body {ms['body']:.1f}, cloth {ms['cloth'] or 0:.1f}, gaussians {ms['gaussians'] or 0:.1f}, "
          f"render {ms['render'] or 0:.1f}); penetration max {100 * m['penetration_fraction_max']:.2f}%, "
          f"stretch max {m['stretch_max']:.3f}; material: {source} -> {args.out} ({', '.join(n + '.mp4' for n in names)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
