"""Shared fixtures and writers of real rollout datasets, for every test module.

* :func:`write_lerobot_v3_with_lerobot` writes a LeRobot v3.0 folder with lerobot's own
  ``LeRobotDataset.create / add_frame / save_episode / finalize`` (needs lerobot).
* :func:`write_lerobot_v21` writes a LeRobot v2.1 folder in its format (per-episode parquet,
  jsonl metadata, GR00T's ``meta/modality.json``) with pyarrow.
* :func:`write_robomimic_hdf5` writes a robomimic / RoboCasa HDF5 file with h5py.
* :func:`make_episodes` makes the per-episode arrays they take.

The session fixtures ``lerobot_v3_dataset``, ``lerobot_v21_dataset``, ``robomimic_hdf5`` and
``synthetic_v3`` write each dataset once; tests that modify a dataset must copy it first.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

STATE_DIM = 4
ACTION_DIM = 3
FPS = 10
REPO_ID = "deas/test_rollouts"

# lerobot feature spec of the datasets the writers produce (no video features).
LEROBOT_FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
    "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
    "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
    "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    "next.done": {"dtype": "bool", "shape": (1,), "names": None},
}

# GR00T-style modality.json of the v2.1 writer: parts of observation.state and action.
MODALITY = {
    "state": {"eef_pos": {"start": 0, "end": 3}, "gripper_qpos": {"start": 3, "end": 4}},
    "action": {
        "eef_delta": {"start": 0, "end": 2, "original_key": "action"},
        "gripper": {"start": 2, "end": 3, "original_key": "action"},
    },
    "annotation": {"human.task_description": {"original_key": "task_index"}},
}


def make_episodes(
    num_episodes: int = 4,
    *,
    lengths: list[int] | None = None,
    state_dim: int = STATE_DIM,
    action_dim: int = ACTION_DIM,
    seed: int = 0,
) -> list[dict]:
    """Random episodes: ``{"state" (T, P), "action" (T, A), "reward" (T,), "success" (T,),
    "done" (T,), "task": str, "episode_success": bool}``.

    Even-numbered episodes succeed on their last frame (reward 1, success true); odd ones are cut
    by a time limit. ``done`` is true on every episode's last frame.
    """
    rng = np.random.default_rng(seed)
    lengths = lengths or [int(n) for n in rng.integers(5, 12, num_episodes)]
    episodes = []
    for i, length in enumerate(lengths):
        succeeded = i % 2 == 0
        success = np.zeros(length, dtype=bool)
        success[-1] = succeeded
        done = np.zeros(length, dtype=bool)
        done[-1] = True
        episodes.append(
            {
                "state": rng.standard_normal((length, state_dim)).astype(np.float32),
                "action": rng.uniform(-1, 1, (length, action_dim)).astype(np.float32),
                "reward": success.astype(np.float32),
                "success": success,
                "done": done,
                "task": f"task {i % 2}",
                "episode_success": succeeded,
            }
        )
    return episodes


def write_lerobot_v3_with_lerobot(root: Path, episodes: list[dict], *, fps: int = FPS) -> Path:
    """Write ``episodes`` (from :func:`make_episodes`) with lerobot's own v3.0 writer; returns ``root``.

    Features: ``observation.state (4,)``, ``action (3,)``, ``next.reward``, ``next.success``,
    ``next.done``; no videos. ``root`` must not exist yet.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset.create(REPO_ID, fps=fps, features=LEROBOT_FEATURES, root=root, use_videos=False)
    for episode in episodes:
        for t in range(len(episode["action"])):
            dataset.add_frame(
                {
                    "observation.state": episode["state"][t],
                    "action": episode["action"][t],
                    "next.reward": episode["reward"][t : t + 1],
                    "next.success": episode["success"][t : t + 1],
                    "next.done": episode["done"][t : t + 1],
                    "task": episode["task"],
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return Path(root)


def write_lerobot_v21(
    root: Path,
    episodes: list[dict],
    *,
    fps: int = FPS,
    modality: dict | None = MODALITY,
    with_reward: bool = True,
) -> Path:
    """Write ``episodes`` as a LeRobot v2.1 folder (GR00T / RoboCasa 1.0 style); returns ``root``.

    One parquet file per episode under ``data/chunk-000/`` with variable-length list columns (as
    older ``datasets`` wrote them), ``meta/info.json``, ``episodes.jsonl`` (with a boolean
    ``success`` per episode), ``tasks.jsonl`` and, unless ``modality`` is None, ``modality.json``.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    (root / "meta").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    tasks = sorted({e["task"] for e in episodes})
    offset = 0
    for index, episode in enumerate(episodes):
        length = len(episode["action"])
        columns = {
            "observation.state": pa.array([row.tolist() for row in episode["state"]], pa.list_(pa.float32())),
            "action": pa.array([row.tolist() for row in episode["action"]], pa.list_(pa.float32())),
            "timestamp": pa.array(np.arange(length, dtype=np.float32) / fps),
            "frame_index": pa.array(np.arange(length, dtype=np.int64)),
            "episode_index": pa.array(np.full(length, index, dtype=np.int64)),
            "index": pa.array(np.arange(offset, offset + length, dtype=np.int64)),
            "task_index": pa.array(np.full(length, tasks.index(episode["task"]), dtype=np.int64)),
        }
        if with_reward:
            columns["next.reward"] = pa.array(episode["reward"])
        columns["next.success"] = pa.array(episode["success"])
        columns["next.done"] = pa.array(episode["done"])
        pq.write_table(pa.table(columns), root / "data" / "chunk-000" / f"episode_{index:06d}.parquet")
        offset += length
    features = {
        "observation.state": {"dtype": "float32", "shape": [episodes[0]["state"].shape[1]], "names": None},
        "action": {"dtype": "float32", "shape": [episodes[0]["action"].shape[1]], "names": None},
        "next.success": {"dtype": "bool", "shape": [1], "names": None},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
        **{
            k: {"dtype": "int64", "shape": [1], "names": None}
            for k in ("frame_index", "episode_index", "index")
        },
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    }
    if with_reward:
        features["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
    info = {
        "codebase_version": "v2.1",
        "robot_type": "panda",
        "total_episodes": len(episodes),
        "total_frames": offset,
        "total_tasks": len(tasks),
        "total_videos": 0,
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": None,
        "features": features,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (root / "meta" / "episodes.jsonl").write_text(
        "".join(
            json.dumps(
                {
                    "episode_index": i,
                    "tasks": [e["task"]],
                    "length": len(e["action"]),
                    "success": e["episode_success"],
                }
            )
            + "\n"
            for i, e in enumerate(episodes)
        )
    )
    (root / "meta" / "tasks.jsonl").write_text(
        "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(tasks))
    )
    if modality is not None:
        (root / "meta" / "modality.json").write_text(json.dumps(modality, indent=4))
    return root


HDF5_OBS = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 5}


def make_hdf5_episodes(demo_numbers: list[int], *, action_dim: int = 7, seed: int = 0) -> dict[int, dict]:
    """Random robomimic demos ``{number: {"obs": {key: (T, d)}, "actions", "rewards", "dones", "lang"}}``.

    Demos with an even number end in success (reward 1 on their last two frames, as robomimic's
    sparse reward stays 1 while the task holds); odd ones have zero reward.
    """
    rng = np.random.default_rng(seed)
    demos = {}
    for number in demo_numbers:
        length = int(rng.integers(4, 9))
        rewards = np.zeros(length, dtype=np.float64)
        if number % 2 == 0:
            rewards[-2:] = 1.0
        dones = np.zeros(length, dtype=np.int64)
        dones[-1] = 1
        demos[number] = {
            "obs": {k: rng.standard_normal((length, d)) for k, d in HDF5_OBS.items()},
            "actions": rng.uniform(-1, 1, (length, action_dim)),
            "rewards": rewards,
            "dones": dones,
            "lang": f"pick object {number}",
        }
    return demos


def write_robomimic_hdf5(path: Path, demos: dict[int, dict], *, control_freq: int = 20) -> Path:
    """Write ``demos`` (from :func:`make_hdf5_episodes`) as a robomimic / RoboCasa HDF5 file."""
    import h5py

    with h5py.File(path, "w") as handle:
        data = handle.create_group("data")
        data.attrs["env_args"] = json.dumps(
            {"env_name": "Lift", "env_kwargs": {"control_freq": control_freq}}
        )
        data.attrs["total"] = sum(len(d["actions"]) for d in demos.values())
        for number, demo in demos.items():
            group = data.create_group(f"demo_{number}")
            group.attrs["num_samples"] = len(demo["actions"])
            group.attrs["ep_meta"] = json.dumps({"lang": demo["lang"], "layout_id": 1})
            group.create_dataset("actions", data=demo["actions"])
            group.create_dataset("rewards", data=demo["rewards"])
            group.create_dataset("dones", data=demo["dones"])
            group.create_dataset("states", data=np.zeros((len(demo["actions"]), 12)))
            for key, values in demo["obs"].items():
                group.create_dataset(f"obs/{key}", data=values)
    return Path(path)


@pytest.fixture(scope="session")
def lerobot_v3_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    """A LeRobot v3.0 folder written by lerobot itself, and the episodes that were added."""
    pytest.importorskip("lerobot")
    episodes = make_episodes(5, seed=1)
    root = tmp_path_factory.mktemp("lerobot_v3") / "rollouts"
    return write_lerobot_v3_with_lerobot(root, episodes), episodes


@pytest.fixture(scope="session")
def lerobot_v21_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    """A LeRobot v2.1 folder with modality.json, and its episodes."""
    episodes = make_episodes(4, seed=2)
    root = tmp_path_factory.mktemp("lerobot_v21") / "rollouts"
    return write_lerobot_v21(root, episodes), episodes


@pytest.fixture(scope="session")
def robomimic_hdf5(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[int, dict]]:
    """A robomimic HDF5 file with demos 0, 1, 2, 10 (numeric order differs from string order)."""
    demos = make_hdf5_episodes([0, 1, 2, 10], seed=3)
    path = tmp_path_factory.mktemp("robomimic") / "demo.hdf5"
    return write_robomimic_hdf5(path, demos), demos


@pytest.fixture(scope="session")
def synthetic_v3(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The generated reaching dataset (``deas-vla make-dataset``), 40 episodes of 2-D reaching."""
    from deas_vla.data.synthetic import write_synthetic_lerobot_v3

    return write_synthetic_lerobot_v3(tmp_path_factory.mktemp("synthetic") / "rollouts", 40, seed=0)
