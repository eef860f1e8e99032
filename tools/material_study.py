#!/usr/bin/env python
"""The three-subject material study of issue 16, from fitted trajectories, end to end:

    python tools/material_study.py --work DIR [--out study.json] [--minutes 4] [--frames 24]
                                   [--variants default,bending_x10,density_x3] [--test-motion spin]

Three synthetic subjects differ only in the skirt's material (pica_ti/bench/material.py's
VARIANTS: the default; bending x10; density x3 with the stiffness unchanged). For each,
tools/demo.py makes the subject, fits the avatar for --minutes, fits the material by rollouts
(the density held at the default 0.2 kg/m^2, the prior centred on the default material, not on
the truth) and animates and scores the held-out --test-motion. Then the physics is scored again
with the default and with the true material, so the row says whether the fitted material beats
the default one on a motion the fit never saw.

Each subject lives in DIR/VARIANT (a demo folder), so an interrupted study continues where it
stopped when run again with the same --work. The JSON (--out, default DIR/study.json) holds, per
subject: the true and fitted stiffness-to-density ratios and their errors against the 25% bound,
each ratio's status from the fit, and the held-out clothing error (mm) and masked PSNR (dB) of
physics with the fitted, default and true material beside LBS and nearest-pose. About 7 minutes
a subject on 2 cores with the default budget.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
sys.path.insert(0, str(TOOLS.parent))

BOUND = 0.25  # issue 16: determined ratios within 25% from the fitted trajectories
RATIOS = ("stretch", "shear", "bending")


def _tool(name: str):
    spec = importlib.util.spec_from_file_location(f"pica_ti_tool_{name}", TOOLS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def variant_scene(name: str, change: dict, path: Path) -> Path:
    """Write the default scene with the skirt's material changed by ``change`` to ``path``
    (atomically; the scene renamed ``name``) and return it."""
    import yaml

    from pica_ti.io import atomic_write_text
    from pica_ti.sim.scene import SCENE_DIR

    d = yaml.safe_load((SCENE_DIR / "default.yaml").read_text())
    d["name"], d["description"] = name, f"{d['description']} Material changed: {change or 'none'}."
    d["garments"][0]["material"].update(change)
    atomic_write_text(path, yaml.safe_dump(d, sort_keys=False))
    return path


def true_material(root: Path) -> dict:
    """The garment's true material of the subject in demo folder ``root`` (its gt/material.json)."""
    return next(iter(json.loads((root / "subject" / "gt" / "material.json").read_text())["garments"].values()))


def study_row(name: str, root: Path, motion: str) -> dict:
    """One subject's row from its demo folder ``root`` and its extra evaluations."""
    truth = true_material(root)
    fitted = json.loads((root / "fit" / "material.json").read_text())
    fm = fitted["material"]
    err = {k: (fm[k] / fm["density"]) / (truth[k] / truth["density"]) - 1 for k in RATIOS}
    status = fitted["fit"].get("status", {})
    ev = {}
    for m, sfx in (("fitted", ""), ("default", "_default_material"), ("true", "_true_material")):
        ev[m] = json.loads((root / f"evaluation{sfx}" / "report.json").read_text())
        if ev[m]["motion"] != motion:
            raise ValueError(f"evaluation{sfx} scored test motion {ev[m]['motion']!r}, not {motion!r} "
                             "(remove it to rescore)")
    held = {f"physics_{m}_material": {k: r["methods"]["physics"]["mean"][k] for k in ("cloth_error_mm", "psnr_masked")}
            for m, r in ev.items()}
    for b in ("lbs", "nearest"):
        held[b] = {k: ev["fitted"]["methods"][b]["mean"][k] for k in ("cloth_error_mm", "psnr_masked")}
    fit_metrics = json.loads((root / "fit" / "metrics.json").read_text())
    return {"subject": name, "truth": truth, "fitted": fm, "ratio_error": err,
            "within_bound": {k: abs(v) <= BOUND for k, v in err.items()}, "status": status,
            "determined": [k for k in RATIOS if status.get(k) == "determined"],
            "held_out": held, "test_motion": motion,
            "fitted_beats_default": held["physics_fitted_material"]["cloth_error_mm"]
            < held["physics_default_material"]["cloth_error_mm"],
            "effective_frames": fitted["fit"].get("effective_frames"), "data_weight": fitted["fit"].get("data_weight"),
            "fit_iterations": fit_metrics.get("iterations"), "material_evaluations": fitted["fit"].get("evaluations")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", required=True, help="folder of the subjects' demo folders (reused to continue)")
    ap.add_argument("--out", help="the study's JSON (default WORK/study.json)")
    ap.add_argument("--variants", default=None, help="comma-separated subset of default,bending_x10,density_x3")
    ap.add_argument("--minutes", type=float, default=4, help="avatar fitting budget per subject (default 4)")
    ap.add_argument("--iters", type=int, help="stop each avatar fit after this many steps instead (tests)")
    ap.add_argument("--frames", type=int, default=24, help="frames of the training and test motions (default 24)")
    ap.add_argument("--size", default="128x128", help="image size of the subjects (default 128x128)")
    ap.add_argument("--views", type=int, default=6, help="subject cameras (default 6, 2 held out)")
    ap.add_argument("--test-motion", default="spin", help="the held-out motion (default spin)")
    ap.add_argument("--material-evals", type=int, default=40, help="rollouts at most of each material fit (default 40)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)

    import dataclasses

    from pica_ti.bench.material import VARIANTS
    from pica_ti.cloth.material import Material
    from pica_ti.io import atomic_write_json

    names = [v.strip() for v in (args.variants or ",".join(VARIANTS)).split(",") if v.strip()]
    bad = [v for v in names if v not in VARIANTS]
    if bad or not names:
        print(f"error: --variants: expected some of {', '.join(VARIANTS)}, got {args.variants!r}", file=sys.stderr)
        return 2
    work = Path(args.work)
    if work.exists() and not work.is_dir():
        print(f"error: --work {work}: exists and is not a folder", file=sys.stderr)
        return 2
    work.mkdir(parents=True, exist_ok=True)
    out = Path(args.out) if args.out else work / "study.json"
    if out.is_dir() or (out.parent.exists() and not out.parent.is_dir()):
        print(f"error: --out {out}: expected a JSON file path in a folder", file=sys.stderr)
        return 2
    q = ["--quiet"] if args.quiet else []
    rows = []
    for name in names:
        root = work / name
        scene = variant_scene(name, VARIANTS[name], work / f"{name}.yaml")
        print(f"== subject {name} (material change: {VARIANTS[name] or 'none'}) -> {root}", flush=True)
        demo = ["--scene", scene, "--out", root, "--frames", args.frames, "--test-motion", args.test_motion,
                "--minutes", args.minutes, "--material-evals", args.material_evals, "--size", args.size,
                "--views", args.views] + (["--iters", args.iters] if args.iters else []) + q
        rc = _tool("demo")([str(a) for a in demo])
        if rc != 0:
            print(f"error: the demo of subject {name} exited with status {rc}; run the same command again to "
                  "continue", file=sys.stderr)
            return rc
        try:
            true_m = true_material(root)
        except (OSError, KeyError, StopIteration, json.JSONDecodeError) as e:
            print(f"error: {root / 'subject' / 'gt' / 'material.json'}: no true material ({e})", file=sys.stderr)
            return 2
        for sfx, m in (("_default_material", dataclasses.asdict(Material())), ("_true_material", true_m)):
            ev = root / f"evaluation{sfx}"
            if (ev / "report.json").is_file():  # done before (study_row checks it scored this motion)
                continue
            mfile = root / f"material{sfx}.json"
            atomic_write_json(mfile, {"material": m})
            print(f"   physics with the {sfx[1:].replace('_', ' ')} ...", flush=True)
            rc = _tool("evaluate")([str(root / "fit"), "--test-motion", args.test_motion, "--out", str(ev),
                                    "--methods", "physics", "--material", str(mfile)] + q)
            if rc != 0:
                print(f"error: evaluate ({ev}) exited with status {rc}", file=sys.stderr)
                return rc
        try:
            rows.append(study_row(name, root, args.test_motion))
        except (OSError, KeyError, ValueError) as e:
            print(f"error: {root}: an unfinished or foreign subject folder ({type(e).__name__}: {e})", file=sys.stderr)
            return 2
    result = {"bound": BOUND, "density_held": Material().density, "prior_mean": "the default Material",
              "minutes": args.minutes, "iters": args.iters, "frames": args.frames, "size": args.size,
              "views": args.views, "test_motion": args.test_motion, "rows": rows}
    atomic_write_json(out, result)
    print(f"\n{'subject':12s} {'stretch':>8s} {'shear':>8s} {'bending':>8s}   physics mm: fitted / default / true"
          f"   LBS    nearest")
    for r in rows:
        e, h = r["ratio_error"], r["held_out"]
        print(f"{r['subject']:12s} " + " ".join(f"{100 * e[k]:+7.1f}%" for k in RATIOS)
              + f"   {h['physics_fitted_material']['cloth_error_mm']:6.1f} / "
                f"{h['physics_default_material']['cloth_error_mm']:6.1f} / {h['physics_true_material']['cloth_error_mm']:6.1f}"
              + f"   {h['lbs']['cloth_error_mm']:6.1f} {h['nearest']['cloth_error_mm']:6.1f}")
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
