"""Per-frame weights for weighted behaviour cloning, from the critic's advantages or success labels.

Each mode is a small pure function of numpy arrays (one row per frame); ``deas-vla score`` writes
one column per mode and ``deas-vla finetune --mode M`` samples (or weights the loss of) frames by
that column. Every function refuses what would silently train on nothing: NaN / inf inputs, an
all-zero result, out-of-range settings (one :class:`~deas_vla.errors.DeasError` naming the flag).

* ``filtered``: ``w = 1[episode succeeded]`` (the paper's Filtered BC);
* ``awr``: ``w = min(exp(A / beta), max_weight)``, then ``w / mean(w)``; ``beta`` defaults to ``std(A)``;
* ``advantage-filtered``: ``w = 1[A is in the top positive_fraction of frames]`` (RECAP-style label);
* ``bc``: ``w = 1``.
"""

from __future__ import annotations

import math

import numpy as np

from deas_vla.errors import DeasError

MODES = ("filtered", "awr", "advantage-filtered", "bc")
MODES_NEEDING_SUCCESS = ("filtered",)
MODES_NEEDING_ADVANTAGE = ("awr", "advantage-filtered")
DEFAULT_MAX_WEIGHT = 20.0
DEFAULT_POSITIVE_FRACTION = 0.3


def _finite(x: np.ndarray, what: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    bad = ~np.isfinite(x)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DeasError(f"{what}: {int(bad.sum())} non-finite value(s) (first at row {i}: {x[i]})")
    if x.size == 0:
        raise DeasError(f"{what}: no frames")
    return x


def _nonzero(w: np.ndarray, what: str) -> np.ndarray:
    if not (w > 0).any():
        raise DeasError(f"{what}: every weight is 0, nothing would be trained on")
    return w


def bc_weights(num_frames: int) -> np.ndarray:
    """Plain behaviour cloning: w = 1 everywhere."""
    return np.ones(int(num_frames), dtype=np.float64)  # w = 1


def filtered_weights(success: np.ndarray | None, what: str = "filtered weights") -> np.ndarray:
    """Filtered BC: ``success (T,)`` bool, the frame's episode succeeded; w = 1[success]."""
    if success is None:
        raise DeasError(
            f"{what}: --mode filtered needs per-episode success labels and the data has none "
            "(no next.success, success flag or 0/1 reward)"
        )
    s = np.asarray(success)
    if s.dtype != bool:
        raise DeasError(f"{what}: success labels must be booleans, got {s.dtype}")
    return _nonzero(s.astype(np.float64), f"{what} (no successful episode)")  # w = 1[success]


def default_beta(advantage: np.ndarray, what: str = "advantage") -> float:
    """AWR's temperature by default: the standard deviation of A over the dataset (1 if A is constant)."""
    a = _finite(advantage, what)
    std = float(a.std())
    return std if std > 1e-12 else 1.0


def awr_weights(
    advantage: np.ndarray,
    beta: float | None = None,
    max_weight: float = DEFAULT_MAX_WEIGHT,
    what: str = "advantage",
) -> np.ndarray:
    """Advantage-weighted regression: w = min(exp(A / beta), max_weight) / mean(min(exp(A / beta), max_weight)).

    ``beta`` defaults to :func:`default_beta` (``std(A)``); ``max_weight`` is AWR's usual cap of 20.
    """
    a = _finite(advantage, what)
    if beta is None:
        beta = default_beta(a, what)
    if not (math.isfinite(beta) and beta > 0):
        raise DeasError(f"--beta must be > 0, got {beta}")
    if not (math.isfinite(max_weight) and max_weight > 0):
        raise DeasError(f"--max-weight must be > 0, got {max_weight}")
    # exp(A / beta) overflows for large A / beta: clip the exponent at log(max_weight) first
    w = np.exp(np.minimum(a / beta, math.log(max_weight)))  # w = min(exp(A / beta), max_weight)
    return w / w.mean()  # normalised to mean 1


def advantage_positive(
    advantage: np.ndarray, positive_fraction: float = DEFAULT_POSITIVE_FRACTION, what: str = "advantage"
) -> np.ndarray:
    """``(T,)`` bool: A is among the top ``positive_fraction`` of frames (ties at the threshold included).

    The threshold is the ``1 - positive_fraction`` quantile of A (``method="higher"``), so with
    distinct advantages exactly ``ceil(positive_fraction * T)`` frames are positive.
    """
    a = _finite(advantage, what)
    if not (math.isfinite(positive_fraction) and 0 < positive_fraction <= 1):
        raise DeasError(f"--positive-fraction must be in (0, 1], got {positive_fraction}")
    k = max(1, math.ceil(positive_fraction * a.size - 1e-9))
    threshold = np.sort(a)[a.size - k]
    return a >= threshold  # 1[A >= the k-th largest A]


def advantage_filtered_weights(
    advantage: np.ndarray, positive_fraction: float = DEFAULT_POSITIVE_FRACTION, what: str = "advantage"
) -> np.ndarray:
    """Advantage-filtered BC: w = 1[A in the top positive_fraction of frames]."""
    return advantage_positive(advantage, positive_fraction, what).astype(np.float64)


def _unit_scale(w: np.ndarray) -> float:
    """The largest |w| (1 for an empty or all-zero ``w``): dividing by it keeps sums of huge weights finite."""
    top = float(np.abs(w).max()) if w.size else 0.0
    return top if top > 0 and math.isfinite(top) else 1.0


def effective_sample_size(weights: np.ndarray) -> float:
    """Kish's effective sample size of sampling by ``weights``: ESS = (sum w)^2 / sum w^2.

    Computed on ``w / max(w)`` (ESS does not depend on the scale), so weights near the float64
    limit give their ESS, not ``nan``.
    """
    w = np.asarray(weights, dtype=np.float64)
    w = w / _unit_scale(w)
    s2 = float((w * w).sum())
    return float(w.sum() ** 2 / s2) if s2 > 0 else 0.0


def weight_stats(weights: np.ndarray) -> dict[str, float]:
    """Mean, std, min, max, fraction of zeros and ESS (absolute and as a fraction of the frames).

    Mean and std are computed on ``w / max(w)`` and scaled back, so they stay finite for finite weights.
    """
    w = np.asarray(weights, dtype=np.float64)
    scale = _unit_scale(w)
    ess = effective_sample_size(w)
    return {
        "mean": float((w / scale).mean() * scale),
        "std": float((w / scale).std() * scale),
        "min": float(w.min()),
        "max": float(w.max()),
        "zero_fraction": float((w == 0).mean()),
        "ess": ess,
        "ess_fraction": ess / max(len(w), 1),
    }
