"""The scaling benchmark's refusals (its timings are measured by tools/bench.py --only
scaling, never asserted)."""
import pytest

from pica_ti.bench.scaling import run_scaling_benchmark
from pica_ti.errors import PicaError


def test_scaling_refuses_unknown_sizes_and_too_few_frames():
    with pytest.raises(PicaError, match="unknown size"):
        run_scaling_benchmark(sizes=("1k", "3k"), progress=False)
    with pytest.raises(PicaError, match="frames must be >= 3"):
        run_scaling_benchmark(sizes=("1k",), frames=2, progress=False)
