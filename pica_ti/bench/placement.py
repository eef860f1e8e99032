"""Placement benchmark (``tools/bench.py --only placement``): every scene under
scenes/placement/ (build: repair, un-posing, placement; then one second of the scene with the
classical stepper), and garments made for bodies 20% larger or smaller (the default skirt and
t-shirt scaled about the body's axis by 0.8 and 1.2) placed on the default body. Per row: the
placement method, vertices inside before and after (the placement's own signed distance), the
deepest one, the grading (stretch_max / stretch_min: placed over authored edge lengths;
area_ratio_min), seconds, and for scenes the rollout's penetration, stretch and NaN flag
(rollout_*).
"""
from __future__ import annotations

import time

import numpy as np


def _scaled_rows() -> list[dict]:
    from pica_ti.body.rig import load_anny
    from pica_ti.cloth.garment import MIN_CLEARANCE, make_template
    from pica_ti.cloth.placement import place_on_body

    body = load_anny({}, "notoes_collapse10pc")
    bv, bf = body.rest_vertices.numpy().astype(np.float64), body.faces.numpy()
    axis = bv[body.part_mask("torso", "pelvis").numpy()].mean(0)
    rows = []
    for template in ("skirt", "tshirt"):
        g = make_template(template, body)
        for s in (0.8, 1.2):
            v = g.rest_vertices.copy()
            # the garment of a body s times the size: scaled about the torso's axis, at its height
            v[:, [0, 2]] = axis[[0, 2]] + s * (v[:, [0, 2]] - axis[[0, 2]])
            top = v[:, 1].max()
            v[:, 1] = top + s * (v[:, 1] - top)
            t0 = time.perf_counter()
            try:
                _, rep = place_on_body(v, g.faces, bv, bf, body.bone_heads.numpy(), body.parents.numpy(),
                                       MIN_CLEARANCE, g.material, where=f"{template} x{s}")
                row = {"case": f"{template}_x{s}", **rep.to_json(), "error": None}
            except Exception as e:  # noqa: BLE001 - a refused placement is a result to report
                row = {"case": f"{template}_x{s}", "error": str(e), "seconds": time.perf_counter() - t0}
            rows.append(row)
    return rows


def run_placement_benchmark(quick: bool = False) -> dict:
    """Rows for the placement scenes and the scaled garments (module docstring)."""
    from pica_ti.sim.rollout import run_scene
    from pica_ti.sim.scene import SCENE_DIR, load_scene

    rows = []
    for p in sorted((SCENE_DIR / "placement").glob("*.yaml")):
        scene = load_scene(p)
        t0 = time.perf_counter()
        gs = scene.build_garments()
        build = time.perf_counter() - t0
        g = gs[0]
        res = run_scene(scene, "classical", 10 if quick else None, progress=False, garments=gs)
        m = res.metrics
        rows.append({"case": p.stem, "vertices": g.num_vertices, "pinned": int(len(g.pinned)),
                     "build_seconds": build, **({} if g.placement is None else g.placement.to_json()),
                     "repair": None if g.repair is None else g.repair.summary(),
                     "frames": m["frames"], "ms_per_frame": m["ms_per_frame"],
                     "rollout_penetration_max": m["penetration_fraction_max"], "rollout_stretch_max": m["stretch_max"],
                     "any_nan": m["any_nan"], "error": None})
    rows += _scaled_rows()
    return {"rows": rows}
