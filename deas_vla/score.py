"""``deas-vla score``: the critic's view of every frame of a dataset, as advantages and BC weights.

For every frame ``t`` of ``--dataset``, :func:`score_dataset` writes one row of
``<output>/scores.parquet``, keyed by ``index`` / ``episode_index`` / ``frame_index``:

* ``q``: min-over-heads Q of the recorded chunk ``a_{t:t+H}``, padded past the episode end as in
  training (the actions repeat the last one: :class:`deas_vla.data.chunks.ChunkIndex`);
* ``v``: ``V(s_t)``; ``advantage``: ``q - v``;
* ``success``: whether the frame's episode succeeded (null when the data says nothing);
* ``weight_<mode>`` for every mode of :mod:`deas_vla.weights` (``weight_filtered`` only with
  success labels) and ``advantage_positive`` (the top ``--positive-fraction`` of advantages).

The embeddings come exactly as in training, from the critic's fingerprint: a dataset column, a
``state:`` encoder (rebuilt from the dataset's keys), or ``--embeddings`` (a cache from
``deas-vla embed``, refused when its encoder differs from the critic's). ``--format lerobot-rabc``
also writes ``sarm_progress.parquet`` (``index``, ``episode_index``, ``progress_sparse`` = V
rescaled to [0, 1] over the dataset), the file LeRobot's RA-BC sample weighting reads
(``lerobot-train --sample_weighting.type=rabc
--sample_weighting.progress_path=<output>/sarm_progress.parquet``).

Both parquet files carry, in their schema metadata, the critic's fingerprint and the dataset's:
the frames and actions, the keys read, and hashes of everything the scores depend on (reward /
success / done labels, the state values, the embedding's column, state keys or the cache's
inputs), and ``scores.json`` lists every file written with its hash. So ``deas-vla finetune``
refuses scores of another critic, of another dataset, or of a dataset relabelled or re-observed
since (:func:`scores_mismatch`). The output folder is written whole beside ``--output`` and renamed
into place, replacing a previous ``score`` output as a whole (no stale ``sarm_progress.parquet``);
a folder inside a dataset, or one holding other files, is refused.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from deas_vla.config import Command, option, save_config
from deas_vla.data.keys import DEFAULT_ACTION_KEY, DEFAULT_STATE_KEY
from deas_vla.data.options import DatasetOptions
from deas_vla.errors import DeasError
from deas_vla.weights import (
    DEFAULT_MAX_WEIGHT,
    DEFAULT_POSITIVE_FRACTION,
    advantage_positive,
    awr_weights,
    bc_weights,
    default_beta,
    weight_stats,
)

SCORES_FILE = "scores.parquet"
RABC_FILE = "sarm_progress.parquet"
META_FILE = "scores.json"
CONFIG_FILE = "score_config.json"
METADATA_KEY = b"deas_vla.scores"
FORMATS = ("deas", "lerobot-rabc")
SCORES_VERSION = 2
OUTPUT_FILES = (SCORES_FILE, RABC_FILE, META_FILE, CONFIG_FILE)


@dataclass
class ScoreConfig(DatasetOptions):
    """Every knob of ``deas-vla score`` (the dataset key flags default to the critic's own keys)."""

    critic: str = option("", help="critic folder from `deas-vla train-critic`", required=True)
    embeddings: str | None = option(
        None, help="embedding cache from `deas-vla embed` (when the critic was trained on one)"
    )
    output: str = option("scores", help="output folder (scores.parquet, scores.json, score_config.json)")
    format: str = option(
        "deas", help="also write LeRobot's RA-BC progress file (lerobot-rabc)", choices=FORMATS
    )
    beta: float | None = option(None, help="AWR temperature (default: the std of the advantages)")
    max_weight: float = option(DEFAULT_MAX_WEIGHT, help="AWR weight cap before normalising to mean 1")
    positive_fraction: float = option(
        DEFAULT_POSITIVE_FRACTION, help="fraction of frames labelled advantage-positive, in (0, 1]"
    )
    batch_size: int = option(4096, help="frames per critic call")
    device: str = option("cpu", help="device of the critic (cpu, cuda, ...)")
    progress: bool = option(True, help="show a progress bar")

    def validate(self) -> None:
        if not self.dataset:
            raise DeasError("--dataset is required")
        if not self.critic:
            raise DeasError("--critic is required")
        if self.beta is not None and not (math.isfinite(self.beta) and self.beta > 0):
            raise DeasError(f"--beta must be > 0, got {self.beta}")
        if not (math.isfinite(self.max_weight) and self.max_weight > 0):
            raise DeasError(f"--max-weight must be > 0, got {self.max_weight}")
        if not (math.isfinite(self.positive_fraction) and 0 < self.positive_fraction <= 1):
            raise DeasError(f"--positive-fraction must be in (0, 1], got {self.positive_fraction}")
        if self.batch_size < 1:
            raise DeasError(f"--batch-size must be >= 1, got {self.batch_size}")
        if self.format not in FORMATS:
            raise DeasError(f"--format must be one of {list(FORMATS)}, got {self.format!r}")


# ---- fingerprints -----------------------------------------------------------------------------------
def critic_fingerprint(critic_dir: str | Path, critic: Any) -> dict[str, Any]:
    """What identifies a critic: the hash of its weights file, its embedding and horizon (``path`` informational)."""
    from deas_vla.critic import WEIGHTS_NAME
    from deas_vla.fingerprint import file_digest

    path = Path(critic_dir)
    weights = path / WEIGHTS_NAME
    return {
        "path": str(path.resolve()) if path.exists() else str(critic_dir),
        "weights_hash": file_digest(weights) if weights.is_file() else None,
        "horizon": int(critic.config.horizon),
        "embedding": critic.config.embedding_fingerprint,
    }


def _digest(values: np.ndarray | None) -> str | None:
    from deas_vla.fingerprint import array_digest

    return None if values is None else array_digest(values)


def dataset_fingerprint(
    rollouts: Any,
    index: np.ndarray,
    keys: dict[str, str | None] | None = None,
    embedding: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """What identifies the frames scores belong to and everything the scores depend on.

    :func:`deas_vla.fingerprint.dataset_fingerprint` (counts, (episode, frame) index, actions)
    plus the global ``index`` range (``(T,)`` ``index``), ``keys`` (the key flags ``rollouts`` was
    read with: action, state, reward, success, done; default the LeRobot defaults), ``labels``
    (hashes of the reward / success / done columns and per-episode success) and ``inputs`` (the
    hash of the ``(T, P)`` state and ``embedding``, what the critic's embedding was made from:
    ``{"source": "column", "key", "hash"}``, ``{"source": "state", "keys", "hash"}``,
    ``{"source": "cache", "inputs"}`` or ``{"source": None}``).
    """
    from deas_vla.data.keys import (
        DEFAULT_DONE_KEY,
        DEFAULT_REWARD_KEY,
        DEFAULT_SUCCESS_KEY,
    )
    from deas_vla.fingerprint import dataset_fingerprint as frames_fingerprint

    if keys is None:
        keys = {
            "action": rollouts.keys.get("action", DEFAULT_ACTION_KEY),
            "state": rollouts.keys.get("state") or None,
            "reward": DEFAULT_REWARD_KEY,
            "success": DEFAULT_SUCCESS_KEY,
            "done": DEFAULT_DONE_KEY,
        }
    return frames_fingerprint(
        rollouts,
        index_min=int(index.min()),
        index_max=int(index.max()),
        keys=dict(keys),
        labels={
            "reward_hash": _digest(rollouts.reward),
            "success_hash": _digest(rollouts.success),
            "done_hash": _digest(rollouts.done),
            "episode_success_hash": _digest(rollouts.episode_success),
        },
        inputs={"state_hash": _digest(rollouts.state), "embedding": embedding or {"source": None}},
    )


# What a differing fingerprint entry means, for the message that refuses stale scores.
_CHANGED = {
    "format": "the dataset format",
    "num_episodes": "the episode count",
    "num_frames": "the frame count",
    "index_hash": "the (episode, frame) index",
    "index_min": "the global index range",
    "index_max": "the global index range",
    "action_hash": "the actions",
    "labels.reward_hash": "the rewards",
    "labels.success_hash": "the success labels",
    "labels.done_hash": "the done flags",
    "labels.episode_success_hash": "the per-episode success",
    "inputs.state_hash": "the state values",
    "inputs.embedding.hash": "the embedding the critic reads",
}


def scores_mismatch(scores: Scores, dataset: str | Path, index: np.ndarray) -> str | None:
    """``None`` when ``dataset`` (whose ``(T,)`` global ``index`` column is ``index``) still holds
    what ``scores`` were computed from, else what differs, in words.

    The dataset is read again with the keys the scores recorded, and every hash is compared: the
    frames and actions, the labels (a relabelled ``next.success`` differs) and the critic's inputs
    (state values, the embedding's column or state keys, or the embedding cache's inputs: camera
    frames, instructions). Scores written before these hashes existed (version 1) are refused
    with the command that writes them again.
    """
    from deas_vla.data.load import load_rollouts
    from deas_vla.fingerprint import dataset_mismatch

    want = scores.meta.get("dataset") or {}
    if scores.meta.get("version") != SCORES_VERSION or "keys" not in want:
        raise DeasError(
            f"--scores {scores.path}: written by an older deas-vla (scores version {scores.meta.get('version')}), "
            "whose fingerprint does not cover the success labels and the critic's inputs; score the dataset "
            f"again: {_rescore_hint(scores.path)}"
        )
    keys, emb = want["keys"], dict(want.get("inputs", {}).get("embedding") or {"source": None})
    try:
        r = load_rollouts(
            dataset,
            action_key=keys.get("action") or DEFAULT_ACTION_KEY,
            state_key=keys.get("state"),
            embedding_key=emb.get("key") if emb.get("source") == "column" else None,
            reward_key=keys.get("reward"),
            success_key=keys.get("success"),
            done_key=keys.get("done"),
        )
    except DeasError as exc:
        return f"it cannot be read with the keys the scores were computed with ({exc})"
    if r.num_frames != len(index):
        return f"{r.num_frames} frames, the scores' dataset had {want.get('num_frames')}"
    actual_emb = dict(emb)
    if emb.get("source") == "column":
        actual_emb["hash"] = _digest(r.embedding)
    elif emb.get("source") == "state":
        try:
            keyed = load_rollouts(
                dataset,
                action_key=keys.get("action") or DEFAULT_ACTION_KEY,
                state_key=",".join(emb.get("keys") or []),
                reward_key=None,
                success_key=None,
                done_key=None,
            )
        except DeasError as exc:
            return f"the critic's state-encoder keys cannot be read ({exc})"
        actual_emb["hash"] = _digest(keyed.state)
    diff = dataset_mismatch(want, dataset_fingerprint(r, index, keys, actual_emb))
    if diff is None and emb.get("source") == "cache":
        from deas_vla.embeddings.cache import inputs_mismatch

        diff = inputs_mismatch(emb.get("inputs") or {}, r)
        if diff:
            return f"the embedding cache's inputs changed since scoring: {diff}"
    if diff is None:
        return None
    changed = sorted({_CHANGED.get(part.split(":")[0], part.split(":")[0]) for part in diff.split("; ")})
    return f"{', '.join(changed)} differ ({diff})"


def _rescore_hint(path: Path) -> str:
    """The ``deas-vla score`` command that wrote ``path`` (from its ``score_config.json``), to rerun."""
    cfg_file = Path(path).parent / CONFIG_FILE
    try:
        c = json.loads(cfg_file.read_text())
        flags = " ".join(
            f"--{k} {c[k]}" for k in ("dataset", "critic", "embeddings", "output", "format") if c.get(k)
        )
        return f"deas-vla score {flags}"
    except (OSError, ValueError, TypeError, AttributeError):
        return f"deas-vla score --dataset <dataset> --critic <critic> --output {Path(path).parent}"


# ---- embeddings as in training ----------------------------------------------------------------------
def _embedding(cfg: ScoreConfig, critic: Any, rollouts: Any) -> tuple[np.ndarray, dict[str, Any]]:
    """``(embedding (T, D) float32, what it was made from)`` (the ``embedding`` record of
    :func:`dataset_fingerprint`)."""
    from deas_vla.fingerprint import check_fingerprint, describe_encoder

    fp = critic.config.embedding_fingerprint
    t = rollouts.num_frames
    if cfg.embeddings:
        from deas_vla.embeddings.cache import load_embedding_cache

        emb, cache_fp = load_embedding_cache(cfg.embeddings, rollouts)
        if fp is None:
            raise DeasError(
                f"--embeddings {cfg.embeddings}: the critic {cfg.critic} takes no embedding; drop --embeddings"
            )
        check_fingerprint(
            fp,
            cache_fp,
            f"--embeddings {cfg.embeddings} holds {describe_encoder(cache_fp)}, the critic {cfg.critic} was "
            f"trained on {describe_encoder(fp)}",
            hint="embed the dataset with the critic's encoder",
        )
        from deas_vla.embeddings.cache import cache_dataset

        return np.asarray(emb, dtype=np.float32), {
            "source": "cache",
            "inputs": cache_dataset(cfg.embeddings)["inputs"],
        }
    if fp is None:
        if cfg.embedding_key:
            raise DeasError(
                f"--embedding-key {cfg.embedding_key}: the critic {cfg.critic} takes no embedding; drop it"
            )
        return np.zeros((t, 0), dtype=np.float32), {"source": None}
    source = fp.get("source")
    if source == "column":
        key = fp.get("key")
        if cfg.embedding_key and cfg.embedding_key != key:
            raise DeasError(
                f"--embedding-key {cfg.embedding_key}: the critic {cfg.critic} was trained on the column {key!r}"
            )
        if rollouts.embedding is None:
            raise DeasError(f"{cfg.dataset}: no embedding column {key!r} (the critic {cfg.critic} needs it)")
        emb = rollouts.embedding
        check_fingerprint(
            fp,
            {"source": "column", "key": key, "dim": int(emb.shape[1])},
            f"{cfg.dataset}: column {key!r} is not what the critic {cfg.critic} was trained on",
        )
        return np.asarray(emb, dtype=np.float32), {"source": "column", "key": key, "hash": _digest(emb)}
    if source == "state":
        from deas_vla.data.load import load_rollouts
        from deas_vla.embeddings.factory import encoder_from_fingerprint
        from deas_vla.embeddings.state import StateEncoder

        encoder_from_fingerprint(fp)  # refuses a fingerprint it cannot rebuild exactly
        actual = StateEncoder.from_dataset(fp["keys"], cfg.dataset).fingerprint
        check_fingerprint(
            fp, actual, f"{cfg.dataset}: state keys {fp['keys']} differ from the critic {cfg.critic}'s"
        )
        keyed = load_rollouts(
            cfg.dataset,
            action_key=rollouts.keys.get("action", DEFAULT_ACTION_KEY),
            state_key=",".join(fp["keys"]),
            reward_key=None,
            success_key=None,
            done_key=None,
        )
        return np.asarray(keyed.state, dtype=np.float32), {
            "source": "state",
            "keys": list(fp["keys"]),
            "hash": _digest(keyed.state),
        }
    raise DeasError(
        f"the critic {cfg.critic} was trained on {describe_encoder(fp)} embeddings: pass --embeddings <cache> written "
        "by `deas-vla embed` with the same encoder on this dataset"
    )


# ---- scoring --------------------------------------------------------------------------------------
def _load_rollouts(cfg: ScoreConfig, critic: Any):
    """The dataset with the critic's own state / action / embedding keys unless the flags say otherwise."""
    from deas_vla.data.load import load_rollouts

    c = critic.config
    fp = c.embedding_fingerprint or {}
    action_key = c.action_key if cfg.action_key == DEFAULT_ACTION_KEY else cfg.action_key
    state_key = c.state_key if cfg.state_key == DEFAULT_STATE_KEY else cfg.state_key
    embedding_key = cfg.embedding_key or (fp.get("key") if fp.get("source") == "column" else None)
    kw = dict(
        action_key=action_key,
        state_key=state_key,
        embedding_key=embedding_key,
        reward_key=cfg.reward_key,
        success_key=cfg.success_key,
        done_key=cfg.done_key,
    )
    try:
        rollouts = load_rollouts(cfg.dataset, **kw, extra_keys=(*cfg.extra_key, "index"))
        index = rollouts.extra.pop("index").astype(np.int64).reshape(-1)
    except DeasError:
        rollouts = load_rollouts(cfg.dataset, **kw, extra_keys=tuple(cfg.extra_key))
        index = np.arange(rollouts.num_frames, dtype=np.int64)  # HDF5: rows are the index
    for name, dim, want in (
        ("action", rollouts.action_dim, c.action_dim),
        ("state", rollouts.state_dim, c.state_dim),
    ):
        if dim != want:
            key = kw[f"{name}_key"]
            raise DeasError(
                f"{cfg.dataset}: {name} key {key!r} has {dim} dims, the critic {cfg.critic} expects {want}"
            )
    keys = {
        "action": action_key,
        "state": state_key or None,
        "reward": cfg.reward_key,
        "success": cfg.success_key,
        "done": cfg.done_key,
    }
    return rollouts, index, keys


def compute_scores(critic: Any, rollouts: Any, embedding: np.ndarray, batch_size: int = 4096, progress=False):
    """``(q, v)`` float64 ``(T,)`` for every frame: Q of the recorded chunk (padded as in training) and V."""
    from tqdm.auto import tqdm

    from deas_vla.data.chunks import ChunkIndex

    h = int(critic.config.horizon)
    t = rollouts.num_frames
    nonempty = np.flatnonzero(rollouts.episode_lengths > 0)
    index = ChunkIndex(
        embedding=torch.from_numpy(np.require(embedding, np.float32, ["C", "W"])),
        state=torch.from_numpy(np.require(rollouts.state, np.float32, ["C", "W"])),
        action=torch.from_numpy(np.require(rollouts.action, np.float32, ["C", "W"])),
        reward=np.zeros(t, dtype=np.float32),
        episode_starts=rollouts.episode_starts,
        episode_lengths=rollouts.episode_lengths,
        terminal=np.ones(rollouts.num_episodes, dtype=bool),  # every frame starts a chunk
        episodes=nonempty,
        horizon=h,
        gamma1=1.0,
        gamma2=1.0,
    )
    q = np.empty(t, dtype=np.float64)
    v = np.empty(t, dtype=np.float64)
    rows = index.rows.numpy()
    positions = torch.arange(len(index))
    bar = tqdm(total=len(index), desc="score", unit="frame", disable=not progress, dynamic_ncols=True)
    critic.eval()
    for part in positions.split(batch_size):
        b = index.gather(part)
        r = rows[part.numpy()]
        q[r] = critic.score(b.embedding, b.state, b.chunks[:, None])[:, 0].double().cpu().numpy()
        v[r] = critic.value(b.embedding, b.state).double().cpu().numpy()
        bar.update(len(part))
    bar.close()
    return q, v


def score_table(
    rollouts: Any,
    index: np.ndarray,
    q: np.ndarray,
    v: np.ndarray,
    beta: float | None = None,
    max_weight: float = DEFAULT_MAX_WEIGHT,
    positive_fraction: float = DEFAULT_POSITIVE_FRACTION,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The columns of ``scores.parquet`` and a summary, from per-frame ``q`` and ``v``."""
    from deas_vla.data.rewards import frame_success

    adv = q - v
    what = f"{rollouts.source}: advantages"
    beta_used = float(beta) if beta is not None else default_beta(adv, what)
    succ = frame_success(rollouts)
    episode_ids = rollouts.episode_ids()
    columns: dict[str, np.ndarray] = {
        "index": index.astype(np.int64),
        "episode_index": np.repeat(rollouts.episode_index.astype(np.int64), rollouts.episode_lengths),
        "frame_index": (
            rollouts.frame_index.astype(np.int64)
            if rollouts.frame_index is not None
            else np.arange(rollouts.num_frames) - np.repeat(rollouts.episode_starts, rollouts.episode_lengths)
        ),
        "q": q,
        "v": v,
        "advantage": adv,
    }
    # None: the data says nothing about success (a null column)
    columns["success"] = None if succ is None else rollouts.episode_any(succ)[episode_ids]
    columns["advantage_positive"] = advantage_positive(adv, positive_fraction, what)
    columns["weight_bc"] = bc_weights(len(adv))
    columns["weight_awr"] = awr_weights(adv, beta_used, max_weight, what)
    columns["weight_advantage_filtered"] = columns["advantage_positive"].astype(np.float64)
    if succ is not None:
        columns["weight_filtered"] = columns["success"].astype(np.float64)
    summary = {
        "frames": int(len(adv)),
        "episodes": int(rollouts.num_episodes),
        "advantage": {
            "mean": float(adv.mean()),
            "std": float(adv.std()),
            "min": float(adv.min()),
            "max": float(adv.max()),
        },
        "beta": beta_used,
        "max_weight": float(max_weight),
        "positive_fraction": float(positive_fraction),
        "success_labels": succ is not None,
        "success_rate": None if succ is None else float(rollouts.episode_any(succ).mean()),
        "weights": {
            k[len("weight_") :]: weight_stats(c) for k, c in columns.items() if k.startswith("weight_")
        },
    }
    return columns, summary


def _write_parquet(
    columns: dict[str, np.ndarray], path: Path, metadata: dict[str, Any] | None = None
) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from deas_vla.checkpoint import atomic_write_bytes, json_dumps

    n = len(next(iter(columns.values())))
    table = pa.table({k: pa.nulls(n, pa.bool_()) if v is None else pa.array(v) for k, v in columns.items()})
    if metadata is not None:
        table = table.replace_schema_metadata({METADATA_KEY: json_dumps(metadata).encode()})
    buf = io.BytesIO()
    pq.write_table(table, buf)
    atomic_write_bytes(buf.getvalue(), path)


def rabc_progress(v: np.ndarray) -> np.ndarray:
    """V rescaled to [0, 1] over the dataset: progress = (v - min v) / (max v - min v) (0 if V is constant)."""
    lo, hi = float(np.min(v)), float(np.max(v))
    return (v - lo) / (hi - lo) if hi > lo else np.zeros_like(v, dtype=np.float64)


def _dataset_holding(path: Path) -> Path | None:
    """The LeRobot dataset folder (one with ``meta/info.json``) that ``path`` is or lies inside, if any."""
    for folder in (path, *path.parents):
        if (folder / "meta" / "info.json").is_file():
            return folder
    return None


def check_output(out: Path, dataset: str | Path) -> None:
    """Refuse an ``--output`` that is a file, lies inside a dataset, or holds files ``score`` did not write."""
    resolved = out.resolve()
    data = Path(dataset).resolve()
    inside = _dataset_holding(resolved)
    if inside is not None or resolved == data or (data.is_dir() and resolved.is_relative_to(data)):
        raise DeasError(
            f"--output {out}: lies inside the dataset {inside or data}; writing there would make it "
            "unreadable (LeRobot reads every parquet under data/): choose a folder outside it"
        )
    if out.exists() and not out.is_dir():
        raise DeasError(f"--output {out}: is a file, not a folder")
    if out.is_dir():
        other = sorted(p.name for p in out.iterdir() if p.name not in OUTPUT_FILES)
        if other:
            raise DeasError(
                f"--output {out}: holds files `deas-vla score` did not write ({', '.join(other[:5])}"
                f"{', ...' if len(other) > 5 else ''}); choose a new or empty folder"
            )


def score_dataset(cfg: ScoreConfig) -> Path:
    """Score every frame of ``cfg.dataset`` with ``cfg.critic``; returns the path of ``scores.parquet``.

    Writes ``<output>/scores.parquet`` (columns in the module docstring; its schema metadata
    holds the dataset's and critic's fingerprints), ``scores.json`` (the same fingerprints, weight
    statistics and the hash of every file written), ``score_config.json`` (this config) and, with
    ``format="lerobot-rabc"``, ``sarm_progress.parquet`` (with the same metadata). The files are
    written into a temporary folder beside ``output`` that replaces it once complete, so a failed
    run (a full disk) leaves ``output`` as it was and a rerun leaves no file of the previous one.
    Raises :class:`DeasError` on bad input (non-finite advantages, an embedding the critic was not
    trained on, out-of-range settings, an output inside a dataset or holding other files).
    """
    from deas_vla.checkpoint import atomic_write_json
    from deas_vla.critic import Critic
    from deas_vla.fingerprint import file_digest
    from deas_vla.staging import written_whole

    cfg.validate()
    out = Path(cfg.output)
    check_output(out, cfg.dataset)
    critic_dir = Path(cfg.critic)
    if not critic_dir.is_dir():
        raise DeasError(f"--critic {cfg.critic}: no such folder (train one with `deas-vla train-critic`)")
    critic = Critic.from_pretrained(critic_dir, device=cfg.device)
    rollouts, index, keys = _load_rollouts(cfg, critic)
    emb, emb_record = _embedding(cfg, critic, rollouts)
    q, v = compute_scores(critic, rollouts, emb, cfg.batch_size, cfg.progress)
    columns, summary = score_table(rollouts, index, q, v, cfg.beta, cfg.max_weight, cfg.positive_fraction)
    meta = {
        "version": SCORES_VERSION,
        "dataset": dataset_fingerprint(rollouts, index, keys, emb_record),
        "critic": critic_fingerprint(critic_dir, critic),
        **summary,
    }
    # a previous score output (check_output) is replaced as a whole
    with written_whole(out, "score", "the scores") as tmp:
        _write_parquet(columns, tmp / SCORES_FILE, meta)
        if cfg.format == "lerobot-rabc":
            _write_parquet(
                {
                    "index": columns["index"],
                    "episode_index": columns["episode_index"],
                    "frame_index": columns["frame_index"],
                    "progress_sparse": rabc_progress(v),
                },
                tmp / RABC_FILE,
                {"version": SCORES_VERSION, "dataset": meta["dataset"], "critic": meta["critic"]},
            )
        meta["files"] = {p.name: file_digest(p) for p in sorted(tmp.iterdir())}
        atomic_write_json(meta, tmp / META_FILE)
        save_config(cfg, tmp / CONFIG_FILE)
    return out / SCORES_FILE


# ---- reading scores back ------------------------------------------------------------------------------
@dataclass
class Scores:
    """A ``scores.parquet`` read back: its columns and the fingerprints it was written with."""

    path: Path
    columns: dict[str, np.ndarray]
    meta: dict[str, Any]

    @property
    def num_frames(self) -> int:
        return int(len(self.columns["index"]))


def read_scores(path: str | Path) -> Scores:
    """Read ``<folder>/scores.parquet`` (or the file itself), refusing a file that is not one."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    file = path / SCORES_FILE if path.is_dir() else path
    if not file.is_file():
        raise DeasError(f"--scores {path}: no {SCORES_FILE} (write one with `deas-vla score`)")
    try:
        table = pq.read_table(file)
    except (pa.ArrowException, OSError) as exc:
        raise DeasError(f"{file}: cannot read parquet ({str(exc).splitlines()[0]})") from exc
    raw = (table.schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        raise DeasError(f"{file}: not written by `deas-vla score` (no {METADATA_KEY.decode()} metadata)")
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise DeasError(f"{file}: damaged {METADATA_KEY.decode()} metadata ({exc})") from exc
    missing = [
        c for c in ("index", "episode_index", "frame_index", "advantage") if c not in table.column_names
    ]
    if missing:
        raise DeasError(f"{file}: missing column(s) {missing}")
    recorded = _recorded_files(file.parent / META_FILE) if file.name == SCORES_FILE else {}
    if SCORES_FILE in recorded:
        from deas_vla.fingerprint import file_digest

        if recorded[SCORES_FILE] != file_digest(file):
            raise DeasError(
                f"{file}: not the scores.parquet that {file.parent / META_FILE} records (the folder mixes "
                f"two `deas-vla score` runs); score again: {_rescore_hint(file)}"
            )
    columns = {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
    return Scores(file, columns, meta)


def _recorded_files(meta_file: Path) -> dict[str, str]:
    """``{file name: hash}`` that a ``scores.json`` lists (empty when there is none, or it is older)."""
    try:
        files = json.loads(meta_file.read_text()).get("files")
    except (OSError, ValueError, AttributeError):
        return {}
    return files if isinstance(files, dict) else {}


# ---- CLI ----------------------------------------------------------------------------------------
def run(cfg: ScoreConfig) -> int:
    path = score_dataset(cfg)
    s = json.loads((path.parent / META_FILE).read_text())
    a, w = s["advantage"], s["weights"]
    print(
        f"scored {s['frames']} frames of {s['episodes']} episodes: advantage mean {a['mean']:.4g} std {a['std']:.4g}; "
        f"awr ESS {w['awr']['ess_fraction']:.1%}, beta {s['beta']:.4g}"
    )
    print(
        f"scores written to {path}"
        + (f" and {path.parent / RABC_FILE}" if cfg.format == "lerobot-rabc" else "")
    )
    return 0


COMMANDS = [
    Command(
        "score",
        ScoreConfig,
        run,
        help="score every frame of a dataset with a critic (Q, V, advantage, BC weights)",
        description=__doc__,
    )
]
