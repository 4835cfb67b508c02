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


# ---- the critics' held-out diagnostics: intervals, ranks and values read back from eval.json ----------
def test_auroc_interval_is_wide_on_few_episodes_and_never_degenerate() -> None:
    from deas_vla.diagnostics import auroc_interval

    lo, hi = auroc_interval(0.222, 7, 13)  # the quick demo's 20 held-out episodes
    assert lo < 0.222 < 0.5 < hi  # holds chance: no verdict either way
    lo, hi = auroc_interval(0.81, 70, 130)
    assert 0.5 < lo < 0.81 < hi < 1.0
    lo, hi = auroc_interval(1.0, 2, 3)  # a perfect ranking of 5 episodes is not certainty
    assert hi == 1.0 and lo < 0.6
    assert auroc_interval(float("nan"), 0, 5) is None and auroc_interval(0.5, 0, 5) is None


def test_spearman_ranks_with_ties_and_is_undefined_on_constants() -> None:
    import math

    import numpy as np

    from deas_vla.diagnostics import spearman

    x = np.array([1.0, 2.0, 3.0, 4.0])
    assert spearman(x, x**3) == pytest.approx(1.0) and spearman(x, -x) == pytest.approx(-1.0)
    assert spearman(np.array([1.0, 1.0, 2.0]), np.array([0.0, 0.0, 5.0])) == pytest.approx(1.0)
    assert math.isnan(spearman(x, np.ones(4))) and math.isnan(spearman(x[:1], x[:1]))


def test_metrics_read_back_from_json_null_are_not_available() -> None:
    import json

    from deas_vla.checkpoint import json_dumps
    from deas_vla.diagnostics import fmt, fmt_interval, metric, summary_line

    ev = json.loads(json_dumps({"episodes": 4, "v_start_auroc": float("nan"), "v_start_auroc_interval": None,
                                "q_calibration": {"mae": 1.5, "pearson": float("nan")}}))
    assert ev["v_start_auroc"] is None and metric(ev["v_start_auroc"]) is None and metric(True) is None
    assert fmt(None) == "n/a" and fmt(0.25) == "0.250" and fmt_interval(None) == ""
    assert fmt_interval([0.1, 0.6]) == " [0.10, 0.60]"
    assert summary_line(ev, None) == "deas-vla: held-out 4 episodes: V(s0) AUROC n/a, Q MAE 1.500, Pearson n/a"


def test_heldout_diagnostics_rank_v_at_later_frames_of_the_episodes_still_running() -> None:
    import numpy as np
    import torch

    from deas_vla import Critic, CriticConfig
    from deas_vla.data.chunks import ChunkIndex
    from deas_vla.diagnostics import heldout_diagnostics

    torch.manual_seed(0)
    critic = Critic(CriticConfig(embedding_dim=0, state_dim=2, action_dim=1, horizon=4, q_hidden=(8,),
                                 v_hidden=(8,), v_min=-60, v_max=0))
    lengths = np.array([10, 60, 25, 60, 40, 60])  # successes end early, failures run to the limit
    success = lengths < 60
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    frames = int(lengths.sum())
    reward = np.full(frames, -1.0, dtype=np.float32)
    val = ChunkIndex(torch.zeros(frames, 0), torch.randn(frames, 2), torch.randn(frames, 1), reward, starts,
                     lengths, success, np.arange(6), 4, 0.9, 0.99)
    ev = heldout_diagnostics(critic, val, starts, success)
    assert ev["episodes"] == 6 and len(ev["v_start_auroc_interval"]) == 2
    # at frame t, only the episodes longer than t are ranked
    assert {t: r["episodes"] for t, r in ev["v_auroc_by_step"].items()} == {"16": 5, "32": 4, "48": 3}
    assert ev["v_auroc_by_step"]["48"]["successes"] == 0 and ev["v_auroc_by_step"]["48"]["interval"] is None
    assert -1 <= ev["q_return_spearman"] <= 1
