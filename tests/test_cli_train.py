"""`deas-vla train-critic` on real files of every accepted format, through the CLI."""

import json

import pytest
import torch

from deas_vla import Critic
from deas_vla.cli import main

TINY = [
    "--horizon",
    "4",
    "--steps",
    "30",
    "--batch-size",
    "32",
    "--q-hidden",
    "32,32",
    "--v-hidden",
    "16",
    "--save-every",
    "15",
    "--eval-every",
    "15",
    "--no-progress",
]


def _train(dataset, out, *extra):
    assert main(["train-critic", "--dataset", str(dataset), "--output", str(out), *TINY, *extra]) == 0
    return Critic.from_pretrained(out)


def test_train_on_lerobot_written_v3(lerobot_v3_dataset, tmp_path):
    root, episodes = lerobot_v3_dataset
    critic = _train(root, tmp_path / "c", "--val-fraction", "0.4")
    assert (critic.config.state_dim, critic.config.action_dim, critic.config.horizon) == (4, 3, 4)
    assert critic.config.embedding_fingerprint is None
    assert critic.config.metadata["reward"] == "success-cost"
    # the action statistics in the checkpoint are those of the training episodes' frames
    assert torch.all(critic.action_std > 0)
    ev = json.loads((tmp_path / "c" / "eval.json").read_text())
    assert ev["episodes"] == 2 and "mae" in ev["q_calibration"] and "v_start_auroc" in ev


def test_train_on_v21_modality_parts_and_hdf5(lerobot_v21_dataset, robomimic_hdf5, tmp_path):
    root, _ = lerobot_v21_dataset
    critic = _train(root, tmp_path / "v21", "--state-key", "state.eef_pos", "--val-fraction", "0")
    assert critic.config.state_dim == 3
    path, _ = robomimic_hdf5
    critic = _train(path, tmp_path / "h5", "--val-fraction", "0")
    assert critic.config.action_dim == 7


def test_synthetic_dataset_command_then_train_with_embedding_column(tmp_path, capsys):
    data = tmp_path / "rollouts"
    assert main(["make-dataset", "--output", str(data), "--episodes", "30"]) == 0
    assert main(["inspect", "--dataset", str(data)]) == 0
    assert "episodes" in capsys.readouterr().out
    critic = _train(data, tmp_path / "c", "--embedding-key", "observation.environment_state")
    assert critic.config.embedding_fingerprint == {
        "source": "column",
        "key": "observation.environment_state",
        "dim": 2,
    }


def test_resume_continues_a_finished_run_to_more_steps(lerobot_v3_dataset, tmp_path):
    root, _ = lerobot_v3_dataset
    _train(root, tmp_path / "c")
    args = ["train-critic", "--dataset", str(root), "--output", str(tmp_path / "c"), *TINY, "--resume"]
    args[args.index("--steps") + 1] = "45"
    assert main(args) == 0
    assert (tmp_path / "c" / "checkpoints" / "step-00000045").is_dir()


@pytest.mark.parametrize(
    "flags,needle",
    [
        (["--action-key", "nope"], "nope"),
        (["--reward", "stage"], "--stage-key"),
        (["--horizon", "40"], "shorter than H"),
    ],
)
def test_bad_input_is_a_one_line_error_and_writes_no_critic(
    lerobot_v3_dataset, tmp_path, capsys, flags, needle
):
    root, _ = lerobot_v3_dataset
    code = main(["train-critic", "--dataset", str(root), "--output", str(tmp_path / "c"), *TINY, *flags])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error:") and needle in err[0], err
    assert not (tmp_path / "c" / "model.safetensors").exists()
