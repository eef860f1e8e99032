"""The neural stepper against the classical reference on a held-out scene (issue 21): the
muscular body jumping in a loose t-shirt (pica_ti/scenes/heldout, never trained on). The
bound is set between the network's one-step error and that of the same stepper with the
network's output zeroed (its ablation), so the ablation must fail it."""
from pica_ti.bench.compare import compare_scene
from pica_ti.sim.scene import load_scene

#: mm, mean one-step error against the converged classical step over 6 states of 13 frames;
#: measured 2.49 (neural+c128) against 3.24 for jacobi+c128 (the network zeroed)
BOUND_MM = 2.9


def test_the_network_beats_its_ablation_on_a_heldout_scene():
    rep = compare_scene(load_scene("heldout/tshirt_jump_muscular"), ["neural+c128", "jacobi+c128"], frames=13,
                        states=6, progress=False)
    net, ablation = rep["neural+c128"], rep["jacobi+c128"]
    assert net["states"] == ablation["states"] == 6
    assert net["step_err_mean_mm"] < BOUND_MM < ablation["step_err_mean_mm"], (net, ablation)
    assert not net["any_nan"] and net["stretch_max"] < 3.0
