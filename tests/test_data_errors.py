"""Bad rollout input: every case ends in one ``error:`` line naming the file and key, status 2."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from deas_vla.cli import main
from deas_vla.data.load import list_keys, load_rollouts
from deas_vla.data.synthetic import write_synthetic_lerobot_v3
from deas_vla.errors import DeasError
from tests.fixtures.datasets import make_episodes, make_hdf5_episodes, write_lerobot_v21, write_robomimic_hdf5

V3_DATA = Path("data") / "chunk-000" / "file-000.parquet"
V3_EPISODES = Path("meta") / "episodes" / "chunk-000" / "file-000.parquet"


def inspect_error(capsys: pytest.CaptureFixture, path: Path, *flags: str) -> str:
    """Run ``deas-vla inspect``; assert status 2 and a single ``error:`` line, and return it."""
    capsys.readouterr()
    code = main(["inspect", "--dataset", str(path), *flags])
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert code == 2, captured
    assert len(lines) == 1 and lines[0].startswith("error: "), captured.err
    assert "Traceback" not in captured.err
    return lines[0]


@pytest.fixture
def v3(tmp_path: Path) -> Path:
    return write_synthetic_lerobot_v3(tmp_path / "v3", 6, max_steps=20, seed=1)


@pytest.fixture
def v21(tmp_path: Path) -> Path:
    return write_lerobot_v21(tmp_path / "v21", make_episodes(3, lengths=[6, 7, 8]))


@pytest.fixture
def hdf5(tmp_path: Path) -> Path:
    return write_robomimic_hdf5(tmp_path / "demos.hdf5", make_hdf5_episodes([0, 1, 2]))


def _rewrite(path: Path, column: str, edit) -> None:
    """Rewrite one column of a parquet file; ``edit`` changes its ``(N, ...)`` numpy values in place."""
    table = pq.read_table(path)
    array = table.column(column).combine_chunks()
    if pa.types.is_fixed_size_list(array.type) or pa.types.is_list(array.type):
        rows = len(array)
        values = array.flatten().to_numpy().copy().reshape(rows, -1)
        edit(values)
        new = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])
        new = (
            new.cast(array.type)
            if pa.types.is_fixed_size_list(array.type)
            else new.cast(pa.list_(pa.float32()))
        )
    else:
        values = array.to_numpy(zero_copy_only=False).copy()
        edit(values)
        new = pa.array(values)
    pq.write_table(table.set_column(table.schema.get_field_index(column), column, new), path)


def _truncate(path: Path, keep: float = 0.6) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _row(root: Path, episode: int, frame: int) -> int:
    table = pq.read_table(root / V3_DATA, columns=["episode_index", "frame_index"])
    ep, fr = table.column("episode_index").to_numpy(), table.column("frame_index").to_numpy()
    return int(np.flatnonzero((ep == episode) & (fr == frame))[0])


# ------------------------------------------------------------------------ missing / unknown


def test_missing_folder(capsys, tmp_path):
    line = inspect_error(capsys, tmp_path / "nowhere")
    assert "dataset not found" in line and str(tmp_path / "nowhere") in line


def test_unknown_format_folder_and_file(capsys, tmp_path):
    folder = tmp_path / "notes"
    folder.mkdir()
    (folder / "readme.txt").write_text("hello")
    line = inspect_error(capsys, folder)
    assert str(folder) in line and "LeRobot v3.0 or v2.1" in line and "HDF5" in line
    csv = tmp_path / "rollouts.csv"
    csv.write_text("a,b\n1,2\n")
    line = inspect_error(capsys, csv)
    assert str(csv) in line and "unknown dataset format" in line


def test_folder_holding_an_hdf5_file_says_so(capsys, tmp_path, hdf5):
    line = inspect_error(capsys, hdf5.parent)
    assert "demos.hdf5" in line and "pass the file itself" in line


def test_unsupported_codebase_version(capsys, v3):
    info_path = v3 / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["codebase_version"] = "v1.6"
    info_path.write_text(json.dumps(info))
    line = inspect_error(capsys, v3)
    assert str(info_path) in line and "'v1.6'" in line and "v3.0 and v2.1" in line


def test_truncated_info_json(capsys, v3):
    _truncate(v3 / "meta" / "info.json", 0.5)
    line = inspect_error(capsys, v3)
    assert str(v3 / "meta" / "info.json") in line and "cannot read JSON" in line


def test_missing_action_key_lists_available_keys(capsys, v3):
    line = inspect_error(capsys, v3, "--action-key", "actions")
    assert "no key 'actions' (--action-key)" in line and str(v3) in line
    assert "observation.environment_state" in line and "next.reward" in line


def test_missing_state_key(capsys, v21):
    line = inspect_error(capsys, v21, "--state-key", "state.eef_pos,state.wrist")
    assert (
        "no key 'state.wrist' (--state-key)" in line and "state.gripper_qpos" in line
    )  # modality parts listed
    line = inspect_error(capsys, v21, "--state-key", "observation.images.top")
    assert "no key 'observation.images.top'" in line and "observation.state" in line


def test_explicit_reward_key_must_exist(capsys, v3):
    line = inspect_error(capsys, v3, "--reward-key", "next.rew")
    assert "no key 'next.rew' (--reward-key)" in line


def test_hdf5_without_default_state_keys_lists_obs_keys(capsys, tmp_path):
    demos = make_hdf5_episodes([0, 1])
    for demo in demos.values():
        demo["obs"] = {"joint_pos": demo["obs"]["object"]}
    path = write_robomimic_hdf5(tmp_path / "joints.hdf5", demos)
    line = inspect_error(capsys, path)
    assert str(path) in line and "robot0_eef_pos" in line and "joint_pos" in line
    line = inspect_error(capsys, path, "--action-key", "actions_abs")
    assert "no key 'actions_abs' (--action-key) in data/demo_0" in line and "obs/joint_pos" in line


def test_hdf5_without_data_group(capsys, tmp_path):
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as handle:
        handle.create_dataset("x", data=np.zeros(3))
    line = inspect_error(capsys, path)
    assert str(path) in line and "no 'data' group" in line


# -------------------------------------------------------------------------------- NaN / inf


def test_nan_in_v3_action_names_episode_and_frame(capsys, v3):
    row = _row(v3, episode=2, frame=3)

    def poke(values):
        values[row, 1] = np.nan

    _rewrite(v3 / V3_DATA, "action", poke)
    line = inspect_error(capsys, v3)
    assert str(v3 / V3_DATA) in line and "key 'action' has nan at episode 2 frame 3" in line


def test_inf_in_v21_state(capsys, v21):
    path = v21 / "data" / "chunk-000" / "episode_000001.parquet"

    def poke(values):
        values[4, 0] = np.inf

    _rewrite(path, "observation.state", poke)
    line = inspect_error(capsys, v21)
    assert str(path) in line and "key 'observation.state' has inf at episode 1 frame 4" in line
    line = inspect_error(capsys, v21, "--state-key", "state.eef_pos")
    assert "key 'state.eef_pos' has inf at episode 1 frame 4" in line
    # only the columns that are read are checked: the gripper part of the state is finite
    assert main(["inspect", "--dataset", str(v21), "--state-key", "state.gripper_qpos"]) == 0


def test_nan_reward_in_v21(capsys, v21):
    path = v21 / "data" / "chunk-000" / "episode_000002.parquet"

    def poke(values):
        values[5] = np.nan

    _rewrite(path, "next.reward", poke)
    line = inspect_error(capsys, v21)
    assert str(path) in line and "key 'next.reward' has nan at episode 2 frame 5" in line


def test_nan_in_hdf5_actions(capsys, tmp_path):
    demos = make_hdf5_episodes([0, 1, 2])
    demos[1]["actions"][2, 3] = np.nan
    path = write_robomimic_hdf5(tmp_path / "nan.hdf5", demos)
    line = inspect_error(capsys, path)
    assert str(path) in line and "key 'actions' has nan at episode 1 frame 2" in line


# ---------------------------------------------------------------------------- inconsistent dims


def test_inconsistent_action_dims_across_v21_files(capsys, tmp_path):
    episodes = make_episodes(3)
    episodes[2]["action"] = np.zeros((len(episodes[2]["action"]), 4), dtype=np.float32)
    root = write_lerobot_v21(tmp_path / "dims", episodes, modality=None)
    line = inspect_error(capsys, root)
    assert "inconsistent action dims" in line and "episode_000002.parquet has [4]" in line
    assert "episode_000000.parquet has [3]" in line


def test_ragged_action_rows_inside_a_file(capsys, tmp_path):
    root = write_lerobot_v21(tmp_path / "ragged", make_episodes(2, lengths=[5, 6]), modality=None)
    path = root / "data" / "chunk-000" / "episode_000001.parquet"
    table = pq.read_table(path)
    rows = table.column("action").to_pylist()
    rows[3] = rows[3][:2]
    table = table.set_column(
        table.schema.get_field_index("action"), "action", pa.array(rows, pa.list_(pa.float32()))
    )
    pq.write_table(table, path)
    line = inspect_error(capsys, root)
    assert (
        str(path) in line
        and "key 'action' has rows of different lengths (3 and 2) at episode 1 frame 3" in line
    )


def test_inconsistent_action_dims_across_hdf5_demos(capsys, tmp_path):
    demos = make_hdf5_episodes([0, 1, 2])
    demos[2]["actions"] = np.zeros((len(demos[2]["actions"]), 12))
    path = write_robomimic_hdf5(tmp_path / "dims.hdf5", demos)
    line = inspect_error(capsys, path)
    assert "inconsistent action dims" in line and "data/demo_2/actions has [12]" in line and str(path) in line


def test_feature_shape_disagreeing_with_info_json(capsys, v3):
    info_path = v3 / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"]["action"]["shape"] = [3]
    info_path.write_text(json.dumps(info))
    line = inspect_error(capsys, v3)
    assert (
        str(v3 / V3_DATA) in line
        and "key 'action' has shape [2] per frame, but meta/info.json says [3]" in line
    )


# ------------------------------------------------------------------------------- truncated files


def test_truncated_v3_data_parquet(capsys, v3):
    _truncate(v3 / V3_DATA)
    line = inspect_error(capsys, v3)
    assert str(v3 / V3_DATA) in line and "truncated or corrupt" in line


def test_truncated_v3_episodes_parquet(capsys, v3):
    _truncate(v3 / V3_EPISODES)
    line = inspect_error(capsys, v3)
    assert str(v3 / V3_EPISODES) in line and "truncated or corrupt" in line


def test_truncated_hdf5(capsys, tmp_path):
    demos = make_hdf5_episodes(list(range(6)))
    path = write_robomimic_hdf5(tmp_path / "cut.hdf5", demos)
    _truncate(path, 0.5)
    line = inspect_error(capsys, path)
    assert str(path) in line and "truncated or corrupt" in line


def test_missing_v21_episode_file(capsys, v21):
    path = v21 / "data" / "chunk-000" / "episode_000001.parquet"
    path.unlink()
    line = inspect_error(capsys, v21)
    assert f"{path}: file not found (episode 1 of" in line


def test_v3_episode_listed_in_metadata_without_data(capsys, v3):
    table = pq.read_table(v3 / V3_DATA)
    keep = pa.array(table.column("episode_index").to_numpy() != 5)
    pq.write_table(table.filter(keep), v3 / V3_DATA)
    line = inspect_error(capsys, v3)
    assert "episode 5 is listed but no data file" in line and str(v3 / "meta" / "episodes") in line


# ------------------------------------------------------------------------ episode structure / empty


def test_non_contiguous_episode(capsys, v3):
    table = pq.read_table(v3 / V3_DATA)
    episode = table.column("episode_index").to_numpy()
    order = np.concatenate([np.flatnonzero(episode != 1), np.flatnonzero(episode == 1)])
    order = np.concatenate([order[:3], order[-2:], order[3:-2]])  # two frames of episode 1 up front
    pq.write_table(table.take(pa.array(order)), v3 / V3_DATA)
    line = inspect_error(capsys, v3)
    assert str(v3 / V3_DATA) in line and "frames of episode" in line and "not contiguous" in line


def test_frame_index_gap(capsys, v3):
    row = _row(v3, episode=3, frame=4)

    def poke(values):
        values[row] = 40

    _rewrite(v3 / V3_DATA, "frame_index", poke)
    line = inspect_error(capsys, v3)
    assert "frame_index of episode 3 does not run 0..length-1 (found 40 where 4 was expected)" in line


def test_episode_length_disagreeing_with_metadata(capsys, v21):
    path = v21 / "meta" / "episodes.jsonl"
    lines = path.read_text().splitlines()
    first = json.loads(lines[0])
    first["length"] = 99
    path.write_text("\n".join([json.dumps(first), *lines[1:]]) + "\n")
    line = inspect_error(capsys, v21)
    assert str(path) in line and "episode 0 has length 99 but its data has 6 frames" in line


def test_empty_datasets(capsys, tmp_path, v21):
    (v21 / "meta" / "episodes.jsonl").write_text("")
    shutil.rmtree(v21 / "data")
    line = inspect_error(capsys, v21)
    assert str(v21) in line and "empty dataset" in line

    v3 = write_synthetic_lerobot_v3(tmp_path / "v3", 2, max_steps=5)
    table = pq.read_table(v3 / V3_DATA)
    pq.write_table(table.slice(0, 0), v3 / V3_DATA)
    line = inspect_error(capsys, v3)
    assert str(v3) in line and "empty dataset (0 frames in 1 data files)" in line

    path = tmp_path / "empty.hdf5"
    with h5py.File(path, "w") as handle:
        handle.create_group("data")
    line = inspect_error(capsys, path)
    assert str(path) in line and "empty dataset" in line

    zero = write_robomimic_hdf5(tmp_path / "zero.hdf5", make_hdf5_episodes([0]))
    with h5py.File(zero, "a") as handle:
        group = handle["data/demo_0"]
        for name in list(group.keys()):
            del group[name]
        group.create_dataset("actions", data=np.zeros((0, 7)))
        group.create_dataset("obs/robot0_eef_pos", data=np.zeros((0, 3)))
    line = inspect_error(capsys, zero)
    assert str(zero) in line and "empty dataset (1 episodes, 0 frames)" in line


def test_make_dataset_refuses_a_non_empty_output(capsys, v3):
    before = sorted(p.relative_to(v3) for p in v3.rglob("*"))
    capsys.readouterr()
    assert main(["make-dataset", "--output", str(v3), "--episodes", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and str(v3) in err[0] and "not empty" in err[0]
    assert sorted(p.relative_to(v3) for p in v3.rglob("*")) == before  # nothing touched


# ------------------------------------------------- flags, metadata and layout that are malformed (issue 10)


def load_error(path: Path, **keys: str | None) -> str:
    """``load_rollouts(path, **keys)``; assert it raises a one-line DeasError and return its message."""
    with pytest.raises(DeasError) as info:
        load_rollouts(path, **keys)
    message = str(info.value)
    assert "\n" not in message and type(info.value) is DeasError
    return message


def _set_column(path: Path, column: str, values: np.ndarray) -> None:
    table = pq.read_table(path)
    field = table.schema.get_field_index(column)
    pq.write_table(table.set_column(field, column, pa.array(values)), path)


@pytest.mark.parametrize("role", ["next.success", "next.done"])
def test_nan_in_a_float_flag_column_is_refused_not_read_as_true(capsys, tmp_path, role):
    root = write_lerobot_v21(tmp_path / "v21", make_episodes(3, lengths=[6, 7, 8]))
    path = root / "data" / "chunk-000" / "episode_000001.parquet"
    values = pq.read_table(path).column(role).to_numpy().astype(np.float32)
    values[2] = np.nan
    _set_column(path, role, values)
    assert f"{path}: key '{role}' has nan at episode 1 frame 2" in load_error(root)
    values[2] = 0.5
    _set_column(path, role, values)
    message = load_error(root)
    assert f"{path}: key '{role}' has 0.5 at episode 1 frame 2, expected 0 or 1" in message
    assert f"key '{role}' has 0.5 at episode 1 frame 2" in inspect_error(capsys, root)  # one `error:` line
    values[2] = 1.0  # a float 0/1 flag column is fine
    _set_column(path, role, values)
    assert load_rollouts(root).success[6 + 2] == (role == "next.success")


def test_nan_done_in_a_dataset_written_by_lerobot(tmp_path):
    from tests.fixtures.datasets import write_lerobot_v3_with_lerobot

    pytest.importorskip("lerobot")
    root = write_lerobot_v3_with_lerobot(tmp_path / "v3", make_episodes(3, lengths=[5, 6, 7]))
    table = pq.read_table(root / V3_DATA)
    done = np.asarray(table.column("next.done").to_pylist(), dtype=np.float64).reshape(-1)
    episode, frame = table.column("episode_index").to_numpy(), table.column("frame_index").to_numpy()
    done[int(np.flatnonzero((episode == 2) & (frame == 4))[0])] = np.nan
    _set_column(root / V3_DATA, "next.done", done)
    assert f"{root / V3_DATA}: key 'next.done' has nan at episode 2 frame 4" in load_error(root)


def test_nan_flags_in_hdf5(tmp_path):
    demos = make_hdf5_episodes([0, 1, 2])
    demos[1]["dones"] = demos[1]["dones"].astype(np.float64)
    demos[1]["dones"][1] = np.nan
    path = write_robomimic_hdf5(tmp_path / "dones.hdf5", demos)
    assert f"{path}: key 'dones' has nan at episode 1 frame 1" in load_error(path)
    # next.success is derived from the rewards: a NaN reward is refused even when rewards are not read
    demos = make_hdf5_episodes([0, 1, 2])
    demos[2]["rewards"][0] = np.nan
    path = write_robomimic_hdf5(tmp_path / "rewards.hdf5", demos)
    assert f"{path}: key 'rewards' has nan at episode 2 frame 0" in load_error(path, reward_key=None)


def test_info_json_feature_that_is_not_a_mapping_or_has_a_bad_shape(tmp_path, v21):
    info_path = v21 / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    for feature, expected in (
        (5, "feature 'action' is 5, expected a mapping with 'dtype' and 'shape'"),
        ({"dtype": "float32", "shape": 3}, "feature 'action' has shape 3, expected a list of sizes"),
        ({"dtype": "float32", "shape": ["3"]}, "feature 'action' has shape [\"3\"], expected a list"),
        ({"dtype": 7, "shape": [3]}, "feature 'action' has dtype 7, expected a string"),
    ):
        info_path.write_text(json.dumps(info | {"features": info["features"] | {"action": feature}}))
        assert f"{info_path}: {expected}" in load_error(v21)
        with pytest.raises(DeasError, match="feature 'action'"):
            list_keys(v21)


def test_v21_data_path_that_is_not_a_string(v21):
    info_path = v21 / "meta" / "info.json"
    info_path.write_text(json.dumps(json.loads(info_path.read_text()) | {"data_path": 5}))
    assert f"{info_path}: 'data_path' is 5, expected a string" in load_error(v21)


@pytest.mark.parametrize("value", ["1000", 2.5, 0, True])
def test_v21_chunks_size_that_is_not_a_positive_integer(v21, value):
    info_path = v21 / "meta" / "info.json"
    info_path.write_text(json.dumps(json.loads(info_path.read_text()) | {"chunks_size": value}))
    message = load_error(v21)
    assert f"{info_path}: 'chunks_size' is {json.dumps(value)}, expected a positive integer" in message


def test_modality_json_group_that_is_not_a_mapping(v21):
    path = v21 / "meta" / "modality.json"
    path.write_text(json.dumps({"state": ["eef_pos"], "action": {}}))
    assert f"{path}: 'state' must map each part to" in load_error(v21, state_key="state.eef_pos")


def test_hdf5_rewards_stored_as_strings(tmp_path):
    path = write_robomimic_hdf5(tmp_path / "strings.hdf5", make_hdf5_episodes([0, 1]))
    with h5py.File(path, "a") as handle:
        n = len(handle["data/demo_1/rewards"])
        del handle["data/demo_1/rewards"]
        handle["data/demo_1"].create_dataset("rewards", data=np.array([b"0.0"] * n))
    message = load_error(path)
    assert f"{path}: data/demo_1/rewards has dtype |S3, which is not numeric" in message
    assert "not numeric" in load_error(path, reward_key=None)  # success is derived from them


def test_hdf5_dataset_where_a_demo_group_should_be(tmp_path):
    path = write_robomimic_hdf5(tmp_path / "flat.hdf5", make_hdf5_episodes([0, 1]))
    with h5py.File(path, "a") as handle:
        del handle["data/demo_1"]
        handle["data"].create_dataset("demo_1", data=np.zeros((4, 7)))
    assert f"{path}: data/demo_1 is a Dataset, expected a demo group" in load_error(path)
    with pytest.raises(DeasError, match="data/demo_1 is a Dataset"):
        list_keys(path)
    path = write_robomimic_hdf5(tmp_path / "nested.hdf5", make_hdf5_episodes([0, 1]))
    with h5py.File(path, "a") as handle:
        del handle["data/demo_1/actions"]
        handle["data/demo_1"].create_group("actions")
    assert f"{path}: data/demo_1/actions is a Group, expected a dataset" in load_error(path)
