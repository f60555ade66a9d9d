"""``benchmarks/active_queries.py --quick``: active queries teach more per answer than random ones."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import active_queries


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    return active_queries.run(quick=True, out=tmp_path_factory.mktemp("aq") / "quick.json")


@pytest.mark.slow
def test_active_selection_beats_random_at_equal_answers(quick):
    cell = quick["cells"]["8x8/f=0.0"]
    for method in active_queries.METHODS:
        error = cell[method]["error"]["mean"]
        assert all(math.isfinite(e) for e in error)
        assert error[-1] < error[0], method  # every selection learns
    n = cell["information_gain"]["answered"][-1]
    at = cell["random"]["answered"].index(n)
    random_error = cell["random"]["error"]["mean"][at]
    for method in ("information_gain", "volume_removal"):
        assert cell[method]["error"]["mean"][-1] < random_error, method
        assert cell[method]["suggest_seconds"]["mean"] > 0


@pytest.mark.slow
def test_the_quick_figure_is_drawn(quick, tmp_path):
    path = active_queries.plot(quick, tmp_path)
    assert path.is_file() and path.stat().st_size > 10_000
