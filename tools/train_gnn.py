#!/usr/bin/env python
"""Train the neural cloth stepper on the one energy (see pica_ti/nn/train.py).

    python tools/train_gnn.py --minutes 32 --threads 1   # retrains the default checkpoint

Writes OUT/NAME.pt (inference weights), OUT/NAME.json (config + summary), OUT/NAME_log.jsonl
(per-iteration loss and validation error) and a resumable OUT/NAME_state.pt; --resume
continues an interrupted run with the same options. The classical-solver pool is cached in
--pool (default out/gnn_pool, outside the package).
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pica_ti.errors import PicaError  # noqa: E402
from pica_ti.io import check_out_dir  # noqa: E402
from pica_ti.nn.train import TrainConfig, train  # noqa: E402


def main(argv=None) -> int:
    d = TrainConfig()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="pica_ti/nn/weights", help="output folder")
    ap.add_argument("--name", default="gnn_small_jitter", help="file stem of the outputs (default: the committed default's)")
    ap.add_argument("--pool", default="out/gnn_pool", help="folder caching the classical rollouts")
    ap.add_argument("--iterations", type=int, default=d.iterations, help="training samples (curriculum length)")
    ap.add_argument("--minutes", type=float, default=None, help="stop after this much wall-clock time")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--latent", type=int, default=d.latent, help="latent width")
    ap.add_argument("--steps", type=int, default=d.steps, help="message-passing steps")
    ap.add_argument("--levels", type=int, default=d.levels, help="graph levels the network supports")
    ap.add_argument("--sequences", type=int, default=d.sequences, help="classical rollouts in the pool")
    ap.add_argument("--frames", type=int, default=d.frames, help="frames per rollout")
    ap.add_argument("--lr", type=float, default=d.lr)
    ap.add_argument("--max-rollout", type=int, default=d.max_rollout)
    ap.add_argument("--motion-jitter", type=float, default=d.motion_jitter,
                    help="draw each training motion's parameters within default*(1 +- J) (0: defaults)")
    ap.add_argument("--lr-final", type=float, default=d.lr_final, help="learning rate at the last iteration")
    ap.add_argument("--collision-w0", type=float, default=d.collision_w0,
                    help="initial weight of the collision penalty (1: no ramp, for fine-tuning)")
    ap.add_argument("--init", default=None, help="start from this checkpoint's weights (fine-tuning)")
    ap.add_argument("--loss", choices=("energy", "cycle"), default=d.loss,
                    help="energy: the incremental potential (HOOD); cycle: the length of the two-grid "
                         "correction's descent from the network's answer")
    ap.add_argument("--correct-clusters", type=int, default=d.correct_clusters, help="clusters of that correction")
    ap.add_argument("--correct-smooth", type=int, default=d.correct_smooth, help="its Jacobi smoothing steps")
    ap.add_argument("--correct-sweeps", type=int, default=d.correct_sweeps, help="its smoothing sweeps")
    ap.add_argument("--threads", type=int, default=None, help="torch threads")
    ap.add_argument("--resume", action="store_true", help="continue from OUT/NAME_state.pt")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    cfg = TrainConfig(seed=a.seed, iterations=a.iterations, minutes=a.minutes, latent=a.latent, steps=a.steps,
                      levels=a.levels, sequences=a.sequences, frames=a.frames, lr=a.lr, lr_final=a.lr_final,
                      collision_w0=a.collision_w0, max_rollout=a.max_rollout, threads=a.threads, init=a.init,
                      loss=a.loss, correct_clusters=a.correct_clusters, motion_jitter=a.motion_jitter,
                      correct_smooth=a.correct_smooth, correct_sweeps=a.correct_sweeps)
    try:
        check_out_dir(a.out)
        check_out_dir(a.pool, "--pool")
        tr = train(cfg, Path(a.out), a.pool, resume=a.resume, progress=not a.quiet, name=a.name)
    except PicaError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted: state saved in {a.out}; rerun with --resume", file=sys.stderr)
        return 130
    print(f"trained {tr.it} iterations in {tr.seconds:.0f} s -> {Path(a.out) / (a.name + '.pt')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
