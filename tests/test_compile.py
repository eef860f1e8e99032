"""The neural stepper through torch.compile (issue 20, part 3): the same step as eager to
float rounding, its compile time kept; without a working compiler it warns and runs eager."""
import shutil
import warnings

import numpy as np
import pytest
import torch

from pica_ti.cloth.model import ClothState
from pica_ti.errors import PicaError
from pica_ti.nn.stepper import NeuralStepper


def one_step(st, model, frames):
    x0 = model.skinned(frames[0].transforms)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the tiny garment's untrained-range notes
        return st.step(model, ClothState(x0, np.zeros_like(x0)), frames[0], frames[1], 1 / 30).x


def test_a_failed_compile_falls_back_to_eager_and_says_why(tiny_setup, monkeypatch):
    model, frames = tiny_setup
    eager = one_step(NeuralStepper(coarse=0), model, frames)

    def broken(*a, **k):
        raise RuntimeError("Compiler: cc is not found\nmore detail")

    monkeypatch.setattr(torch, "compile", broken)
    st = NeuralStepper(coarse=0, compile=True)
    x0 = model.skinned(frames[0].transforms)
    with pytest.warns(UserWarning, match="torch.compile failed .*cc is not found.*running eager"):
        got = st.step(model, ClothState(x0, np.zeros_like(x0)), frames[0], frames[1], 1 / 30).x
    np.testing.assert_array_equal(got, eager)
    assert st.compile_error.startswith("RuntimeError: Compiler: cc is not found") and st.compile_seconds is None
    with pytest.raises(PicaError, match="compile must be true or false"):
        NeuralStepper(compile="yes")


@pytest.mark.skipif(shutil.which("g++") is None and shutil.which("c++") is None, reason="no C++ compiler")
def test_the_compiled_network_steps_as_eager(tiny_setup):
    model, frames = tiny_setup
    eager = one_step(NeuralStepper(coarse=0), model, frames)
    st = NeuralStepper(coarse=0, compile=True)
    got = one_step(st, model, frames)
    assert st.compile_error is None and st.compile_seconds > 0
    # float32 network: a different kernel order moves the answer by rounding only (measured 1e-9 m)
    np.testing.assert_allclose(got, eager, atol=1e-6)
    assert np.abs(got - model.skinned(frames[0].transforms)).max() > 1e-4  # the step moved the cloth
