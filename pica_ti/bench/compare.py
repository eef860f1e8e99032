"""Neural-vs-classical comparison: speed against error on the same scenes (tools/compare.py).

For each scene, the *reference* is the classical implicit solver run to a tight tolerance.
Every method is measured two ways:

* **one step from identical states**: states sampled along the reference rollout; each
  method takes one step of the scene's dt from the same state as the reference; the error
  is the vertex distance to the reference step (mean and max, mm), and the **energy gap** is
  ``(E(x_method) - E(x_ref)) / (E(x_guess) - E(x_ref))`` on the reference's final-pass
  incremental potential, where x_guess is the inertial guess ``x_t + dt v_t`` with pins at
  their targets: the share of the reference's energy decrease the method leaves undone
  (0 = as good as the reference, 1 = no better than not solving, negative = lower energy);
* **rollout**: the method simulates the scene on its own; ``rollout_err_mm`` is the mean
  vertex distance to the reference rollout after one second, plus the health metrics and
  ``ms_per_frame`` (stepping only, the first step, which compiles kernels, excluded).

Each method's place against the classical speed-error front (:func:`front_analysis`):
``within_limits`` (the rollout keeps penetration under 1% and stretch under 1.5, no NaN:
the limits the classical default meets on every hard scene), ``dominated_by`` (the classical
settings at least as fast and at least as accurate, one-step mean error, one of the two
strictly) and ``dominated_by_within_limits`` (the same among the classical settings whose
own rollouts stay within the limits). A method with an empty list is on or beyond that front.
"""
from __future__ import annotations

import numpy as np

from pica_ti.bench.methods import COMPARE_DEFAULT, classical_methods, make_method
from pica_ti.cloth.model import ClothState
from pica_ti.errors import PicaError
from pica_ti.sim.rollout import Setup

#: rollout health limits (tests/test_hard_cases.py and the neural rollouts assert the same)
LIMITS = {"penetration_fraction_max": 0.01, "stretch_max": 1.5}


def one_step_errors(setup: Setup, ref_traj: dict, methods: dict, states: int) -> dict:
    """Per method: step_err_mean_mm, step_err_max_mm, energy_gap (means over sampled states).

    ref_traj: garment name -> (T,N,3) reference positions; velocities are taken as backward
    differences (exact for one implicit substep). methods: name -> stepper; the reference
    stepper must be among them under "reference"."""
    ref = methods["reference"]
    T = len(next(iter(ref_traj.values())))
    ts = np.unique(np.linspace(1, T - 2, min(states, T - 2)).astype(int))
    acc = {name: {"mean": [], "max": [], "gap": []} for name in methods if name != "reference"}
    for model in setup.models:
        X = ref_traj[model.name]
        for t in ts:
            st = ClothState(X[t].copy(), (X[t] - X[t - 1]) / setup.dt)
            b0, b1 = setup.frames[t], setup.frames[t + 1]
            x_ref = ref.step(model, st, b0, b1, setup.dt).x
            inputs = ref.last_inputs
            K = ref.kernels_for(model, b0)
            K.set_inputs(inputs)
            guess = st.x + setup.dt * st.v
            pin = model.skinned(b1.transforms)
            guess[model.pinned] = pin[model.pinned]
            E_ref, E_guess = K.energy(x_ref), K.energy(guess)
            for name, m in methods.items():
                if name == "reference":
                    continue
                x = m.step(model, ClothState(st.x.copy(), st.v.copy()), b0, b1, setup.dt).x
                K.set_inputs(inputs)
                d = np.linalg.norm(x - x_ref, axis=1) * 1000.0
                acc[name]["mean"].append(d.mean())
                acc[name]["max"].append(d.max())
                acc[name]["gap"].append((K.energy(x) - E_ref) / max(E_guess - E_ref, 1e-300))
    return {name: {"step_err_mean_mm": float(np.mean(a["mean"])), "step_err_max_mm": float(np.max(a["max"])),
                   "energy_gap": float(np.mean(a["gap"])), "states": int(len(a["mean"]))}
            for name, a in acc.items()}


def compare_scene(scene, methods=COMPARE_DEFAULT, frames: int | None = None, states: int = 8,
                  checkpoint=None, progress: bool = True) -> dict:
    """The comparison report of one scene: {method: metrics} (see the module docstring)."""
    from pica_ti.sim.rollout import prepare, rollout, summarise_rollout

    n = frames or int(round(scene.fps)) + 1  # one second after the initial frame
    methods = list(methods)
    if "reference" not in methods:
        methods.insert(0, "reference")
    steppers = {name: make_method(name, scene.substeps, checkpoint) for name in methods}
    if n < 3:
        raise PicaError(f"compare: frames must be >= 3 (two timed steps after the compiling one), got {n}")
    setup = prepare(scene, n, force="classical")  # every garment simulated (with a proxy)
    rolls = {}
    for name in methods:
        roll = rollout(steppers[name], setup, progress=progress, desc=f"{scene.name} [{name}]")
        rolls[name] = (roll, summarise_rollout(scene, name, setup, roll))
    ref = rolls["reference"][0]
    # one-step comparisons at the scene's dt without substeps: the same step for everyone
    one = {name: make_method(name, 1, checkpoint) for name in methods}
    steps = one_step_errors(setup, ref.x, one, states)
    report = {}
    for name in methods:
        r, m = rolls[name]
        last = {g: np.linalg.norm(r.x[g][-1] - ref.x[g][-1], axis=1).mean() * 1000.0 for g in r.x}
        verts = sum(g.num_vertices for g in setup.models)
        report[name] = {"ms_per_frame": m["ms_per_frame"], "rollout_err_mm": float(np.mean(list(last.values()))),
                        "vertex_steps_per_s": float(verts / (m["ms_per_frame"] / 1000.0)) if m["ms_per_frame"] else 0.0,
                        "rollout_seconds": (n - 1) / scene.fps,
                        "penetration_fraction_max": m["penetration_fraction_max"], "stretch_max": m["stretch_max"],
                        "any_nan": m["any_nan"], "max_speed": m["max_speed"],
                        **({"compile_seconds": steppers[name].compile_seconds}
                           if getattr(steppers[name], "compile_seconds", None) is not None else {}),
                        **(steps.get(name) or {"step_err_mean_mm": 0.0, "step_err_max_mm": 0.0, "energy_gap": 0.0,
                                               "states": 0})}
    add_front_analysis(report)
    report["_scene"] = {"vertices": {g.name: g.num_vertices for g in setup.models}, "dt": setup.dt, "frames": n}
    return report


def within_limits(metrics: dict) -> bool:
    """True when a rollout's metrics keep to LIMITS and hold no NaN."""
    return (not metrics["any_nan"]) and all(metrics[k] < v for k, v in LIMITS.items())


def front_analysis(report: dict) -> dict:
    """Per method of ``report`` ({method: metrics}, keys starting with '_' skipped):
    within_limits, dominated_by and dominated_by_within_limits (see the module docstring).
    Classical settings are the registered methods that run the classical stepper."""
    rows = {k: v for k, v in report.items() if not k.startswith("_")}
    known = set(classical_methods())
    classical = [k for k in rows if k in known]
    ok = {k: within_limits(v) for k, v in rows.items()}
    out = {}
    for name, r in rows.items():
        t, e = r["ms_per_frame"], r["step_err_mean_mm"]
        by = [c for c in classical if c != name and rows[c]["ms_per_frame"] <= t and rows[c]["step_err_mean_mm"] <= e
              and (rows[c]["ms_per_frame"] < t or rows[c]["step_err_mean_mm"] < e)]
        out[name] = {"within_limits": ok[name], "dominated_by": by,
                     "dominated_by_within_limits": [c for c in by if ok[c]]}
    return out


def add_front_analysis(report: dict) -> dict:
    """``report`` with each method's :func:`front_analysis` fields merged in (in place)."""
    for name, extra in front_analysis(report).items():
        report[name].update(extra)
    return report


def report_markdown(reports: dict, machine: str) -> str:
    """reports {scene: compare_scene(...)} as a markdown table per scene."""
    lines = ["# Neural vs classical: speed against error", "", f"Machine: {machine}.", "",
             "Errors against the converged classical solver (`reference`); one-step errors from identical "
             "states, rollout error after one second; energy gap = share of the reference's energy decrease "
             "left undone. `limits`: the rollout keeps penetration under 1% and stretch under 1.5. "
             "`behind`: the classical settings at least as fast and as accurate (one-step mean error); in "
             "parentheses those whose own rollouts fail the limits; none: on or beyond the classical front.", ""]
    cols = ("ms_per_frame", "vertex_steps_per_s", "step_err_mean_mm", "step_err_max_mm", "energy_gap",
            "rollout_err_mm", "penetration_fraction_max", "stretch_max", "any_nan")
    for scene, rep in reports.items():
        meta = rep.get("_scene", {})
        lines += [f"## {scene} ({', '.join(f'{k}: {v} vertices' for k, v in meta.get('vertices', {}).items())}, "
                  f"dt = {meta.get('dt', 0):.4f} s)", "",
                  "| method | " + " | ".join(cols) + " | limits | behind |", "|---|" + "---|" * (len(cols) + 2)]
        fronts = front_analysis(rep)  # recomputed: a reused scene file may predate it
        for name, r in rep.items():
            if name.startswith("_"):
                continue
            cells = []
            verts = sum(meta.get("vertices", {}).values())
            for c in cols:
                # a scene file saved before the column existed: the same quantity from its parts
                v = r.get(c, verts / (r["ms_per_frame"] / 1000.0) if c == "vertex_steps_per_s" and r["ms_per_frame"]
                          else 0.0)
                cells.append(str(v) if isinstance(v, bool) else (f"{v:.4f}" if c in ("energy_gap", "penetration_fraction_max")
                                                                 else f"{v:,.0f}" if c == "vertex_steps_per_s"
                                                                 else f"{v:.3g}" if c != "ms_per_frame" else f"{v:.1f}"))
            inside = fronts[name]["dominated_by_within_limits"]
            rest = [c for c in fronts[name]["dominated_by"] if c not in inside]
            cells.append("ok" if fronts[name]["within_limits"] else "fail")
            cells.append(", ".join(inside + [f"({c})" for c in rest]) or "none")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def plot_speed_vs_error(reports: dict, path) -> None:
    """Time per frame against one-step mean error, one point per method and setting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    markers = "osD^v<>px*"
    # one colour per method (the same in every scene), one marker per scene
    names = list(dict.fromkeys(n for rep in reports.values() for n in rep if not n.startswith("_") and n != "reference"))
    cmap = plt.get_cmap("tab20")
    for i, (scene, rep) in enumerate(reports.items()):
        for name, r in rep.items():
            if name.startswith("_") or name == "reference":
                continue
            xy = (r["ms_per_frame"], max(r["step_err_mean_mm"], 1e-3))
            ax.scatter(*xy, marker=markers[i % len(markers)], color=cmap(names.index(name) % 20),
                       label=f"{scene}: {name}")
            ax.annotate(name, xy, fontsize=6, xytext=(3, 3), textcoords="offset points")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("time per frame (ms)")
    ax.set_ylabel("one-step mean error vs converged (mm)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6, loc="best")
    fig.tight_layout()
    from pica_ti.io import atomic_path

    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, dpi=130)
    plt.close(fig)
