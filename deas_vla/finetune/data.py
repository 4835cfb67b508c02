"""The data of ``deas-vla finetune``: LeRobot datasets opened as ``lerobot-train`` opens them, and batches.

* :func:`open_metas` / :func:`open_datasets`: every ``--dataset`` as ``LeRobotDatasetMetadata``,
  then as a ``LeRobotDataset`` with the policy's ``delta_timestamps`` (pad masks come from LeRobot);
  a folder LeRobot cannot read is one error naming it.
* :class:`FrameSource`: the mixed datasets as one map-style dataset of ``(row, item)``, with an
  in-memory frame cache (camera images kept as uint8).
* :func:`step_batch` / :class:`StepBatches`: the rows of each step's batch, drawn by weight, a
  pure function of ``(seed, step)`` so a resumed run draws the same batches.
* :func:`episode_tail_mask`: the frames LeRobot's ``EpisodeAwareSampler`` draws.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from deas_vla.errors import DeasError, require
from deas_vla.finetune.config import FinetuneConfig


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
        except _unreadable() as exc:
            raise DeasError(f"--dataset {d}: LeRobot cannot open it ({_reason(exc, root)})") from exc
    return out


def open_datasets(cfg: FinetuneConfig, metas: list[Any], policy_cfg: Any) -> list[Any]:
    """Every ``cfg.dataset`` as a ``LeRobotDataset`` with the policy's ``delta_timestamps``, as lerobot-train."""
    from deas_vla.data.lerobot import video_backend

    lerobot_dataset = require("lerobot.datasets.lerobot_dataset", "lerobot", "deas-vla finetune")
    ds_factory = require("lerobot.datasets.factory", "lerobot", "deas-vla finetune")
    out = []
    for d, meta in zip(cfg.dataset, metas, strict=True):
        root = Path(d)
        try:
            delta = ds_factory.resolve_delta_timestamps(policy_cfg, meta)
            out.append(
                lerobot_dataset.LeRobotDataset(
                    f"local/{root.name}", root=root, delta_timestamps=delta, video_backend=video_backend()
                )
            )
        except _unreadable() as exc:
            raise DeasError(f"--dataset {d}: LeRobot cannot open it ({_reason(exc, root)})") from exc
    return out


def _unreadable() -> tuple[type[BaseException], ...]:
    """What LeRobot raises for a folder it cannot read: missing or damaged files (``datasets`` wraps a
    damaged parquet file in ``DatasetGenerationError``, pyarrow raises ``ArrowException``)."""
    import pyarrow
    from datasets.exceptions import DatasetGenerationError

    return (OSError, ValueError, KeyError, DatasetGenerationError, pyarrow.ArrowException)


def _reason(exc: BaseException, root: Path) -> str:
    """``exc``, what caused it, and the first parquet file of ``root`` that pyarrow cannot open
    (``DatasetGenerationError`` names neither the cause nor the file)."""
    import pyarrow.parquet as pq

    text = f"{type(exc).__name__}: {exc}"
    cause = exc.__cause__ or exc.__context__
    if cause is not None and str(cause) not in text:
        text += f"; {type(cause).__name__}: {cause}"
    for file in sorted(root.rglob("*.parquet")):
        try:
            pq.read_metadata(file)
        except Exception:  # pyarrow's ArrowInvalid / OSError for a cut-short or foreign file
            return f"{file} is damaged: {text}"
    return text


def check_features(policy_cfg: Any, datasets: list[Any], names: list[str]) -> None:
    """Every feature the policy takes is in every dataset, non-image ones with the same size."""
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
            elif (
                self.camera_bytes + sum(item[key].numel() for key in cams if key in item)
                <= self.camera_budget
            ):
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

    def __iter__(self) -> Iterator[list[int]]:
        for step in range(self.start, self.steps):
            yield step_batch(self.cdf, self.batch_size, self.seed, step).tolist()


def episode_tail_mask(ds: Any, drop_last: int) -> np.ndarray:
    """``(len(ds),)`` bool: frames LeRobot's EpisodeAwareSampler would draw (not the last ``drop_last`` per episode)."""
    keep = np.zeros(len(ds), dtype=bool)
    eps = ds.meta.episodes
    for start, end in zip(eps["dataset_from_index"], eps["dataset_to_index"], strict=True):
        keep[int(start) : max(int(end) - drop_last, int(start))] = True
    return keep


def dataset_index(ds: Any) -> np.ndarray:
    """``(len(ds),)`` int64: the dataset's own ``index`` column (global frame ids)."""
    return np.asarray(ds.hf_dataset.data.column("index").to_numpy(), dtype=np.int64)


def collate_rows(datasets: list[Any]) -> Any:
    """The DataLoader's ``collate_fn``: ``[(row, item)]`` -> ``(rows (B,), batch)``, batch collated as
    lerobot-train does (``lerobot_collate_fn`` when a dataset has language columns)."""
    from torch.utils.data import default_collate

    base = default_collate
    if any(getattr(ds.meta, "has_language_columns", False) for ds in datasets):
        base = require("lerobot.utils.collate", "lerobot", "deas-vla finetune").lerobot_collate_fn

    def collate(items: list[tuple[int, dict]]) -> tuple[torch.Tensor, dict]:
        return torch.tensor([r for r, _ in items], dtype=torch.long), base([it for _, it in items])

    return collate


def frame_loader(
    source: FrameSource, cdf: torch.Tensor, cfg: FinetuneConfig, start: int, pin_memory: bool
) -> torch.utils.data.DataLoader:
    """Batches ``(rows (B,), batch)`` of steps ``start .. cfg.steps - 1`` (:class:`StepBatches`)."""
    return torch.utils.data.DataLoader(
        source,
        batch_sampler=StepBatches(cdf, cfg.batch_size, cfg.seed, start, cfg.steps),
        num_workers=cfg.num_workers,
        collate_fn=collate_rows(source.datasets),
        pin_memory=pin_memory,
        generator=torch.Generator().manual_seed(cfg.seed),  # never touches the global RNG
    )


def to_policy_batch(batch: dict[str, Any], camera_keys: set[str], pre: Any) -> dict[str, Any]:
    """A collated batch as the policy takes it: cached uint8 images as float in [0, 1], then ``pre``
    (the policy's own preprocessor: normalisation, device, tokenizer)."""
    for key in camera_keys:
        if key in batch and batch[key].dtype == torch.uint8:
            batch[key] = batch[key].to(dtype=torch.float32) / 255.0
    return pre(batch)
