"""The HL-Gauss support ``[v_min, v_max]``: *universal* (from the reward range) or *data-centric*.

Universal bounds, derived for DEAS's dual discount. The value of a chunk decision at ``t`` is
``G = sum_{j<K} (gamma2^H)^j sum_{k<H} gamma1^k r_{t+jH+k}`` over at most ``K = ceil(L / H)``
chunks of an episode of at most ``L`` steps. With every reward in ``[r_min, r_max]``, and zero
after a terminal state,

    c1 = (1 - gamma1^H) / (1 - gamma1)                 (one chunk, discounted inside by gamma1)
    c2 = (1 - gamma2^(H K)) / (1 - gamma2^H)           (K chunks, discounted between by gamma2^H)
    v_min = min(0, r_min * c1 * c2),  v_max = max(0, r_max * c1 * c2).

The paper's appendix writes ``(1 - gamma2^H) / (1 - gamma2) * (1 - gamma1^K) / (1 - gamma1)``,
with the two discounts swapped; for ``gamma1 = 0.9, gamma2 = 0.99, H = 16, K = 32`` it gives
143.5 per unit reward where the true bound is 54.5, spending most bins on unreachable values.
"""

from __future__ import annotations

import math

import numpy as np

from deas_vla.errors import DeasError

SUPPORT_TYPES = ("universal", "data-centric")


def return_factor(horizon: int, gamma1: float, gamma2: float, max_episode_length: int | None = None) -> float:
    """``c1 * c2``: the dual-discounted return of a reward of 1 at every step (module docstring)."""
    c1 = (1 - gamma1**horizon) / (1 - gamma1) if gamma1 < 1 else float(horizon)
    g = gamma2**horizon
    if max_episode_length is None:
        if g >= 1:
            raise DeasError("universal support needs gamma2 < 1 or a maximum episode length")
        return c1 / (1 - g)
    k = math.ceil(max_episode_length / horizon)
    return c1 * ((1 - g**k) / (1 - g) if g < 1 else float(k))


def universal_support(
    r_min: float,
    r_max: float,
    horizon: int,
    gamma1: float,
    gamma2: float,
    max_episode_length: int | None = None,
) -> tuple[float, float]:
    """Bounds on every dual-discounted return (module docstring); ``max_episode_length=None`` is unbounded."""
    factor = return_factor(horizon, gamma1, gamma2, max_episode_length)
    lo, hi = min(0.0, r_min * factor), max(0.0, r_max * factor)
    if hi <= lo:  # all rewards zero: any small non-empty support
        hi = lo + 1.0
    return float(lo), float(hi)


def data_centric_support(
    returns: np.ndarray, lower: float = 0.01, upper: float = 0.99, padding: float = 0.2
) -> tuple[float, float]:
    """The ``lower``/``upper`` quantiles of the dataset's returns, widened by ``padding`` of their range."""
    returns = np.asarray(returns, dtype=np.float64)
    if returns.size == 0:
        raise DeasError("data-centric support needs at least one chunk return")
    lo, hi = np.quantile(returns, [lower, upper])
    pad = padding * (hi - lo) if hi > lo else max(abs(lo), 1.0) * padding
    return float(lo - pad), float(hi + pad)
