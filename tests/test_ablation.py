"""Feature ablation (issue 21; tools/ablate_gnn.py): a dropped feature group never reaches
the network, in training or from its checkpoint; the ablation's pool can be held fixed
across seeds; every row is scored from the same reference states."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from pica_ti.errors import PicaError
from pica_ti.nn import features as F
from pica_ti.nn.gnn import ClothGNN

ROOT = Path(__file__).resolve().parents[1]


def random_inputs(n=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    node = torch.randn(n, len(F.NODE_FEATURES), generator=g)
    s = torch.arange(n)
    r = (s + 1) % n
    edges = [torch.randn(n, len(F.EDGE_FEATURES), generator=g)]
    body = torch.randn(n, len(F.BODY_FEATURES), generator=g)
    mask = (torch.rand(n, 1, generator=g) > 0.3).float()
    return node, edges, [s], [r], body, mask


def columns(kind, group):
    names = {"node": F.NODE_FEATURES, "edge": F.EDGE_FEATURES, "body": F.BODY_FEATURES}[kind]
    return [names.index(c) for c in F.FEATURE_GROUPS[group][kind]]


def test_dropped_feature_groups_do_not_reach_the_network():
    torch.manual_seed(0)
    drop = ("jacobi", "rest_shape", "predictions")
    net = ClothGNN(len(F.NODE_FEATURES), len(F.EDGE_FEATURES), len(F.BODY_FEATURES), 8, 2, 1, drop=drop)
    node, edges, s, r, body, mask = random_inputs()
    y = net(node, edges, s, r, body, mask)
    n2, e2, b2 = node.clone(), [edges[0].clone()], body.clone()
    n2[:, columns("node", "jacobi")] += 5.0
    e2[0][:, columns("edge", "rest_shape") + columns("edge", "predictions")] -= 3.0
    b2[:, columns("body", "predictions")] += 7.0
    torch.testing.assert_close(net(n2, e2, s, r, b2, mask), y, rtol=0, atol=0)
    # a kept column still matters, and the same perturbation moves the full network
    full = ClothGNN(len(F.NODE_FEATURES), len(F.EDGE_FEATURES), len(F.BODY_FEATURES), 8, 2, 1)
    full.load_state_dict(net.state_dict())  # the masks are not saved: the same parameters
    assert (full(n2, e2, s, r, b2, mask) - full(node, edges, s, r, body, mask)).abs().max() > 1e-3
    n3 = node.clone()
    n3[:, columns("node", "lbs")] += 5.0
    assert (net(n3, edges, s, r, body, mask) - y).abs().max() > 1e-3
    # the full network's config has no trace of an ablation (the committed checkpoints load)
    assert "drop" not in full.config and net.config["drop"] == list(drop)
    with pytest.raises(PicaError, match="unknown feature group 'nose'"):
        ClothGNN(len(F.NODE_FEATURES), len(F.EDGE_FEATURES), len(F.BODY_FEATURES), 8, 2, 1, drop=("nose",))


def tiny_config(**over):
    from pica_ti.nn.train import TrainConfig

    return TrainConfig(**{**dict(seed=3, iterations=3, latent=8, steps=1, levels=2, sequences=1, frames=6,
                                 templates=("skirt",), edge_lengths=(0.06,), motions=("walk",), val_sequences=0,
                                 max_rollout=2, checkpoint_every=2, val_every=100), **over})


def test_an_ablation_checkpoint_runs_as_it_was_trained_and_old_states_resume(tmp_path):
    from pica_ti.nn.stepper import load_checkpoint
    from pica_ti.nn.train import train

    cfg = tiny_config(drop_features=("lbs",))
    tr = train(cfg, tmp_path / "run", tmp_path / "pool", progress=False, name="abl")
    net, ck = load_checkpoint(tmp_path / "run" / "abl.pt")
    assert net.drop == ("lbs",) and ck["train_config"]["drop_features"] == ["lbs"]
    node, edges, s, r, body, mask = random_inputs()
    with torch.no_grad():
        y = net(node, edges, s, r, body, mask)
        node[:, columns("node", "lbs")] = 9.0
        torch.testing.assert_close(net(node, edges, s, r, body, mask), y, rtol=0, atol=0)
        torch.testing.assert_close(tr.net.float()(node, edges, s, r, body, mask), y)
    # a state written before drop_features and pool_seed existed resumes: it was trained with
    # their defaults
    cfg0 = tiny_config(iterations=4)
    # a zero time budget stops after the first iteration (a resume may change the budget)
    assert train(tiny_config(iterations=4, minutes=0.0), tmp_path / "old", tmp_path / "pool", progress=False,
                 name="old").it == 1
    st_path = tmp_path / "old" / "old_state.pt"
    st = torch.load(st_path, weights_only=False)
    for k in ("drop_features", "pool_seed"):
        st["train_config"].pop(k)
    torch.save(st, st_path)
    assert train(cfg0, tmp_path / "old", tmp_path / "pool", resume=True, progress=False, name="old").it == 4
    # the check can fail: another setting than the new ones is still refused
    with pytest.raises(PicaError, match="differs in lr"):
        train(tiny_config(iterations=4, lr=1e-2), tmp_path / "old", tmp_path / "pool", resume=True, progress=False,
              name="old")


def test_unknown_groups_are_named_and_the_pool_seed_holds_the_pool():
    from pica_ti.nn.train import TrainConfig, pool_specs

    with pytest.raises(PicaError, match="unknown feature group.*'bogus'.*groups: velocity"):
        TrainConfig(drop_features=("bogus",)).check()
    base = pool_specs(TrainConfig(seed=0))
    assert pool_specs(TrainConfig(seed=5, pool_seed=0)) == base
    assert pool_specs(TrainConfig(seed=5)) != base  # the check can fail: the seed alone moves the pool
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "ablate_gnn.py"), "--out", "/nonexistent/x",
                        "--groups", "jacobi,bogus"], capture_output=True, text=True)
    assert r.returncode == 2 and "unknown feature group(s) bogus" in r.stderr, r.stderr


def tiny_scene(tmp_path):
    doc = {"name": "tiny_abl", "body": {"model": "anny", "topology": "notoes_collapse10pc"},
           "garments": [{"name": "skirt", "template": "skirt", "params": {"edge_length": 0.06, "length": 0.4,
                                                                         "flare": 0.25}}],
           "motion": {"name": "walk", "speed": 1.2}, "simulation": {"fps": 30, "frames": 6, "stepper": "classical"}}
    p = tmp_path / "tiny_abl.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def test_rows_are_scored_from_the_same_states_and_the_reference_cache_changes_nothing(tmp_path):
    """A network whose output is zero steps exactly like the network-free floor from the same
    states (an independent row of the same report), and a cached reference scores the same."""
    from pica_ti.bench import ablation
    from pica_ti.nn.stepper import DEFAULT_CHECKPOINT
    from pica_ti.sim.scene import load_scene

    ck = torch.load(DEFAULT_CHECKPOINT, weights_only=False)
    last = max(k for k in ck["state_dict"] if k.startswith("dec."))  # the decoder's last layer
    layer = last.rsplit(".", 1)[0]
    for k in (f"{layer}.weight", f"{layer}.bias"):
        ck["state_dict"][k] = torch.zeros_like(ck["state_dict"][k])
    zero = tmp_path / "zero.pt"
    torch.save(ck, zero)
    scene = load_scene(tiny_scene(tmp_path))
    nets = {"zero": zero, "shipped": DEFAULT_CHECKPOINT}
    got = ablation.score_networks(scene, nets, frames=5, states=2, cache_dir=tmp_path / "ref")
    assert set(got) == {"jacobi+c128", "zero:neural", "zero:neural+c128", "shipped:neural", "shipped:neural+c128"}
    for key in ("step_err_mean_mm", "step_err_max_mm", "energy_gap"):
        assert got["zero:neural+c128"][key] == pytest.approx(got["jacobi+c128"][key], rel=1e-9, abs=1e-12)
    # the shipped network is not the zero one: the rows can differ
    assert got["shipped:neural+c128"]["step_err_mean_mm"] != pytest.approx(got["jacobi+c128"]["step_err_mean_mm"])
    assert (tmp_path / "ref" / "tiny_abl_5.npz").is_file()
    again = ablation.score_networks(scene, nets, frames=5, states=2, cache_dir=tmp_path / "ref")
    for row in got:
        assert again[row] == pytest.approx(got[row], rel=1e-6)


def test_the_table_reports_changes_against_the_baseline():
    from pica_ti.bench.ablation import ablation_table

    row = lambda e, g: {"step_err_mean_mm": e, "step_err_max_mm": 2 * e, "energy_gap": g, "states": 2}  # noqa: E731
    report = {"networks": {"full": {"drop": []}, "no_lbs": {"drop": ["lbs"]}},
              "scenes": {"s": {"jacobi+c128": row(3.0, 0.3), "full:neural": row(2.0, 0.2), "full:neural+c128": row(1.0, 0.1),
                               "no_lbs:neural": row(3.0, 0.1), "no_lbs:neural+c128": row(1.5, 0.2)}}}
    md = ablation_table(report)
    assert "| no_lbs | lbs | 3.00 / 0.100 (+50% / -50%) |" in md
    assert "| no_lbs | lbs | 1.50 / 0.200 (+50% / +100%) |" in md
    assert "| full | - | 2.00 / 0.200 |" in md and "s: 3.00 / 0.300" in md
