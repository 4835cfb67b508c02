"""The recipes' interval statistics at the edges (all or no successes)."""

from __future__ import annotations

import pytest

from deas_vla.recipes.stats import format_p, wilson_interval


@pytest.mark.parametrize("k, n", [(0, 1), (4, 4), (10, 10), (0, 40), (40, 40), (23, 40)])
def test_wilson_interval_holds_the_observed_rate(k: int, n: int) -> None:
    lo, hi = wilson_interval(k, n)
    assert 0.0 <= lo <= k / n <= hi <= 1.0
    if k == n:
        assert hi == 1.0


def test_wilson_interval_known_value() -> None:
    lo, hi = wilson_interval(23, 40)
    assert (round(lo * 100, 1), round(hi * 100, 1)) == (42.2, 71.5)


def test_p_values_print_as_below_one_in_a_thousand_never_as_zero() -> None:
    assert [format_p(p) for p in (0.0, 2.1e-6, 0.000999, 0.001, 0.0414, 1.0)] == [
        "<0.001",
        "<0.001",
        "<0.001",
        "0.001",
        "0.041",
        "1.000",
    ]


def test_rounds_table_prints_small_p_values_as_below_one_in_a_thousand() -> None:
    from deas_vla.recipes.rounds import summary_table
    from deas_vla.recipes.stats import MethodResult

    seeds = list(range(40))

    def result(name: str, wins: int) -> MethodResult:
        return MethodResult(name, seeds, [i < wins for i in seeds], [50] * 40)

    table = summary_table(
        [{"round": 2, "results": [result("base", 10), result("finetuned", 12), result("finetuned-deas", 33)]}]
    )
    row = table.splitlines()[2]
    assert (
        row.split()[0] == "2" and "30.0% [18.1, 45.4] p=0.500" in row and "82.5% [68.1, 91.3] p=<0.001" in row
    )
