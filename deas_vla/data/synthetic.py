"""A small generated rollout dataset in LeRobot v3.0 layout, and ``deas-vla make-dataset``.

The task is point-mass reaching in 1-D or 2-D: the state is position and velocity
(``observation.state``, ``2 * dim``), the goal is ``observation.environment_state`` (``dim``) and
the action is an acceleration in ``[-1, 1]^dim``. A scripted PD policy with per-episode noise
(from none to heavy) drives the mass; an episode ends with success when the mass is within
``tolerance`` of the goal and slower than ``speed_tolerance`` (``next.reward = 1``, ``next.success = True``: a terminal end) or is cut
at ``max_steps`` (a truncation, reward 0 throughout). With the defaults about 75 % of 1-D and
45 % of 2-D episodes succeed. ``next.done`` is true on the last frame of
every episode, as lerobot's recorders write it, so success, not done, marks the terminal ends.

The files follow lerobot 0.6.1's writer exactly (``meta/info.json``, ``meta/stats.json``,
``meta/tasks.parquet``, ``meta/episodes/chunk-000/file-000.parquet``,
``data/chunk-000/file-000.parquet`` with one row group per episode), so ``LeRobotDataset(repo_id,
root=path)`` reads them; they are written with pyarrow only.
"""

from __future__ import annotations

import json
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deas_vla.config import Command, option
from deas_vla.errors import DeasError

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
_DT = 0.1


@dataclass
class ReachingEpisodes:
    """Simulated frames of all episodes, concatenated in episode order.

    ``state (T, 2*dim)``, ``goal (T, dim)``, ``action (T, dim)``, ``reward / success / done (T,)``,
    ``episode_lengths (E,)``.
    """

    state: np.ndarray
    goal: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    success: np.ndarray
    done: np.ndarray
    episode_lengths: np.ndarray


def simulate_reaching(
    num_episodes: int,
    *,
    dim: int = 2,
    max_steps: int = 60,
    tolerance: float = 0.08,
    speed_tolerance: float = 0.15,
    max_noise: float = 2.0,
    seed: int = 0,
) -> ReachingEpisodes:
    """Roll out the noisy scripted reaching policy for ``num_episodes`` episodes at once."""
    if dim not in (1, 2):
        raise DeasError(f"--dim must be 1 or 2, got {dim}")
    if num_episodes < 1 or max_steps < 1:
        raise DeasError(
            f"need at least one episode and one step, got {num_episodes} episodes, {max_steps} steps"
        )
    rng = np.random.default_rng(seed)
    position = rng.uniform(-1.0, 1.0, (num_episodes, dim))
    goal = rng.uniform(-1.0, 1.0, (num_episodes, dim))
    for _ in range(100):  # goals at least 0.3 away from the start: no episode is won at frame 0
        close = np.linalg.norm(goal - position, axis=1) < 0.3
        if not close.any():
            break
        goal[close] = rng.uniform(-1.0, 1.0, (int(close.sum()), dim))
    velocity = np.zeros((num_episodes, dim))
    noise = rng.uniform(0.0, max_noise, (num_episodes, 1))
    gain = rng.uniform(1.0, 3.0, (num_episodes, 1))
    shape = (max_steps, num_episodes)
    states, actions = np.zeros((*shape, 2 * dim)), np.zeros((*shape, dim))
    succeeded = np.zeros(shape, dtype=bool)
    active = np.ones(num_episodes, dtype=bool)
    lengths = np.full(num_episodes, max_steps, dtype=np.int64)
    for t in range(max_steps):
        states[t] = np.concatenate([position, velocity], axis=1)
        command = gain * (goal - position) - 1.5 * velocity + noise * rng.standard_normal((num_episodes, dim))
        action = np.clip(command, -1.0, 1.0)
        actions[t] = action
        velocity = velocity + _DT * action
        position = np.clip(position + _DT * velocity, -1.5, 1.5)
        near = np.linalg.norm(position - goal, axis=1) < tolerance
        reached = active & near & (np.linalg.norm(velocity, axis=1) < speed_tolerance)
        succeeded[t] = reached
        lengths[reached] = t + 1
        active &= ~reached
    steps = np.arange(max_steps)[:, None]
    keep = (steps < lengths[None, :]).T  # (E, max_steps): frames that exist, in episode order
    last = (steps == lengths[None, :] - 1).T
    success = succeeded.transpose(1, 0)[keep]
    return ReachingEpisodes(
        state=states.transpose(1, 0, 2)[keep].astype(np.float32),
        goal=np.repeat(goal, lengths, axis=0).astype(np.float32),
        action=actions.transpose(1, 0, 2)[keep].astype(np.float32),
        reward=success.astype(np.float32),
        success=success,
        done=last[keep],
        episode_lengths=lengths,
    )


def write_synthetic_lerobot_v3(
    path: str | Path,
    num_episodes: int = 200,
    *,
    dim: int = 2,
    max_steps: int = 60,
    fps: int = 10,
    seed: int = 0,
    task: str = "reach the goal",
) -> Path:
    """Write the reaching dataset to ``path`` in LeRobot v3.0 layout; returns ``path``.

    ``path`` must not exist or be an empty folder (nothing is overwritten). The folder appears
    complete or not at all: it is written next to ``path`` and renamed into place.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(path)
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise DeasError(f"{root}: already exists and is not empty; choose another --output")
    episodes = simulate_reaching(num_episodes, dim=dim, max_steps=max_steps, seed=seed)
    lengths = episodes.episode_lengths
    total = int(lengths.sum())
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    frame_index = np.arange(total) - np.repeat(starts, lengths)
    axes = ["x", "y"][:dim]
    columns: dict[str, np.ndarray] = {
        "observation.state": episodes.state,
        "observation.environment_state": episodes.goal,
        "action": episodes.action,
        "next.reward": episodes.reward,
        "next.success": episodes.success,
        "next.done": episodes.done,
        "timestamp": (frame_index / fps).astype(np.float32),
        "frame_index": frame_index.astype(np.int64),
        "episode_index": np.repeat(np.arange(num_episodes), lengths).astype(np.int64),
        "index": np.arange(total, dtype=np.int64),
        "task_index": np.zeros(total, dtype=np.int64),
    }
    names = {
        "observation.state": axes + [f"v{a}" for a in axes],
        "observation.environment_state": [f"goal_{a}" for a in axes],
        "action": [f"a{a}" for a in axes],
    }
    features = {
        key: {
            "dtype": "bool" if values.dtype == bool else str(values.dtype),
            "shape": [values.shape[1]] if values.ndim == 2 else [1],
            "names": names.get(key),
        }
        for key, values in columns.items()
    }
    episode_stats = [
        {key: _stats(values[s : s + n]) for key, values in columns.items()}
        for s, n in zip(starts.tolist(), lengths.tolist(), strict=True)
    ]

    root.parent.mkdir(parents=True, exist_ok=True)
    staging = root.parent / f".{root.name}.partial-{uuid.uuid4().hex[:8]}"
    staging.mkdir()
    try:
        (staging / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
        (staging / "data" / "chunk-000").mkdir(parents=True)
        _write_data(
            pa,
            pq,
            staging / DATA_PATH.format(chunk_index=0, file_index=0),
            columns,
            features,
            starts,
            lengths,
        )
        _write_episodes(
            pa,
            pq,
            staging / "meta" / "episodes" / "chunk-000" / "file-000.parquet",
            episode_stats,
            starts,
            lengths,
            task,
        )
        _write_tasks(pa, pq, staging / "meta" / "tasks.parquet", [task])
        info = {
            "codebase_version": CODEBASE_VERSION,
            "fps": fps,
            "features": features,
            "total_episodes": num_episodes,
            "total_frames": total,
            "total_tasks": 1,
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "data_path": DATA_PATH,
            "video_path": None,
            "robot_type": None,
            "splits": {"train": f"0:{num_episodes}"},
        }
        _write_json(staging / "meta" / "info.json", info)
        _write_json(staging / "meta" / "stats.json", _aggregate(episode_stats))
        if root.exists():
            root.rmdir()
        staging.rename(root)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return root


def _stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """lerobot's per-episode feature stats: min/max/mean/std/count and quantiles, per dimension."""
    array = values.reshape(len(values), -1).astype(np.float64)
    stats = {
        "min": array.min(axis=0),
        "max": array.max(axis=0),
        "mean": array.mean(axis=0),
        "std": array.std(axis=0),
        "count": np.array([len(array)]),
    }
    quantiles = (
        np.quantile(array, QUANTILES, axis=0) if len(array) > 1 else np.repeat(stats["mean"][None], 5, 0)
    )
    for q, value in zip(QUANTILES, quantiles, strict=True):
        stats[f"q{int(q * 100):02d}"] = value
    return stats


def _aggregate(episode_stats: list[dict[str, dict[str, np.ndarray]]]) -> dict:
    """Dataset stats from episode stats, lerobot's way (count-weighted means, pooled variance)."""
    out = {}
    for key in episode_stats[0]:
        items = [s[key] for s in episode_stats]
        counts = np.array([s["count"][0] for s in items], dtype=np.float64)[:, None]
        total = counts.sum()
        means = np.stack([s["mean"] for s in items])
        mean = (means * counts).sum(0) / total
        variance = ((np.stack([s["std"] for s in items]) ** 2 + (means - mean) ** 2) * counts).sum(0) / total
        agg = {
            "min": np.stack([s["min"] for s in items]).min(0),
            "max": np.stack([s["max"] for s in items]).max(0),
            "mean": mean,
            "std": np.sqrt(variance),
            "count": np.array([int(total)]),
        }
        for q in QUANTILES:
            name = f"q{int(q * 100):02d}"
            agg[name] = (np.stack([s[name] for s in items]) * counts).sum(0) / total
        out[key] = {name: value.tolist() for name, value in agg.items()}
    return out


def _hf_feature(spec: dict) -> dict:
    value = {"dtype": spec["dtype"], "_type": "Value"}
    if spec["shape"] == [1]:
        return value
    return {"feature": value, "length": spec["shape"][0], "_type": "List"}


def _write_data(pa, pq, path: Path, columns: dict, features: dict, starts, lengths) -> None:
    arrays = {}
    for key, values in columns.items():
        # a feature of shape [1] is a plain value column, as LeRobot's own writer stores it (_hf_feature)
        if values.ndim == 2 and values.shape[1] > 1:
            flat = pa.array(values.reshape(-1))
            arrays[key] = pa.FixedSizeListArray.from_arrays(
                flat, type=pa.list_(pa.field("element", flat.type), values.shape[1])
            )
        else:
            arrays[key] = pa.array(values.reshape(len(values)))
    table = pa.table(arrays)
    hf = {"info": {"features": {key: _hf_feature(spec) for key, spec in features.items()}}}
    table = table.replace_schema_metadata({"huggingface": json.dumps(hf)})
    with pq.ParquetWriter(path, table.schema, compression="snappy", use_dictionary=True) as writer:
        for start, length in zip(starts.tolist(), lengths.tolist(), strict=True):
            writer.write_table(table.slice(start, length))  # one row group per episode, as lerobot


def _write_episodes(pa, pq, path: Path, episode_stats: list, starts, lengths, task: str) -> None:
    num = len(lengths)
    doubles = pa.list_(pa.field("element", pa.float64()))
    integers = pa.list_(pa.field("element", pa.int64()))
    arrays = {
        "episode_index": pa.array(np.arange(num, dtype=np.int64)),
        "tasks": pa.array([[task]] * num, type=pa.list_(pa.field("element", pa.string()))),
        "length": pa.array(lengths.astype(np.int64)),
        "data/chunk_index": pa.array(np.zeros(num, dtype=np.int64)),
        "data/file_index": pa.array(np.zeros(num, dtype=np.int64)),
        "dataset_from_index": pa.array(starts.astype(np.int64)),
        "dataset_to_index": pa.array((starts + lengths).astype(np.int64)),
    }
    for key in episode_stats[0]:
        for name in episode_stats[0][key]:
            values = [s[key][name].tolist() for s in episode_stats]
            arrays[f"stats/{key}/{name}"] = pa.array(values, type=integers if name == "count" else doubles)
    arrays["meta/episodes/chunk_index"] = pa.array(np.zeros(num, dtype=np.int64))
    arrays["meta/episodes/file_index"] = pa.array(np.zeros(num, dtype=np.int64))
    pq.write_table(pa.table(arrays), path, compression="snappy", use_dictionary=True)


def _write_tasks(pa, pq, path: Path, tasks: list[str]) -> None:
    """``task_index`` plus the task string as the pandas index named ``task`` (what pandas writes)."""
    table = pa.table({"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)), "task": pa.array(tasks)})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
    }
    table = table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
    pq.write_table(table, path)


def _write_json(path: Path, value: dict) -> None:
    path.write_text(json.dumps(value, indent=4, ensure_ascii=False))


@dataclass
class MakeDatasetConfig:
    """``deas-vla make-dataset``: a point-mass reaching dataset in LeRobot v3.0 layout."""

    output: str = option("", help="folder to create (must not exist)", required=True)
    episodes: int = option(200, help="number of episodes")
    dim: int = option(2, help="1-D or 2-D reaching", choices=(1, 2))
    max_steps: int = option(60, help="time limit per episode")
    fps: int = option(10, help="frames per second recorded in info.json")
    seed: int = option(0, help="random seed")

    def __post_init__(self) -> None:
        if self.fps < 1:
            raise DeasError(f"--fps must be positive, got {self.fps}")
        if self.episodes < 1:
            raise DeasError(f"--episodes must be >= 1, got {self.episodes}")
        if self.max_steps < 2:
            raise DeasError(f"--max-steps must be >= 2, got {self.max_steps}")


def run(cfg: MakeDatasetConfig) -> int:
    root = write_synthetic_lerobot_v3(
        Path(cfg.output), cfg.episodes, dim=cfg.dim, max_steps=cfg.max_steps, fps=cfg.fps, seed=cfg.seed
    )
    from deas_vla.data.inspect import print_summary
    from deas_vla.data.load import load_rollouts

    print(f"wrote {root}")
    print_summary(load_rollouts(root))
    return 0


COMMANDS = [
    Command(
        "make-dataset",
        MakeDatasetConfig,
        run,
        help="write a small generated reaching dataset in LeRobot v3.0 layout",
        description="Write a point-mass reaching dataset (noisy scripted policy, some successes, some "
        "time-limit truncations) in LeRobot v3.0 layout, readable by deas-vla and lerobot.",
    )
]
