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
    from deas_vla.recipes.demo.rounds import summary_table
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


def _power_by_enumeration(episodes: int, rate: float, difference: float) -> float:
    """The same chance, summed over every (only_better, only_worse) outcome with the exact test itself."""
    import math

    from deas_vla.recipes.stats import mcnemar_exact

    q = 0.5 + difference / (2 * rate)
    total = 0.0
    for n in range(episodes + 1):
        p_n = math.comb(episodes, n) * rate**n * (1 - rate) ** (episodes - n)
        for a in range(n + 1):
            if a > n - a and mcnemar_exact(a, n - a) < 0.05:
                total += p_n * math.comb(n, a) * q**a * (1 - q) ** (n - a)
    return total


@pytest.mark.parametrize(
    "episodes, rate, difference", [(12, 0.5, 0.2), (30, 0.36, 0.1), (40, 0.3, 0.0), (9, 1.0, 1.0)]
)
def test_mcnemar_power_matches_enumerating_the_exact_test(
    episodes: int, rate: float, difference: float
) -> None:
    from deas_vla.recipes.stats import mcnemar_power

    assert mcnemar_power(episodes, rate, difference) == pytest.approx(
        _power_by_enumeration(episodes, rate, difference), abs=1e-9
    )


def test_detectable_difference_is_the_first_grid_step_with_the_power() -> None:
    from deas_vla.errors import DeasError
    from deas_vla.recipes.stats import detectable_difference, mcnemar_power

    d = detectable_difference(150, 0.36)
    assert d is not None and mcnemar_power(150, 0.36, d) >= 0.8 > mcnemar_power(150, 0.36, d - 0.005)
    assert detectable_difference(450, 0.36) < d  # more episodes show smaller differences
    assert mcnemar_power(150, 0.36, 0.0) < 0.05  # the test's size
    assert detectable_difference(5, 0.5) is None  # 5 pairs can never give p < 0.05
    assert detectable_difference(40, 0.0) is None
    with pytest.raises(DeasError, match="difference"):
        mcnemar_power(40, 0.1, 0.2)
