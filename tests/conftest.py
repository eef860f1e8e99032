import os
import signal
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("PICA_TI_ARCH", "cpu")

# A shell without job control starts background jobs (`pytest &`, `nohup ... &`) with SIGINT
# ignored, and an ignored signal stays ignored in every child: the Ctrl-C tests (tests/
# test_interrupt.py, test_simulate.py) then saw nothing interrupted and failed or skipped. The
# suite takes SIGINT back; the tools it starts inherit a default SIGINT from it.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

#: a whole-run override of every test's precision (the splatter's other-precision child run)
ENV_TEST_PRECISION = "PICA_TI_TEST_PRECISION"


def pytest_configure(config):
    config.addinivalue_line("markers", "f64: run this test with Taichi in float64 (gradient and parity checks); "
                                       "every other test runs in float32, the precision users run")


def test_precision(item) -> str:
    """The precision ``item`` runs in: f64 when marked, else f32 (the tools' default)."""
    forced = os.environ.get(ENV_TEST_PRECISION)
    if forced:
        return forced
    return "f64" if item.get_closest_marker("f64") is not None else "f32"


def pytest_collection_modifyitems(config, items):
    # float32 tests first, then float64 ones: one re-initialisation of Taichi per run (stable
    # within each group, so module order and fixtures are kept)
    items.sort(key=lambda it: test_precision(it) == "f64")


@pytest.fixture(autouse=True)
def taichi_precision(request, monkeypatch):
    """Initialise Taichi in the test's precision (see :func:`test_precision`) and hand it to
    the tools a test starts (``PICA_TI_PRECISION``), so a test's precision never depends on
    which other tests were collected."""
    from pica_ti import runtime

    prec = test_precision(request.node)
    monkeypatch.setenv("PICA_TI_PRECISION", prec)
    current = runtime.current()
    if current is None or current.precision != prec:
        if current is not None:
            _drop_taichi_caches()
        runtime.init(precision=prec)
    yield prec


def _drop_taichi_caches():
    """Module-level caches holding Taichi buffers of the previous precision (dead after a
    re-initialisation)."""
    import sys as _sys

    penalty = _sys.modules.get("pica_ti.avatar.penalty")
    if penalty is not None:
        penalty.COLLIDER_CACHE.clear()


@pytest.fixture(scope="session")
def body():
    """The default scene's body: Anny at the 1.2k-vertex topology."""
    from pica_ti.body.rig import load_anny

    return load_anny({}, "notoes_collapse10pc")


@pytest.fixture(scope="session")
def tiny_setup(body):
    """A coarse skirt on the default body and three body frames of a walk (shared by the
    neural stepper and contact tests)."""
    import torch as T

    from pica_ti.body.rig import linear_blend_skinning
    from pica_ti.cloth.model import BodyFrame, ClothModel
    from pica_ti.cloth.garment import make_template
    from pica_ti.cloth.material import Material
    from pica_ti.body.motion import make_motion

    g = make_template("skirt", body, {"edge_length": 0.06, "length": 0.3}, Material(), "skirt")
    model = ClothModel.from_garment(g)
    mo = make_motion("walk", frames=3, fps=30, bone_names=body.bone_names)
    G = body.transforms(T.from_numpy(mo.rotvec).double(), T.from_numpy(mo.root_translation).double())
    with T.no_grad():
        bx = linear_blend_skinning(body.rest_vertices.double(), body.weights.double(), G).numpy()
    frames = [BodyFrame(bx[t], body.faces.numpy(), G[t]) for t in range(3)]
    return model, frames


@pytest.fixture(scope="session")
def tiny_subject(tmp_path_factory):
    """A synthetic subject shared by the subject, fit and avatar tests: the default scene, 3
    ring views (cam01 held out), 3 frames, 48x40 pixels, and the test motion 'spin' in
    test/spin/ (about 25 s to make). It declares the true pose and shape (no estimate
    errors), so that the tests built on it measure what they did before estimates existed;
    tests/test_estimates.py has subjects with the default errors."""
    from pica_ti.sim.scene import load_scene
    from pica_ti.avatar.synth import make_subject

    out = tmp_path_factory.mktemp("subject") / "tiny"
    make_subject(load_scene("default"), out, 3, 1, (48, 40), 3, supersample=2, progress=False,
                 test_motions=["spin"], pose_noise=0.0, root_noise=0.0, shape_noise=0.0)
    return out


@pytest.fixture(scope="session")
def tiny_run(tiny_subject, tmp_path_factory):
    """A finished fit of the tiny subject by tools/fit.py (40 steps: a poor avatar, but a
    complete run folder, about 15 s)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("fit_tool", ROOT / "tools" / "fit.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path_factory.mktemp("run") / "fit"
    assert mod.main([str(tiny_subject), "--out", str(out), "--iters", "40", "--quiet"]) == 0
    return out
