"""robomimic / RoboCasa HDF5 reader against files written with h5py in that layout."""

from __future__ import annotations

import numpy as np

from deas_vla.cli import main
from deas_vla.data.inspect import summarize
from deas_vla.data.load import list_keys, load_rollouts


def _cat(demos: dict[int, dict], order: list[int], get) -> np.ndarray:
    return np.concatenate([get(demos[n]) for n in order])


def test_hdf5_default_keys(robomimic_hdf5):
    path, demos = robomimic_hdf5
    r = load_rollouts(path)
    order = [0, 1, 2, 10]  # numeric, not string order (demo_10 < demo_2)
    assert r.format == "hdf5" and r.fps == 20.0
    np.testing.assert_array_equal(r.episode_index, order)
    np.testing.assert_array_equal(r.episode_lengths, [len(demos[n]["actions"]) for n in order])
    np.testing.assert_array_equal(r.action, _cat(demos, order, lambda d: d["actions"]).astype(np.float32))
    state = _cat(
        demos,
        order,
        lambda d: np.concatenate(
            [d["obs"]["robot0_eef_pos"], d["obs"]["robot0_eef_quat"], d["obs"]["robot0_gripper_qpos"]], axis=1
        ),
    )
    np.testing.assert_array_equal(r.state, state.astype(np.float32))
    assert (
        r.state.shape[1] == 9
        and r.keys["state"] == "obs/robot0_eef_pos,obs/robot0_eef_quat,obs/robot0_gripper_qpos"
    )
    rewards = _cat(demos, order, lambda d: d["rewards"])
    np.testing.assert_array_equal(r.reward, rewards.astype(np.float32))
    np.testing.assert_array_equal(r.success, rewards > 0)
    np.testing.assert_array_equal(r.done, _cat(demos, order, lambda d: d["dones"]) != 0)
    np.testing.assert_array_equal(r.episode_success, [True, False, True, True])
    assert r.tasks == [f"pick object {n}" for n in order]
    assert summarize(r)["success_rate"] == 0.75


def test_hdf5_chosen_keys_and_embedding(robomimic_hdf5):
    path, demos = robomimic_hdf5
    order = [0, 1, 2, 10]
    r = load_rollouts(
        path, state_key="object, robot0_gripper_qpos", embedding_key="obs/object", extra_keys=["states"]
    )
    expected = _cat(
        demos, order, lambda d: np.concatenate([d["obs"]["object"], d["obs"]["robot0_gripper_qpos"]], 1)
    )
    np.testing.assert_array_equal(r.state, expected.astype(np.float32))
    np.testing.assert_array_equal(
        r.embedding, _cat(demos, order, lambda d: d["obs"]["object"]).astype(np.float32)
    )
    assert r.extra["states"].shape == (r.num_frames, 12)
    no_state = load_rollouts(path, state_key="", reward_key=None, success_key=None)
    assert no_state.state.shape == (no_state.num_frames, 0)
    assert no_state.reward is None and no_state.success is None and no_state.episode_success is None


def test_hdf5_inspect_lists_every_key(robomimic_hdf5, capsys):
    path, _ = robomimic_hdf5
    keys = list_keys(path)
    assert keys["obs/robot0_eef_quat"] == {"shape": [4], "dtype": "float64"}
    assert keys["actions"]["shape"] == [7]
    assert main(["inspect", "--dataset", str(path)]) == 0
    out = capsys.readouterr().out
    assert "episodes  4" in out and "75.0% of episodes" in out and "obs/object" in out
