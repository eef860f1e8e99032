"""How the cloth steppers scale with mesh size and threads, in one run (``tools/bench.py
--only scaling``): the cloth benchmark's walking skirt at ~1k, ~5k and ~20k vertices, each
setting timed with 1 and 2 threads.

Taichi takes its thread count once per process, so each thread count runs in a worker
process of its own (``python -m pica_ti.bench.scaling worker ...``) with ``PICA_TI_THREADS``
and torch's threads set; the parent merges the rows. Timings only: no converged reference
is run (at 20k it would take minutes a frame), so the errors of these settings are the
cloth benchmark's and the comparison's.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pica_ti.errors import PicaError

SETTINGS = ("classical-n1", "classical-n3", "classical", "classical-pcg2", "neural", "neural+c128")


def run_worker(sizes: list[str], settings: list[str], frames: int) -> list[dict]:
    """Rows {size, vertices, setting, threads, ms_per_frame, vertex_steps_per_s, stretch_max,
    penetration_fraction_max} for this process's thread count (the first, compiling, frame
    is not timed)."""
    from pica_ti.bench.cloth import SIZES, skirt_walk_setup
    from pica_ti.bench.methods import make_method
    from pica_ti.runtime import cpu_threads
    from pica_ti.sim.rollout import rollout

    rows = []
    for size in sizes:
        setup = skirt_walk_setup(SIZES[size], frames, 30.0)
        m = setup.models[0]
        for name in settings:
            roll = rollout(make_method(name), setup)
            t = np.asarray(roll.step_times[1:])
            pf = roll.per_frame[m.name][1:]
            rows.append({"size": size, "vertices": int(m.num_vertices), "setting": name,
                         "threads": cpu_threads(), "ms_per_frame": float(1000 * t.mean()),
                         "vertex_steps_per_s": float(m.num_vertices / t.mean()),
                         "stretch_max": float(max(f["stretch_max"] for f in pf)),
                         "penetration_fraction_max": float(max(f["penetration_fraction"] for f in pf))})
    return rows


def run_scaling_benchmark(sizes=("1k", "5k", "20k"), threads=(1, 2), settings=SETTINGS, frames: int = 6,
                          progress: bool = True) -> dict:
    """The scaling table: one worker process per thread count; returns a JSON-able dict."""
    from pica_ti.bench.cloth import SIZES, machine

    bad = [s for s in sizes if s not in SIZES]
    if bad:
        raise PicaError(f"scaling: unknown size(s) {', '.join(bad)} (expected {', '.join(SIZES)})")
    if frames < 3:
        raise PicaError(f"scaling: frames must be >= 3 (two timed frames), got {frames}")
    rows = []
    root = Path(__file__).resolve().parents[2]
    for n in threads:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "rows.json"
            env = dict(os.environ, PICA_TI_THREADS=str(n), OMP_NUM_THREADS=str(n),
                       PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
            cmd = [sys.executable, "-m", "pica_ti.bench.scaling", "worker", "--sizes", ",".join(sizes),
                   "--settings", ",".join(settings), "--frames", str(frames), "--out", str(out)]
            t0 = time.perf_counter()
            r = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if r.returncode != 0:
                raise PicaError(f"scaling: the {n}-thread worker failed: {r.stderr.strip().splitlines()[-1:]}")
            rows += json.loads(out.read_text())
            if progress:
                print(f"[scaling] {n} thread(s): {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return {"scene": "skirt on walking Anny body (notoes_collapse10pc), dt = 1/30 s", "frames": frames,
            "threads": list(threads), "rows": rows, "machine": machine()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="one scaling worker (see the module docstring)")
    ap.add_argument("mode", choices=("worker",))
    ap.add_argument("--sizes", required=True)
    ap.add_argument("--settings", required=True)
    ap.add_argument("--frames", type=int, required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    import torch

    from pica_ti.runtime import cpu_threads

    torch.set_num_threads(cpu_threads() or 1)
    rows = run_worker(a.sizes.split(","), a.settings.split(","), a.frames)
    Path(a.out).write_text(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
