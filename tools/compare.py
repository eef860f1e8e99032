#!/usr/bin/env python
"""Neural-vs-classical comparison runner: speed against error (see pica_ti/bench/compare.py).

    python tools/compare.py --scene scenes/default.yaml [--scene S2 ...] --out DIR
    python tools/compare.py --suite heldout --out DIR    # the scenes the GNN never trains on

Writes DIR/report.json ({scene: {method: metrics}}), DIR/report.md and
DIR/speed_vs_error.png. Each finished scene is kept in DIR/scenes/NAME.json, so an
interrupted run picks up where it stopped when rerun with the same options.
"""
import argparse
import json
import os
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pica_ti.errors import PicaError  # noqa: E402


def main(argv=None) -> int:
    from pica_ti.bench.compare import add_front_analysis, compare_scene, plot_speed_vs_error, report_markdown
    from pica_ti.bench.methods import COMPARE_DEFAULT as DEFAULT_METHODS
    from pica_ti.bench.methods import METHODS
    from pica_ti.io import atomic_write_json, atomic_write_text, check_out_dir
    from pica_ti.sim.scene import load_scene

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", action="append", default=[], help="scene file (repeatable)")
    ap.add_argument("--suite", choices=("heldout",), default=None,
                    help="add a suite's scenes: heldout = pica_ti/scenes/heldout, the scenes the neural stepper "
                         "never trains on (pica_ti/nn/split.py)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                    help=f"comma-separated, from: {', '.join(METHODS)} (reference is always run)")
    ap.add_argument("--frames", type=int, default=None, help="frames per rollout (default: one second + 1)")
    ap.add_argument("--states", type=int, default=8, help="states sampled for the one-step errors")
    ap.add_argument("--checkpoint", default=None, help="neural stepper checkpoint (default: the committed one)")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    try:
        out = check_out_dir(a.out)
        for m in methods:
            if m not in METHODS:
                raise PicaError(f"--methods: unknown method {m!r} (expected one of {', '.join(METHODS)})")
        if a.frames is not None and a.frames < 3:
            raise PicaError(f"--frames must be >= 3, got {a.frames}")
        if a.states < 1:
            raise PicaError(f"--states must be >= 1, got {a.states}")
        files = list(a.scene)
        if a.suite == "heldout":
            from pica_ti.nn.split import heldout_scenes

            files += [str(p) for p in heldout_scenes()]
        if not files:
            raise PicaError("give --scene FILE (repeatable) or --suite heldout")
        scenes = [load_scene(s) for s in files]  # validate every scene before any work
        named = {}
        for sc in scenes:
            if sc.name in named:
                raise PicaError(f"--scene: {named[sc.name]} and {sc.file} are both named {sc.name!r}; the report "
                                f"is keyed by scene name (rename one, or pass it once)")
            named[sc.name] = sc.file
        if a.checkpoint is not None and any(METHODS[m].stepper == "neural" for m in methods):
            from pica_ti.nn.stepper import load_checkpoint

            load_checkpoint(a.checkpoint)  # a bad file is an error before anything is written
        check_out_dir(out / "scenes")
        (out / "scenes").mkdir(parents=True, exist_ok=True)
        opts = {"methods": methods, "frames": a.frames, "states": a.states, "checkpoint": a.checkpoint}
        reports = {}
        for sc in scenes:
            part = out / "scenes" / f"{sc.name}.json"
            if part.is_file():
                saved = json.loads(part.read_text())
                if saved.get("options") == opts and saved.get("file") == str(sc.file):
                    reports[sc.name] = add_front_analysis(saved["report"])  # a file may predate it
                    continue
            if not a.quiet:
                print(f"[compare] {sc.name}: {', '.join(methods)}", file=sys.stderr)
            rep = compare_scene(sc, methods, a.frames, a.states, a.checkpoint, progress=not a.quiet)
            atomic_write_json(part, {"options": opts, "file": str(sc.file), "report": rep})
            reports[sc.name] = rep
    except PicaError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
    atomic_write_json(out / "report.json", {"machine": machine, "scenes": reports})
    atomic_write_text(out / "report.md", report_markdown(reports, machine))
    plot_speed_vs_error(reports, out / "speed_vs_error.png")
    print(f"wrote {out / 'report.json'}, {out / 'report.md'}, {out / 'speed_vs_error.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
