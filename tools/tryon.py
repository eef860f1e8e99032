#!/usr/bin/env python
"""Virtual try-on: put avatar B's clothing layer on avatar A's body, then animate and render it
through the same path as tools/animate.py.

    python tools/tryon.py RUN_A --garment RUN_B|MESH --motion NAME|FILE.npz --out DIR
                          [--stepper classical|neural|skinned] [--frames N] [--views ...] [--size WxH]
                          [--material FILE] [--colour R,G,B --units cm --up z --pose tpose --pins none]

RUN_A and RUN_B are --out folders of tools/fit.py. A's own clothing layer is removed; B's
(mesh, Gaussians with their features, colour MLP, and RUN_B/material.json unless --material
names another) is carried to A's body and placed outside it (pica_ti.cloth.placement).
Writes what tools/animate.py writes, plus in metrics.json 'tryon': the placement report and
'exposed_body', the share of the rendered person where A's body shows that A's own garment
covered while fitting (those body Gaussians were never seen; their colours are guesses).
A mesh garment (OBJ, PLY, STL, OFF, glTF/GLB in the rest pose of A's body, or --pose tpose)
is rendered in one --colour, with the default material unless --material names one.

With no fitted avatars, the scene form places a scene's or a file's garment on another
scene's body and simulates it (no rendering):

    python tools/tryon.py --scene SCENE_A --garment SCENE_B|MESH.obj --out DIR [--frames N]

A scene is a name (tools/simulate.py --list) or a YAML file; SCENE_B's first garment, made
for SCENE_B's body, goes on SCENE_A's body in SCENE_A's motion; a mesh is read in the rest
pose of SCENE_A's body (--units, --up, --pose, --pins as for the avatar form). Writes DIR/meshes.xdmf
and DIR/metrics.json. DIR appears only when complete. See docs/avatar.md.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _parse_colour(spec: str | None) -> list[float]:
    from pica_ti.errors import PicaError

    if spec is None:
        return [0.5, 0.5, 0.5]
    try:
        c = [float(x) for x in spec.split(",")]
    except ValueError:
        c = []
    if len(c) != 3 or not all(0.0 <= x <= 1.0 for x in c):
        raise PicaError(f"--colour: expected three numbers in [0, 1] as r,g,b, got {spec!r}")
    return c


def _avatar_tryon(args, names_arg):
    import numpy as np

    from pica_ti.avatar.animate import animate_sim, load_material, load_motion
    from pica_ti.avatar.run_dir import load_run
    from pica_ti.avatar.tryon import exposure_report, try_on, try_on_mesh
    from pica_ti.cloth.material import Material
    from pica_ti.errors import PicaError
    from pica_ti.io import atomic_write_json, staged_out_dir, write_png
    from pica_ti.mesh.repair import MESH_SUFFIXES

    run_a = load_run(args.run)
    mesh = Path(args.garment).suffix.lower() in MESH_SUFFIXES
    if not mesh and not Path(args.garment).is_dir():
        raise PicaError(f"--garment: {args.garment!r} is neither a fit's run folder nor a mesh file "
                        f"({', '.join(MESH_SUFFIXES)})")
    run_b = None if mesh else load_run(args.garment)
    names, cams = run_a.views(names_arg, args.size)
    meta = run_a.subject_meta()
    fps = args.fps or float(meta.get("fps", 30.0))
    motion = load_motion(args.motion, run_a.avatar, args.frames, fps)
    if args.material and not Path(args.material).is_file():
        raise PicaError(f"--material: {args.material!r} does not exist")
    if mesh:
        material, source = load_material(args.material) if args.material else (Material(), "default")
        colour = _parse_colour(args.colour)
        t = try_on_mesh(run_a.avatar, args.garment, colour, cams, material, units=args.units, up=args.up,
                        pose=args.pose, pins=args.pins, where=f"--garment {args.garment}")
    else:
        material, source = load_material(args.material or run_b.material_file)
        t = try_on(run_a.avatar, run_b.avatar, material, where_a=str(args.run), where_b=str(args.garment))
    print(t.placement.summary())
    with staged_out_dir(args.out) as tmp:
        m, sim = animate_sim(run_a.avatar, motion, material, cams, tmp, args.stepper, args.frames, fps, names,
                             meta.get("background"), progress=not args.quiet, layers=t.layers, renderer=t,
                             extra_metrics={"run": str(Path(args.run).resolve()),
                                            "garment": str(Path(args.garment).resolve()),
                                            "motion": args.motion, "material_source": source}, start="rest")
        # where A's body shows that its own garment covered: first and last frame, every camera
        exposed, masks = exposure_report(t, sim, motion, cams, names)
        for e, mask in zip(exposed, masks):
            write_png(tmp / "frames" / f"exposed_{e['view']}_{e['frame']:04d}.png",
                      np.repeat(mask[..., None], 3, 2).astype(np.float32))
        m["tryon"] = {"placement": t.placement.to_json(), "garment_kind": "mesh" if mesh else "avatar",
                      "carried_with_body": t.carried, "exposed_body": exposed,
                      "exposed_fraction_max": max(e["exposed_fraction"] for e in exposed)}
        atomic_write_json(tmp / "metrics.json", m)
    ex = m["tryon"]["exposed_fraction_max"]
    print(f"{args.garment}'s clothing on {args.run}: {m['frames']} frames of {args.motion!r} "
          f"({m['ms_per_frame']['total']:.0f} ms/frame); penetration max {100 * m['penetration_fraction_max']:.2f}%, "
          f"stretch max {m['stretch_max']:.3f}; A's body newly shown on up to {100 * ex:.1f}% of the person "
          f"(never-seen Gaussians) -> {args.out}")


def _scene_tryon(args):
    from pica_ti.avatar.tryon import carry_garment
    from pica_ti.cloth.garment import finish_garment, load_garment_mesh
    from pica_ti.errors import PicaError
    from pica_ti.io import staged_out_dir
    from pica_ti.sim.rollout import SimulationResult, run_scene, write_result
    from pica_ti.sim.scene import load_scene

    scene = load_scene(args.scene)
    body = scene.build_body()
    g = Path(args.garment)
    if g.suffix.lower() in (".yaml", ".yml") or not g.suffix:
        other = load_scene(args.garment)
        if not other.garments:
            raise PicaError(f"--garment: scene {other.file} has no garment")
        src = other.build_garments()[0]
        src_body = other.build_body()
        f64 = lambda b: b.rest_vertices.numpy().astype("float64")  # noqa: E731
        v, _ = carry_garment(src.rest_vertices, f64(src_body), src_body.faces.numpy(), f64(body), body.faces.numpy())
        garment = finish_garment(src.name, src.template, v, src.faces, body, src.material, None,
                                 "none" if len(src.pinned) == 0 else "top",
                                 f"{other.file}: garments[0] on {scene.file}'s body",
                                 elastic=None if src.band is None else src.band[1])
    else:
        garment = load_garment_mesh(g, body, args.pins, name=g.stem, where=f"--garment {g}", units=args.units,
                                    up=args.up, pose=args.pose)
    print(garment.placement.summary() if garment.placement is not None else "placement: none needed")
    res: SimulationResult = run_scene(scene, args.stepper, args.frames, progress=not args.quiet, garments=[garment])
    res.metrics["tryon"] = {"garment": str(args.garment), "placement": None if garment.placement is None
                            else garment.placement.to_json()}
    with staged_out_dir(args.out) as tmp:
        write_result(res, tmp)
    m = res.metrics
    print(f"{args.garment} on {scene.name}: {m['frames']} frames; penetration max "
          f"{100 * m['penetration_fraction_max']:.2f}%, stretch max {m['stretch_max']:.3f} -> {args.out}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", nargs="?", help="avatar A: the --out folder of tools/fit.py")
    ap.add_argument("--scene", help="instead of RUN_A: a scene (name or YAML) whose body wears the garment")
    ap.add_argument("--garment", required=True, help="avatar B's run folder, or with --scene a scene or mesh file")
    ap.add_argument("--motion", help="a procedural motion name or a motion .npz file (avatar form; required there)")
    ap.add_argument("--out", required=True, help="output folder (must not exist or be empty)")
    ap.add_argument("--stepper", default="classical", choices=("classical", "neural", "skinned"))
    ap.add_argument("--frames", type=int, default=None, help="frames (default 60; the scene's with --scene)")
    ap.add_argument("--fps", type=float, help="frame rate (default: A's subject's)")
    ap.add_argument("--views", default=None, help="A's subject camera names, comma-separated, or 'all' "
                    "(default: the first view)")
    ap.add_argument("--size", help="image size WxH (default: the subject's)")
    ap.add_argument("--material", help="a material.json instead of RUN_B/material.json (a mesh: the default)")
    ap.add_argument("--colour", help="a mesh garment's colour r,g,b in [0, 1] (default 0.5,0.5,0.5)")
    ap.add_argument("--units", default="m", help="a mesh garment's units: m (default), cm, mm, in")
    ap.add_argument("--up", default="y", help="a mesh garment's up axis: y (default), z, -z, ...")
    ap.add_argument("--pose", default="rest", choices=("rest", "tpose"), help="the pose a mesh garment was authored in")
    ap.add_argument("--pins", default="top", choices=("top", "none"), help="a mesh garment's pins (default top)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)

    import torch

    from pica_ti.errors import PicaError

    torch.set_num_threads(max(1, args.threads))
    try:
        if (args.run is None) == (args.scene is None):
            raise PicaError("give exactly one of RUN_A (a fit's run folder) or --scene SCENE")
        if args.frames is not None and args.frames < 2:
            raise PicaError(f"--frames: expected at least 2 frames, got {args.frames}")
        if args.scene:
            _scene_tryon(args)
        else:
            if not args.motion:
                raise PicaError("--motion is required with a run folder (a motion name or a .npz file)")
            args.frames = args.frames or 60
            _avatar_tryon(args, args.views)
    except KeyboardInterrupt:
        print(f"interrupted: nothing was written to {args.out}", file=sys.stderr)
        return 130
    except PicaError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
