"""The neural stepper's train/held-out split (pica_ti/nn/split.py): the training pool never
comes near a held-out scene along any axis, and the check is the one pool_specs applies."""
import json
import math
from dataclasses import asdict

import pytest

from pica_ti.cloth.material import Material
from pica_ti.errors import PicaError
from pica_ti.nn import split
from pica_ti.nn.stepper import DEFAULT_CHECKPOINT
from pica_ti.nn.train import TrainConfig, pool_specs


def test_the_heldout_suite_is_unseen_along_every_axis_by_the_default_pool():
    cases = split.heldout_cases()
    assert len({c.name for c in cases}) >= 3
    # at least three bodies, spanning gender, weight and height
    for k in ("gender", "weight", "height"):
        assert max(c.phenotype[k] for c in cases) - min(c.phenotype[k] for c in cases) >= 0.3, k
    train, _ = pool_specs(TrainConfig())
    saved = json.loads(DEFAULT_CHECKPOINT.with_suffix(".json").read_text())["summary"]["pool"]
    keys = ("template", "edge_length", "motion", "speed", "material", "params")
    # the split changed no draw of the default pool: the committed network's pool is this one
    assert [{k: s.get(k) for k in keys} for s in train] == [{k: s.get(k) for k in keys} for s in saved]
    assert not [s for s in train if split.conflicts(s)]
    for c in cases:
        # each case's tempo lies outside what the default pool reached for its motion
        seen = [split.tempo(s["motion"], s["speed"], s.get("params")) for s in train if s["motion"] == c.motion]
        assert all(abs(math.log(t / c.tempo)) >= split.TEMPO_BAND for t in seen), c.name


def test_each_axis_of_a_heldout_scene_is_refused():
    c = next(x for x in split.heldout_cases() if x.motion == "squat")
    base = {"template": "skirt", "edge_length": 0.03, "motion": "walk", "speed": 1.0, "material": asdict(Material())}
    assert split.conflicts(base) == []
    assert any("motion near" in w for w in split.conflicts(dict(base, motion="squat", speed=c.tempo * 1.05)))
    # a jittered period reaches the same tempo at speed 1: still refused
    period = 2.5 / c.tempo
    assert any("motion near" in w for w in split.conflicts(dict(base, motion="squat", params={"period": period})))
    assert split.conflicts(dict(base, motion="squat", speed=c.tempo * 1.15)) == []
    assert any("held out" in w for w in split.conflicts(dict(base, motion="run")))
    near = {k: v * 1.1 for k, v in c.material.items()}
    assert any("material near" in w for w in split.conflicts(dict(base, material=dict(base["material"], **near))))
    off = dict(near, bending=c.material["bending"] * 1.3)
    assert split.conflicts(dict(base, material=dict(base["material"], **off))) == []
    gp = {k: v for k, v in c.params.items() if k != "edge_length"}
    spec = dict(base, template=c.template, edge_length=c.params["edge_length"], garment_params=gp)
    assert any("garment near" in w for w in split.conflicts(spec))
    assert any("body near" in w for w in split.conflicts(base, phenotype=dict(c.phenotype, age=c.phenotype["age"] + 0.05)))


def test_training_refuses_to_sample_the_heldout_suite(monkeypatch):
    c = next(x for x in split.heldout_cases() if x.motion == "squat")
    wide = TrainConfig(motions=("squat",), speed_range=(0.8 * c.tempo, 1.25 * c.tempo), motion_jitter=0.0,
                       sequences=40, val_sequences=0)
    specs, _ = pool_specs(wide)
    assert not [s for s in specs if split.conflicts(s)]
    # the test can fail: without the split, the same ranges draw held-out tempos
    monkeypatch.setattr(split, "conflicts", lambda spec, phenotype=None: [])
    unchecked, _ = pool_specs(wide)
    monkeypatch.undo()
    assert [s for s in unchecked if split.conflicts(s)]
    with pytest.raises(PicaError, match="came near the held-out suite"):
        pool_specs(TrainConfig(motions=("squat",), speed_range=(0.97 * c.tempo, 1.03 * c.tempo), motion_jitter=0.0))
    with pytest.raises(PicaError, match="run are held out for evaluation"):
        TrainConfig(motions=("walk", "run")).check()


def test_compare_suite_heldout_adds_the_heldout_scenes(tmp_path, capsys):
    """tools/compare.py --suite heldout expands to the suite's files (seen through the
    duplicate-name refusal, before any simulation) and needs a scene or a suite."""
    import shutil
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import compare

    first = split.heldout_scenes()[0]
    copy = tmp_path / "copy.yaml"
    shutil.copy(first, copy)
    assert compare.main(["--suite", "heldout", "--scene", str(copy), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "both named" in err and first.name in err
    assert compare.main(["--out", str(tmp_path / "out2")]) == 2
    assert "--suite heldout" in capsys.readouterr().err


def test_bodies_and_cuts_are_drawn_only_when_asked_and_stay_off_the_suite():
    """phenotype_jitter / garment_jitter draw a body and a cut per sequence (within their
    ranges, never near a held-out scene); at 0 the pool is the committed one's."""
    from pica_ti.cloth.garment import TEMPLATE_DEFAULTS

    plain, _ = pool_specs(TrainConfig())
    assert all("phenotype" not in s and "garment_params" not in s for s in plain)
    wide, _ = pool_specs(TrainConfig(phenotype_jitter=0.45, garment_jitter=0.4, sequences=60))
    assert not [s for s in wide if split.conflicts(s)]
    for s in wide:
        assert all(0.05 - 1e-12 <= v <= 0.95 + 1e-12 for v in s["phenotype"].values())
        d = TEMPLATE_DEFAULTS[s["template"]]
        assert set(s["garment_params"]) == set(d) - {"edge_length"}
        assert all(0.6 * d[k] - 1e-12 <= v <= 1.4 * d[k] + 1e-12 for k, v in s["garment_params"].items())
    spread = [s["phenotype"]["weight"] for s in wide]
    assert max(spread) - min(spread) > 0.6
    # a body near a held-out one is refused: the check reads the spec's own phenotype
    c = split.heldout_cases()[0]
    assert any("body near" in w for w in split.conflicts(dict(wide[0], phenotype=dict(c.phenotype))))
    with pytest.raises(PicaError, match="phenotype_jitter must be in"):
        TrainConfig(phenotype_jitter=0.7).check()


def test_a_drawn_body_and_cut_reach_the_simulated_sequence(tmp_path):
    from pica_ti.nn.train import make_sequence

    cfg = TrainConfig(frames=4, templates=("skirt",), edge_lengths=(0.06,), motions=("walk",))
    base = {"template": "skirt", "edge_length": 0.06, "motion": "walk", "speed": 1.0, "material": asdict(Material())}
    plain = make_sequence(base, cfg)
    other = make_sequence(dict(base, phenotype={"weight": 0.9, "height": 0.8},
                               garment_params={"length": 0.3, "flare": 0.3}), cfg)
    h = lambda seq: float(seq.frames[0].vertices[:, 1].max() - seq.frames[0].vertices[:, 1].min())  # noqa: E731
    assert h(other) > h(plain) + 0.05  # a taller body
    drop = lambda seq: float(seq.model.rest[:, 1].max() - seq.model.rest[:, 1].min())  # noqa: E731
    assert drop(other) < drop(plain) - 0.05  # a shorter skirt (0.30 against 0.45 m)


def test_a_cut_the_builder_refuses_is_pulled_back_towards_the_default():
    """The first draw of a wide pool is a long t-shirt at 4 cm edges whose remesh has a
    degenerate face: make_sequence refuses it by name, simulate_spec pulls the cut halfway to
    the default and keeps the drawn cut in the spec (so a cached file is recognised)."""
    from pica_ti.cloth.garment import TEMPLATE_DEFAULTS
    from pica_ti.nn.train import make_sequence, simulate_spec

    cfg = TrainConfig(phenotype_jitter=0.4, garment_jitter=0.3, frames=2)
    spec = pool_specs(cfg)[0][0]
    assert spec["template"] == "tshirt" and spec["edge_length"] == 0.04
    with pytest.raises(PicaError, match="aspect ratio"):
        make_sequence(spec, cfg)
    seq = simulate_spec(spec, cfg)
    assert seq.spec["garment_params"] == spec["garment_params"]
    d = TEMPLATE_DEFAULTS["tshirt"]
    used = seq.spec["garment_params_used"]
    assert all(used[k] == pytest.approx(0.5 * (spec["garment_params"][k] + d[k])) for k in used)
