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
    from pica_ti.body import load_anny

    return load_anny({}, "notoes_collapse10pc")
