"""Critic training end to end: closed-form values, resume after a kill, outputs and flag errors."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from deas_vla import Critic
from deas_vla.train import TrainConfig, prepare_data, train_critic
from tests.fixtures.problems import countdown_rollouts, dual_discounted
from tests.fixtures.processes import run_python

H = 8
SMALL = dict(
    horizon=H,
    batch_size=256,
    q_hidden=(64, 64),
    v_hidden=(64, 64),
    lr=3e-3,
    target_update=0.02,
    progress=False,
    log_every=50,
)


def test_critic_learns_closed_form_chunk_values(tmp_path):
    """Episodes succeed after n steps whatever the actions: with the per-step cost the true value of
    every chunk is the dual-discounted sum of n costs. Tolerance: mean error < 1% and worst < 5% of
    the support width (24.4)."""
    torch.manual_seed(0)
    r = countdown_rollouts(num_episodes=40, max_len=40)
    cfg = TrainConfig(
        output=str(tmp_path / "run"), steps=800, val_fraction=0.0, save_every=10**6, eval_every=10**6, **SMALL
    )
    critic = Critic.from_pretrained(train_critic(cfg, r))
    b = prepare_data(cfg, r).train.gather(torch.arange(866))
    true = torch.tensor([dual_discounted(-np.ones(int(n)), H, 0.9, 0.99) for n in b.state[:, 0]])
    q = critic.score(None, b.state, b.chunks[:, None])[:, 0]
    v = critic.value(None, b.state)
    width = critic.config.v_max - critic.config.v_min
    assert width == pytest.approx(24.40, abs=0.01)
    assert (q - true).abs().mean() < 0.01 * width and (q - true).abs().max() < 0.05 * width
    assert (v - true).abs().mean() < 0.01 * width


_SCRIPT = """
import torch
torch.set_num_threads(1)
from tests.fixtures.problems import countdown_rollouts
from deas_vla.train import TrainConfig, train_critic
cfg = TrainConfig(output={out!r}, steps={steps}, save_every=20, eval_every=40, val_fraction=0.2, resume={resume},
                  **{small!r})
train_critic(cfg, countdown_rollouts(num_episodes=30, max_len=30))
"""


def _run(out: Path, steps: int, resume: bool, kill_after_checkpoint: bool = False) -> None:
    code = _SCRIPT.format(out=str(out), steps=steps, resume=resume, small=SMALL)
    # killed right after the second checkpoint appears: mid-training, 80 steps before the end
    run_python(code, out / "checkpoints" / "step-00000040" if kill_after_checkpoint else None)


def test_killed_run_resumes_to_the_same_weights(tmp_path):
    steps = 120
    _run(tmp_path / "straight", steps, resume=False)
    _run(tmp_path / "killed", steps, resume=False, kill_after_checkpoint=True)
    assert not (tmp_path / "killed" / "model.safetensors").exists()
    _run(tmp_path / "killed", steps, resume=True)
    a = load_file(str(tmp_path / "straight" / "model.safetensors"))
    b = load_file(str(tmp_path / "killed" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    ckpts = sorted(p.name for p in (tmp_path / "killed" / "checkpoints").glob("step-*"))
    assert ckpts[-1] == f"step-{steps:08d}" and len(ckpts) <= 2
    assert not list((tmp_path / "killed" / "checkpoints").glob(".tmp-*"))


def test_outputs_diagnostics_and_resume_guard(tmp_path, capsys):
    out = tmp_path / "run"
    r = countdown_rollouts(num_episodes=30, max_len=30)
    cfg = TrainConfig(output=str(out), steps=40, save_every=20, eval_every=20, val_fraction=0.3, **SMALL)
    train_critic(cfg, r)
    names = {p.name for p in out.iterdir()}
    assert {
        "config.json",
        "model.safetensors",
        "train_config.json",
        "eval.json",
        "metrics.jsonl",
        "diagnostics.png",
        "checkpoints",
        "tensorboard",
    } <= names
    assert any((out / "tensorboard").iterdir())
    ev = json.loads((out / "eval.json").read_text())
    assert ev["episodes"] == 9 and "mae" in ev["q_calibration"]
    assert ev["v_start_auroc"] is None  # every countdown episode succeeds: AUROC undefined, null in JSON
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    keys = set().union(*rows)
    assert {"loss/q", "loss/v", "value/q", "value/v", "value/bellman_target", "heldout/v_start_auroc"} <= keys
    ckpt = out / "checkpoints" / "step-00000040"
    assert sorted(p.name for p in ckpt.iterdir()) == [
        "model.safetensors",
        "optimizer.safetensors",
        "rng.safetensors",
        "state.json",
        "target.safetensors",
    ]
    assert not list(out.rglob("*.pt")) and not list(out.rglob("*.bin")) and not list(out.rglob("*.pkl"))
    from deas_vla.errors import DeasError

    with pytest.raises(DeasError, match="already holds checkpoints"):
        train_critic(cfg, r)
    changed = TrainConfig(**{**cfg.to_dict(), "q_hidden": (32,), "resume": True})
    with pytest.raises(DeasError, match=r"changed settings \['q_hidden'\]"):
        train_critic(changed, r)


@pytest.mark.parametrize(
    "flag,value,message",
    [
        ("--gamma1", "1.5", "--gamma1 must be in (0, 1]"),
        ("--expectile", "1", "--expectile must be in (0, 1)"),
        ("--steps", "0", "--steps must be >= 1"),
        ("--horizon", "0", "--horizon must be >= 1"),
        ("--val-fraction", "1", "--val-fraction must be in [0, 1)"),
    ],
)
def test_out_of_range_flags_are_one_line_errors(tmp_path, capsys, flag, value, message):
    from deas_vla.cli import main

    code = main(["train-critic", "--dataset", str(tmp_path), "--output", str(tmp_path / "o"), flag, value])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0]
    assert not (tmp_path / "o").exists()  # nothing written for a rejected run


def test_cli_help_lists_every_hyperparameter(capsys):
    from deas_vla.cli import main

    with pytest.raises(SystemExit):
        main(["train-critic", "--help"])
    text = capsys.readouterr().out
    for flag in (
        "--horizon",
        "--gamma1",
        "--gamma2",
        "--expectile",
        "--steps",
        "--batch-size",
        "--lr",
        "--q-hidden",
        "--v-hidden",
        "--support",
        "--reward",
        "--resume",
        "--embeddings",
        "--embedding-key",
    ):
        assert flag in text
