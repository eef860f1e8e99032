"""Material-recovery study (Eq. 18): the default skirt walking, simulated with three materials
that differ only in one parameter (the default; bending x10; density x3 with the stiffness
unchanged), each fitted back from its true trajectory with the density held at the default
0.2 kg/m^2, starting from the default material, by the MAP fit with the prior centred there
(``prior_std`` log units, default PRIOR_STD = log 3; None: the unregularised fit).

The truth is simulated with the fit's own stepper (:func:`pica_ti.cloth.material_fit.fit_stepper`,
one implicit step per frame), frames ``first`` .. ``frames``-1 enter the fit. For the density
x3 subject the held density is wrong by 3x: the fitted ratios absorb it exactly but for the
contact terms, which do not scale, so its error measures what contact makes identifiable.
"""
from __future__ import annotations

import dataclasses
import time

VARIANTS = {"default": {}, "bending_x10": {"bending": 2e-5}, "density_x3": {"density": 0.6}}
BOUND = 0.10  # issue 16: determined ratios within 10% from the true trajectories


def run_material_benchmark(quick: bool = False, frames: int = 16, first: int = 6, iters: int = 6,
                           prior_std="default") -> dict:
    """Fit each of VARIANTS back from its true trajectory; rows with the ratio errors
    (fitted / true - 1), relative and posterior standard errors (log units), the data's and
    the prior's curvature (m^2), each ratio's status, one-step RMS error before and after (mm).
    prior_std: the prior's std per log-ratio ("default": PRIOR_STD; None: no prior)."""
    from pica_ti.cloth.material import Material
    from pica_ti.cloth.material_fit import PRIOR_STD, fit_material, fit_stepper
    from pica_ti.sim.rollout import prepare, rollout
    from pica_ti.sim.scene import load_scene

    if isinstance(prior_std, str) and prior_std == "default":
        prior_std = PRIOR_STD

    if quick:
        frames, iters = 10, 3
    rows = []
    for name, change in VARIANTS.items():
        t0 = time.time()
        setup = prepare(load_scene("default"), frames=frames)
        m = setup.models[0]
        m.material = dataclasses.replace(m.material, **change)
        truth = m.material
        traj = rollout(fit_stepper(), setup).x[m.name]
        fit = fit_material(m, setup.frames[first:], traj[first:], setup.dt, density=0.2, init=Material(), iters=iters,
                           prior_std=prior_std)
        err = {k: getattr(fit.material, k) / fit.material.density / (getattr(truth, k) / truth.density) - 1
               for k in ("stretch", "shear", "bending")}
        rows.append({"subject": name, "truth": dataclasses.asdict(truth), "fitted": dataclasses.asdict(fit.material),
                     "ratio_error": err, "within_bound": {k: abs(v) <= BOUND for k, v in err.items()},
                     "relative_std_error": fit.relative_std_error, "determined": fit.determined,
                     "posterior_std_error": fit.posterior_std_error, "curvature": fit.curvature,
                     "prior_curvature": fit.prior_curvature, "data_weight": fit.data_weight, "status": fit.status,
                     "at_bound": fit.at_bound,
                     "rms_mm_initial": fit.objective["initial_rms_mm"], "rms_mm_final": fit.objective["final_rms_mm"],
                     "iterations": fit.iterations, "steps": fit.steps, "seconds": time.time() - t0})
    return {"frames": frames, "first": first, "iters": iters, "density_held": 0.2, "bound": BOUND,
            "prior_std": prior_std, "prior_mean": "the default Material", "rows": rows}
