#!/usr/bin/env python
"""Benchmarks: speed against error of the cloth solvers, and the Gaussian splatter.

    python tools/bench.py --out bench.json [--quick] [--only cloth|splat|animate|newton] [--sizes 1k,5k] [--settings implicit,neural]
                          [--run FIT_DIR]

``--only placement`` places and runs the placement hard cases and garments made for bodies
20% larger or smaller (pica_ti/bench/placement.py; runs only when asked for, about 3 minutes).
``--only material`` fits the cloth material back from true trajectories of three materials
(pica_ti/bench/material.py; runs only when asked for, about 8 minutes). ``--only animate`` times the physics-integrated avatar (LBS body, simulated clothing, Gaussians,
splatting) at 512x512 with one camera, split per part (pica_ti/bench/animate.py); ``--run``
times a fitted avatar instead of the default scene's.

``--only scaling`` times the cloth steppers on the skirt at ~1k, ~5k and ~20k vertices with 1
and 2 threads in one run (one worker process per thread count; ``--settings`` here lists
method names; timings only; pica_ti/bench/scaling.py; runs only when asked for).

``--only newton`` runs the optional side-by-side with the ``newton`` package's VBD and XPBD
cloth solvers (pica_ti/bench/newton.py; needs the ``bench`` extra: ``pip install -e .[bench]``).
It runs only when asked for.

Writes machine-readable JSON (atomically) and prints a table. Timings are of this machine;
the JSON's "machine" block says which.
"""
import argparse
import sys
from pathlib import Path

# run from a checkout without installing too: the package sits one folder up
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def table(rows, cols):
    head = " | ".join(cols)
    lines = [head, " | ".join("---" for _ in cols)]
    for r in rows:
        lines.append(" | ".join(f"{r[c]:.2f}" if isinstance(r.get(c), float) else str(r.get(c, "")) for c in cols))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--quick", action="store_true", help="smaller sizes and fewer frames")
    ap.add_argument("--only", choices=("cloth", "splat", "animate", "material", "placement", "newton", "scaling"),
                    help="one benchmark; 'newton' (the optional Newton VBD/XPBD side-by-side) runs only when named")
    ap.add_argument("--sizes", help="cloth sizes, comma-separated, from 1k,5k,20k")
    ap.add_argument("--settings", help="cloth settings whose names start with these, comma-separated "
                                       "(e.g. 'implicit n1,neural'); the reference always runs")
    ap.add_argument("--run", help="animate: a tools/fit.py output folder to time instead of the default avatar")
    args = ap.parse_args(argv)

    from pica_ti.io import atomic_write_json

    result = {}
    if args.only == "newton":
        from pica_ti.bench.newton import newton_import_error

        why = newton_import_error()
        if why is not None:
            print(f"the Newton benchmark needs the 'newton' package (the 'bench' extra: pip install -e .[bench]); "
                  f"importing it failed: {why}", file=sys.stderr)
            return 3
        from pica_ti.bench.newton import run_newton_benchmark

        sizes = args.sizes.split(",") if args.sizes else None
        result["newton"] = run_newton_benchmark(quick=args.quick, sizes=sizes)
        atomic_write_json(args.out, result)
        rows = [{k: (" / ".join(f"{x:.2f}" for x in v) if isinstance(v, list) else v) for k, v in r.items()}
                for r in result["newton"]["rows"]]  # [mean, max] pairs as "mean / max"
        for r in rows:  # vertices advanced one frame per second, the unit other CPU solvers publish
            r.setdefault("vertex_steps_per_s", r["vertices"] / (r["ms_per_frame"] / 1000.0) if r["ms_per_frame"] else 0.0)
        print(table(rows, ["size", "vertices", "setting", "ms_per_frame", "fps", "vertex_steps_per_s", "self_step_err_mm",
                           "self_rollout_err_05s_mm", "ref_step_err_mm", "ref_rollout_err_05s_mm",
                           "ref_rollout_err_1s_mm", "stretch_max", "any_nan"]))
        print(f"-> {args.out}")
        return 0
    if args.only in (None, "cloth"):
        from pica_ti.bench.cloth import run_cloth_benchmark

        sizes = args.sizes.split(",") if args.sizes else None
        settings = args.settings.split(",") if args.settings else None
        result["cloth"] = run_cloth_benchmark(quick=args.quick, sizes=sizes, settings=settings)
        atomic_write_json(args.out, result)  # keep what is done if the splat part is interrupted
        print(table(result["cloth"]["rows"], ["size", "vertices", "setting", "ms_per_frame", "fps",
                                              "vertex_steps_per_s", "step_err_mean_mm", "step_err_max_mm", "rollout_err_mean_mm",
                                              "rollout_err_max_mm", "penetration_fraction_max", "stretch_max"]))
    if args.only in (None, "splat"):
        try:
            from pica_ti.bench.splat import run_splat_benchmark
        except ImportError as e:
            print(f"splat benchmark not available: {e}", file=sys.stderr)
        else:
            result["splat"] = run_splat_benchmark(quick=args.quick)
            atomic_write_json(args.out, result)
    if args.only in (None, "animate"):
        from pica_ti.bench.animate import run_animate_benchmark

        result["animate"] = a = run_animate_benchmark(quick=args.quick, run_dir=args.run)
        atomic_write_json(args.out, result)
        print(f"animation of {a['avatar']} ({a['gaussians']['body']} + {a['gaussians']['clothing']} Gaussians, "
              f"{a['width']}x{a['height']}, 1 camera, {a['timed_frames']} timed frames; floor {a['floor_fps']} fps):")
        print(table(a["rows"], ["stepper", "body_ms", "cloth_ms", "gaussians_ms", "render_ms", "total_ms", "fps",
                                "meets_floor"]))
    if args.only == "material":
        from pica_ti.bench.material import run_material_benchmark

        result["material"] = r = run_material_benchmark(quick=args.quick)
        rows = [{"subject": x["subject"], **{f"{k}_err_%": 100 * v for k, v in x["ratio_error"].items()},
                 "rms_mm_initial": x["rms_mm_initial"], "rms_mm_final": x["rms_mm_final"], "iterations": x["iterations"]}
                for x in r["rows"]]
        print(table(rows, ["subject", "stretch_err_%", "shear_err_%", "bending_err_%", "rms_mm_initial",
                           "rms_mm_final", "iterations"]))
    if args.only == "scaling":
        from pica_ti.bench.scaling import SETTINGS, run_scaling_benchmark

        sizes = args.sizes.split(",") if args.sizes else (["1k", "5k"] if args.quick else ["1k", "5k", "20k"])
        settings = args.settings.split(",") if args.settings else list(SETTINGS)
        result["scaling"] = r = run_scaling_benchmark(sizes, settings=settings, frames=4 if args.quick else 6)
        print(table(r["rows"], ["size", "vertices", "setting", "threads", "ms_per_frame", "vertex_steps_per_s",
                                "stretch_max", "penetration_fraction_max"]))
    if args.only == "placement":
        from pica_ti.bench.placement import run_placement_benchmark

        result["placement"] = r = run_placement_benchmark(quick=args.quick)
        print(table(r["rows"], ["case", "method", "inside_before", "depth_before", "inside_after", "stretch_max",
                                "area_ratio_min", "seconds", "rollout_penetration_max", "rollout_stretch_max", "error"]))
    atomic_write_json(args.out, result)
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
