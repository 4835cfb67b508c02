"""Held-out diagnostics of a critic: does V at an episode's start predict success, is Q calibrated?"""

from __future__ import annotations

import numpy as np


def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U with tied ranks averaged); NaN if one class is absent."""
    scores, labels = np.asarray(scores, dtype=np.float64), np.asarray(labels).astype(bool)
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(scores, kind="mergesort")
    sorted_scores = scores[order]
    ranks = np.empty(len(scores), dtype=np.float64)
    # average rank over ties
    uniq, first, counts = np.unique(sorted_scores, return_index=True, return_counts=True)
    avg = first + (counts - 1) / 2.0 + 1.0
    ranks[order] = np.repeat(avg, counts)
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def calibration(predicted: np.ndarray, actual: np.ndarray, bins: int = 10) -> dict:
    """How well predicted Q matches realised returns, both ``(N,)``.

    Returns mean absolute error, Pearson correlation, the least-squares slope of actual on
    predicted (1 is calibrated) and a reliability table over equal-count bins of predictions.
    """
    predicted, actual = np.asarray(predicted, dtype=np.float64), np.asarray(actual, dtype=np.float64)
    out: dict = {"n": int(len(predicted))}
    if len(predicted) == 0:
        return out
    out["mae"] = float(np.abs(predicted - actual).mean())
    if predicted.std() > 0 and actual.std() > 0:
        out["pearson"] = float(np.corrcoef(predicted, actual)[0, 1])
        out["slope"] = float(np.polyfit(predicted, actual, 1)[0])
    order = np.argsort(predicted)
    table = []
    for part in np.array_split(order, min(bins, len(order))):
        table.append(
            {"predicted": float(predicted[part].mean()), "actual": float(actual[part].mean()), "n": len(part)}
        )
    out["bins"] = table
    return out
