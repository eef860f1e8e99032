#!/usr/bin/env python
"""Render a simulated scene with mesh-aligned Gaussians: PNG frames, one MP4 per camera, and
optionally the Gaussians of one frame as a 3DGS PLY.

    python tools/render.py SIM_DIR --scene SCENE --out DIR [--frames a:b] [--ply-frame K] [--size WxH]

SIM_DIR is the output of ``tools/simulate.py`` (meshes.xdmf, meshes.parts.json). Cameras come
from the scene; a scene without cameras gets a ring of 4 around the body. Gaussians sit on the
body (part 0, label 0) and garments (label 1) with K per face from the faces' projected size
in frame 0 (at most 13), coloured by a procedural texture fixed to the surface and shaded by
one directional light. Writes DIR/frames/camCC_TTTT.png, DIR/camCC.mp4, DIR/gaussians_KKKK.ply
and DIR/render.json, every file under a temporary name first.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

# run from a checkout without installing: the package is the folder above tools/
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

def _parse_frames(spec: str | None, n: int) -> range:
    from pica_ti.errors import PicaError

    if spec is None:
        return range(n)
    parts = spec.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        a = int(parts[0]) if parts[0] else 0
        b = int(parts[1]) if parts[1] else n
    except ValueError:
        raise PicaError(f"--frames: expected a:b (frame indices, b exclusive, either may be empty), got {spec!r}") from None
    if not (0 <= a < b <= n):
        raise PicaError(f"--frames: {spec!r} is not a non-empty range within the {n} simulated frames (0:{n})")
    return range(a, b)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sim_dir", help="output folder of tools/simulate.py")
    ap.add_argument("--scene", required=True, help="scene YAML or name under scenes/ (for the cameras)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--frames", help="frames a:b to render (b exclusive; default all)")
    ap.add_argument("--ply-frame", type=int, help="also export this frame's Gaussians as a 3DGS PLY")
    ap.add_argument("--size", help="image size WxH (rescales the cameras' intrinsics)")
    ap.add_argument("--px-per-gaussian", type=float, default=2.0,
                    help="target projected face area per Gaussian in pixels^2 (default 2; K <= 13 per face)")
    ap.add_argument("--fps", type=float, help="video frame rate (default: the scene's)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)

    from pica_ti.cameras import parse_size
    from pica_ti.errors import PicaError
    from pica_ti.io import check_out_dir, new_out_dir
    from pica_ti.splat.sequence import render_sequence, sequence_cameras

    try:
        size = None if args.size is None else parse_size(args.size, lo=1, hi=8192)
        if not args.px_per_gaussian > 0:
            raise PicaError(f"--px-per-gaussian: expected a positive area, got {args.px_per_gaussian}")
        if args.fps is not None and not args.fps > 0:
            raise PicaError(f"--fps: expected a positive frame rate, got {args.fps}")
        out = check_out_dir(args.out)
        sim = Path(args.sim_dir)
        xdmf, parts_json = sim / "meshes.xdmf", sim / "meshes.parts.json"
        for f in (xdmf, xdmf.with_suffix(".h5"), parts_json):
            if not f.is_file():
                raise PicaError(f"{sim}: {f.name} is missing (expected the output of tools/simulate.py --out {sim})")
        from pica_ti.sim.scene import load_scene

        scene = load_scene(args.scene)
        from pica_ti.io import read_xdmf_sequence

        try:
            times, X, faces, part = read_xdmf_sequence(xdmf)
        except Exception as e:  # noqa: BLE001 - meshio/h5py raise many types
            raise PicaError(f"{xdmf}: could not be read ({type(e).__name__}: {e})") from None
        try:
            names = json.loads(parts_json.read_text()).get("parts", [])
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                raise ValueError("'parts' is not a list of names")
        except (ValueError, AttributeError) as e:  # JSONDecodeError is a ValueError
            raise PicaError(f"{parts_json}: not a parts list written by tools/simulate.py ({e})") from None
        if len(names) == 0 or part.max() >= len(names):
            raise PicaError(f"{parts_json}: lists {len(names)} parts, the mesh uses {int(part.max()) + 1}")
        if not np.isfinite(X).all():
            raise PicaError(f"{xdmf}: positions contain non-finite values")
        frames = _parse_frames(args.frames, len(times))
        if args.ply_frame is not None and not 0 <= args.ply_frame < len(times):
            raise PicaError(f"--ply-frame: {args.ply_frame} is not a frame index in 0..{len(times) - 1}")
        cams = sequence_cameras(scene, X[0], size)
        fps = args.fps or scene.fps
        with new_out_dir(out):
            render_sequence(X, faces, part, names, cams, frames, args.ply_frame, out, fps,
                            args.px_per_gaussian, progress=not args.quiet)
    except PicaError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
