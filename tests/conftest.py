import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("PICA_TI_ARCH", "cpu")


@pytest.fixture(scope="session")
def body():
    """The default scene's body: Anny at the 1.2k-vertex topology."""
    from pica_ti.body.rig import load_anny

    return load_anny({}, "notoes_collapse10pc")


@pytest.fixture(scope="session")
def tiny_subject(tmp_path_factory):
    """A synthetic subject shared by the subject and fit tests: the default scene, 3 ring
    views (cam01 held out), 3 frames, 48x40 pixels (about 17 s to make)."""
    from pica_ti.sim.scene import load_scene
    from pica_ti.avatar.synth import make_subject

    out = tmp_path_factory.mktemp("subject") / "tiny"
    make_subject(load_scene("default"), out, 3, 1, (48, 40), 3, supersample=2, progress=False)
    return out
