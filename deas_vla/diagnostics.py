"""Held-out diagnostics of a trained critic and their plot (``eval.json``, ``diagnostics.png``).

Does V at an episode's start rank successful episodes above failed ones (AUROC), and does Q match
the realised dual-discounted returns of the recorded chunks (calibration)? The metrics themselves
are the pure functions of :mod:`deas_vla.metrics`.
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


@torch.no_grad()
def heldout_diagnostics(
    critic: Critic, val: ChunkIndex | None, starts: np.ndarray, success: np.ndarray, batch: int = 4096
) -> dict[str, Any]:
    """AUROC of V(s_0) for episode success and Q calibration on the held-out episodes.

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
    return {
        "episodes": int(len(success)),
        "success_rate": float(success.mean()) if len(success) else float("nan"),
        "v_start_auroc": auroc(v0, success),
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
    return flat


def summary_line(ev: dict[str, Any], plot: Path | None) -> str:
    """One line for the console: held-out AUROC and Q calibration."""
    if "v_start_auroc" not in ev:
        return f"deas-vla: {ev.get('note', '')}"
    cal = ev["q_calibration"]

    def fmt(x: Any) -> str:
        return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"

    return (
        f"deas-vla: held-out {ev['episodes']} episodes: V(s0) AUROC {fmt(ev['v_start_auroc'])}, "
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
    auc = ev["v_start_auroc"]
    title = "V at episode start" + ("" if math.isnan(auc) else f", AUROC {auc:.3f}")
    ax2.set(xlabel="V(s_0)", ylabel="episodes", title=title)
    ax2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
