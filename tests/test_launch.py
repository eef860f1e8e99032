"""Kernel launches through compiled graphs (pica_ti/kernels/launch.py): the same results as
a direct call, bit for bit, and clear errors for what a graph cannot take."""
import numpy as np
import pytest
import taichi as ti

from pica_ti.cloth.energy import ContactSet, StepInputs
from pica_ti.cloth.material import Material
from pica_ti.cloth.model import ClothModel
from pica_ti.errors import PicaError
from pica_ti.kernels.energy import ClothKernels
from pica_ti.kernels.launch import GraphLauncher, graph_launcher, graphs_enabled

from test_mass_spring import sheet  # noqa: E402 - the shared grid builder


def kernels_and_inputs(seed=0):
    v, f, _ = sheet(7, 0.3)
    m = ClothModel.from_mesh("sheet", v, f, [0, 1, 2], material=Material(friction=0.3))
    n = m.num_vertices
    rng = np.random.default_rng(seed)
    x = v + rng.normal(scale=0.004, size=(n, 3))
    normal = np.tile([0.0, 0.0, 1.0], (n, 1))
    cs = ContactSet(x - 0.002 * normal, normal, rng.random(n) < 0.5, rng.random(n), np.zeros((n, 3)))
    inputs = StepInputs(v, rng.normal(scale=0.1, size=(n, 3)), 1 / 30, v, cs, kappa=2e4, eps=0.004,
                        damping=0.01, friction=0.3)
    K = ClothKernels(m)
    K.set_inputs(inputs)
    K.set_x(x)
    return K


def test_a_graph_launch_computes_what_the_direct_call_computes_bit_for_bit():
    """The energy terms, the gradient, a whole Newton direction and a coarse-free line-search
    trial through the graphs against the same kernels called directly (``.kernel``)."""
    K = kernels_and_inputs()
    assert isinstance(K.k["energy"], GraphLauncher) == graphs_enabled()
    results = []
    for direct in (False, True):
        if direct:  # the same buffers, the kernels called as Taichi kernels
            K.k = {n: (k.kernel if isinstance(k, GraphLauncher) else k) for n, k in K.k.items()}
        K.set_x(kernels_and_inputs().get_x())
        terms = K.energy_terms()
        grad = K.gradient(K.get_x(), free_only=True)
        its, gdx, dmax = K.newton_direction(32, 1e-3)
        trial = K.trial_energy(0.5)
        results.append((terms, grad, its, gdx, dmax, trial, K.dx.to_numpy()))
    for a, b in zip(*results):
        np.testing.assert_array_equal(a, b)
    assert results[0][2] > 0 and np.abs(results[0][6]).max() > 0  # the solve ran


def test_a_graph_launcher_names_the_kernel_when_called_wrongly():
    K = kernels_and_inputs()
    launcher = K.k["energy"]
    if not isinstance(launcher, GraphLauncher):
        pytest.skip("graphs are off ($PICA_TI_KERNEL_GRAPHS=0)")
    with pytest.raises(TypeError, match="energy.*takes 20 arguments, got 2"):
        launcher(1, 2)


def test_what_a_graph_cannot_take_stays_a_direct_call():
    @ti.kernel
    def returns(n: ti.i32) -> ti.i32:
        return n + 1

    @ti.kernel
    def templated(a: ti.template()):
        pass

    for kern in (returns, templated):
        with pytest.raises(PicaError, match="a graph takes only"):
            GraphLauncher(kern)
        assert graph_launcher(kern) is kern
    assert returns(2) == 3


def test_a_bad_setting_of_the_graph_switch_is_named(monkeypatch):
    monkeypatch.setenv("PICA_TI_KERNEL_GRAPHS", "yes")
    with pytest.raises(PicaError, match=r"\$PICA_TI_KERNEL_GRAPHS must be 0 or 1, got 'yes'"):
        graphs_enabled()
    monkeypatch.setenv("PICA_TI_KERNEL_GRAPHS", "0")
    assert not graphs_enabled()
