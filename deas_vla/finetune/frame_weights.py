"""The weight of every frame of ``deas-vla finetune``: scores matched to their dataset, experts' weight, the
episode-tail mask, and the sampling distribution built from them.

:func:`frame_weights` returns a :class:`FrameWeights`: the weights as the user set them (for
``weights.json`` and the logs) and the same weights scaled by a power of two (for the sampling CDF
and the loss), so huge weights (``1e306``) neither overflow the cumulative sum nor change a draw.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from deas_vla.errors import DeasError
from deas_vla.finetune.config import FinetuneConfig
from deas_vla.finetune.data import dataset_index, episode_tail_mask
from deas_vla.weights import (
    DEFAULT_MAX_WEIGHT,
    advantage_filtered_weights,
    awr_weights,
    effective_sample_size,
    weight_stats,
)


@dataclass
class FrameWeights:
    """The frames' weights, rows in the order of the mixed datasets (``N`` frames in all).

    ``weights (N,)`` float64 as configured (0 outside the episode-tail mask); ``drawable (N,)``
    bool, the frames LeRobot's ``EpisodeAwareSampler`` draws; ``cdf (N,)`` float64, the cumulative
    sum of the sampling probabilities (the weights for ``weighting="sample"``, the mask for
    ``"loss"``); ``loss (N,)`` float32 weights of the loss (scaled by the same power of two);
    ``stats`` what ``weights.json`` records; ``notes`` one entry per dataset.
    """

    weights: np.ndarray
    drawable: np.ndarray
    cdf: torch.Tensor
    loss: torch.Tensor
    stats: dict[str, Any]
    notes: list[dict[str, Any]]


def frame_weights(cfg: FinetuneConfig, datasets: list[Any], drop_last: int) -> FrameWeights:
    """Every frame's weight under ``cfg`` (``drop_last``: the policy's ``drop_n_last_frames``).

    Refuses all-zero weights and a sampling distribution whose sum is not a positive finite number.
    """
    per_dataset, notes = dataset_weights(cfg, datasets)
    masks = [episode_tail_mask(ds, drop_last) for ds in datasets]
    weights = np.concatenate([w * m for w, m in zip(per_dataset, masks, strict=True)])
    drawable = np.concatenate(masks)
    if not (weights > 0).any():
        raise DeasError(
            f"every frame has weight 0 under --mode {cfg.mode} (datasets {cfg.dataset}, "
            f"--expert-weight {cfg.expert_weight}): nothing to train on"
        )
    scaled = scale_to_unit(weights)
    ends = np.cumsum([len(m) for m in masks])
    pieces = np.split(scaled, ends[:-1]) if cfg.weighting == "sample" else [m.astype(np.float64) for m in masks]
    sample_p = batch_mass(cfg, pieces, notes)
    cdf = np.cumsum(sample_p)
    if not (np.isfinite(cdf[-1]) and cdf[-1] > 0):
        raise DeasError(
            f"the frames' weights sum to {cdf[-1]} under --mode {cfg.mode} (datasets {cfg.dataset}, "
            f"--expert-weight {cfg.expert_weight}): cannot sample by them"
        )
    stats = {
        **weight_stats(weights[drawable]),
        "frames": int(len(weights)),
        "drawn_frames": int(drawable.sum()),
    }
    if cfg.dataset_share:  # the shares change how often each frame is drawn: the ESS is of that
        effective = sample_p * (scaled if cfg.weighting == "loss" else 1.0)
        ess = effective_sample_size(effective[drawable])
        stats.update(ess=ess, ess_fraction=ess / max(int(drawable.sum()), 1))
    return FrameWeights(
        weights=weights,
        drawable=drawable,
        cdf=torch.from_numpy(cdf),
        loss=torch.from_numpy(scaled).float(),
        stats=stats,
        notes=notes,
    )


def batch_mass(cfg: FinetuneConfig, drawn: list[np.ndarray], notes: list[dict[str, Any]]) -> np.ndarray:
    """The sampling mass of every frame, ``(N,)``, from each dataset's ``(N_k,)`` draw weights (at
    most 1 each): as they are, or rescaled so dataset ``k`` gets ``--dataset-share`` ``s_k / sum(s)`` of it. Each
    dataset's resulting share is added to its entry of ``notes`` (``batch_share``)."""
    totals = np.array([float(d.sum()) for d in drawn])
    if cfg.dataset_share:
        shares = np.asarray(cfg.dataset_share, dtype=np.float64) / float(np.sum(cfg.dataset_share))
        for k, (share, total) in enumerate(zip(shares, totals, strict=True)):
            if share > 0 and not total > 0:
                raise DeasError(
                    f"--dataset-share gives --dataset {cfg.dataset[k]} {share:.0%} of each batch, but none of "
                    f"its frames can be drawn under --mode {cfg.mode}"
                )
        scale = np.divide(shares, totals, out=np.zeros_like(shares), where=totals > 0)
        drawn = [d * c for d, c in zip(drawn, scale, strict=True)]
        totals = totals * scale
    for note, total in zip(notes, totals, strict=True):
        note["batch_share"] = float(total / totals.sum()) if totals.sum() > 0 else 0.0
    mass = np.concatenate(drawn)
    return scale_to_unit(mass) if cfg.dataset_share else mass


def scale_to_unit(weights: np.ndarray) -> np.ndarray:
    """``weights (N,)`` >= 0, finite, times the power of two that puts the largest in [0.5, 1).

    The sum of the result is below ``N`` whatever the weights' size, and scaling by a power of two
    is exact, so sampling by the result draws exactly what sampling by ``weights`` would.
    """
    top = float(np.max(weights))
    if not np.isfinite(top):
        raise DeasError(f"a frame weight is {top}: weights must be finite")
    if top <= 0:
        return weights.astype(np.float64)
    _, exponent = np.frexp(top)
    return np.ldexp(weights.astype(np.float64), -int(exponent))


def dataset_weights(
    cfg: FinetuneConfig, datasets: list[Any]
) -> tuple[list[np.ndarray], list[dict[str, Any]]]:
    """Per dataset, ``(N_k,)`` float64 weights (scores matched to their dataset; experts ``expert_weight``)."""
    from deas_vla.data.load import load_rollouts
    from deas_vla.score import critic_fingerprint, dataset_fingerprint, read_scores, scores_mismatch

    scores = [read_scores(p) for p in cfg.scores]
    critic_fp = None
    if cfg.critic is not None:
        from deas_vla.critic import Critic

        critic_fp = critic_fingerprint(cfg.critic, Critic.from_pretrained(cfg.critic))
    indexes = [dataset_index(ds) for ds in datasets]
    fingerprints: dict[tuple[int, str], dict] = {}

    def fingerprint_of(k: int, action_key: str) -> dict:
        if (k, action_key) not in fingerprints:
            r = load_rollouts(
                cfg.dataset[k],
                action_key=action_key,
                state_key=None,
                reward_key=None,
                success_key=None,
                done_key=None,
            )
            fingerprints[(k, action_key)] = dataset_fingerprint(r, indexes[k])
        return fingerprints[(k, action_key)]

    def describe(fp: dict) -> str:
        return f"{fp.get('source')} ({fp.get('num_frames')} frames, index {fp.get('index_min')}..{fp.get('index_max')})"

    assigned: dict[int, Any] = {}
    for s in scores:
        want = s.meta.get("dataset") or {}
        if critic_fp is not None:
            have = (s.meta.get("critic") or {}).get("weights_hash")
            if have != critic_fp["weights_hash"]:
                raise DeasError(
                    f"--scores {s.path} was written by the critic {(s.meta.get('critic') or {}).get('path')}, "
                    f"not by --critic {cfg.critic} (weights hash {have} vs {critic_fp['weights_hash']})"
                )
        keys = ("num_frames", "num_episodes", "index_hash", "action_hash", "index_min", "index_max")
        match = [
            k
            for k in range(len(datasets))
            if all(fingerprint_of(k, want.get("action_key", "action")).get(x) == want.get(x) for x in keys)
        ]
        if not match:
            near = fingerprint_of(0, want.get("action_key", "action"))
            raise DeasError(
                f"--scores {s.path} belongs to another dataset: it was written for {describe(want)}, "
                f"--dataset {cfg.dataset[0]} is {describe(near)}"
                + (f" (and {len(datasets) - 1} more, none matching)" if len(datasets) > 1 else "")
            )
        k = next((m for m in match if m not in assigned), None)
        if k is None:
            raise DeasError(f"--scores {s.path}: its dataset {cfg.dataset[match[0]]} already has scores")
        if s.num_frames != len(datasets[k]):
            raise DeasError(
                f"--scores {s.path} has {s.num_frames} rows, --dataset {cfg.dataset[k]} has {len(datasets[k])} frames"
            )
        stale = scores_mismatch(s, cfg.dataset[k], indexes[k])
        if stale:
            raise DeasError(
                f"--scores {s.path} no longer matches --dataset {cfg.dataset[k]}: {stale}; score it again with "
                "`deas-vla score`"
            )
        assigned[k] = s

    weights, notes = [], []
    for k, ds in enumerate(datasets):
        s = assigned.get(k)
        if s is None:
            w = np.full(len(ds), float(cfg.expert_weight))
            notes.append({"dataset": cfg.dataset[k], "scores": None, "weight": float(cfg.expert_weight)})
        else:
            w = _aligned(scored_weights(cfg, s), s, indexes[k], cfg.dataset[k])
            notes.append({"dataset": cfg.dataset[k], "scores": str(s.path), "mode": cfg.mode})
        weights.append(w)
    return weights, notes


def scored_weights(cfg: FinetuneConfig, s: Any) -> np.ndarray:
    """The ``cfg.mode`` weights of a scores file (recomputed when ``beta`` / ``max_weight`` / ``positive_fraction`` are set)."""
    what = f"{s.path}: column 'advantage'"
    adv = np.asarray(s.columns["advantage"], dtype=np.float64)
    bad = ~np.isfinite(adv)
    if bad.any():
        raise DeasError(
            f"{what} has {int(bad.sum())} NaN/inf value(s) (first at index {int(s.columns['index'][bad][0])})"
        )
    if cfg.mode == "awr" and (cfg.beta is not None or cfg.max_weight is not None):
        beta = cfg.beta if cfg.beta is not None else s.meta.get("beta")
        return awr_weights(adv, beta, cfg.max_weight or s.meta.get("max_weight", DEFAULT_MAX_WEIGHT), what)
    if cfg.mode == "advantage-filtered" and cfg.positive_fraction is not None:
        return advantage_filtered_weights(adv, cfg.positive_fraction, what)
    if cfg.mode == "filtered":
        succ = s.columns.get("success")
        if succ is None or any(x is None for x in succ[:1]) or np.asarray(succ).dtype == object:
            raise DeasError(
                f"--mode filtered needs success labels: {s.path} has none (its dataset "
                f"{(s.meta.get('dataset') or {}).get('source')} records no success); use --mode awr or advantage-filtered"
            )
    column = f"weight_{cfg.mode.replace('-', '_')}"
    if column not in s.columns:
        raise DeasError(f"{s.path}: no column {column!r} for --mode {cfg.mode}")
    w = np.asarray(s.columns[column], dtype=np.float64)
    bad = ~np.isfinite(w) | (w < 0)
    if bad.any():
        raise DeasError(f"{s.path}: column {column!r} has {int(bad.sum())} negative or non-finite weight(s)")
    return w


def _aligned(w: np.ndarray, s: Any, ds_index: np.ndarray, name: str) -> np.ndarray:
    """Weights ``w`` keyed by the scores' ``index``, in the order of the dataset's frames."""
    sidx = np.asarray(s.columns["index"], dtype=np.int64)
    order = np.argsort(sidx, kind="stable")
    pos = np.clip(np.searchsorted(sidx[order], ds_index), 0, len(sidx) - 1)
    if not np.array_equal(sidx[order][pos], ds_index):
        raise DeasError(
            f"--scores {s.path} (index {sidx.min()}..{sidx.max()}) does not cover the frames of --dataset {name} "
            f"(index {ds_index.min()}..{ds_index.max()})"
        )
    return w[order][pos]
