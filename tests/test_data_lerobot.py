"""LeRobot v3.0 / v2.1 readers against files written by lerobot itself and in the v2.1 format."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from deas_vla.cli import main
from deas_vla.data.inspect import summarize
from deas_vla.data.load import list_keys, load_rollouts


def _concat(episodes: list[dict], key: str) -> np.ndarray:
    return np.concatenate([e[key] for e in episodes])


def _lerobot_reader(root: Path, **kwargs):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("deas/any", root=root, **kwargs)


def test_v3_reader_returns_what_lerobot_wrote_frame_by_frame(lerobot_v3_dataset):
    root, episodes = lerobot_v3_dataset
    r = load_rollouts(root)
    assert r.format == "lerobot-v3" and r.fps == 10.0
    assert r.num_episodes == len(episodes)
    np.testing.assert_array_equal(r.episode_lengths, [len(e["action"]) for e in episodes])
    np.testing.assert_array_equal(
        r.episode_starts, np.cumsum([0] + [len(e["action"]) for e in episodes[:-1]])
    )
    np.testing.assert_array_equal(r.episode_index, np.arange(len(episodes)))
    assert (
        r.action.dtype == np.float32 and r.action.flags.c_contiguous and r.action.shape == (r.num_frames, 3)
    )
    np.testing.assert_array_equal(r.action, _concat(episodes, "action"))
    np.testing.assert_array_equal(r.state, _concat(episodes, "state"))
    np.testing.assert_array_equal(r.reward, _concat(episodes, "reward"))
    np.testing.assert_array_equal(r.success, _concat(episodes, "success"))
    np.testing.assert_array_equal(r.done, _concat(episodes, "done"))
    np.testing.assert_array_equal(
        r.frame_index, np.concatenate([np.arange(len(e["action"])) for e in episodes])
    )
    assert r.tasks == [e["task"] for e in episodes]
    assert r.episode_success is None  # lerobot's episodes metadata has no success column
    assert r.keys["action"] == "action" and r.keys["state"] == "observation.state"


def test_v3_reader_agrees_with_lerobot_reader(lerobot_v3_dataset):
    root, _ = lerobot_v3_dataset
    ours = load_rollouts(root)
    theirs = _lerobot_reader(root)
    assert len(theirs) == ours.num_frames and theirs.meta.total_episodes == ours.num_episodes
    for row in (0, 7, ours.num_frames // 2, ours.num_frames - 1):
        item = theirs[row]
        np.testing.assert_array_equal(item["action"].numpy(), ours.action[row])
        np.testing.assert_array_equal(item["observation.state"].numpy(), ours.state[row])
        assert float(item["next.reward"]) == ours.reward[row]
        assert bool(item["next.success"]) == ours.success[row]
        episode = int(item["episode_index"])
        assert ours.episode_ids()[row] == episode and int(item["frame_index"]) == ours.frame_index[row]
        assert item["task"] == ours.tasks[episode]


def _split_v3_data_file(root: Path, first_episodes: int) -> None:
    """Move the episodes after the first ``first_episodes`` into data/chunk-000/file-001.parquet."""
    path = root / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    cut = int(np.searchsorted(table.column("episode_index").to_numpy(), first_episodes))
    pq.write_table(table.slice(0, cut), path)
    pq.write_table(table.slice(cut), path.with_name("file-001.parquet"))
    meta_path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    meta = pq.read_table(meta_path)
    file_index = (meta.column("episode_index").to_numpy() >= first_episodes).astype(np.int64)
    meta = meta.set_column(
        meta.schema.get_field_index("data/file_index"), "data/file_index", pa.array(file_index)
    )
    pq.write_table(meta, meta_path)


def test_v3_reader_concatenates_several_data_files(lerobot_v3_dataset, tmp_path):
    source, episodes = lerobot_v3_dataset
    root = tmp_path / "split"
    shutil.copytree(source, root)
    _split_v3_data_file(root, first_episodes=2)
    assert len(list((root / "data").glob("*/*.parquet"))) == 2
    r = load_rollouts(root)
    np.testing.assert_array_equal(r.action, _concat(episodes, "action"))
    np.testing.assert_array_equal(r.episode_lengths, [len(e["action"]) for e in episodes])
    theirs = _lerobot_reader(root)  # lerobot accepts the split folder too and agrees
    row = int(r.episode_starts[3]) + 1
    np.testing.assert_array_equal(theirs[row]["action"].numpy(), r.action[row])


def test_v3_episode_success_column_is_read(lerobot_v3_dataset, tmp_path):
    source, episodes = lerobot_v3_dataset
    root = tmp_path / "flagged"
    shutil.copytree(source, root)
    meta_path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    meta = pq.read_table(meta_path)
    flags = [e["episode_success"] for e in episodes]
    pq.write_table(meta.append_column("success", pa.array(flags)), meta_path)
    r = load_rollouts(root)
    np.testing.assert_array_equal(r.episode_success, flags)
    assert r.keys["episode_success"] == "success"
    assert summarize(r)["success_rate"] == pytest.approx(np.mean(flags))


def test_v21_reader_with_modality_parts(lerobot_v21_dataset):
    root, episodes = lerobot_v21_dataset
    r = load_rollouts(root)
    assert r.format == "lerobot-v2.1" and r.fps == 10.0
    np.testing.assert_array_equal(r.action, _concat(episodes, "action"))
    np.testing.assert_array_equal(r.state, _concat(episodes, "state"))
    np.testing.assert_array_equal(r.reward, _concat(episodes, "reward"))
    np.testing.assert_array_equal(r.episode_success, [e["episode_success"] for e in episodes])
    assert r.tasks == [e["task"] for e in episodes]

    parts = load_rollouts(
        root,
        state_key="state.gripper_qpos,state.eef_pos",
        action_key="action.gripper",
        extra_keys=["timestamp"],
    )
    state = _concat(episodes, "state")
    np.testing.assert_array_equal(parts.state, np.concatenate([state[:, 3:4], state[:, 0:3]], axis=1))
    np.testing.assert_array_equal(parts.action, _concat(episodes, "action")[:, 2:3])
    assert parts.state.flags.c_contiguous and parts.keys["state"] == "state.gripper_qpos,state.eef_pos"
    np.testing.assert_allclose(parts.extra["timestamp"], parts.frame_index / 10.0, rtol=1e-6)
    keys = list_keys(root)
    assert keys["state.eef_pos"] == {"shape": [3], "dtype": "float32", "of": "observation.state"}


def test_v21_without_reward_column_reads_reward_as_none(tmp_path):
    from tests.fixtures.datasets import make_episodes, write_lerobot_v21

    root = write_lerobot_v21(tmp_path / "noreward", make_episodes(3), with_reward=False, modality=None)
    r = load_rollouts(root)
    assert r.reward is None and r.success is not None
    assert summarize(r)["success_rate"] == pytest.approx(2 / 3)


def test_synthetic_dataset_is_lerobot_v3_and_reads_the_same(synthetic_v3):
    pytest.importorskip("lerobot")
    ours = load_rollouts(synthetic_v3, embedding_key="observation.environment_state")
    theirs = _lerobot_reader(synthetic_v3, delta_timestamps={"action": [i / 10 for i in range(16)]})
    assert theirs.meta.info.codebase_version == "v3.0"
    assert theirs.meta.total_episodes == ours.num_episodes == 40 and len(theirs) == ours.num_frames
    for row in (0, 5, ours.num_frames // 3, ours.num_frames - 1):
        item = theirs[row]
        np.testing.assert_array_equal(item["observation.state"].numpy(), ours.state[row])
        np.testing.assert_array_equal(item["observation.environment_state"].numpy(), ours.embedding[row])
        np.testing.assert_array_equal(item["action"][0].numpy(), ours.action[row])
        assert bool(item["next.done"]) == ours.done[row] and item["task"] == "reach the goal"
    np.testing.assert_allclose(theirs.meta.stats["action"]["mean"], ours.action.mean(0), atol=1e-5)


def test_synthetic_dataset_has_terminal_and_truncated_episodes(synthetic_v3):
    r = load_rollouts(synthetic_v3)
    ends = r.episode_starts + r.episode_lengths - 1
    assert r.state.shape[1] == 4 and r.action.shape[1] == 2
    assert r.done[ends].all() and r.done.sum() == r.num_episodes  # done on every last frame only
    terminal = r.success[ends]
    assert 0.2 < terminal.mean() < 0.8  # the noisy policy succeeds some of the time
    assert (r.episode_lengths[~terminal] == 60).all()  # the others are cut by the time limit
    returns = np.add.reduceat(r.reward, r.episode_starts)
    np.testing.assert_array_equal(returns, terminal.astype(np.float32))  # sparse 1 at success
    np.testing.assert_array_equal(r.reward[ends], terminal)
    assert np.abs(r.action).max() <= 1.0


def test_make_dataset_and_inspect_cli(tmp_path, capsys):
    out = tmp_path / "rollouts"
    assert main(["make-dataset", "--output", str(out), "--episodes", "12", "--dim", "1"]) == 0
    assert (out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rollouts"]  # no staging folder left
    capsys.readouterr()
    assert main(["inspect", "--dataset", str(out)]) == 0
    text = capsys.readouterr().out
    r = load_rollouts(out)
    assert f"episodes  12   frames {r.num_frames}" in text
    assert f"{100 * summarize(r)['success_rate']:.1f}% of episodes" in text
    assert "observation.environment_state  (1,) float32" in text and f"({r.num_frames}, 2) float32" in text
    assert main(["inspect", "--dataset", str(out), "--json"]) == 0
    assert '"frames": ' + str(r.num_frames) in capsys.readouterr().out


def test_a_one_dimensional_synthetic_dataset_is_read_by_lerobot(tmp_path):
    """`make-dataset --dim 1`: features of shape [1] are plain value columns, as LeRobot writes them
    (a fixed_size_list[1] column made LeRobot's reader fail to cast it)."""
    pytest.importorskip("lerobot")
    out = tmp_path / "one"
    assert main(["make-dataset", "--output", str(out), "--episodes", "3", "--dim", "1", "--max-steps", "8"]) == 0
    ours = load_rollouts(out, embedding_key="observation.environment_state")
    assert ours.action.shape == (ours.num_frames, 1) and ours.embedding.shape == (ours.num_frames, 1)
    theirs = _lerobot_reader(out)
    assert len(theirs) == ours.num_frames
    for row in (0, ours.num_frames - 1):
        item = theirs[row]
        np.testing.assert_array_equal(item["action"].numpy().reshape(-1), ours.action[row])
        np.testing.assert_array_equal(item["observation.state"].numpy(), ours.state[row])
        goal = item["observation.environment_state"].numpy().reshape(-1)
        np.testing.assert_array_equal(goal, ours.embedding[row])


def test_inspect_into_a_closed_pipe_prints_no_error(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "rollouts"
    assert main(["make-dataset", "--output", str(out), "--episodes", "3", "--max-steps", "8"]) == 0
    code = f"import sys; from deas_vla.cli import main; sys.exit(main(['inspect', '--dataset', {str(out)!r}]))"
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # `| head` that has read its lines: every write of inspect's hits a closed pipe
    err = proc.stderr.read().decode()
    proc.wait(timeout=120)
    assert err == "" and proc.returncode in (0, 141), (proc.returncode, err)


def test_video_datasets_open_with_a_decoder_that_loads_here_without_lerobots_fallback_noise(tmp_path, caplog):
    """Without FFmpeg's shared libraries torchcodec cannot load, and LeRobot's default decoder choice
    logs its ~90-line loading traceback for every dataset opened; video_backend() decides once, quietly."""
    pytest.importorskip("lerobot")
    import importlib

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from deas_vla.data.lerobot import video_backend
    from tests.test_embeddings import episode_frames, write_camera_dataset

    try:
        importlib.import_module("torchcodec")
        loads = True
    except (ImportError, OSError, RuntimeError):
        loads = False
    assert video_backend() == ("torchcodec" if loads else "pyav")
    root = write_camera_dataset(tmp_path / "video", episode_frames([3, 4]))
    caplog.clear()
    with caplog.at_level("WARNING"):
        ds = LeRobotDataset("deas/any", root=root, video_backend=video_backend())
        item = ds[2]
    assert not [r for r in caplog.records if r.levelname == "WARNING"], caplog.text[:500]
    assert any(k.startswith("observation.images") and v.ndim == 3 for k, v in item.items())
