"""train-critic under ``accelerate launch --num_processes 2`` on the CPU (gloo), for real."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from deas_vla.critic import Critic

pytestmark = pytest.mark.slow
ACCELERATE = Path(sys.executable).with_name("accelerate")


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(cwd: Path, *flags: str) -> str:
    # accelerate 1.x starts CPU processes through its torchrun path: --multi_gpu with ACCELERATE_USE_CPU=1
    cmd = [
        str(ACCELERATE),
        "launch",
        "--multi_gpu",
        "--num_processes",
        "2",
        "--num_machines",
        "1",
        "--mixed_precision",
        "no",
        "--dynamo_backend",
        "no",
        "--main_process_port",
        str(_free_port()),  # not torchrun's default 29500, which another run on the machine may hold
        "-m",
        "deas_vla.cli",
        "train-critic",
        "--dataset",
        "data",
        "--horizon",
        "4",
        "--batch-size",
        "16",
        "--q-hidden",
        "16",
        "--v-hidden",
        "16",
        "--save-every",
        "20",
        "--no-progress",
        "--embedding-key",
        "observation.environment_state",
        *flags,
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "ACCELERATE_USE_CPU": "1"}
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    if not ACCELERATE.exists():
        pytest.skip("the accelerate launcher is not installed beside this Python")
    from deas_vla.data.synthetic import write_synthetic_lerobot_v3

    root = tmp_path_factory.mktemp("mp")
    write_synthetic_lerobot_v3(root / "data", 24, dim=1, max_steps=24)
    return root


def test_two_processes_train_resume_and_save_one_critic(data_dir: Path) -> None:
    _launch(data_dir, "--output", "straight", "--steps", "60")
    _launch(data_dir, "--output", "resumed", "--steps", "40")
    log = _launch(data_dir, "--output", "resumed", "--steps", "60", "--resume")
    assert (
        "resumed from" in log and log.count("resumed from") == 1
    )  # the log comes from the main process only
    ckpt = data_dir / "resumed" / "checkpoints" / "step-00000060"
    rng = load_file(ckpt / "rng.safetensors")
    assert set(rng) == {"generator.0", "generator.1"}
    assert not torch.equal(rng["generator.0"], rng["generator.1"])  # each process draws its own batches
    a, b = (
        load_file(data_dir / "straight" / "model.safetensors"),
        load_file(data_dir / "resumed" / "model.safetensors"),
    )
    assert all(torch.equal(a[k], b[k]) for k in a)  # resumed with the same process count: same weights
    critic = Critic.from_pretrained(data_dir / "resumed")
    assert critic.score(
        torch.zeros(1, critic.config.embedding_dim),
        torch.zeros(1, critic.config.state_dim),
        torch.zeros(1, 3, 4, critic.config.action_dim),
    ).shape == (1, 3)
    shutil.rmtree(data_dir / "straight")
