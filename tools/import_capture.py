#!/usr/bin/env python
"""Import a real multi-view capture (ActorsHQ or a generic folder) as a pica_ti subject folder.

    python tools/import_capture.py SRC --out DIR [--layout actorshq|generic] [--cameras cameras.json]
                                   [--frames N] [--views a,b] [--holdout c] [--poses poses.npz]
                                   [--labels-from DIR | --label-colour R,G,B [--label-tol X]]
                                   [--background R,G,B] [--fps F] [--garment-template NAME]
                                   [--body-topology NAME] [--crop-square] [--k-integer-centres] [--quiet]

SRC is an ActorsHQ scale folder (calibration.csv, rgbs/CAM/CAM_rgbNNNNNN.jpg,
masks/CAM/CAM_maskNNNNNN.png) or a generic folder (cameras.json of OpenCV cameras {K, R, t,
width, height}, images/CAM/*.png|jpg, masks/CAM/NAME.png); --layout is detected from the files
when not given. The layouts and the camera conversion are documented in
pica_ti/avatar/capture.py and docs/fitting.md ("Importing a real capture").

Clothing labels are optional: --labels-from DIR (DIR/CAM/<image stem>.png, or for ActorsHQ
CAM_labelNNNNNN.png; 255 = clothing, clipped to the mask) or --label-colour R,G,B with
--label-tol X (mask pixels within X of that colour, 8-bit units). Poses: --poses FILE.npz in the
Anny rig (rotvec, root_translation, bone_names), otherwise the rest pose for every frame.

A bad input prints one line `error: ...` naming the camera, frame and file and exits with
status 2; DIR appears only when the import is complete (Ctrl-C: status 130, nothing left).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _numbers(spec: str, flag: str, n: int, cast):
    from pica_ti.errors import PicaError

    try:
        vals = [cast(x) for x in spec.split(",")]
    except ValueError:
        raise PicaError(f"{flag}: expected {n} comma-separated numbers, got {spec!r}") from None
    if len(vals) != n:
        raise PicaError(f"{flag}: expected {n} comma-separated numbers, got {spec!r}")
    return vals


def _names(spec: str | None):
    if spec is None:
        return None
    return [v.strip() for v in spec.split(",") if v.strip()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", help="capture folder: an ActorsHQ scale folder (e.g. Actor01/Sequence1/4x) or a generic one")
    ap.add_argument("--out", required=True, help="subject folder to write (must not exist or be empty)")
    ap.add_argument("--layout", choices=("actorshq", "generic"), help="source layout (default: from the files)")
    ap.add_argument("--cameras", help="generic layout: the camera JSON (default SRC/cameras.json)")
    ap.add_argument("--frames", type=int, help="import only the first N frames")
    ap.add_argument("--views", help="cameras to import, comma-separated (default all)")
    ap.add_argument("--holdout", help="imported cameras kept for evaluation, comma-separated (default none)")
    ap.add_argument("--poses", help="Anny-rig poses .npz: rotvec (T,J,3), root_translation (T,3), bone_names (J,)")
    ap.add_argument("--labels-from", help="folder of clothing segmentations, DIR/CAM/NAME.png (255 = clothing)")
    ap.add_argument("--label-colour", help="R,G,B (0..255): mask pixels of this colour are clothing")
    ap.add_argument("--label-tol", type=float, help="--label-colour's tolerance per channel, 8-bit units (default 30)")
    ap.add_argument("--background", help="r,g,b in [0,1] when the images show that colour outside the masks "
                    "(checked); default none (a real background)")
    ap.add_argument("--fps", type=float, default=30.0, help="frame rate written to subject.json (default 30)")
    ap.add_argument("--garment-template", help="the fit's clothing hint: skirt, dress, tshirt or pants")
    ap.add_argument("--body-topology", default="notoes_collapse10pc", help="Anny mesh named in subject.json")
    ap.add_argument("--crop-square", action="store_true", help="centred square crops (cameras of mixed orientation)")
    ap.add_argument("--k-integer-centres", action="store_true", help="generic layout: K puts pixel centres at "
                    "integers (OpenCV calibration); adds 0.5 px to cx, cy")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)

    from pica_ti.errors import PicaError
    from pica_ti.avatar.capture import LABEL_TOL, detect_layout, import_actorshq, import_generic
    from pica_ti.io import check_out_dir

    try:
        check_out_dir(args.out)
        if args.labels_from and args.label_colour:
            raise PicaError("--labels-from and --label-colour: give one source of clothing labels, not both")
        if args.label_tol is not None and not args.label_colour:
            raise PicaError("--label-tol: only with --label-colour")
        if args.frames is not None and args.frames < 1:
            raise PicaError(f"--frames: expected >= 1, got {args.frames}")
        layout = args.layout or detect_layout(args.src, args.cameras)
        if layout == "actorshq" and (args.cameras or args.k_integer_centres):
            raise PicaError("--cameras and --k-integer-centres are for --layout generic; ActorsHQ's cameras are "
                            "SRC/calibration.csv")
        colour = _numbers(args.label_colour, "--label-colour", 3, int) if args.label_colour else None
        kw = dict(frames=args.frames, views=_names(args.views), labels_from=args.labels_from, label_colour=colour,
                  label_tol=LABEL_TOL if args.label_tol is None else args.label_tol, poses=args.poses,
                  holdout=_names(args.holdout) or (), fps=args.fps,
                  background=_numbers(args.background, "--background", 3, float) if args.background else None,
                  topology=args.body_topology, garment=args.garment_template, crop_square=args.crop_square,
                  progress=not args.quiet)
        if layout == "actorshq":
            meta = import_actorshq(args.src, args.out, **kw)
        else:
            meta = import_generic(args.src, args.out, cameras=args.cameras, integer_centres=args.k_integer_centres,
                                  **kw)
    except KeyboardInterrupt:
        print(f"interrupted: nothing was written to {args.out}", file=sys.stderr)
        return 130
    except PicaError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"subject {args.out}: {len(meta['views'])} views ({len(meta['holdout'])} held out), {meta['frames']} "
          f"frames from {layout} {args.src}; labels: {'yes' if meta['labels'] else 'none'}; poses: {meta['poses']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
