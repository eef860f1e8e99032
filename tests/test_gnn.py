"""Neural stepper pieces: the hierarchical graph, features, network, checkpoints, bad input,
and a short training run that lowers the loss."""
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from pica_ti.errors import MeshError, PicaError
from pica_ti.nn import features as F
from pica_ti.nn.gnn import ClothGNN
from pica_ti.nn.graph import build_graph


def grid(n):
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    return np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])


def hops(n, s, r):
    A = csr_matrix((np.ones(len(s)), (s, r)), shape=(n, n))
    return shortest_path(A, unweighted=True, directed=False)


def test_graph_levels_are_subsets_joined_within_two_hops():
    n = 24
    g = build_graph(grid(n), n * n, max_levels=4, target_diameter=8)
    assert g.num_levels >= 3
    D = hops(n * n, g.senders[0], g.receivers[0])
    assert g.diameters[0] == int(D.max())  # double BFS is exact on this grid
    for l in range(1, g.num_levels):
        assert set(g.nodes[l]) <= set(g.nodes[l - 1])
        prev = hops(n * n, g.senders[l - 1], g.receivers[l - 1])
        d = prev[g.senders[l], g.receivers[l]]
        assert d.min() >= 1 and d.max() <= 2  # coarse edges join nodes 1-2 finer hops apart
        # each level roughly halves the hop diameter
        assert g.diameters[l] <= g.diameters[l - 1] // 2 + 2
        # both directions of every edge
        fwd = set(zip(g.senders[l].tolist(), g.receivers[l].tolist()))
        assert all((r, s) in fwd for s, r in fwd)
        # the coarse level stays connected
        Dl = hops(n * n, g.senders[l], g.receivers[l])[np.ix_(g.nodes[l], g.nodes[l])]
        assert np.isfinite(Dl).all()
    assert g.diameters[-1] <= 8 or g.num_levels == 4


def test_graph_depth_follows_the_garment_size():
    small = build_graph(grid(6), 36, max_levels=4)
    large = build_graph(grid(40), 1600, max_levels=4)
    assert small.num_levels == 1  # a diameter of 10 hops needs no hierarchy
    assert large.num_levels > small.num_levels


def test_graph_rejects_disconnected_meshes():
    f = grid(4)
    two = np.concatenate([f, f + 16])
    with pytest.raises(MeshError, match="2 connected components"):
        build_graph(two, 32, name="garment 'x'")


def test_parameter_normalisation_and_range_notes():
    lo = [F.PARAM_RANGES[k][0] for k in ("density", "stretch", "shear", "bending")]
    hi = [F.PARAM_RANGES[k][1] for k in ("density", "stretch", "shear", "bending")]
    np.testing.assert_allclose(F.normalise_params(lo), -1.0, atol=1e-12)
    np.testing.assert_allclose(F.normalise_params(hi), 1.0, atol=1e-12)
    notes = F.out_of_range([0.2, 5000.0, 10.0, 2e-6])
    assert len(notes) == 1 and "stretch" in notes[0] and "1500" in notes[0]


def test_network_is_permutation_equivariant():
    """Relabelling the vertices relabels the output: no hidden dependence on vertex order."""
    torch.manual_seed(0)
    n = 7
    f = grid(n)
    g = build_graph(f, n * n, max_levels=2, target_diameter=4)
    net = ClothGNN(len(F.NODE_FEATURES), len(F.EDGE_FEATURES), len(F.BODY_FEATURES), 16, 3, 2).double()
    N = n * n
    node = torch.randn(N, len(F.NODE_FEATURES), dtype=torch.double)
    body = torch.randn(N, len(F.BODY_FEATURES), dtype=torch.double)
    mask = (torch.rand(N, 1) > 0.5).double()
    S = [torch.as_tensor(s) for s in g.senders]
    R = [torch.as_tensor(r) for r in g.receivers]
    E = [torch.randn(len(s), len(F.EDGE_FEATURES), dtype=torch.double) for s in S]
    out = net(node, E, S, R, body, mask)
    perm = torch.randperm(N)
    inv = torch.argsort(perm)  # new index of old vertex i is inv[i]
    eperm = [torch.randperm(len(s)) for s in S]
    out2 = net(node[perm], [e[p] for e, p in zip(E, eperm)], [inv[s][p] for s, p in zip(S, eperm)],
               [inv[r][p] for r, p in zip(R, eperm)], body[perm], mask[perm])
    torch.testing.assert_close(out2, out[perm], rtol=1e-10, atol=1e-10)
    assert out.abs().max() > 1e-3  # not a constant


def test_sparse_message_sums_match_index_add():
    """Inference sums messages with a CSR matrix per level; with autograd on (training) the
    network uses index_add_. Both give the same output on a two-level graph."""
    from pica_ti.nn.gnn import aggregation_matrix

    torch.manual_seed(1)
    n = 7
    g = build_graph(grid(n), n * n, max_levels=2, target_diameter=4)
    assert len(g.senders) == 2
    net = ClothGNN(len(F.NODE_FEATURES), len(F.EDGE_FEATURES), len(F.BODY_FEATURES), 16, 3, 3).double()
    N = n * n
    S = [torch.as_tensor(s) for s in g.senders]
    R = [torch.as_tensor(r) for r in g.receivers]
    args = (torch.randn(N, len(F.NODE_FEATURES), dtype=torch.double),
            [torch.randn(len(s), len(F.EDGE_FEATURES), dtype=torch.double) for s in S], S, R,
            torch.randn(N, len(F.BODY_FEATURES), dtype=torch.double), (torch.rand(N, 1) > 0.5).double())
    A = [aggregation_matrix(r, N, torch.double) for r in R]
    dense = torch.zeros(N, len(R[0]), dtype=torch.double)
    dense[R[0], torch.arange(len(R[0]))] = 1.0
    torch.testing.assert_close(A[0].to_dense(), dense, rtol=0, atol=0)
    trained = net(*args, A)  # autograd on: index_add_ path
    with torch.no_grad():
        fast = net(*args, A)
        slow = net(*args)
        fast32 = net(*args, [aggregation_matrix(r, N) for r in R])  # the stepper's float32 matrices
    # the network has 3 levels, the graph 2: the missing level is empty on both paths
    torch.testing.assert_close(fast, slow, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(fast32, slow, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(trained.detach(), slow, rtol=1e-12, atol=1e-12)
    net32 = net.float()  # the stepper's precision: the same sums in another order
    args32 = [a.float() if torch.is_tensor(a) and a.is_floating_point() else
              [t.float() if t.is_floating_point() else t for t in a] if isinstance(a, list) else a for a in args]
    with torch.no_grad():
        torch.testing.assert_close(net32(*args32, [aggregation_matrix(r, N) for r in R]), net32(*args32),
                                   rtol=1e-4, atol=1e-5)


def test_edge_feature_kernel_matches_numpy(tiny_setup):
    """The Taichi edge-feature loop against a numpy evaluation of the same layout, on every
    level of a skirt's graph at a perturbed state."""
    model = tiny_setup[0]
    g = build_graph(model.faces, model.num_vertices, max_levels=3, name="skirt")
    static = F.StaticEdges.of(g, model.rest)
    rng = np.random.default_rng(4)
    x = model.rest + rng.normal(scale=0.01, size=model.rest.shape)
    xp = x + rng.normal(scale=0.01, size=x.shape)
    got = F.edge_features(static, x, xp)
    assert len(got) == len(g.senders) >= 2
    for f, s, r in zip(got, g.senders, g.receivers):
        s, r = np.asarray(s), np.asarray(r)
        L = np.linalg.norm(model.rest[r] - model.rest[s], axis=1)[:, None]
        d, dp = x[r] - x[s], xp[r] - xp[s]
        ref = np.concatenate([d / L, np.linalg.norm(d, axis=1, keepdims=True) / L - 1.0,
                              np.linalg.norm(dp, axis=1, keepdims=True) / L - 1.0,
                              (model.rest[r] - model.rest[s]) / L, np.log(L / 0.03)], 1)
        assert f.dtype == np.float32 and f.shape == (len(s), len(F.EDGE_FEATURES))
        np.testing.assert_allclose(f, ref, rtol=2e-6, atol=1e-6)
    with pytest.raises(PicaError, match=r"x_pred must have shape \(%d, 3\)" % model.num_vertices):
        F.edge_features(static, x, xp[:-1])


def _save_ckpt(path, net, **over):
    ck = {"config": net.config, "layout": dict(F.FEATURE_LAYOUT), "state_dict": net.state_dict(), "dt": 1 / 30}
    ck.update(over)
    torch.save(ck, path)


def test_checkpoint_mismatches_are_named(tmp_path):
    from pica_ti.nn.stepper import load_checkpoint

    net = ClothGNN(len(F.NODE_FEATURES), len(F.EDGE_FEATURES), len(F.BODY_FEATURES), 8, 1, 1)
    with pytest.raises(PicaError, match="does not exist"):
        load_checkpoint(tmp_path / "none.pt")
    bad = tmp_path / "layout.pt"
    _save_ckpt(bad, net, layout=dict(F.FEATURE_LAYOUT, node=list(F.NODE_FEATURES)[:-1]))
    with pytest.raises(PicaError, match="node features"):
        load_checkpoint(bad)
    arch = tmp_path / "arch.pt"
    _save_ckpt(arch, net, config=dict(net.config, latent=16))
    with pytest.raises(PicaError, match="does not match the network architecture"):
        load_checkpoint(arch)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(PicaError, match="cannot read"):
        load_checkpoint(junk)
    good = tmp_path / "good.pt"
    _save_ckpt(good, net)
    net2, meta = load_checkpoint(good)
    assert meta["dt"] == pytest.approx(1 / 30)


@pytest.mark.parametrize("name", ["gnn_small_jitter", "gnn_latent32"])
def test_committed_checkpoints_load_and_step(tiny_setup, name):
    """Each committed checkpoint matches this code's layout and architecture and gives a
    finite step that lowers the energy below the inertial guess's."""
    from pica_ti.cloth.model import ClothState
    from pica_ti.nn.stepper import WEIGHTS_DIR, NeuralStepper, step_problem

    model, frames = tiny_setup
    st = NeuralStepper(WEIGHTS_DIR / f"{name}.pt", strain_limit=None, project_collisions=False)
    x0 = model.skinned(frames[0].transforms)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        x1 = st.step(model, ClothState(x0, np.zeros_like(x0)), frames[0], frames[1], 1 / 30).x
    assert np.isfinite(x1).all()
    cache = st.cache_for(model, frames[0])
    pin = model.skinned(frames[1].transforms)
    prob = step_problem(model, cache, x0, np.zeros_like(x0), frames[0].vertices, frames[1].vertices, x0, pin,
                        1 / 30, st.contact)
    guess = x0.copy()
    guess[model.pinned] = pin[model.pinned]
    K = cache.kernels
    K.set_inputs(prob.inputs)
    assert K.energy(x1) < K.energy(guess)


def test_untrained_parameters_warn_and_a_floating_garment_is_refused(tiny_setup):
    from pica_ti.cloth.model import BodyFrame, ClothModel, ClothState
    from pica_ti.nn.stepper import NeuralStepper

    model, frames = tiny_setup
    st = NeuralStepper()
    stiff = replace(model, material=replace(model.material, stretch=5000.0))
    x0 = stiff.skinned(frames[0].transforms)
    with pytest.warns(UserWarning, match=r"stretch = 5000 is outside the trained range \[5, 1500\]"):
        st.step(stiff, ClothState(x0, np.zeros_like(x0)), frames[0], frames[1], 1 / 30)
    # the same garment 2 m in front of the body: no body edges at all
    away = replace(model, rest=model.rest + [0.0, 0.0, 2.0])
    xa = x0 + [0.0, 0.0, 2.0]
    far = [BodyFrame(f.vertices, f.faces, f.transforms) for f in frames]
    with pytest.raises(PicaError, match="no vertex within 0.04 m of the body"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            st.step(away, ClothState(xa, np.zeros_like(xa)), far[0], far[1], 1 / 30)


def test_short_training_lowers_the_loss(tmp_path):
    """A tiny network on a tiny garment: the mean energy loss on fixed states drops."""
    from pica_ti.nn.train import TrainConfig, Trainer, build_pool

    cfg = TrainConfig(seed=3, iterations=60, latent=16, steps=2, levels=2, sequences=1, frames=8,
                      templates=("skirt",), edge_lengths=(0.06,), motions=("walk",), val_sequences=0,
                      max_rollout=2, lr=1e-3, lr_final=1e-3, collision_w0=1.0)
    train_pool, val_pool = build_pool(cfg, tmp_path / "pool", progress=False)
    tr = Trainer(cfg, train_pool, val_pool)
    before = tr.mean_loss(train_pool)
    for _ in range(cfg.iterations):
        tr.train_iteration()
    after = tr.mean_loss(train_pool)
    assert after < before - 0.3 * abs(before), (before, after)


def test_train_validates_checkpoints_and_an_interrupted_run_resumes_to_the_same_weights(tmp_path, monkeypatch):
    """train() end to end on a tiny garment: validation records a finite held-out error, the
    outputs are written, and a run stopped by Ctrl-C after 4 of 6 iterations, then resumed,
    ends with exactly the weights and log of the run that was never stopped."""
    import json

    import torch as T

    from pica_ti.nn import train as TR

    cfg = TR.TrainConfig(seed=5, iterations=6, latent=8, steps=1, levels=2, sequences=1, frames=6,
                         templates=("skirt",), edge_lengths=(0.06,), motions=("walk",), val_sequences=1,
                         max_rollout=2, collision_w0=1.0, val_every=3, checkpoint_every=3, threads=1)
    pool = tmp_path / "pool"
    whole = TR.train(cfg, tmp_path / "whole", pool, progress=False, name="g")
    log = [json.loads(line) for line in (tmp_path / "whole" / "g_log.jsonl").read_text().splitlines()]
    assert [r["it"] for r in log] == list(range(6))
    assert all(np.isfinite(log[k]["val_step_err_mm"]) and log[k]["val_step_err_mm"] > 0 for k in (2, 5))
    summary = json.loads((tmp_path / "whole" / "g.json").read_text())["summary"]
    assert np.isfinite(summary["final_val_step_err_mm"]) and summary["iterations"] == 6

    real = TR.Trainer.train_iteration

    def stop_at_four(self):
        if self.it == 4:
            raise KeyboardInterrupt
        return real(self)

    monkeypatch.setattr(TR.Trainer, "train_iteration", stop_at_four)
    with pytest.raises(KeyboardInterrupt):
        TR.train(cfg, tmp_path / "cut", pool, progress=False, name="g")
    assert T.load(tmp_path / "cut" / "g_state.pt", weights_only=False)["it"] == 4
    monkeypatch.setattr(TR.Trainer, "train_iteration", real)
    resumed = TR.train(cfg, tmp_path / "cut", pool, resume=True, progress=False, name="g")
    assert resumed.it == 6
    for k, v in whole.net.state_dict().items():
        T.testing.assert_close(resumed.net.state_dict()[k], v, rtol=0, atol=0)
    cut_log = [json.loads(line) for line in (tmp_path / "cut" / "g_log.jsonl").read_text().splitlines()]
    assert [r["loss"] for r in cut_log] == [r["loss"] for r in log]
    with pytest.raises(PicaError, match="another training config"):
        TR.train(TR.TrainConfig(**{**cfg.__dict__, "seed": 6}), tmp_path / "cut", pool, resume=True,
                 progress=False, name="g")


def test_cycle_loss_fine_tuning_from_a_checkpoint_needs_less_correction(tmp_path):
    """Fine-tuning with loss "cycle": --init loads the weights exactly, and a short run
    shrinks how far the two-grid correction moves the network's answer on fixed states
    (measured here independently of the trainer's loss); bad settings are named."""
    import torch as T

    from pica_ti.nn.stepper import correct
    from pica_ti.nn.train import TrainConfig, Trainer, build_pool, export_weights

    base = dict(seed=3, iterations=40, latent=16, steps=2, levels=2, sequences=1, frames=8, templates=("skirt",),
                edge_lengths=(0.06,), motions=("walk",), val_sequences=0, max_rollout=1, collision_w0=1.0,
                lr=1e-3, lr_final=1e-3)
    pool, _ = build_pool(TrainConfig(**base), tmp_path / "pool", progress=False)
    src = Trainer(TrainConfig(**base), pool, [])
    export_weights(src, tmp_path / "init.pt")
    cfg = TrainConfig(**base, init=str(tmp_path / "init.pt"), loss="cycle", correct_clusters=8, correct_smooth=2)
    tuned = Trainer(cfg, pool, [])
    for k, v in src.net.state_dict().items():
        T.testing.assert_close(tuned.net.state_dict()[k], v.float())
    seq = pool[0]
    cache = tuned.cache(seq)
    w = cache.masses * ~seq.model.pinned

    def correction_mm2():
        out = []
        with T.no_grad():
            for t in (2, 4, 6):
                x, _, prob = tuned.net_step(seq, cache, seq.x[t], seq.v[t], t)
                x = x.numpy()
                x1 = correct(seq.model, cache, prob.inputs, x, 8, 1, 2)
                out.append((w * ((x - x1) ** 2).sum(1)).sum() / w.sum() * 1e6)
        return float(np.mean(out))

    before = correction_mm2()
    for _ in range(cfg.iterations):
        assert np.isfinite(tuned.train_iteration()["loss"])
    after = correction_mm2()
    assert after < 0.7 * before, (before, after)
    with pytest.raises(PicaError, match="--init checkpoint"):
        Trainer(TrainConfig(**dict(base, latent=8), init=str(tmp_path / "init.pt")), pool, [])
    with pytest.raises(PicaError, match="loss must be 'energy' or 'cycle'"):
        Trainer(TrainConfig(**base, loss="l2"), pool, [])


def test_training_defaults_are_the_default_checkpoints_settings():
    """tools/train_gnn.py without options retrains the default checkpoint: every setting its
    .json records equals TrainConfig's default, except the run's time budget and threads."""
    import json

    from pica_ti.nn.stepper import DEFAULT_CHECKPOINT
    from pica_ti.nn.train import TrainConfig

    saved = json.loads(DEFAULT_CHECKPOINT.with_suffix(".json").read_text())["train_config"]
    now = TrainConfig().to_json()
    differ = {k: (saved[k], now.get(k)) for k in saved if saved[k] != now.get(k)}
    assert set(differ) == {"minutes", "threads"}, differ


def test_pool_specs_jitter_the_training_motions_only_when_asked():
    """motion_jitter 0 keeps the committed pool's specs (no parameters drawn); 0.3 draws each
    training motion's parameters within 30% of their defaults and bounds, and the motion
    generator accepts them; the validation motions stay at their defaults."""
    from pica_ti.body.motion import make_motion, motion_params
    from pica_ti.nn.train import TrainConfig, pool_specs

    plain_train, plain_val = pool_specs(TrainConfig(motion_jitter=0.0))
    assert all("params" not in s for s in plain_train + plain_val)
    train, val = pool_specs(TrainConfig(motion_jitter=0.3))
    assert all("params" not in s for s in val)
    seen = set()
    for s in train:
        spec = motion_params(s["motion"])
        assert set(s["params"]) == {k for k, v in spec.items() if k != "ramp" and v[0]}
        for k, v in s["params"].items():
            default, lo, hi, _ = spec[k]
            assert lo <= v <= hi and abs(v / default - 1.0) <= 0.3 + 1e-12, (s["motion"], k, v)
            seen.add(round(v / default, 6))
        make_motion(s["motion"], frames=4, fps=30, **s["params"])
    assert len(seen) > 20  # drawn, not all the defaults
    with pytest.raises(PicaError, match="motion_jitter must be in"):
        pool_specs(TrainConfig(motion_jitter=1.5))


@pytest.mark.parametrize("opts,message", [(dict(coarse=-1), "coarse must be an integer >= 0"),
                                          (dict(coarse=True), "coarse must be an integer >= 0"),
                                          (dict(coarse=8, coarse_iters=1.5), "coarse_iters must be an integer >= 0"),
                                          (dict(smooth=-2), "smooth must be an integer >= 0"),
                                          (dict(sweeps=-1), "sweeps must be an integer >= 0"),
                                          (dict(use_network="no"), "use_network must be true or false")])
def test_bad_coarse_settings_are_named(opts, message):
    from pica_ti.nn.stepper import NeuralStepper

    with pytest.raises(PicaError, match=message):
        NeuralStepper(**opts)


def test_the_ablation_without_the_network_ignores_the_checkpoint(tiny_setup):
    """use_network=False steps from the network's base alone: the same answer whichever
    checkpoint is loaded, and not the answer with the network."""
    from pica_ti.cloth.model import ClothState
    from pica_ti.nn.stepper import WEIGHTS_DIR, NeuralStepper

    model, frames = tiny_setup
    x0 = model.skinned(frames[0].transforms)
    out = {}
    for name in ("gnn_small_jitter", "gnn_latent32"):
        for net in (True, False):
            st = NeuralStepper(WEIGHTS_DIR / f"{name}.pt", coarse=16, use_network=net)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                out[name, net] = st.step(model, ClothState(x0, np.zeros_like(x0)), frames[0], frames[1], 1 / 30).x
    np.testing.assert_array_equal(out["gnn_small_jitter", False], out["gnn_latent32", False])
    assert np.abs(out["gnn_small_jitter", True] - out["gnn_small_jitter", False]).max() > 1e-5


def test_coarse_correction_lowers_the_network_step_energy(tiny_setup):
    """With the coarse step on, the neural step's energy (frictionless, the network's own
    objective) is lower than the network's alone from the same state."""
    from pica_ti.cloth.model import ClothState
    from pica_ti.nn.stepper import NeuralStepper

    model, frames = tiny_setup
    x0 = model.skinned(frames[0].transforms)
    s0 = ClothState(x0, np.zeros_like(x0))
    plain = NeuralStepper(strain_limit=None, project_collisions=False, coarse=0)
    fixed = NeuralStepper(strain_limit=None, project_collisions=False, coarse=16)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        x_plain = plain.step(model, s0, frames[0], frames[1], 1 / 30).x
        x_fixed = fixed.step(model, s0, frames[0], frames[1], 1 / 30).x
    cache = fixed.cache_for(model, frames[0])
    assert cache.clusters is not None and cache.clusters.max() == 15
    from pica_ti.nn.stepper import step_problem

    pin = model.skinned(frames[1].transforms)
    prob = step_problem(model, cache, x0, np.zeros_like(x0), frames[0].vertices, frames[1].vertices, x0, pin,
                        1 / 30, fixed.contact)
    K = cache.kernels
    K.set_inputs(prob.inputs)
    assert K.energy(x_fixed) < K.energy(x_plain)
    assert not np.allclose(x_fixed, x_plain)


def test_strain_limiting_shortens_over_long_edges_and_keeps_pins():
    """One over-long edge is brought exactly to the limit (split between free ends, all on the
    free end when the other is pinned); on a heavily stretched hanging sheet more passes get
    closer to the limit, and pinned vertices never move."""
    from pica_ti.mesh import topology as mesh_ops
    from pica_ti.nn.stepper import limit_strain

    x = np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0]])
    e = np.array([[0, 1]])
    for free, expect in (([True, True], [[0.0375, 0, 0], [0.1625, 0, 0]]), ([False, True], [[0, 0, 0], [0.125, 0, 0]])):
        y = limit_strain(x, e, np.array([0.1]), np.array(free), 1.25)
        np.testing.assert_allclose(y, expect, atol=1e-12)
    n = 8
    u = np.linspace(0, 0.2, n)
    X, Y = np.meshgrid(u, u, indexing="ij")
    v = np.stack([X.ravel(), np.zeros(n * n), Y.ravel()], 1)
    idx = np.arange(n * n).reshape(n, n)
    f = [[idx[i, j], idx[i + 1, j], idx[i + 1, j + 1]] for i in range(n - 1) for j in range(n - 1)]
    f += [[idx[i, j], idx[i + 1, j + 1], idx[i, j + 1]] for i in range(n - 1) for j in range(n - 1)]
    e = mesh_ops.unique_edges(np.array(f))
    rl = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    free = np.ones(n * n, bool)
    free[idx[0]] = False
    x = v.copy()
    x[free, 1] -= np.linspace(0, 0.3, n * n)[free]  # pulled down, up to 3x stretched
    x[free] += np.random.default_rng(0).normal(scale=0.01, size=(int(free.sum()), 3))

    def stretch(y):
        return (np.linalg.norm(y[e[:, 0]] - y[e[:, 1]], axis=1) / rl).max()

    s = [stretch(limit_strain(x, e, rl, free, 1.25, it)) for it in (10, 50, 200)]
    assert stretch(x) > 3.0 and s[0] < stretch(x) and s[1] < s[0] and s[2] < s[1] and s[2] < 1.35, s
    np.testing.assert_array_equal(limit_strain(x, e, rl, free, 1.25)[~free], x[~free])


def _limit_strain_numpy(x, edges, rest, free, limit, iterations):
    """Dense numpy reference of one Jacobi-mean strain-limiting loop (the pre-Taichi code):
    (positions, passes that moved vertices)."""
    x = x.copy()
    i, j = edges[:, 0], edges[:, 1]
    wi, wj = free[i].astype(float), free[j].astype(float)
    ws = wi + wj
    n = len(x)
    passes = 0
    for _ in range(iterations):
        d = x[j] - x[i]
        length = np.linalg.norm(d, axis=1)
        o = np.nonzero((length > limit * rest) & (ws > 0))[0]
        if not len(o):
            break
        passes += 1
        corr = ((length[o] - limit * rest[o]) / length[o])[:, None] * d[o]
        delta = np.zeros((n, 3))
        for k in range(3):
            delta[:, k] += np.bincount(i[o], (wi[o] / ws[o]) * corr[:, k], n)
            delta[:, k] -= np.bincount(j[o], (wj[o] / ws[o]) * corr[:, k], n)
        count = np.bincount(i[o], wi[o], n) + np.bincount(j[o], wj[o], n)
        x += delta / np.maximum(count, 1.0)[:, None]
    return x, passes


def test_strain_limiter_active_set_equals_full_passes(tiny_setup):
    """The CPU kernel re-tests only the edges at vertices the last pass moved; on a garment
    with one stretched patch (a few over-long edges that take all 200 passes) and on one
    stretched everywhere it gives the full-pass kernels' positions bit for bit, over
    repeated calls (its scratch stamps carry over between calls)."""
    from pica_ti.kernels.strain import StrainLimiter

    m = tiny_setup[0]
    free = ~m.pinned
    rng = np.random.default_rng(5)
    patch = m.rest.copy()
    far = np.argsort(np.linalg.norm(m.rest - m.rest[free][0], axis=1))[:6]
    patch[far] += rng.normal(scale=0.03, size=(len(far), 3))
    everywhere = m.rest * 1.3 + rng.normal(scale=0.005, size=m.rest.shape)
    active = StrainLimiter(m.edges, m.rest_lengths, free)
    full = StrainLimiter(m.edges, m.rest_lengths, free)
    full.serial = False
    for x in (patch, everywhere, patch, everywhere):
        for it in (1, 7, 200):
            a, b = active(x, 1.1, it), full(x, 1.1, it)
            np.testing.assert_array_equal(a, b)
            assert active.last_passes == full.last_passes
    assert active.serial and full.last_passes == 200 and np.abs(a - x).max() > 1e-3


@pytest.mark.parametrize("serial", [True, False])
def test_strain_limiter_kernels_match_numpy_reference(serial, tiny_setup):
    """Both kernel paths (the CPU's one serial kernel, the GPU's two parallel loops per pass)
    give the dense numpy loop's positions on a randomly perturbed garment with pins, pass
    for pass, and report how many passes moved vertices."""
    from pica_ti.kernels.strain import StrainLimiter

    m = tiny_setup[0]
    free = ~m.pinned
    x = m.rest + np.random.default_rng(3).normal(scale=0.01, size=m.rest.shape)
    lim = StrainLimiter(m.edges, m.rest_lengths, free)
    lim.serial = serial
    for it in (1, 3, 400):
        ref, passes = _limit_strain_numpy(x, m.edges, m.rest_lengths, free, 1.1, it)
        got = lim(x, 1.1, it)
        np.testing.assert_allclose(got, ref, atol=1e-12, rtol=0)
        assert lim.last_passes == passes
    assert lim.last_passes == 400  # this case never quite meets the limit: the cap holds
    assert np.abs(got - x).max() > 1e-3  # it did move vertices
    np.testing.assert_array_equal(got[m.pinned], x[m.pinned])
    np.testing.assert_array_equal(lim(m.rest, 1.1, 50), m.rest)  # nothing over: no pass moves
    assert lim.last_passes == 0
    with pytest.raises(PicaError, match=r"positions must have shape"):
        lim(x[:-1], 1.1)
