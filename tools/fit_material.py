#!/usr/bin/env python
"""Fit the clothing's physical parameters to the reconstructed clothing motion (PICA Eq. 18).

    python tools/fit_material.py RUN_DIR [--objective one-step|rollout] [--density RHO] [--iters N]
                                 [--evals N] [--frames N] [--first-frame K] [--trajectory fit|truth]
                                 [--prior-std S] [--out FILE]

RUN_DIR is the --out folder of tools/fit.py. The reconstructed clothing p^r_t is the fitted
avatar's clothing at every training frame (Eq. 7); one implicit-Euler step of the classical
stepper from (p^r_t, p^r_t - p^r_{t-1}) should land on p^r_{t+1}, and Levenberg-Marquardt with
derivatives through the implicit step (implicit function theorem) fits the three
stiffness-to-density ratios with the areal density held at --density (default the default
material's): scaling density and stiffness together leaves the motion unchanged but for
contact, so the motion cannot determine the density. --trajectory truth fits the synthetic
subject's true garment motion instead (a check of the fit itself).

The fit is a MAP estimate: each log(stiffness/density) has a Gaussian prior centred on the
default material with std --prior-std (default log 3 = 1.0986: a factor of 3 either way), so a
ratio the motion does not determine stays near the default instead of wandering off;
--prior-std inf is the unregularised least-squares fit. The ratios are also clamped to the
span of the documented material ranges (pica_ti.cloth.material_fit.RATIO_BOX).

--objective rollout scores a material instead by whole rollouts: the clothing simulated from
the reconstruction of --first-frame through the avatar's fitted poses, against the
reconstruction of every later frame (Nelder-Mead over the same three ratios, with the same
prior, at most --evals rollouts; pica_ti.avatar.material_rollout). A noisy reconstruction
biases the one-step fit towards soft materials, whose springs do not react to the noise; the
demo uses the rollout objective for that reason (docs/avatar.md). With --trajectory truth the
rollouts are the synthetic subject's true garment, simulated from its true state through the
true body against its true motion: what the rollout objective recovers from perfect data.

Writes RUN_DIR/material.json (or --out): the material tools/animate.py and tools/evaluate.py
use, with the fit's report (curvature per ratio against the prior's, relative and posterior
standard errors, which ratios the motion does not determine and which are held at the prior)
and the prior used. See docs/avatar.md.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="the --out folder of tools/fit.py")
    ap.add_argument("--density", type=float, help="areal density held during the fit, kg/m^2 (default 0.2)")
    ap.add_argument("--objective", default="one-step", choices=("one-step", "rollout"),
                    help="one-step: Eq. 18's one-step prediction error from each reconstructed state (default); "
                         "rollout: the distance of whole rollouts from the window's first frame to the "
                         "reconstruction (pica_ti.avatar.material_rollout; robust to a noisy reconstruction)")
    ap.add_argument("--evals", type=int, default=None, help="rollouts at most of --objective rollout (default 40)")
    ap.add_argument("--iters", type=int, default=8, help="Levenberg-Marquardt iterations at most (default 8)")
    ap.add_argument("--frames", type=int, help="use only N frames (default all the fit used from --first-frame on)")
    ap.add_argument("--first-frame", type=int, default=0, help="the first training frame used (default 0)")
    ap.add_argument("--horizon", type=int, default=None, help="--objective rollout: restart each rollout from the "
                    "trajectory every K steps (multiple shooting; default: one rollout over the window)")
    ap.add_argument("--trajectory", default="fit", choices=("fit", "truth"),
                    help="the reconstructed clothing (default) or the subject's true garment motion")
    ap.add_argument("--prior-std", type=float, default=None,
                    help="std of the prior on each log(stiffness/density), centred on the default material "
                         "(default log 3 = 1.0986; inf: no prior, the unregularised fit)")
    ap.add_argument("--out", help="where to write the material (default RUN_DIR/material.json)")
    ap.add_argument("--subject", help="the subject folder, if it moved since the fit")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)

    import torch

    from pica_ti.avatar.material import fit_run_material
    from pica_ti.avatar.run_dir import load_run
    from pica_ti.cloth.material_fit import PRIOR_STD
    from pica_ti.errors import PicaError
    from pica_ti.io import atomic_write_json, check_out_dir

    torch.set_num_threads(max(1, args.threads))
    try:
        if args.density is not None and not (math.isfinite(args.density) and args.density > 0):
            raise PicaError(f"--density: expected a positive areal density in kg/m^2, got {args.density}")
        if args.iters < 0 or (args.frames is not None and args.frames < 3):
            raise PicaError(f"--iters must be >= 0 and --frames >= 3, got {args.iters} and {args.frames}")
        prior = PRIOR_STD if args.prior_std is None else args.prior_std
        if not prior > 0:  # NaN too
            raise PicaError(f"--prior-std: expected a positive std of log(stiffness/density) (inf: no prior), "
                            f"got {args.prior_std}")
        run = load_run(args.run, args.subject)
        out = Path(args.out) if args.out else run.material_file
        check_out_dir(out.parent, "--out")
        if out.exists() and out.is_dir():
            raise PicaError(f"--out: {str(out)!r} is a folder, expected a .json file")
        if args.horizon is not None and args.objective != "rollout":
            raise PicaError("--horizon: only with --objective rollout (the one-step fit predicts one step)")
        if args.objective == "rollout":
            from pica_ti.avatar.material_rollout import ROLLOUT_EVALS, fit_run_material_rollout

            evals = ROLLOUT_EVALS if args.evals is None else args.evals
            report = fit_run_material_rollout(run, density=args.density, evals=evals,
                                              frames=args.frames, first=args.first_frame, progress=not args.quiet,
                                              prior_std=None if math.isinf(prior) else prior,
                                              source=args.trajectory, horizon=args.horizon)
        else:
            report = fit_run_material(run, density=args.density, iters=args.iters, frames=args.frames,
                                      source=args.trajectory, progress=not args.quiet, first=args.first_frame,
                                      prior_std=None if math.isinf(prior) else prior)
        atomic_write_json(out, report)
    except KeyboardInterrupt:
        print("interrupted: no material was written", file=sys.stderr)
        return 130
    except PicaError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    f, m = report["fit"], report["material"]
    print(f"{args.run}: material from the {args.trajectory} trajectory ({f['steps']} steps), density held at "
          f"{m['density']:g} kg/m^2: stretch {m['stretch']:.4g} N/m, shear {m['shear']:.4g} N/m, "
          f"bending {m['bending']:.4g} N*m; {args.objective} error {f['objective']['initial_rms_mm']:.3f} -> "
          f"{f['objective']['final_rms_mm']:.3f} mm RMS in {f['iterations']} iterations")
    std = f["prior"]["std_log"]["stretch"]
    print(f"  prior: log-ratio std {std:.4g} around the default material" if std is not None
          else "  no prior (--prior-std inf): the unregularised fit")
    unit = "nats" if args.objective == "rollout" else "m^2"
    if "effective_frames" in f:
        print(f"  the rollout's errors are correlated in time: its {f['frames']} frames count as "
              f"{f['effective_frames']:.1f} independent ones in the curvatures below")
    for k in ("stretch", "shear", "bending"):
        st = f["status"][k]
        note = {"determined": "", "not determined": "  (NOT determined by this motion)",
                "held at the prior": "  (NOT determined by this motion: held at the prior)",
                "partly determined": "  (NOT determined by this motion: pulled towards the prior)"}[st]
        print(f"  {k}/density: relative standard error {f['relative_std_error'][k]:.3g}, data curvature "
              f"{f['curvature'][k]:.3g} against the prior's {f['prior_curvature'][k]:.3g} {unit}, data weight "
              f"{f['data_weight'][k]:.2f}{note}")
    print(f"  {f['summary']}; the density is held, not fitted -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
