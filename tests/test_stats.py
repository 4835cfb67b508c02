"""The recipes' interval statistics at the edges (all or no successes)."""

from __future__ import annotations

import pytest

from deas_vla.recipes.stats import wilson_interval


@pytest.mark.parametrize("k, n", [(0, 1), (4, 4), (10, 10), (0, 40), (40, 40), (23, 40)])
def test_wilson_interval_holds_the_observed_rate(k: int, n: int) -> None:
    lo, hi = wilson_interval(k, n)
    assert 0.0 <= lo <= k / n <= hi <= 1.0
    if k == n:
        assert hi == 1.0


def test_wilson_interval_known_value() -> None:
    lo, hi = wilson_interval(23, 40)
    assert (round(lo * 100, 1), round(hi * 100, 1)) == (42.2, 71.5)
