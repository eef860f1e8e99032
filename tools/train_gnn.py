#!/usr/bin/env python
"""Train the neural cloth stepper on the one energy (see pica_ti/nn/train.py).

    python tools/train_gnn.py --minutes 32 --threads 1   # retrains the default checkpoint

Writes OUT/NAME.pt (inference weights), OUT/NAME.json (config + summary), OUT/NAME_log.jsonl
(per-iteration loss and validation error) and a resumable OUT/NAME_state.pt; --resume
continues an interrupted run with the same options. The classical-solver pool is cached in
--pool (default out/gnn_pool, outside the package).

Data-parallel, on one machine or several (torch.distributed: gloo on CPU, nccl on GPU):

    torchrun --nproc_per_node 2 tools/train_gnn.py --batch 4 --minutes 32 --threads 1
    torchrun --nnodes 2 --node_rank R --nproc_per_node 8 --rdzv_backend c10d \
             --rdzv_endpoint HOST:29500 tools/train_gnn.py --batch 16 --pool /shared/gnn_pool

--batch is the global batch: the same options give the same weights (to float rounding) on
any number of ranks. Rank 0 writes the outputs; the ranks share the pool's simulation
(--pool on a shared disk, or each node simulates what it cannot read); --resume works with
any number of ranks.
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pica_ti.errors import PicaError  # noqa: E402
from pica_ti.io import check_out_dir  # noqa: E402
from pica_ti.nn import features as F  # noqa: E402
from pica_ti.nn.distributed import SINGLE, init_from_env, shutdown  # noqa: E402
from pica_ti.nn.train import TrainConfig, config_from_file, train  # noqa: E402


#: what --finetune changes unless the options say otherwise: start from the shipped weights,
#: no collision ramp (they already respect the body), a gentler learning rate, a small pool
FINETUNE_DEFAULTS = dict(lr=2e-4, lr_final=5e-5, collision_w0=1.0, sequences=6, val_sequences=1, iterations=1500)

FIELDS = ("iterations", "minutes", "seed", "latent", "steps", "levels", "sequences", "frames", "lr", "max_rollout",
          "motion_jitter", "lr_final", "collision_w0", "init", "loss", "correct_clusters", "correct_smooth",
          "correct_sweeps", "threads", "batch", "phenotype_jitter", "garment_jitter", "drop_features", "pool_seed")


def main(argv=None) -> int:
    d = TrainConfig()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, help="output folder (default pica_ti/nn/weights; out/finetune with --finetune)")
    ap.add_argument("--name", default=None,
                    help="file stem of the outputs (default: the committed default's; gnn_finetuned_SCENE with --finetune)")
    ap.add_argument("--finetune", default=None, metavar="SCENE_OR_RUN_DIR",
                    help="adapt the shipped network to this scene's garment, body and material, or to a fitted "
                         "avatar's (a tools/fit.py run folder: its clothing layer, body and material.json), "
                         "self-supervised on the same energy; the scene's or subject's own motion is held out "
                         "and validates; pair with --minutes")
    ap.add_argument("--pool", default="out/gnn_pool", help="folder caching the classical rollouts")
    ap.add_argument("--config", default=None,
                    help="start from the settings of this JSON (a run's NAME.json, or an object of TrainConfig "
                         "fields); the options below override it")
    ap.add_argument("--iterations", type=int, help=f"training iterations (curriculum length; {d.iterations})")
    ap.add_argument("--batch", type=int, help=f"samples per iteration, over all ranks ({d.batch})")
    ap.add_argument("--minutes", type=float, help="stop after this much wall-clock time")
    ap.add_argument("--seed", type=int, help=f"({d.seed})")
    ap.add_argument("--pool-seed", type=int, help="seed of the pool's draws (default: --seed)")
    ap.add_argument("--latent", type=int, help=f"latent width ({d.latent})")
    ap.add_argument("--steps", type=int, help=f"message-passing steps ({d.steps})")
    ap.add_argument("--levels", type=int, help=f"graph levels the network supports ({d.levels})")
    ap.add_argument("--sequences", type=int, help=f"classical rollouts in the pool ({d.sequences})")
    ap.add_argument("--frames", type=int, help=f"frames per rollout ({d.frames})")
    ap.add_argument("--lr", type=float, help=f"({d.lr})")
    ap.add_argument("--max-rollout", type=int, help=f"({d.max_rollout})")
    ap.add_argument("--motion-jitter", type=float,
                    help=f"draw each training motion's parameters within default*(1 +- J) (0: defaults; {d.motion_jitter})")
    ap.add_argument("--phenotype-jitter", type=float,
                    help=f"draw each sequence's Anny body: every phenotype value in 0.5 +- J (0: the default body; "
                         f"{d.phenotype_jitter})")
    ap.add_argument("--garment-jitter", type=float,
                    help=f"draw each sequence's cut: every template parameter but the edge in default*(1 +- J) "
                         f"({d.garment_jitter})")
    ap.add_argument("--lr-final", type=float, help=f"learning rate at the last iteration ({d.lr_final})")
    ap.add_argument("--collision-w0", type=float,
                    help=f"initial weight of the collision penalty (1: no ramp, for fine-tuning; {d.collision_w0})")
    ap.add_argument("--init", default=None, help="start from this checkpoint's weights (fine-tuning)")
    ap.add_argument("--loss", choices=("energy", "cycle"),
                    help="energy: the incremental potential (HOOD; default); cycle: the length of the two-grid "
                         "correction's descent from the network's answer")
    ap.add_argument("--correct-clusters", type=int, help=f"clusters of that correction ({d.correct_clusters})")
    ap.add_argument("--correct-smooth", type=int, help=f"its Jacobi smoothing steps ({d.correct_smooth})")
    ap.add_argument("--correct-sweeps", type=int, help=f"its smoothing sweeps ({d.correct_sweeps})")
    ap.add_argument("--drop-features", type=lambda v: tuple(g for g in v.split(",") if g), metavar="G1,G2",
                    help="a feature ablation: train (and run) with these feature groups zeroed; groups: "
                         + ", ".join(F.FEATURE_GROUPS))
    ap.add_argument("--threads", type=int, help="torch threads (per rank)")
    ap.add_argument("--resume", action="store_true", help="continue from OUT/NAME_state.pt (any number of ranks)")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    ranks = SINGLE
    try:
        fields = config_from_file(a.config) if a.config else {}
        if a.finetune:
            from pica_ti.nn.stepper import DEFAULT_CHECKPOINT
            from pica_ti.sim.scene import load_scene

            if Path(a.finetune).is_dir():  # a fitted avatar's run folder (tools/fit.py --out)
                from pica_ti.avatar.run_dir import load_run

                stem = load_run(a.finetune).root.resolve().name
            else:
                stem = load_scene(a.finetune).name
            # a file or folder by its absolute path, so the run's config reads the same from anywhere
            target = str(Path(a.finetune).resolve()) if Path(a.finetune).exists() else a.finetune
            fields = {**FINETUNE_DEFAULTS, "init": str(DEFAULT_CHECKPOINT), **fields, "finetune": target}
            a.out = a.out or "out/finetune"
            a.name = a.name or f"gnn_finetuned_{stem}"
        a.out = a.out or "pica_ti/nn/weights"
        a.name = a.name or "gnn_small_jitter"
        fields.update({k: getattr(a, k) for k in FIELDS if getattr(a, k) is not None})
        cfg = TrainConfig(**fields)
        cfg.check()
        ranks = init_from_env()
        if ranks.main:
            check_out_dir(a.out)
            check_out_dir(a.pool, "--pool")
        tr = train(cfg, Path(a.out), a.pool, resume=a.resume, progress=not a.quiet, name=a.name, ranks=ranks)
    except PicaError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if ranks.main:
            print(f"interrupted: state saved in {a.out}; rerun with --resume", file=sys.stderr)
        return 130
    finally:
        shutdown(ranks)
    if ranks.main:
        where = f" on {ranks.world} ranks" if ranks.active else ""
        print(f"trained {tr.it} iterations{where} in {tr.seconds:.0f} s -> {Path(a.out) / (a.name + '.pt')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
