"""Data-parallel GNN training (tools/train_gnn.py under torchrun, gloo): two local processes
take the same steps as one process with the same global batch, and a checkpoint written by
two ranks resumes in one."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pica_ti.errors import PicaError

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(seed=5, iterations=3, batch=2, latent=8, steps=1, levels=2, sequences=2, frames=6,
            templates=["skirt"], edge_lengths=[0.06], motions=["walk"], val_sequences=0, max_rollout=2,
            collision_w0=1.0, val_every=100, checkpoint_every=100, threads=1)


def _config(**over):
    from pica_ti.nn.train import TrainConfig

    d = dict(TINY, **over)
    return TrainConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _torchrun(tmp_path, out, *extra):
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    env = dict(os.environ, OMP_NUM_THREADS="1", PICA_TI_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(ROOT / "tools" / "train_gnn.py"), "--config", str(cfg), "--out", str(out),
           "--pool", str(tmp_path / "pool"), "--name", "g", "--quiet", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)


def _weights(path):
    return torch.load(path, map_location="cpu", weights_only=False)["state_dict"]


def _max_diff(a, b):
    return max(float((a[k] - b[k]).abs().max()) for k in a)


def test_two_ranks_match_one_process_with_the_same_global_batch_and_resume_in_one(tmp_path):
    from pica_ti.nn.train import train

    # one process, global batch 2 (builds the pool the ranks then read)
    train(_config(), tmp_path / "one", tmp_path / "pool", progress=False, name="g")
    one = _weights(tmp_path / "one" / "g.pt")

    # two processes, one sample each, gradients summed over ranks
    run = _torchrun(tmp_path, tmp_path / "two")
    assert run.returncode == 0, run.stderr[-3000:]
    assert "on 2 ranks" in run.stdout
    two = _weights(tmp_path / "two" / "g.pt")
    assert _max_diff(two, one) < 1e-6

    # the test can fail: a batch of 1 (what either rank alone would train on) ends elsewhere
    train(_config(batch=1), tmp_path / "b1", tmp_path / "pool", progress=False, name="g")
    assert _max_diff(_weights(tmp_path / "b1" / "g.pt"), one) > 1e-4

    # two ranks stop on their time budget after one iteration (both at the same boundary);
    # one process resumes the checkpoint (the budget may change on resume) and ends where the
    # uninterrupted run did
    run = _torchrun(tmp_path, tmp_path / "cut", "--minutes", "0")
    assert run.returncode == 0, run.stderr[-3000:]
    st = torch.load(tmp_path / "cut" / "g_state.pt", map_location="cpu", weights_only=False)
    assert st["it"] == 1
    resumed = train(_config(), tmp_path / "cut", tmp_path / "pool", resume=True, progress=False, name="g")
    assert resumed.it == 3
    assert _max_diff(_weights(tmp_path / "cut" / "g.pt"), one) < 1e-6
    log = [json.loads(x) for x in (tmp_path / "cut" / "g_log.jsonl").read_text().splitlines()]
    ref = [json.loads(x) for x in (tmp_path / "one" / "g_log.jsonl").read_text().splitlines()]
    assert [r["it"] for r in log] == [0, 1, 2]
    assert [r["loss"] for r in log] == pytest.approx([r["loss"] for r in ref], rel=1e-5)

    with pytest.raises(PicaError, match=r"differs in seed"):
        train(_config(seed=6), tmp_path / "cut", tmp_path / "pool", resume=True, progress=False, name="g")


def test_a_batch_smaller_than_the_ranks_and_bad_configs_are_refused(tmp_path):
    """Refused before any collective (so no rank waits for a partner that left)."""
    from pica_ti.nn.distributed import Ranks
    from pica_ti.nn.train import TrainConfig, config_from_file, train

    with pytest.raises(PicaError, match="smaller than the 2 ranks"):
        train(_config(batch=1), tmp_path / "x", tmp_path / "pool", progress=False, ranks=Ranks(0, 2))
    with pytest.raises(PicaError, match="batch must be a positive integer"):
        _config(batch=0).check()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"train_config": {"iterations": 3, "bacth": 2}}))
    with pytest.raises(PicaError, match=r"bad.json: unknown training setting\(s\) bacth"):
        config_from_file(str(bad))
    # a run's own NAME.json is a config: its settings come back as they were saved
    committed = ROOT / "pica_ti" / "nn" / "weights" / "gnn_small_jitter.json"
    raw = json.loads(committed.read_text())["train_config"]
    again = TrainConfig(**config_from_file(str(committed))).to_json()
    assert {k: again[k] for k in raw} == raw
