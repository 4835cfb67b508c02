"""``deas-vla finetune``: weighted behaviour cloning of any LeRobot policy, from a checkpoint or from scratch.

:func:`finetune` trains a LeRobot ``PreTrainedPolicy`` with its own ``forward`` loss on batches
built the way ``lerobot-train`` builds them: ``LeRobotDataset`` with the policy's
``delta_timestamps`` (so pad masks such as ``action_is_pad`` come from LeRobot), the policy's own
pre/post processors, its optimiser and scheduler presets and gradient clipping, and the last
``drop_n_last_frames`` of every episode left out as LeRobot's ``EpisodeAwareSampler`` does.

* Starting point: ``policy`` (a checkpoint folder: ``config.json`` + ``model.safetensors`` + its
  processors, normalisation stats included) or ``policy_config`` (a LeRobot policy
  ``config.json`` with its ``type``, e.g. a saved ``DiffusionConfig``): a fresh policy with random
  weights whose features and normalisation stats come from the datasets.
* Data: several ``dataset`` folders are mixed (experts + rollouts). Each ``scores`` folder (from
  ``deas-vla score``) is matched to the dataset it was written for (same frames, index and
  actions; anything else is refused naming both); frames of a dataset without scores take
  ``expert_weight``.
* Weights (``mode``, see :mod:`deas_vla.weights`) act by weighted sampling of frames
  (``weighting="sample"``, any policy: a frame of weight 0 is never drawn) or, for policies whose
  ``forward`` takes ``reduction="none"`` (SmolVLA, pi0, pi05), in the loss (``weighting="loss"``:
  uniform frames, ``sum(w l) / sum(w)`` as ``lerobot-train`` weights RA-BC).
* Runs through accelerate (``accelerate launch -m deas_vla.cli finetune ...``), shows tqdm, logs
  TensorBoard scalars (loss, lr, grad norm, weight statistics, effective sample size), writes
  atomic safetensors checkpoints; ``resume`` continues from the newest one and ends with the
  same weights as a run never stopped (bit-identical on CPU: batches are a pure function of
  ``(seed, step)``, and the model, optimiser, scheduler and torch RNG states are restored).

The output folder holds the policy as LeRobot saves it (``config.json``, ``model.safetensors``,
``policy_preprocessor.json`` / ``policy_postprocessor.json`` and their stats), so
``PreTrainedPolicy.from_pretrained(out)`` + ``make_pre_post_processors(cfg,
pretrained_path=out)``, ``lerobot-eval --policy.path=out`` and ``ValueGuidedSampler`` load it as is;
plus ``finetune_config.json``, ``weights.json``, ``metrics.jsonl``, ``tensorboard/`` and
``checkpoints/``.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from deas_vla.checkpoint import (
    atomic_write_json,
    check_resume,
    load_checkpoint,
    load_latest,
    optimizer_from_tensors,
    optimizer_to_tensors,
    save_checkpoint,
    sweep_temporaries,
)
from deas_vla.config import Command, option, save_config, to_dict
from deas_vla.errors import DeasError, require
from deas_vla.scalars import ScalarLog
from deas_vla.weights import (
    DEFAULT_MAX_WEIGHT,
    MODES,
    advantage_filtered_weights,
    awr_weights,
    effective_sample_size,
    weight_stats,
)

WEIGHTINGS = ("sample", "loss")
CONFIG_FILE = "finetune_config.json"
WEIGHTS_FILE = "weights.json"
# (the frame cache never changes what a batch holds, so its settings may change on --resume too)
_RESUMABLE_CHANGES = {
    "steps",
    "resume",
    "progress",
    "save_every",
    "log_every",
    "output",
    "num_workers",
    "cache_frames",
    "camera_cache_mb",
}
# fields holding paths: compared resolved on --resume
_PATH_FIELDS = ("policy", "policy_config", "dataset", "scores", "critic")


@dataclass
class FinetuneConfig:
    """Every knob of ``deas-vla finetune`` (stable Python API: ``finetune(FinetuneConfig(...))``)."""

    dataset: list[str] = option(
        [], help="LeRobot dataset folder (repeatable: experts and rollouts are mixed)", required=True
    )
    policy: str | None = option(None, help="LeRobot policy checkpoint folder to fine-tune")
    policy_config: str | None = option(
        None, help='LeRobot policy config.json (with "type") to train a fresh policy from scratch instead'
    )
    scores: list[str] = option([], help="scores folder from `deas-vla score` (repeatable), one per dataset")
    critic: str | None = option(None, help="refuse scores that this critic folder did not write")
    mode: str = option("awr", help="weights of scored frames", choices=MODES)
    expert_weight: float = option(1.0, help="weight of every frame of a dataset without scores")
    weighting: str = option(
        "sample", help="weights act by sampling frames, or in the loss (reduction='none')", choices=WEIGHTINGS
    )
    beta: float | None = option(
        None, help="recompute AWR weights with this temperature (default: the scores')"
    )
    max_weight: float | None = option(None, help="recompute AWR weights with this cap (default: the scores')")
    positive_fraction: float | None = option(
        None, help="recompute advantage-filtered weights with this fraction in (0, 1] (default: the scores')"
    )
    steps: int = option(2000, help="gradient steps")
    batch_size: int = option(32, help="batch size per process")
    lr: float | None = option(None, help="learning rate (default: the policy's optimiser preset)")
    scheduler: bool = option(True, help="use the policy's learning-rate scheduler preset")
    seed: int = option(0, help="random seed (batches, noise, fresh weights)")
    num_workers: int = option(0, help="DataLoader worker processes")
    cache_frames: bool = option(
        True,
        help="keep decoded frames in memory, each read once (camera images as uint8, up to "
        "--camera-cache-mb; each DataLoader worker keeps its own)",
    )
    camera_cache_mb: int = option(
        2048, help="memory for decoded camera images of --cache-frames, in MiB (0: decode every time)"
    )
    device: str | None = option(None, help="cpu or cuda (default: what accelerate picks)")
    save_every: int = option(500, help="checkpoint every N steps")
    log_every: int = option(50, help="scalars every N steps")
    output: str = option("runs/finetuned", help="output folder (policy, checkpoints, logs)")
    resume: bool = option(False, help="continue from the newest checkpoint in --output")
    progress: bool = option(True, help="show a progress bar")

    def validate(self) -> None:
        """Refuse out-of-range settings with the flag's name."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise DeasError(f"--{f.name.replace('_', '-')} must be a finite number, got {value}")
        if not self.dataset:
            raise DeasError("--dataset is required (a LeRobot dataset folder; repeat it to mix several)")
        if (self.policy is None) == (self.policy_config is None):
            raise DeasError(
                "pass exactly one of --policy (a checkpoint to fine-tune) or --policy-config (from scratch)"
            )
        if self.beta is not None and not self.beta > 0:
            raise DeasError(f"--beta must be > 0, got {self.beta}")
        if self.max_weight is not None and not self.max_weight > 0:
            raise DeasError(f"--max-weight must be > 0, got {self.max_weight}")
        if self.positive_fraction is not None and not 0 < self.positive_fraction <= 1:
            raise DeasError(f"--positive-fraction must be in (0, 1], got {self.positive_fraction}")
        if self.expert_weight < 0:
            raise DeasError(f"--expert-weight must be >= 0, got {self.expert_weight}")
        if self.mode not in MODES:
            raise DeasError(f"--mode must be one of {list(MODES)}, got {self.mode!r}")
        if self.weighting not in WEIGHTINGS:
            raise DeasError(f"--weighting must be one of {list(WEIGHTINGS)}, got {self.weighting!r}")
        for flag, value, low in (
            ("--steps", self.steps, 1),
            ("--batch-size", self.batch_size, 1),
            ("--save-every", self.save_every, 1),
            ("--log-every", self.log_every, 1),
            ("--num-workers", self.num_workers, 0),
            ("--camera-cache-mb", self.camera_cache_mb, 0),
        ):
            if value < low:
                raise DeasError(f"{flag} must be >= {low}, got {value}")
        if self.lr is not None and not 0 < self.lr <= 1:
            raise DeasError(f"--lr must be in (0, 1], got {self.lr}")


# ---- the policy ---------------------------------------------------------------------------------
def _read_policy_config(path: Path, flag: str) -> Any:
    """A LeRobot ``PreTrainedConfig`` from a config.json (or a folder holding one)."""
    policies = require("lerobot.configs.policies", "lerobot", "deas-vla finetune")
    require("lerobot.policies", "lerobot", "deas-vla finetune")  # registers every policy type
    file = path / "config.json" if path.is_dir() else path
    if not file.is_file():
        raise DeasError(f"{flag} {path}: no LeRobot config.json (not a LeRobot policy checkpoint or config)")
    try:
        data = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DeasError(f"{file}: cannot read JSON ({exc})") from exc
    if not isinstance(data, dict) or not isinstance(data.get("type"), str):
        raise DeasError(f'{file}: not a LeRobot policy config (no "type" field, e.g. "diffusion" or "act")')
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copyfile(file, Path(tmp) / "config.json")
        try:
            return policies.PreTrainedConfig.from_pretrained(tmp)
        except Exception as exc:  # draccus / the config's own __post_init__ checks
            raise DeasError(
                f"{file}: not a valid LeRobot {data['type']!r} config ({type(exc).__name__}: {exc})"
            ) from exc


def _processor_files(path: Path) -> list[str]:
    return sorted(p.name for p in path.glob("policy_*processor*.json"))


def build_policy(cfg: FinetuneConfig, metas: list[Any], device: torch.device) -> tuple[Any, Any, Any]:
    """``(policy, preprocessor, postprocessor)``: the checkpoint's, or a fresh one from ``policy_config``
    whose features come from the first dataset and whose normalisation stats from all (``metas``:
    their ``LeRobotDatasetMetadata``)."""
    factory = require("lerobot.policies.factory", "lerobot", "deas-vla finetune")
    if cfg.policy is not None:
        path = Path(cfg.policy)
        policy_cfg = _read_policy_config(path, "--policy")
        if not path.is_dir() or not (path / "model.safetensors").is_file():
            raise DeasError(f"--policy {path}: no model.safetensors (pass a LeRobot checkpoint folder)")
        if not _processor_files(path):
            raise DeasError(
                f"--policy {path}: no policy_preprocessor.json / policy_postprocessor.json (LeRobot >= 0.4 "
                "saves its normalisation stats there)"
            )
        policy_cls = factory.get_policy_class(policy_cfg.type)
        policy_cfg.device = device.type
        policy = policy_cls.from_pretrained(str(path), config=policy_cfg)
        pre, post = factory.make_pre_post_processors(
            policy.config,
            pretrained_path=str(path),
            preprocessor_overrides={"device_processor": {"device": device.type}},
        )
    else:
        compute_stats = require("lerobot.datasets.compute_stats", "lerobot", "deas-vla finetune")
        policy_cfg = _read_policy_config(Path(cfg.policy_config), "--policy-config")
        policy_cfg.device = device.type
        policy_cfg.pretrained_path = None
        torch.manual_seed(cfg.seed)  # fresh weights are a function of the seed
        try:
            policy = factory.make_policy(policy_cfg, ds_meta=metas[0])
        except (ValueError, KeyError) as exc:
            raise DeasError(f"--policy-config {cfg.policy_config}: cannot build the policy ({exc})") from exc
        stats = compute_stats.aggregate_stats([m.stats for m in metas])
        pre, post = factory.make_pre_post_processors(policy.config, dataset_stats=stats)
    policy.to(device)
    return policy, pre, post


def supports_loss_weights(policy: Any) -> bool:
    """Whether ``policy.forward`` takes ``reduction=`` (per-sample losses), as lerobot-train requires for RA-BC."""
    try:
        return "reduction" in inspect.signature(policy.forward).parameters
    except (TypeError, ValueError):
        return False


# ---- the data -----------------------------------------------------------------------------------
def open_metas(cfg: FinetuneConfig) -> list[Any]:
    """Every ``cfg.dataset``'s ``LeRobotDatasetMetadata`` (features, fps, stats, episodes)."""
    lerobot_dataset = require("lerobot.datasets.lerobot_dataset", "lerobot", "deas-vla finetune")
    out = []
    for d in cfg.dataset:
        root = Path(d)
        if not (root / "meta" / "info.json").is_file():
            raise DeasError(f"--dataset {d}: not a LeRobot dataset folder (no meta/info.json)")
        try:
            out.append(lerobot_dataset.LeRobotDatasetMetadata(f"local/{root.name}", root=root))
        except (OSError, ValueError, KeyError) as exc:
            raise DeasError(f"--dataset {d}: LeRobot cannot open it ({type(exc).__name__}: {exc})") from exc
    return out


def open_datasets(cfg: FinetuneConfig, metas: list[Any], policy_cfg: Any) -> list[Any]:
    """Every ``cfg.dataset`` as a ``LeRobotDataset`` with the policy's ``delta_timestamps``, as lerobot-train."""
    lerobot_dataset = require("lerobot.datasets.lerobot_dataset", "lerobot", "deas-vla finetune")
    ds_factory = require("lerobot.datasets.factory", "lerobot", "deas-vla finetune")
    out = []
    for d, meta in zip(cfg.dataset, metas, strict=True):
        root = Path(d)
        try:
            delta = ds_factory.resolve_delta_timestamps(policy_cfg, meta)
            out.append(
                lerobot_dataset.LeRobotDataset(f"local/{root.name}", root=root, delta_timestamps=delta)
            )
        except (OSError, ValueError, KeyError) as exc:
            raise DeasError(f"--dataset {d}: LeRobot cannot open it ({type(exc).__name__}: {exc})") from exc
    return out


def _check_features(policy_cfg: Any, datasets: list[Any], names: list[str]) -> None:
    wanted = {**policy_cfg.input_features, **policy_cfg.output_features}
    for ds, name in zip(datasets, names, strict=True):
        for key, ft in wanted.items():
            have = ds.meta.features.get(key)
            if have is None:
                raise DeasError(f"--dataset {name}: no feature {key!r}, which the policy takes")
            shape = tuple(have["shape"])
            if ft.type.name != "VISUAL" and int(np.prod(shape)) != int(np.prod(ft.shape)):
                raise DeasError(
                    f"--dataset {name}: feature {key!r} has shape {list(shape)}, the policy expects {list(ft.shape)}"
                )


class FrameSource(torch.utils.data.Dataset):
    """The mixed datasets as one map-style dataset of ``(row, item)``, items memoised when ``cache``.

    Items of datasets without cameras are kept as they are. Camera images (float ``(..., C, H, W)``
    in [0, 1], decoded from 8-bit video or image files) are kept as uint8, a quarter of the memory,
    until ``camera_cache_mb`` is used up; later frames are decoded on every read. An image that is
    not exactly ``k / 255`` is kept as float, so a cached item always equals a fresh read.
    """

    def __init__(self, datasets: list[Any], cache: bool, camera_cache_mb: float = 0) -> None:
        self.datasets = datasets
        self.offsets = np.cumsum([0] + [len(d) for d in datasets])
        self.cache = cache
        self.camera_keys = [tuple(d.meta.camera_keys) for d in datasets]
        self.camera_budget = int(camera_cache_mb * 2**20)
        self.camera_bytes = 0
        self._cache: dict[int, dict] = {}

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getitem__(self, row: int) -> tuple[int, dict]:
        row = int(row)
        k = int(np.searchsorted(self.offsets, row, side="right") - 1)
        cams = self.camera_keys[k]
        kept = self._cache.get(row)
        if kept is not None and not cams:
            return row, kept
        if kept is not None:
            return row, {key: _unpack_image(v) if key in cams else v for key, v in kept.items()}
        item = self.datasets[k][row - int(self.offsets[k])]
        if self.cache:
            if not cams:
                self._cache[row] = item
            elif self.camera_bytes + sum(item[key].numel() for key in cams if key in item) <= self.camera_budget:
                # (checked at one byte per value first, so a full cache costs no packing per read)
                packed = {key: _pack_image(v) if key in cams else v for key, v in item.items()}
                size = sum(_nbytes(packed[key]) for key in cams if key in packed)
                if self.camera_bytes + size <= self.camera_budget:
                    self._cache[row] = packed
                    self.camera_bytes += size
        return row, item


@dataclasses.dataclass(frozen=True)
class _Uint8Image:
    """A float32 image in [0, 1] kept as its 8-bit values ``(..., C, H, W)``."""

    values: torch.Tensor


def _pack_image(x: Any) -> Any:
    """A decoded image as :class:`_Uint8Image` when that is lossless (``x == k / 255``), else ``x``."""
    if not torch.is_tensor(x) or x.dtype != torch.float32:
        return x
    u = (x * 255).round().clamp(0, 255).to(torch.uint8)
    return _Uint8Image(u) if torch.equal(u.to(torch.float32) / 255, x) else x


def _unpack_image(x: Any) -> Any:
    return x.values.to(torch.float32) / 255 if isinstance(x, _Uint8Image) else x


def _nbytes(x: Any) -> int:
    t = x.values if isinstance(x, _Uint8Image) else x
    return int(t.nbytes) if torch.is_tensor(t) else 0


def step_batch(weights_cdf: torch.Tensor, batch_size: int, seed: int, step: int) -> torch.Tensor:
    """Rows of step ``step``'s batch: i.i.d. draws with P(row) proportional to its weight (inverse CDF).

    A pure function of ``(seed, step)``, so a resumed run draws the same batches. A row of weight 0
    has an empty CDF interval and is never drawn.
    """
    g = torch.Generator().manual_seed((int(seed) * 1_000_003 + int(step)) % (2**63))
    u = torch.rand(batch_size, generator=g, dtype=torch.float64) * weights_cdf[-1]
    return torch.searchsorted(weights_cdf, u, right=True).clamp_max(len(weights_cdf) - 1)


class StepBatches(torch.utils.data.Sampler):
    """Batch sampler yielding :func:`step_batch` for steps ``start .. steps - 1``."""

    def __init__(self, cdf: torch.Tensor, batch_size: int, seed: int, start: int, steps: int) -> None:
        self.cdf, self.batch_size, self.seed, self.start, self.steps = cdf, batch_size, seed, start, steps

    def __len__(self) -> int:
        return max(self.steps - self.start, 0)

    def __iter__(self):
        for step in range(self.start, self.steps):
            yield step_batch(self.cdf, self.batch_size, self.seed, step).tolist()


def _episode_tail_mask(ds: Any, drop_last: int) -> np.ndarray:
    """``(len(ds),)`` bool: frames LeRobot's EpisodeAwareSampler would draw (not the last ``drop_last`` per episode)."""
    keep = np.zeros(len(ds), dtype=bool)
    eps = ds.meta.episodes
    for start, end in zip(eps["dataset_from_index"], eps["dataset_to_index"], strict=True):
        keep[int(start) : max(int(end) - drop_last, int(start))] = True
    return keep


def _dataset_index(ds: Any) -> np.ndarray:
    return np.asarray(ds.hf_dataset.data.column("index").to_numpy(), dtype=np.int64)


def dataset_weights(
    cfg: FinetuneConfig, datasets: list[Any]
) -> tuple[list[np.ndarray], list[dict[str, Any]]]:
    """Per dataset, ``(N_k,)`` float64 weights (scores matched to their dataset; experts ``expert_weight``)."""
    from deas_vla.data.load import load_rollouts
    from deas_vla.score import critic_fingerprint, dataset_fingerprint, read_scores

    scores = [read_scores(p) for p in cfg.scores]
    critic_fp = None
    if cfg.critic is not None:
        from deas_vla.critic import Critic

        critic_fp = critic_fingerprint(cfg.critic, Critic.from_pretrained(cfg.critic))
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
            fingerprints[(k, action_key)] = dataset_fingerprint(r, _dataset_index(datasets[k]))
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
        assigned[k] = s

    weights, notes = [], []
    for k, ds in enumerate(datasets):
        s = assigned.get(k)
        if s is None:
            w = np.full(len(ds), float(cfg.expert_weight))
            notes.append({"dataset": cfg.dataset[k], "scores": None, "weight": float(cfg.expert_weight)})
        else:
            w = _aligned(scored_weights(cfg, s), s, _dataset_index(ds), cfg.dataset[k])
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


# ---- checkpoints ------------------------------------------------------------------------------------
def _rng_tensors() -> dict[str, torch.Tensor]:
    out = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            out[f"cuda.{i}"] = s
    return out


def _set_rng(tensors: dict[str, torch.Tensor]) -> None:
    torch.set_rng_state(tensors["torch"])
    if torch.cuda.is_available():
        states = [tensors[k] for k in sorted(tensors) if k.startswith("cuda.")]
        if len(states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(states)


def _scheduler_state(scheduler: Any) -> dict[str, Any] | None:
    if scheduler is None:
        return None
    return {k: v for k, v in scheduler.state_dict().items() if k != "lr_lambdas"}


def _save_final(policy: Any, pre: Any, post: Any, out: Path) -> None:
    """LeRobot's ``save_pretrained`` files, written into a temporary folder and renamed into ``out``."""
    tmp = Path(tempfile.mkdtemp(dir=out, prefix=".tmp-final-"))
    try:
        policy.save_pretrained(tmp)
        pre.save_pretrained(tmp)
        post.save_pretrained(tmp)
        files = sorted(p for p in tmp.iterdir() if p.is_file())
        # the weights last: a folder with model.safetensors is complete
        files.sort(key=lambda p: p.name == "model.safetensors")
        for f in files:
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
            os.replace(f, out / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# ---- the loop ---------------------------------------------------------------------------------------
def finetune(cfg: FinetuneConfig) -> Path:
    """Weighted behaviour cloning as configured; returns the output folder (a LeRobot checkpoint).

    Stable API: ``finetune(FinetuneConfig(dataset=[...], policy=... | policy_config=..., scores=[...],
    mode=..., steps=..., output=...))``. Raises :class:`DeasError` on bad input: scores of another
    dataset or critic, NaN / inf advantages, all-zero weights, ``mode="filtered"`` without success
    labels, a policy folder without a LeRobot config, ``beta <= 0``, ``positive_fraction`` outside
    (0, 1], ``weighting="loss"`` for a policy whose ``forward`` has no ``reduction``.
    """
    from accelerate import Accelerator
    from tqdm.auto import tqdm

    cfg.validate()
    out = Path(cfg.output)
    if out.exists() and not out.is_dir():
        raise DeasError(f"--output {out}: is a file, not a folder")
    accelerator = Accelerator(cpu=cfg.device == "cpu")
    device = accelerator.device
    log = accelerator.print
    check_resume(out, CONFIG_FILE, cfg.resume, to_dict(cfg), _RESUMABLE_CHANGES, _PATH_FIELDS)

    # the policy needs only the datasets' metadata; the datasets are then opened with its delta_timestamps
    metas = open_metas(cfg)
    policy, pre, post = build_policy(cfg, metas, device)
    datasets = open_datasets(cfg, metas, policy.config)
    _check_features(policy.config, datasets, cfg.dataset)
    if cfg.weighting == "loss" and not supports_loss_weights(policy):
        raise DeasError(
            f"--weighting loss: the {policy.config.type!r} policy's forward takes no reduction='none' "
            "(only pi0, pi05, smolvla do in LeRobot 0.6); use --weighting sample"
        )

    weights_per_ds, notes = dataset_weights(cfg, datasets)
    drop = int(getattr(policy.config, "drop_n_last_frames", 0) or 0)
    masks = [_episode_tail_mask(ds, drop) for ds in datasets]
    weights = np.concatenate([w * m for w, m in zip(weights_per_ds, masks, strict=True)])
    allowed = np.concatenate(masks)
    if not (weights > 0).any():
        raise DeasError(
            f"every frame has weight 0 under --mode {cfg.mode} (datasets {cfg.dataset}, "
            f"--expert-weight {cfg.expert_weight}): nothing to train on"
        )
    sample_p = weights if cfg.weighting == "sample" else allowed.astype(np.float64)
    cdf = torch.from_numpy(np.cumsum(sample_p))
    loss_w = torch.from_numpy(weights).float()
    stats = {
        **weight_stats(weights[allowed]),
        "frames": int(len(weights)),
        "drawn_frames": int(allowed.sum()),
    }
    log(
        f"deas-vla: {len(weights)} frames in {len(datasets)} dataset(s), mode {cfg.mode} by {cfg.weighting}: "
        f"weights mean {stats['mean']:.3g} max {stats['max']:.3g}, {stats['zero_fraction']:.1%} zero, "
        f"effective sample size {stats['ess']:.0f} ({stats['ess_fraction']:.1%})"
    )

    preset = policy.config.get_optimizer_preset()
    if cfg.lr is not None:
        preset.lr = cfg.lr
    optimizer = preset.build(policy.get_optim_params())
    sched_preset = policy.config.get_scheduler_preset() if cfg.scheduler else None
    scheduler = sched_preset.build(optimizer, cfg.steps) if sched_preset is not None else None
    grad_clip = float(getattr(preset, "grad_clip_norm", 0.0) or 0.0)

    ckpt_root = out / "checkpoints"
    step = 0
    torch.manual_seed(cfg.seed + 1)  # the policy's own noise (diffusion timesteps, VAE latents, dropout)
    if accelerator.is_main_process:
        out.mkdir(parents=True, exist_ok=True)
        for p in sweep_temporaries(out, ckpt_root):
            log(f"deas-vla: removed {p}, left by an interrupted write")
    if cfg.resume:
        found = load_latest(ckpt_root, lambda c: _restore(c, policy, optimizer, scheduler), warn=log)
        if found is not None:
            last, _, state = found
            step = int(state["step"])
            log(f"deas-vla: resumed from {last} at step {step}")
    if accelerator.is_main_process:
        save_config(cfg, out / CONFIG_FILE)
        atomic_write_json({"stats": stats, "datasets": notes}, out / WEIGHTS_FILE)

    source = FrameSource(datasets, cfg.cache_frames, cfg.camera_cache_mb)
    collate = _collate(datasets)
    loader = torch.utils.data.DataLoader(
        source,
        batch_sampler=StepBatches(cdf, cfg.batch_size, cfg.seed, step, cfg.steps),
        num_workers=cfg.num_workers,
        collate_fn=collate,
        pin_memory=device.type == "cuda",
        generator=torch.Generator().manual_seed(cfg.seed),  # never touches the global RNG
    )
    policy, optimizer = accelerator.prepare(policy, optimizer)
    core = accelerator.unwrap_model(policy)
    camera_keys = {k for ds in datasets for k in ds.meta.camera_keys}
    scalars_log = ScalarLog(out) if accelerator.is_main_process else None
    bar = tqdm(
        total=cfg.steps,
        initial=step,
        desc="finetune",
        dynamic_ncols=True,
        disable=not (cfg.progress and accelerator.is_main_process),
    )
    t0, n_frames, window_loss, window_ess, window_w = time.perf_counter(), 0, [], [], []
    policy.train()
    for rows, batch in loader:
        for key in camera_keys:
            if key in batch and batch[key].dtype == torch.uint8:
                batch[key] = batch[key].to(dtype=torch.float32) / 255.0
        batch = pre(batch)
        with accelerator.autocast():
            if cfg.weighting == "loss":
                w = loss_w[rows].to(device)
                per_sample, _ = policy.forward(batch, reduction="none")
                loss = (per_sample * w).sum() / (w.sum() + 1e-6)  # sum(w l) / sum(w), as lerobot-train
            else:
                loss, _ = policy.forward(batch)
        accelerator.backward(loss)
        if grad_clip > 0:
            grad_norm = accelerator.clip_grad_norm_(policy.parameters(), grad_clip)
        else:
            grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), float("inf"))
        optimizer.step()
        optimizer.zero_grad()
        if scheduler is not None:
            scheduler.step()
        if hasattr(core, "update"):
            core.update()
        step += 1
        n_frames += len(rows)
        bar.update(1)
        loss_value = float(loss.detach())
        if not math.isfinite(loss_value):
            raise DeasError(
                f"fine-tuning diverged: the loss is {loss_value} at step {step} (--lr {optimizer.param_groups[0]['lr']}); "
                "no policy was saved; lower --lr"
            )
        bw = loss_w[rows].numpy()
        window_loss.append(loss_value)
        window_w.append(float(bw.mean()))
        window_ess.append(effective_sample_size(bw) / len(bw))
        if step % cfg.log_every == 0 or step == cfg.steps:
            now = time.perf_counter()
            scalars = {
                "loss": float(np.mean(window_loss)),
                "lr": float(optimizer.param_groups[0]["lr"]),
                "grad_norm": float(grad_norm),
                "batch/weight_mean": float(np.mean(window_w)),
                "batch/ess_fraction": float(np.mean(window_ess)),
                "frames_per_s": n_frames * accelerator.num_processes / (now - t0),
                **{f"weights/{k}": v for k, v in stats.items()},
            }
            t0, n_frames, window_loss, window_ess, window_w = now, 0, [], [], []
            bar.set_postfix(loss=f"{scalars['loss']:.4f}")
            if accelerator.is_main_process:
                scalars_log.log(step, scalars)
        if step % cfg.save_every == 0 or step == cfg.steps:
            if accelerator.is_main_process:
                _save(core, optimizer, scheduler, step, ckpt_root)
    bar.close()
    if accelerator.is_main_process:
        core.eval()
        try:
            _save_final(core, pre, post, out)
        except OSError as exc:
            raise DeasError(
                f"{out}: cannot write the fine-tuned policy ({exc.strerror or exc}); the checkpoints in "
                f"{ckpt_root} are intact: free space and rerun with --resume"
            ) from exc
        scalars_log.close()
    accelerator.wait_for_everyone()
    return out


def _collate(datasets: list[Any]):
    from torch.utils.data import default_collate

    base = default_collate
    if any(getattr(ds.meta, "has_language_columns", False) for ds in datasets):
        base = require("lerobot.utils.collate", "lerobot", "deas-vla finetune").lerobot_collate_fn

    def collate(items: list[tuple[int, dict]]) -> tuple[torch.Tensor, dict]:
        return torch.tensor([r for r, _ in items], dtype=torch.long), base([it for _, it in items])

    return collate


def _save(core: Any, optimizer: Any, scheduler: Any, step: int, root: Path) -> Path:
    opt_tensors, opt_meta = optimizer_to_tensors(optimizer)
    try:
        return save_checkpoint(
            root,
            step,
            {"model": core.state_dict(), "optimizer": opt_tensors, "rng": _rng_tensors()},
            {"step": step, "optimizer": opt_meta, "scheduler": _scheduler_state(scheduler)},
        )
    except OSError as exc:
        raise DeasError(
            f"{root}: cannot write the checkpoint of step {step} ({exc.strerror or exc}); free space and "
            "rerun with --resume"
        ) from exc


def _restore(ckpt: Path, policy: Any, optimizer: Any, scheduler: Any) -> tuple[dict, dict]:
    expected = {
        "model": {k: v.shape for k, v in policy.state_dict().items()},
        "optimizer": {},
        "rng": {"torch": None},
    }
    tensors, state = load_checkpoint(ckpt, expected)
    try:
        policy.load_state_dict(tensors["model"])
        optimizer_from_tensors(optimizer, tensors["optimizer"], state["optimizer"])
        if scheduler is not None and state.get("scheduler"):
            scheduler.load_state_dict(
                {**state["scheduler"], "lr_lambdas": [None] * len(optimizer.param_groups)}
            )
        _set_rng(tensors["rng"])
    except (RuntimeError, KeyError, ValueError, TypeError, IndexError) as exc:
        raise DeasError(f"{ckpt}: does not fit this run ({type(exc).__name__}: {exc})") from exc
    return tensors, state


# ---- CLI ----------------------------------------------------------------------------------------
def run(cfg: FinetuneConfig) -> int:
    out = finetune(cfg)
    print(
        f"fine-tuned policy saved to {out} (load with PreTrainedPolicy.from_pretrained('{out}') and "
        f"make_pre_post_processors(cfg, pretrained_path='{out}'), or lerobot-eval --policy.path={out})"
    )
    return 0


def _score_commands() -> list[Command]:
    from deas_vla.score import COMMANDS as SCORE_COMMANDS

    return list(SCORE_COMMANDS)


# `deas-vla score` and `deas-vla finetune`, registered together by deas_vla.cli
COMMANDS = [
    *_score_commands(),
    Command(
        "finetune",
        FinetuneConfig,
        run,
        help="weighted behaviour cloning of a LeRobot policy (critic advantages, filtered BC, from scratch)",
        description=__doc__,
    ),
]
