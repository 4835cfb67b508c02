"""Statistics of an evaluation: per-method outcomes, Wilson intervals, the paired McNemar test and its power.

All methods of one evaluation run on the same seeds, so their outcomes are paired episode by
episode; a difference from ``base`` is tested with the exact McNemar test, i.e. the two-sided
binomial test of the discordant pairs (seeds where exactly one of the two succeeded) against 1/2.
Pure functions of counts and outcome lists: no simulator, no torch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from deas_vla.errors import DeasError


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% by default); ``(0, 1)`` for ``n = 0``."""
    if n == 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise DeasError(f"successes must be in [0, {n}], got {successes}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # the interval always holds p (rounding can leave 10/10's upper bound at 0.9999999999999999)
    return min(max(0.0, centre - half), p), max(min(1.0, centre + half), p)


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts: ``only_a`` pairs where only the
    first method succeeded, ``only_b`` where only the second did.

    Under the null both kinds are equally likely, so ``min(only_a, only_b)`` is Binomial(n, 1/2)
    with ``n = only_a + only_b``; p = 2 P(X <= min), capped at 1 (1 when there is no discordant pair).
    """
    if only_a < 0 or only_b < 0:
        raise DeasError(f"discordant counts must be >= 0, got {only_a} and {only_b}")
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def _log_binomial(log_fact: np.ndarray, n: int, p: float) -> np.ndarray:
    """``log P(k)``, ``k = 0..n``, of Binomial(n, p); ``log_fact[k] = log k!``."""
    k = np.arange(n + 1)
    with np.errstate(divide="ignore", invalid="ignore"):  # 0 * log(0) counts as 0 where p is 0 or 1
        hits = np.where(k > 0, k * np.log(p), 0.0)
        misses = np.where(k < n, (n - k) * np.log1p(-p), 0.0)
    return log_fact[n] - log_fact[: n + 1] - log_fact[n::-1] + hits + misses


def _wins_needed(episodes: int, alpha: float, log_fact: np.ndarray) -> list[int | None]:
    """Per discordant count ``n = 0..episodes``: the fewest of the ``n`` that the better method must
    hold for :func:`mcnemar_exact` to give p < ``alpha`` (``None`` where no split does)."""
    out: list[int | None] = [None]
    for n in range(1, episodes + 1):
        small = np.flatnonzero(2 * np.cumsum(np.exp(_log_binomial(log_fact, n, 0.5))) < alpha)
        out.append(n - int(small[-1]) if len(small) else None)  # min(a, b) <= small[-1] gives p < alpha
    return out


def _power(episodes: int, d: float, diff: float, log_fact: np.ndarray, wins: list[int | None]) -> float:
    """:func:`mcnemar_power` from the tables of :func:`_tables` (arguments already checked)."""
    if episodes == 0 or d == 0:
        return 0.0
    q = 0.5 + diff / (2 * d)
    counts = np.exp(_log_binomial(log_fact, episodes, d))  # P(D = n)
    power = sum(
        counts[n] * np.exp(_log_binomial(log_fact, n, q)[w:]).sum()
        for n, w in enumerate(wins)
        if w is not None
    )
    return float(min(1.0, power))


def _checked(episodes: int, discordant_rate: float, difference: float) -> tuple[float, float]:
    d, diff = float(discordant_rate), abs(float(difference))
    if episodes < 0 or not 0 <= d <= 1 or diff > d:
        raise DeasError(
            f"need episodes >= 0 and 0 <= difference <= discordant rate <= 1, got {episodes}, {difference}, {d}"
        )
    return d, diff


def _tables(episodes: int, alpha: float) -> tuple[np.ndarray, list[int | None]]:
    log_fact = np.array([math.lgamma(k + 1) for k in range(episodes + 1)])
    return log_fact, _wins_needed(episodes, alpha, log_fact)


def mcnemar_power(episodes: int, discordant_rate: float, difference: float, alpha: float = 0.05) -> float:
    """The chance that :func:`mcnemar_exact` over ``episodes`` paired episodes gives p < ``alpha``
    in favour of the better method, when the true success rates differ by ``difference`` (a
    fraction) and a fraction ``discordant_rate`` of the pairs is discordant.

    The discordant count is ``D ~ Binomial(episodes, discordant_rate)`` and, given ``D``, the better
    method's share ``~ Binomial(D, 1/2 + difference / (2 discordant_rate))``; exact sums, no simulation.
    """
    d, diff = _checked(episodes, discordant_rate, difference)
    return _power(episodes, d, diff, *_tables(episodes, alpha))


def detectable_difference(
    episodes: int, discordant_rate: float, power: float = 0.8, alpha: float = 0.05, step: float = 0.005
) -> float | None:
    """The smallest true difference in success rate (a fraction, on a grid of ``step``) that
    :func:`mcnemar_exact` finds at p < ``alpha`` with probability >= ``power`` over ``episodes`` paired
    episodes at this discordant rate; ``None`` when not even the largest possible one is."""
    _checked(episodes, discordant_rate, 0.0)
    tables = _tables(episodes, alpha)  # what does not depend on the difference, once
    for i in range(1, int(round(discordant_rate / step)) + 1):
        diff = min(i * step, discordant_rate)
        if _power(episodes, discordant_rate, diff, *tables) >= power:
            return diff
    return None


def discordant(a: Sequence[bool], b: Sequence[bool]) -> tuple[int, int]:
    """``(only a succeeded, only b succeeded)`` over paired outcomes (the same seeds)."""
    x, y = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if x.shape != y.shape:
        raise DeasError(f"paired outcomes must have the same length, got {x.shape} and {y.shape}")
    return int((x & ~y).sum()), int((~x & y).sum())


def format_p(p: float) -> str:
    """A p-value as the tables print it: three decimals, ``<0.001`` below that (never ``0.000``)."""
    return "<0.001" if p < 0.001 else f"{p:.3f}"


def mcnemar_p(a: Sequence[bool], b: Sequence[bool]) -> float:
    """Two-sided exact McNemar p-value for paired binary outcomes ``a`` and ``b`` (same seeds)."""
    return mcnemar_exact(*discordant(a, b))


@dataclass
class MethodResult:
    """Outcomes of one method over the evaluation seeds, and its inference cost (policy samples
    per decision: 1 for a policy alone, N for best-of-N)."""

    name: str
    seeds: list[int]
    successes: list[bool]
    lengths: list[int]
    seconds: float = 0.0
    score_spread: float | None = None
    diversity: float | None = None
    cost: int = 1
    label: str | None = None

    @property
    def n(self) -> int:
        return len(self.successes)

    @property
    def k(self) -> int:
        return int(sum(self.successes))

    @property
    def rate(self) -> float:
        return self.k / self.n if self.n else 0.0

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.k, self.n)

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.lengths)) if self.lengths else 0.0

    def summary(self) -> dict:
        lo, hi = self.interval
        succ_len = [n for n, s in zip(self.lengths, self.successes, strict=True) if s]
        return {
            "method": self.name,
            "label": self.label or self.name,
            "episodes": self.n,
            "successes": self.k,
            "success_rate": self.rate,
            "ci95": [lo, hi],
            "mean_length": self.mean_length,
            "mean_success_length": float(np.mean(succ_len)) if succ_len else None,
            "inference_cost": self.cost,
            "seconds": self.seconds,
            "score_spread": self.score_spread,
            "candidate_std": self.diversity,
        }


def comparisons(results: Sequence[MethodResult], reference: str = "base") -> dict[str, dict[str, float]]:
    """Per method: paired difference in success rate from ``reference``, the discordant counts and
    the exact McNemar p-value. Empty when ``reference`` was not evaluated."""
    ref = next((r for r in results if r.name == reference), None)
    out: dict[str, dict[str, float]] = {}
    if ref is None:
        return out
    for r in results:
        if r.name == reference:
            continue
        if r.seeds != ref.seeds:
            raise DeasError(
                f"{r.name} and {reference} were evaluated on different seeds; outcomes are not paired"
            )
        only_ref, only_r = discordant(ref.successes, r.successes)
        out[r.name] = {
            "difference": r.rate - ref.rate,
            "only_reference": only_ref,
            "only_method": only_r,
            "mcnemar_p": mcnemar_exact(only_ref, only_r),
        }
    return out


def paired_against(results: Sequence[MethodResult], name: str) -> dict[str, dict[str, float]]:
    """``name`` against every other method but ``base``, paired on the same seeds: the difference in
    success rate (``name`` minus the other), the discordant counts (``only_method``: only ``name``
    succeeded; ``only_other``) and the exact McNemar p-value. Empty when ``name`` was not evaluated."""
    me = next((r for r in results if r.name == name), None)
    if me is None:
        return {}
    out: dict[str, dict[str, float]] = {}
    for r in results:
        if r.name in (name, "base"):
            continue
        c = comparisons([r, me], reference=r.name)[name]
        out[r.name] = {
            "difference": c["difference"],
            "only_method": c["only_method"],
            "only_other": c["only_reference"],
            "mcnemar_p": c["mcnemar_p"],
        }
    return out
