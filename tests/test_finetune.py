"""Per-garment fine-tuning (tools/train_gnn.py --finetune SCENE): the shipped network,
adapted on one garment's own pool, steps that garment's held-out motion closer to the
energy minimum; the scene's own motion never enters the pool."""
import numpy as np
import pytest
import yaml

from pica_ti.errors import PicaError
from pica_ti.nn import split
from pica_ti.nn.stepper import DEFAULT_CHECKPOINT
from pica_ti.nn.train import TrainConfig, Trainer, build_pool, pool_specs

MAT = {"density": 0.15, "stretch": 30.0, "shear": 6.0, "bending": 1e-6, "damping": 0.005, "friction": 0.4}


def tiny_scene(tmp_path, garments=1):
    doc = {"name": "tiny_ft", "body": {"model": "anny", "topology": "notoes_collapse10pc"},
           "garments": [{"name": f"skirt{i}", "template": "skirt",
                         "params": {"edge_length": 0.06, "length": 0.4, "flare": 0.25}, "material": MAT}
                        for i in range(garments)],
           "motion": {"name": "walk", "speed": 1.2}, "simulation": {"fps": 30, "frames": 8, "stepper": "classical"}}
    p = tmp_path / f"tiny{garments}.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def config(scene, **over):
    return TrainConfig(**{**dict(finetune=str(scene), init=str(DEFAULT_CHECKPOINT), motions=("spin", "squat", "arm_swing"),
                                 sequences=2, frames=8, val_sequences=1, iterations=60, lr=2e-4, lr_final=5e-5,
                                 collision_w0=1.0, max_rollout=2, seed=0), **over})


def test_a_finetune_lowers_the_heldout_energy_loss(tmp_path):
    scene = tiny_scene(tmp_path)
    cfg = config(scene)
    train, val = build_pool(cfg, tmp_path / "pool", progress=False)
    # the pool is the scene's garment and material, never its own motion, which validates
    assert {s.spec["motion"] for s in train} <= {"spin", "squat", "arm_swing"}
    assert [s.spec["motion"] for s in val] == ["walk"] and val[0].spec["speed"] == 1.2
    assert all(s.spec["material"] == dict(MAT) for s in train + val)
    assert train[0].model.num_vertices == val[0].model.num_vertices
    tr = Trainer(cfg, train, val)
    before, err_before = tr.mean_loss(val), tr.validate()["val_step_err_mm"]
    for _ in range(cfg.iterations):
        tr.train_iteration()
    after, err_after = tr.mean_loss(val), tr.validate()["val_step_err_mm"]
    # measured: loss 0.189 -> -0.096 (1 = the inertial guess's energy above the classical
    # step's, -1 = the classical step's decrease), one-step error 3.24 -> 2.85 mm
    assert after < before - 0.15, (before, after)
    assert err_after < err_before, (err_before, err_after)
    # the bound can fail: without a learning rate the loss stays where the shipped weights put it
    still = Trainer(config(scene, lr=0.0, lr_final=0.0), train, val)
    for _ in range(10):
        still.train_iteration()
    assert still.mean_loss(val) == pytest.approx(before, abs=1e-9)


def test_finetune_refusals_name_the_problem(tmp_path):
    with pytest.raises(PicaError, match="one garment; this scene has 2"):
        pool_specs(config(tiny_scene(tmp_path, garments=2)))
    with pytest.raises(PicaError, match="came near the scene's own motion 'walk'"):
        pool_specs(config(tiny_scene(tmp_path), motions=("walk",), speed_range=(1.15, 1.25), motion_jitter=0.0))
    # draws near the scene's own tempo are skipped
    specs, _ = pool_specs(config(tiny_scene(tmp_path), motions=("walk", "spin"), speed_range=(0.9, 1.5),
                                 motion_jitter=0.0, sequences=30))
    t = [split.tempo(s["motion"], s["speed"], s.get("params")) for s in specs if s["motion"] == "walk"]
    assert t and all(abs(np.log(x / 1.2)) >= split.TEMPO_BAND for x in t)


def energy_sum(tr, pool) -> float:
    """The incremental potential (J) at the network's answer, summed over every state of pool."""
    import torch

    from pica_ti.kernels.energy import IncrementalPotential

    out = 0.0
    for seq in pool:
        cache = tr.cache(seq)
        for t in range(1, len(seq.x) - 1):
            x_new, inputs, _ = tr.net_step(seq, cache, seq.x[t], seq.v[t], t, 1.0)
            out += float(IncrementalPotential.apply(x_new, torch.as_tensor(cache.params), cache.kernels, inputs))
    return out


def test_a_finetune_from_a_fitted_run_trains_on_the_avatars_own_clothing(tiny_run, tmp_path):
    """--finetune RUN_DIR: the pool is the fitted avatar's clothing layer (its vertices, pins and
    material) on its own body through the training motions; the subject's motion validates;
    a short fine-tune lowers the step's energy on the avatar's own states and on that motion.

    The energy itself is measured, not the training loss: the tiny fit's clothing is strained
    (stretch 2.3 in its pool), the classical pool step barely lowers some states' energy, and
    the loss, which divides by that decrease, reads -14 at the shipped weights."""
    from pica_ti.avatar.animate import load_material
    from pica_ti.avatar.run_dir import load_run

    run = load_run(tiny_run)
    cfg = TrainConfig(finetune=str(tiny_run), init=str(DEFAULT_CHECKPOINT), motions=("spin", "squat"), sequences=1,
                      frames=10, val_sequences=1, iterations=60, lr=2e-4, lr_final=5e-5, collision_w0=1.0,
                      max_rollout=2, seed=0)
    train, val = build_pool(cfg, tmp_path / "pool", progress=False)
    assert [s.spec["motion"] for s in val] == ["walk"]  # the tiny subject's own motion
    assert train[0].spec["motion"] in ("spin", "squat") and train[0].spec["template"] == "avatar"
    model = train[0].model
    assert model.num_vertices == run.avatar.cloth_rest.shape[0]
    np.testing.assert_array_equal(np.flatnonzero(model.pinned), np.sort(run.avatar.cloth_pinned))
    assert train[0].spec["material"] == dict(vars(load_material(run.material_file)[0]))
    tr = Trainer(cfg, train, val)
    before, before_val = energy_sum(tr, train), energy_sum(tr, val)
    for _ in range(cfg.iterations):
        tr.train_iteration()
    # measured: 8.63 -> 8.13 J on the training states, 11.32 -> 10.75 J on the held-out walk
    assert energy_sum(tr, train) < 0.98 * before
    assert energy_sum(tr, val) < 0.98 * before_val
    # the bound can fail: with no learning rate the energy stays where the shipped weights put it
    still = Trainer(TrainConfig(**{**vars(cfg), "lr": 0.0, "lr_final": 0.0}), train, val)
    for _ in range(5):
        still.train_iteration()
    assert energy_sum(still, train) == pytest.approx(before, rel=1e-9)


def test_a_finetune_from_an_unfinished_run_is_named(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(PicaError, match="avatar.pt: missing.*did not finish"):
        pool_specs(TrainConfig(finetune=str(tmp_path / "run"), init=str(DEFAULT_CHECKPOINT)))
