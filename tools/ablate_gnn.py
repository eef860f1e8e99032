#!/usr/bin/env python
"""Feature ablation of the neural stepper: which inputs matter (see pica_ti/bench/ablation.py).

    python tools/ablate_gnn.py --out out/ablation --iterations 2000 --jobs 2

Trains one network with every feature ("full"), one per extra seed ("full_s1", ...: the
training's own spread on the same pool), and one per feature group with that group zeroed
("no_GROUP"; groups in pica_ti/nn/features.py FEATURE_GROUPS), all on one pool, with
tools/train_gnn.py (--jobs at a time, 1 torch thread each). Then scores every network, and the
committed one ("shipped"), by one step from the same reference states of the held-out suite
and the default scene, and writes OUT/ablation.json and OUT/ablation.md.

Everything is resumable: a finished network or a scored scene is kept, an interrupted
training resumes (its log is OUT/runs/NAME.log); rerun with the same options.
"""
import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pica_ti.errors import PicaError  # noqa: E402
from pica_ti.io import check_out_dir  # noqa: E402
from pica_ti.nn import features as F  # noqa: E402

DEFAULT_GROUPS = ("jacobi", "lbs", "params", "rest_shape", "predictions", "body_motion", "normals")


def plan_networks(groups, seeds) -> dict:
    """name -> {"drop": [...], "seed": s}: "full" at the first seed, "full_sS" at the others,
    "no_G" for each group at the first seed."""
    nets = {"full": {"drop": [], "seed": seeds[0]}}
    nets.update({f"full_s{s}": {"drop": [], "seed": s} for s in seeds[1:]})
    nets.update({f"no_{g}": {"drop": [g], "seed": seeds[0]} for g in groups})
    return nets


def train_command(name: str, spec: dict, a) -> list:
    cmd = [sys.executable, str(ROOT / "tools" / "train_gnn.py"), "--out", str(Path(a.out) / "runs"), "--name", name,
           "--pool", a.pool, "--iterations", str(a.iterations), "--seed", str(spec["seed"]),
           "--pool-seed", str(a.pool_seed), "--threads", "1", "--resume", "--quiet"]
    if a.config:
        cmd += ["--config", a.config]
    if spec["drop"]:
        cmd += ["--drop-features", ",".join(spec["drop"])]
    return cmd


def run_trainings(nets: dict, a) -> None:
    """Train the networks not yet finished, ``a.jobs`` at a time; PicaError naming any that failed."""
    from tqdm import tqdm

    runs = Path(a.out) / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    todo = [n for n in nets if not (runs / f"{n}.pt").is_file()]
    bar = tqdm(total=len(nets), initial=len(nets) - len(todo), desc="ablate: train", unit="net", disable=a.quiet)
    running, failed = {}, []
    env = dict(os.environ, OMP_NUM_THREADS="1", PICA_TI_THREADS="1")
    try:
        while todo or running:
            while todo and len(running) < a.jobs:
                n = todo.pop(0)
                log = open(runs / f"{n}.log", "a")
                running[n] = (subprocess.Popen(train_command(n, nets[n], a), stdout=log, stderr=subprocess.STDOUT,
                                               env=env), log)
            time.sleep(2.0)
            for n, (p, log) in list(running.items()):
                if p.poll() is not None:
                    log.close()
                    del running[n]
                    if p.returncode != 0:
                        failed.append(f"{n} (exit {p.returncode}, see {runs / (n + '.log')})")
                    bar.update(1)
    except KeyboardInterrupt:
        for p, _ in running.values():
            p.send_signal(2)  # train_gnn saves its state on Ctrl-C: a rerun resumes
        for p, _ in running.values():
            p.wait()
        raise
    bar.close()
    if failed:
        raise PicaError("ablate: training failed for " + "; ".join(failed))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--groups", default=",".join(DEFAULT_GROUPS),
                    help=f"feature groups to drop, one network each (from: {', '.join(F.FEATURE_GROUPS)})")
    ap.add_argument("--seeds", default="0,1", help="training seeds of the full network (the first seeds the ablations)")
    ap.add_argument("--pool-seed", type=int, default=0, help="seed of the shared pool's draws")
    ap.add_argument("--iterations", type=int, default=2000, help="training iterations per network (curriculum length)")
    ap.add_argument("--config", default=None, help="training settings JSON passed to tools/train_gnn.py --config")
    ap.add_argument("--pool", default="out/gnn_pool", help="folder caching the classical rollouts")
    ap.add_argument("--jobs", type=int, default=2, help="trainings at a time")
    ap.add_argument("--scene", action="append", default=None,
                    help="scene to score on (repeatable; default: the held-out suite and scenes/default.yaml)")
    ap.add_argument("--frames", type=int, default=None, help="reference rollout frames (default: one second + 1)")
    ap.add_argument("--states", type=int, default=6, help="reference states each network steps from")
    ap.add_argument("--threads", type=int, default=None, help="torch threads while scoring")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    try:
        groups = [g for g in a.groups.split(",") if g]
        bad = [g for g in groups if g not in F.FEATURE_GROUPS]
        if bad:
            raise PicaError(f"--groups: unknown feature group(s) {', '.join(bad)} (from: {', '.join(F.FEATURE_GROUPS)})")
        try:
            seeds = [int(s) for s in a.seeds.split(",") if s]
        except ValueError:
            raise PicaError(f"--seeds: expected comma-separated integers, got {a.seeds!r}") from None
        if not seeds:
            raise PicaError("--seeds: give at least one seed")
        if a.jobs < 1 or a.iterations < 1:
            raise PicaError("--jobs and --iterations must be positive")
        out = check_out_dir(a.out)
        check_out_dir(a.pool, "--pool")
        from pica_ti.sim.scene import load_scene
        from pica_ti.nn.split import heldout_scenes

        files = a.scene or [str(p) for p in heldout_scenes()] + [str(ROOT / "pica_ti" / "scenes" / "default.yaml")]
        scenes = [load_scene(f) for f in files]  # bad scene files fail before hours of training
        if a.threads:
            import torch

            torch.set_num_threads(a.threads)
        nets = plan_networks(groups, seeds)
        out.mkdir(parents=True, exist_ok=True)
        # the pool is simulated once, here, before the trainings that share it start
        from pica_ti.nn.train import TrainConfig, build_pool

        fields = {}
        if a.config:
            from pica_ti.nn.train import config_from_file

            fields = config_from_file(a.config)
        build_pool(TrainConfig(**{**fields, "pool_seed": a.pool_seed}), Path(a.pool), progress=not a.quiet)
        run_trainings(nets, a)

        from pica_ti.bench import ablation
        from pica_ti.nn.stepper import DEFAULT_CHECKPOINT

        info = {}
        for n, spec in nets.items():
            meta = json.loads((out / "runs" / f"{n}.json").read_text())
            info[n] = {"checkpoint": str(out / "runs" / f"{n}.pt"), "drop": spec["drop"], "seed": spec["seed"],
                       "iterations": meta["summary"]["iterations"], "seconds": meta["summary"]["seconds"],
                       "val_step_err_mm": meta["summary"]["final_val_step_err_mm"]}
        info["shipped"] = {"checkpoint": str(DEFAULT_CHECKPOINT), "drop": [], "seed": 0, "iterations": 6000}
        report = {"header": (f"{len(nets)} networks of {a.iterations} iterations each on one pool (pool seed "
                             f"{a.pool_seed}, settings {a.config or 'the defaults'}), plus the shipped network; "
                             f"{a.states} reference states per scene."),
                  "networks": info, "scenes": {}}
        for sc in scenes:
            path = out / "scores" / f"{sc.name}.json"
            got = ablation.load_scene_scores(path)
            want = {f"{n}:{m}" for n in info for m in ablation.NETWORK_METHODS}
            if got is None or not want <= set(got):
                got = ablation.score_networks(sc, {n: v["checkpoint"] for n, v in info.items()}, a.frames, a.states,
                                              out / "reference", progress=not a.quiet)
                from pica_ti.io import atomic_write_json

                path.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_json(path, got)
            report["scenes"][sc.name] = got
        ablation.write_report(report, out)
    except PicaError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted: rerun the same command to resume ({a.out})", file=sys.stderr)
        return 130
    print(f"wrote {Path(a.out) / 'ablation.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
