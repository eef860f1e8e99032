"""Feature ablation of the neural stepper (issue 21): which inputs the network needs.

Every network is scored by one step from the *same* states of each scene's reference rollout
(the classical solver at a tight tolerance, :mod:`pica_ti.bench.compare`'s reference), so the
reference is simulated once per scene and cached, however many networks are compared:

* ``step_err_mean_mm``: mean vertex distance to the reference's step;
* ``energy_gap``: the share of the reference's energy decrease the step leaves undone (0: as
  good as the reference, 1: no better than the inertial guess).

Each network runs as ``neural`` (the network's answer, safeguards on) and ``neural+c128``
(plus the Galerkin coarse step), beside the network-free ``jacobi+c128``, the floor a network
must beat. Networks come from ``tools/train_gnn.py --drop-features G`` (see
:data:`pica_ti.nn.features.FEATURE_GROUPS`); ``tools/ablate_gnn.py`` trains and scores them.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pica_ti.bench.compare import one_step_errors
from pica_ti.bench.methods import make_method
from pica_ti.errors import PicaError
from pica_ti.io import atomic_write_json

#: the stepper rows each network is scored in, and the network-free floor
NETWORK_METHODS = ("neural", "neural+c128")
FLOOR_METHOD = "jacobi+c128"


def reference_rollout(scene, frames: int, cache: Path | None = None, progress: bool = False):
    """(setup, {garment: (T,N,3) m}) of ``scene``'s reference rollout over ``frames`` frames,
    read from / written to ``cache`` (.npz) when given."""
    from pica_ti.sim.rollout import prepare, rollout

    setup = prepare(scene, frames, force="classical")
    if cache is not None and Path(cache).is_file():
        with np.load(cache) as z:
            ref = {g.name: z[g.name] for g in setup.models if g.name in z.files}
        if len(ref) == len(setup.models) and all(len(v) == frames for v in ref.values()):
            return setup, ref
    roll = rollout(make_method("reference", scene.substeps), setup, progress=progress,
                   desc=f"{scene.name} [reference]")
    ref = {k: np.asarray(v) for k, v in roll.x.items()}
    if cache is not None:
        from pica_ti.io import atomic_path

        Path(cache).parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(cache, suffix=".npz") as tmp:
            np.savez(tmp, **ref)
    return setup, ref


def score_networks(scene, checkpoints: dict, frames: int | None = None, states: int = 8,
                   cache_dir: Path | None = None, progress: bool = False) -> dict:
    """{row: {step_err_mean_mm, step_err_max_mm, energy_gap, states}} for one scene.

    checkpoints: network name -> checkpoint path; rows are ``NAME:neural``,
    ``NAME:neural+c128`` per network and ``jacobi+c128`` once. Every row steps from the same
    reference states (``states`` of them, evenly spaced over ``frames``, default one second)."""
    if not checkpoints:
        raise PicaError("ablation: no networks to score")
    n = frames or int(round(scene.fps)) + 1
    cache = Path(cache_dir) / f"{scene.name}_{n}.npz" if cache_dir is not None else None
    setup, ref = reference_rollout(scene, n, cache, progress)
    methods = {"reference": make_method("reference", 1), FLOOR_METHOD: make_method(FLOOR_METHOD, 1)}
    for name, path in checkpoints.items():
        for m in NETWORK_METHODS:
            methods[f"{name}:{m}"] = make_method(m, 1, path)
    # one call: the reference steps once per state, every row from the same state after it
    return one_step_errors(setup, ref, methods, states)


def ablation_table(report: dict, baseline: str = "full") -> str:
    """Markdown: per network (rows) and scene (columns) the one-step error and energy gap of
    each method, with the change against ``baseline``'s network in percent."""
    scenes = [s for s in report["scenes"]]
    nets = list(report["networks"])
    lines = []
    for method in NETWORK_METHODS:
        lines.append(f"**`{method}`**: one-step mm / energy gap (change against `{baseline}`)\n")
        lines.append("| network | dropped | " + " | ".join(scenes) + " |")
        lines.append("|---|---|" + "---|" * len(scenes))
        for net in nets:
            cells = []
            for sc in scenes:
                r = report["scenes"][sc].get(f"{net}:{method}")
                b = report["scenes"][sc].get(f"{baseline}:{method}")
                if r is None:
                    cells.append("")
                    continue
                cell = f"{r['step_err_mean_mm']:.2f} / {r['energy_gap']:.3f}"
                if b is not None and net != baseline:
                    de = 100.0 * (r["step_err_mean_mm"] / b["step_err_mean_mm"] - 1.0)
                    dg = 100.0 * (r["energy_gap"] / b["energy_gap"] - 1.0) if b["energy_gap"] else float("nan")
                    cell += f" ({de:+.0f}% / {dg:+.0f}%)"
                cells.append(cell)
            dropped = ", ".join(report["networks"][net].get("drop", [])) or "-"
            lines.append(f"| {net} | {dropped} | " + " | ".join(cells) + " |")
        lines.append("")
    floor = [f"{sc}: {report['scenes'][sc][FLOOR_METHOD]['step_err_mean_mm']:.2f} / "
             f"{report['scenes'][sc][FLOOR_METHOD]['energy_gap']:.3f}" for sc in scenes]
    lines.append(f"No network (`{FLOOR_METHOD}`): " + "; ".join(floor) + ".\n")
    return "\n".join(lines)


def write_report(report: dict, out_dir: Path, baseline: str = "full") -> None:
    """ablation.json and ablation.md in ``out_dir``, each written atomically."""
    from pica_ti.io import atomic_write_text

    out_dir = Path(out_dir)
    atomic_write_json(out_dir / "ablation.json", report)
    atomic_write_text(out_dir / "ablation.md", "# Feature ablation of the neural stepper\n\n"
                      + report.get("header", "") + "\n\n" + ablation_table(report, baseline))


def load_scene_scores(path: Path) -> dict | None:
    """A scene's cached scores (None when absent or unreadable: scored again)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
