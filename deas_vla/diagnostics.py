"""Held-out diagnostics of a trained critic and their plot (``eval.json``, ``diagnostics.png``).

Does V rank successful held-out episodes above failed ones (AUROC, with its 95% interval), at the
episode's start and at later frames, where selection uses the critic (at s_0 the outcome is mostly
the policy's own future noise)? Does Q match the realised dual-discounted returns of the recorded
chunks (calibration), and rank them in the same order (Spearman)? The metrics themselves are the
pure functions of :mod:`deas_vla.metrics`. In ``eval.json`` a metric that is not defined (one
outcome only, no held-out chunk) is ``null``; :func:`metric` reads it back as not available.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from deas_vla.critic import Critic
from deas_vla.data.chunks import ChunkIndex
from deas_vla.metrics import auroc, calibration

#: frames at which V's ranking of the held-out episodes is reported (episodes still running)
V_STEPS = (0, 16, 32, 48)


def metric(value: Any) -> float | None:
    """A number read from ``eval.json`` (or a diagnostics dict): ``None`` where it is not available
    (``null``, NaN, missing, not a number)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value):
        return None
    return float(value)


def auroc_interval(value: float, positives: int, negatives: int, z: float = 1.959964) -> tuple[float, float] | None:
    """A conservative 95% interval of an AUROC over ``positives`` + ``negatives`` examples: the
    Wilson score interval with the effective size ``min(positives, negatives)``, from van Dantzig's
    bound Var(AUROC) <= A (1 - A) / min(positives, negatives). ``None`` where the AUROC is undefined."""
    n = min(int(positives), int(negatives))
    if n == 0 or metric(value) is None:
        return None
    denom = 1 + z * z / n
    centre = (value + z * z / (2 * n)) / denom
    half = z * math.sqrt(value * (1 - value) / n + z * z / (4 * n * n)) / denom
    return min(max(0.0, centre - half), value), max(min(1.0, centre + half), value)


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation of ``x`` and ``y`` ``(N,)`` (ties get their average rank); NaN
    where either is constant or ``N < 2``."""

    def ranks(v: np.ndarray) -> np.ndarray:
        order = np.argsort(v, kind="mergesort")
        sorted_v = v[order]
        _, first, counts = np.unique(sorted_v, return_index=True, return_counts=True)
        out = np.empty(len(v), dtype=np.float64)
        out[order] = np.repeat(first + (counts - 1) / 2.0, counts)
        return out

    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if len(x) < 2:
        return float("nan")
    rx, ry = ranks(x), ranks(y)
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def ranking(scores: np.ndarray, success: np.ndarray) -> dict[str, Any]:
    """AUROC of ``scores`` for ``success`` (both ``(E,)``) with its :func:`auroc_interval`."""
    success = np.asarray(success, dtype=bool)
    value = auroc(scores, success)
    interval = auroc_interval(value, int(success.sum()), int((~success).sum()))
    return {
        "auroc": value,
        "interval": None if interval is None else list(interval),
        "episodes": int(len(success)),
        "successes": int(success.sum()),
    }


@torch.no_grad()
def heldout_diagnostics(
    critic: Critic, val: ChunkIndex | None, starts: np.ndarray, success: np.ndarray, batch: int = 4096
) -> dict[str, Any]:
    """AUROC of V(s_0) for episode success (and of V(s_t) at the frames :data:`V_STEPS` over the
    episodes still running there), each with its 95% interval, and Q's calibration and rank
    correlation against the realised returns of the recorded chunks, on the held-out episodes.

    Args:
        val: the chunk index of the held-out episodes (``None``: nothing held out).
        starts: ``(E_val,)`` first frame row of each held-out episode.
        success: ``(E_val,)`` bool outcome of each held-out episode.
    Keys starting with ``_`` hold per-episode arrays for the plot, not for ``eval.json``.
    """
    if val is None:
        return {"note": "no held-out episodes (raise --val-fraction to get diagnostics)"}
    dev = critic.embedding_mean.device
    rows0 = torch.from_numpy(np.asarray(starts))
    v0 = critic.value(val.embedding[rows0].to(dev), val.state[rows0].to(dev)).cpu().numpy()
    # V at every frame a chunk bootstraps from, for the tails of time-limited episodes
    v_all = torch.zeros(val.embedding.shape[0])
    for part in torch.unique(val.next_rows).split(batch):
        v_all[part] = critic.value(val.embedding[part].to(dev), val.state[part].to(dev)).cpu()
    mc = val.monte_carlo_returns(v_all).numpy()
    q = np.concatenate(
        [
            critic.score(b.embedding.to(dev), b.state.to(dev), b.chunks.unsqueeze(1).to(dev))[:, 0]
            .cpu()
            .numpy()
            for b in (val.gather(p) for p in torch.arange(len(val)).split(batch))
        ]
    )
    success = np.asarray(success, dtype=bool)
    # V along each held-out episode at V_STEPS, while it is still running (its last frame: that of
    # the chunk at its first frame)
    pos = torch.full((val.embedding.shape[0],), -1, dtype=torch.int64)
    pos[val.rows] = torch.arange(len(val))
    by_step = {}
    for t in V_STEPS:
        keep = [
            i
            for i, s0 in enumerate(np.asarray(starts))
            if pos[s0] >= 0 and s0 + t <= int(val.last_rows[pos[s0]])
        ]
        if t == 0 or not keep:
            continue
        rows = torch.as_tensor([int(starts[i]) + t for i in keep])
        v_t = critic.value(val.embedding[rows].to(dev), val.state[rows].to(dev)).cpu().numpy()
        by_step[str(t)] = ranking(v_t, success[keep])
    start = ranking(v0, success)
    return {
        "episodes": int(len(success)),
        "success_rate": float(success.mean()) if len(success) else float("nan"),
        "v_start_auroc": start["auroc"],
        "v_start_auroc_interval": start["interval"],
        "v_auroc_by_step": by_step,
        "q_return_spearman": spearman(q, mc),
        "v_start_success_mean": float(v0[success].mean()) if success.any() else float("nan"),
        "v_start_failure_mean": float(v0[~success].mean()) if (~success).any() else float("nan"),
        "q_calibration": calibration(q, mc),
        "_v0": v0.tolist(),
        "_success": success.tolist(),
    }


def flat_scalars(ev: dict[str, Any]) -> dict[str, float]:
    """The scalar entries of :func:`heldout_diagnostics` as ``heldout/<name>`` for logging."""
    flat = {f"heldout/{k}": v for k, v in ev.items() if isinstance(v, float | int) and not k.startswith("_")}
    for k in ("mae", "pearson", "slope"):
        if k in ev.get("q_calibration", {}):
            flat[f"heldout/q_{k}"] = ev["q_calibration"][k]
    for t, r in ev.get("v_auroc_by_step", {}).items():
        flat[f"heldout/v_auroc_t{t}"] = r["auroc"]
    return flat


def fmt(value: Any, digits: int = 3) -> str:
    """A metric as text: ``n/a`` where it is not available (:func:`metric`)."""
    x = metric(value)
    return "n/a" if x is None else f"{x:.{digits}f}"


def interval_bounds(interval: Any) -> tuple[float, float] | None:
    """``(lo, hi)`` of an interval read from ``eval.json``; ``None`` where there is none (``null``,
    missing, or not two numbers)."""
    if not isinstance(interval, list | tuple) or len(interval) != 2 or None in map(metric, interval):
        return None
    return float(interval[0]), float(interval[1])


def fmt_interval(interval: Any) -> str:
    """``" [lo, hi]"`` of an interval read from ``eval.json``, or nothing where there is none."""
    bounds = interval_bounds(interval)
    return "" if bounds is None else f" [{bounds[0]:.2f}, {bounds[1]:.2f}]"


def summary_line(ev: dict[str, Any], plot: Path | None) -> str:
    """One line for the console: held-out AUROC (with its 95% interval) and Q calibration."""
    if "v_start_auroc" not in ev:
        return f"deas-vla: {ev.get('note', '')}"
    cal = ev.get("q_calibration") or {}
    return (
        f"deas-vla: held-out {ev['episodes']} episodes: V(s0) AUROC {fmt(ev['v_start_auroc'])}"
        f"{fmt_interval(ev.get('v_start_auroc_interval'))}, "
        f"Q MAE {fmt(cal.get('mae'))}, Pearson {fmt(cal.get('pearson'))}" + (f"; plot {plot}" if plot else "")
    )


def plot_diagnostics(ev: dict[str, Any], path: Path) -> Path | None:
    """Reliability diagram of Q and V(s_0) by episode outcome; ``None`` without matplotlib or held-out data."""
    if "q_calibration" not in ev:
        return None
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    bins = ev["q_calibration"].get("bins", [])
    if bins:
        x, y = [b["predicted"] for b in bins], [b["actual"] for b in bins]
        lo, hi = min(x + y), max(x + y)
        ax1.plot([lo, hi], [lo, hi], "k--", lw=1, label="calibrated")
        ax1.plot(x, y, "o-", label="critic")
    ax1.set(xlabel="predicted Q (min over heads)", ylabel="realised return", title="Q calibration (held out)")
    ax1.legend()
    v0, s = np.asarray(ev["_v0"]), np.asarray(ev["_success"], dtype=bool)
    if len(v0):
        ax2.hist([v0[s], v0[~s]], bins=20, label=["successful", "failed"], color=["tab:green", "tab:red"])
    auc = metric(ev["v_start_auroc"])
    title = "V at episode start" + ("" if auc is None else f", AUROC {auc:.3f}")
    ax2.set(xlabel="V(s_0)", ylabel="episodes", title=title)
    ax2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
