#!/usr/bin/env python
"""Simulate a scene and write DIR/meshes.xdmf, DIR/metrics.json (and per-frame meshes).

    python tools/simulate.py SCENE --out DIR [--stepper NAME] [--frames N] [--per-frame obj|ply]

SCENE is a YAML file or the name of one under scenes/ (``default``).
"""
from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

# run from a checkout without installing too: the package sits one folder up
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", help="scene YAML file, or a name under scenes/ such as 'default'")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--stepper", help="override the scene's stepper")
    ap.add_argument("--frames", type=int, help="override the scene's frame count")
    ap.add_argument("--per-frame", choices=("none", "obj", "ply"), help="also write one mesh file per frame")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--resume", action="store_true",
                    help="continue from DIR/.checkpoint.pkl if an interrupted run of the same scene left one")
    args = ap.parse_args(argv)

    from pica_ti.cloth.stepper import STEPPERS
    from pica_ti.errors import PicaError
    from pica_ti.sim.scene import load_scene
    from pica_ti.io import check_out_dir
    from pica_ti.interrupt import ForcedInterrupt, StepBoundaries
    from pica_ti.sim.rollout import run_scene, write_result

    try:
        if args.frames is not None and args.frames < 1:
            raise PicaError(f"--frames: expected a positive number of frames, got {args.frames}")
        if args.stepper is not None and args.stepper not in STEPPERS:
            raise PicaError(f"--stepper: unknown stepper {args.stepper!r} (expected one of {', '.join(sorted(STEPPERS))})")
        out = check_out_dir(args.out)
        scene = load_scene(args.scene)
        ckpt = out / ".checkpoint.pkl"
        if ckpt.exists() and not args.resume:
            ckpt.unlink()  # a fresh run unless --resume is asked for
        try:
            res = run_scene(scene, args.stepper, args.frames, progress=not args.quiet, checkpoint=ckpt,
                            keep_checkpoint=True)
        except KeyboardInterrupt:
            print(f"interrupted: the frames done are kept in {ckpt}; run again with --resume", file=sys.stderr)
            return 130
        try:
            # a Ctrl-C while the results are written waits until they are whole (a second one
            # stops at once and leaves the checkpoint to resume from)
            with StepBoundaries():
                write_result(res, args.out, args.per_frame or scene.output["per_frame"])
                # only now: a kill while the results were written leaves the checkpoint
                if ckpt.exists():
                    ckpt.unlink()
        except ForcedInterrupt:
            kept = (f"the frames done are kept in {ckpt}; run again with --resume" if ckpt.exists()
                    else "run it again")  # a run shorter than one checkpoint interval has none
            print(f"interrupted while writing the results in {args.out}, which are incomplete; {kept}",
                  file=sys.stderr)
            return 130
        except KeyboardInterrupt:
            print(f"interrupted after the results were written: {args.out} is complete", file=sys.stderr)
        # the run is done: a Ctrl-C from here on (the summary, the interpreter's exit, where
        # Python no longer turns it into KeyboardInterrupt) has nothing left to stop
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except PicaError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    m = res.metrics
    garments = ", ".join(f"{k} {v['vertices']} verts" for k, v in m["garments"].items()) or "no garments"
    print(f"{m['scene']}: {m['frames']} frames, stepper {m['stepper']}, {garments}, "
          f"{'n/a' if m['ms_per_frame'] is None else format(m['ms_per_frame'], '.2f')} ms/frame, max speed {m['max_speed']:.2f} m/s, "
          f"penetration {100 * m['penetration_fraction_max']:.2f}%, stretch max {m['stretch_max']:.3f}, "
          f"NaN {'yes' if m['any_nan'] else 'no'} -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
