"""The QC critic through ``train-critic --bootstrap policy-max``: its target, its chunk table, and the
trainer's resume, checks and errors, as DEAS has them.

Real files and processes: chunk tables written by :meth:`PolicyChunks.save` (and by
:func:`deas_vla.recipes.qc.write_policy_chunks` from a LeRobot v3 dataset written by the project's
writer), a run killed with SIGKILL and resumed, tables edited, cut short or made for other data.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from deas_vla.cli import main
from deas_vla.critic import Critic, CriticConfig
from deas_vla.data.chunks import ChunkBatch
from deas_vla.errors import DeasError
from deas_vla.objective import Learner
from deas_vla.train import PolicyChunks, TrainConfig, frames_digest, prepare_data, train_critic
from tests.fixtures.problems import countdown_rollouts
from tests.fixtures.processes import run_python

REPO = Path(__file__).parent.parent
SMALL = dict(horizon=4, batch_size=16, q_hidden=(16,), v_hidden=(16,), val_fraction=0.2, progress=False)
K = 3


def _rollouts():
    return countdown_rollouts(num_episodes=16, max_len=14)


def _table(cfg: TrainConfig, rollouts, path: Path, seed: int = 0) -> Path:
    """A chunk table of K random chunks at every frame of ``rollouts`` (what an actor would give)."""
    data = prepare_data(cfg, rollouts)
    frames = torch.arange(rollouts.num_frames)
    g = torch.Generator().manual_seed(seed)
    chunks = torch.randn(len(frames), K, cfg.horizon, rollouts.action.shape[1], generator=g)
    info = {"policy": "random", "samples": K, "horizon": cfg.horizon, "dataset": frames_digest(data)}
    return PolicyChunks(frames, chunks, info).save(path)


def _qc(out: Path, table: Path, **kw) -> TrainConfig:
    base = {**SMALL, "steps": 40, "save_every": 20, "eval_every": 1000, **kw}
    return TrainConfig(output=str(out), bootstrap="policy-max", policy_chunks=str(table), **base)


# ---- the target ----------------------------------------------------------------------------------
def _batch(b: int, terminal: list[bool]) -> ChunkBatch:
    g = torch.Generator().manual_seed(0)
    return ChunkBatch(
        embedding=torch.randn(b, 10, generator=g),
        state=torch.randn(b, 9, generator=g),
        chunks=torch.randn(b, 16, 7, generator=g),
        chunk_return=torch.linspace(-3, -1, b),
        discount=torch.tensor([0.0 if t else 0.99**16 for t in terminal]),
        next_embedding=torch.randn(b, 10, generator=g),
        next_state=torch.randn(b, 9, generator=g),
    )


def test_qc_target_bootstraps_from_the_best_policy_chunk() -> None:
    torch.manual_seed(0)
    critic = Critic(CriticConfig(embedding_dim=10, state_dim=9, action_dim=7, q_hidden=(32,), v_hidden=(32,)))
    learner = Learner(critic, 0.7, bootstrap="policy-max")
    b = 5
    batch = _batch(b, [False, True, False, False, False])
    now, nxt = torch.randn(b, K, 16, 7), torch.randn(b, K, 16, 7)
    y, v_logits, bootstrap = learner.policy_max_targets(batch, now, nxt)
    # by hand: lower target head per policy chunk at s_{t+H}, then the best chunk
    q = critic.hl.to_value(critic.q_logits(batch.next_embedding, batch.next_state, nxt, net=learner.target_q))
    expected = q.min(0).values.max(-1).values
    torch.testing.assert_close(bootstrap, expected)
    torch.testing.assert_close(y, batch.chunk_return + batch.discount * expected)
    assert y[1] == batch.chunk_return[1]  # a terminal chunk is not bootstrapped
    # the bootstrap is the max over chunks: adding a copy of the best chunk changes nothing
    best = q.min(0).values.argmax(-1)
    _, _, boot2 = learner.policy_max_targets(
        batch, now, torch.cat([nxt, nxt[torch.arange(b), best][:, None]], 1)
    )
    torch.testing.assert_close(boot2, bootstrap)
    # V's target: the lower head of the best chunk at s_t
    q_now = critic.hl.to_value(critic.q_logits(batch.embedding, batch.state, now, net=learner.target_q))
    best_now = q_now.min(0).values.argmax(-1)
    torch.testing.assert_close(critic.hl.to_value(v_logits), q_now.min(0).values[torch.arange(b), best_now])
    # one optimiser step moves Q; the target network does not learn by gradient
    loss, stats = learner(batch, now, nxt)
    loss.backward()
    assert all(p.grad is None for p in learner.target_q.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in critic.q.parameters())
    assert math.isfinite(float(stats["value/bootstrap_max_q"]))
    with pytest.raises(ValueError, match="needs the actor's chunks"):
        learner(batch)


def test_qc_v_is_unweighted_and_deas_v_expectile_weighted() -> None:
    """The same batch and weights: QC's V loss is the plain cross-entropy, DEAS's the tau-weighted one."""
    torch.manual_seed(1)
    critic = Critic(CriticConfig(embedding_dim=10, state_dim=9, action_dim=7, q_hidden=(8,), v_hidden=(8,)))
    batch = _batch(6, [False] * 6)
    now, nxt = torch.randn(6, K, 16, 7), torch.randn(6, K, 16, 7)
    qc, deas = Learner(critic, 0.9, "policy-max"), Learner(critic, 0.9, "value")
    _, stats = qc(batch, now, nxt)
    _, v_logits, _ = qc.policy_max_targets(batch, now, nxt)
    v = critic.v_logits(batch.embedding, batch.state)
    plain = -(torch.softmax(v_logits, -1) * torch.log_softmax(v, -1)).sum(-1).mean()
    torch.testing.assert_close(stats["loss/v"], plain)
    _, deas_stats = deas(batch)
    assert "value/q_target_min" in deas_stats and "value/bootstrap_max_q" not in deas_stats


# ---- the trainer -----------------------------------------------------------------------------------
_SCRIPT = """
import torch
torch.set_num_threads(1)
from tests.fixtures.problems import countdown_rollouts
from deas_vla.train import TrainConfig, train_critic
cfg = TrainConfig(output={out!r}, steps={steps}, save_every=20, eval_every=40, resume={resume},
                  bootstrap="policy-max", policy_chunks={table!r}, **{small!r})
train_critic(cfg, countdown_rollouts(num_episodes=16, max_len=14))
"""


def _run(out: Path, table: Path, steps: int, resume: bool, kill_after: str | None = None) -> None:
    code = _SCRIPT.format(out=str(out), table=str(table), steps=steps, resume=resume, small=SMALL)
    run_python(code, out / "checkpoints" / kill_after if kill_after else None)


def test_a_killed_qc_run_resumes_to_the_same_weights(tmp_path) -> None:
    table = _table(TrainConfig(**SMALL), _rollouts(), tmp_path / "policy_chunks.safetensors")
    steps = 80
    _run(tmp_path / "straight", table, steps, resume=False)
    _run(tmp_path / "killed", table, steps, resume=False, kill_after="step-00000040")
    assert not (tmp_path / "killed" / "model.safetensors").exists()
    _run(tmp_path / "killed", table, steps, resume=True)
    a = load_file(tmp_path / "straight" / "model.safetensors")
    b = load_file(tmp_path / "killed" / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    for name in ("straight", "killed"):
        out = tmp_path / name
        assert not (out / ".lock").exists()
        rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        assert {"loss/q", "loss/v", "value/bootstrap_max_q", "heldout/v_start_auroc"} <= set().union(*rows)
    critic = Critic.from_pretrained(tmp_path / "killed")
    assert critic.config.metadata["objective"] == "qc" and critic.config.metadata["qc_policy_chunks"] == K
    assert "expectile" not in critic.config.metadata  # QC's target does not use it
    saved = json.loads((tmp_path / "killed" / "train_config.json").read_text())
    assert (
        saved["bootstrap"] == "policy-max"
        and saved["policy_chunks_digest"] == PolicyChunks.read_info(table)["digest"]
    )


def test_qc_and_deas_differ_only_in_the_bootstrap(tmp_path) -> None:
    """Same seed, data, network and batches: the first Q loss is the same cross-entropy form, but
    the targets (and so the weights after training) differ."""
    r = _rollouts()
    table = _table(TrainConfig(**SMALL), r, tmp_path / "t.safetensors")
    qc = train_critic(_qc(tmp_path / "qc", table, steps=20), r)
    deas = train_critic(
        TrainConfig(output=str(tmp_path / "deas"), **{**SMALL, "steps": 20, "save_every": 20}), r
    )
    a, b = load_file(qc / "model.safetensors"), load_file(deas / "model.safetensors")
    assert a.keys() == b.keys()
    assert torch.equal(a["embedding_mean"], b["embedding_mean"]) and torch.equal(
        a["state_std"], b["state_std"]
    )
    assert not torch.equal(a["q.weights.0"], b["q.weights.0"])


def test_resume_takes_a_moved_copy_of_the_table_and_refuses_another(tmp_path, capsys) -> None:
    r = _rollouts()
    table = _table(TrainConfig(**SMALL), r, tmp_path / "t.safetensors")
    out = tmp_path / "run"
    train_critic(_qc(out, table, steps=20), r)
    moved = tmp_path / "elsewhere.safetensors"
    moved.write_bytes(table.read_bytes())
    train_critic(_qc(out, moved, steps=40, resume=True), r)
    assert "resumed from" in capsys.readouterr().out
    other = _table(TrainConfig(**SMALL), r, tmp_path / "other.safetensors", seed=1)
    with pytest.raises(DeasError, match=r"changed settings \['policy_chunks_digest'\]"):
        train_critic(_qc(out, other, steps=60, resume=True), r)
    assert not (out / ".lock").exists()


def _edit(path: Path, **tensors: torch.Tensor) -> None:
    old = load_file(path)
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
    save_file({**old, **tensors}, str(path), metadata=meta)


@pytest.mark.parametrize(
    "damage, message",
    [
        ("missing", r"no such file"),
        ("cut short", r"not a readable chunk table"),
        ("edited", r"do not match its digest \(edited or damaged\)"),
        ("no info", r"no chunk table info"),
        ("other dataset", r"made for another dataset"),
        ("other horizon", r"chunks of H = 5 and A = 2, this run needs H = 4"),
        ("frames missing", r"no chunks at \d+ of the \d+ frames training needs"),
        ("nan", r"non-finite actions"),
    ],
)
def test_a_bad_chunk_table_is_one_error_naming_it_and_leaves_no_lock(damage, message, tmp_path) -> None:
    r = _rollouts()
    cfg = TrainConfig(**SMALL)
    path = tmp_path / "t.safetensors"
    table = PolicyChunks.load(_table(cfg, r, path))
    if damage == "missing":
        path.unlink()
    elif damage == "cut short":
        path.write_bytes(path.read_bytes()[:100])
    elif damage == "edited":
        _edit(path, chunks=table.chunks + 1)
    elif damage == "no info":
        save_file({"frames": table.frames, "chunks": table.chunks}, str(path))
    elif damage == "other dataset":
        other = countdown_rollouts(num_episodes=16, max_len=14, seed=5)
        _table(cfg, other, path)
    elif damage == "other horizon":
        _table(dataclasses.replace(cfg, horizon=5), r, path)
    elif damage == "frames missing":
        PolicyChunks(table.frames[::2].clone(), table.chunks[::2].clone(), table.info).save(path)
    elif damage == "nan":
        chunks = table.chunks.clone()
        chunks[3, 0, 0, 0] = float("nan")
        PolicyChunks(table.frames, chunks, table.info).save(path)
    out = tmp_path / "run"
    with pytest.raises(DeasError, match=message) as err:
        train_critic(_qc(out, path), r)
    assert str(path) in str(err.value)
    assert not out.exists()  # a refused fresh run leaves no folder (and no .lock) behind


def test_bootstrap_flags_are_one_line_errors_before_any_file(tmp_path, capsys) -> None:
    base = ["train-critic", "--dataset", str(tmp_path), "--output", str(tmp_path / "o")]
    for flags, message in (
        (["--bootstrap", "policy-max"], "error: --bootstrap policy-max needs --policy-chunks"),
        (
            ["--policy-chunks", str(tmp_path / "t")],
            "error: --policy-chunks is read by --bootstrap policy-max only",
        ),
        (
            ["--bootstrap", "policy-max", "--policy-chunks", str(tmp_path / "t")],
            f"error: --policy-chunks {tmp_path / 't'}: no such file",
        ),
    ):
        assert main(base + flags) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(message), err
    assert not (tmp_path / "o").exists()


# ---- the table from a policy (deas_vla.recipes.qc) ------------------------------------------------------
def test_write_policy_chunks_covers_the_training_frames_and_is_reused(tmp_path) -> None:
    from deas_vla.data.synthetic import write_synthetic_lerobot_v3
    from deas_vla.recipes.qc import write_policy_chunks

    data = write_synthetic_lerobot_v3(tmp_path / "data", 10, dim=2, max_steps=16)
    cfg = TrainConfig(
        dataset=str(data),
        output=str(tmp_path / "qc"),
        embedding_key=None,
        state_key="observation.state",
        **{**SMALL, "steps": 10, "save_every": 10},
    )
    calls = []

    def sample(obs: dict[str, np.ndarray], k: int) -> np.ndarray:
        state = obs["observation.state"]
        calls.append(len(state))
        return (
            np.repeat(np.tanh(state[:, :2])[:, None, None, :], 6, axis=2).repeat(k, axis=1).astype(np.float32)
        )

    path = write_policy_chunks(
        cfg, sample, 2, tmp_path / "qc" / "policy_chunks.safetensors", policy_name="tanh"
    )
    table = PolicyChunks.load(path)
    d = prepare_data(cfg)
    needed = torch.unique(torch.cat([d.train.rows, d.train.next_rows]))
    assert torch.equal(table.frames, needed) and table.chunks.shape == (len(needed), 2, 4, 2)
    assert table.info["policy"] == "tanh" and sum(calls) == len(needed)
    stamp = path.stat().st_mtime_ns
    assert (
        write_policy_chunks(cfg, sample, 2, path, policy_name="tanh") == path
        and path.stat().st_mtime_ns == stamp
    )
    write_policy_chunks(cfg, sample, 3, path, policy_name="tanh")  # other settings: made again
    assert PolicyChunks.load(path).chunks.shape[1] == 3
    out = train_critic(dataclasses.replace(cfg, bootstrap="policy-max", policy_chunks=str(path)))
    assert Critic.from_pretrained(out).config.metadata["qc_policy_chunks"] == 3


# ---- the lock and the seed (issue 31) ---------------------------------------------------------------
def test_seed_out_of_range_is_one_error_before_any_file(tmp_path, capsys) -> None:
    from deas_vla.data.synthetic import write_synthetic_lerobot_v3

    data = write_synthetic_lerobot_v3(tmp_path / "data", 4, dim=2, max_steps=12)
    args = ["train-critic", "--dataset", str(data), "--output", str(tmp_path / "o"), "--seed"]
    proc = subprocess.run(  # the command as a user runs it (it used to end in a ValueError, leaving .lock)
        [sys.executable, "-m", "deas_vla.cli", *args, "-1"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["error: --seed must be in [0, 18446744073709550], got -1"]
    assert main([*args, str(2**64)]) == 2
    assert capsys.readouterr().err.strip() == f"error: --seed must be in [0, 18446744073709550], got {2**64}"
    assert not (tmp_path / "o").exists()


def test_no_exit_leaves_the_lock_behind(tmp_path) -> None:
    r = _rollouts()
    ok = tmp_path / "ok"
    train_critic(TrainConfig(output=str(ok), **{**SMALL, "steps": 5, "save_every": 5}), r)
    assert (ok / "model.safetensors").is_file() and not (ok / ".lock").exists()
    # fails after the lock (every episode shorter than H): the folder this run made goes too
    with pytest.raises(DeasError, match="shorter than H = 40"):
        train_critic(TrainConfig(output=str(tmp_path / "fresh"), **{**SMALL, "horizon": 40}), r)
    assert not (tmp_path / "fresh").exists()
    # the same failure in a folder that was there keeps the folder and what it held
    (tmp_path / "kept").mkdir()
    (tmp_path / "kept" / "notes.txt").write_text("mine")
    with pytest.raises(DeasError, match="shorter than H = 40"):
        train_critic(TrainConfig(output=str(tmp_path / "kept"), **{**SMALL, "horizon": 40}), r)
    assert sorted(p.name for p in (tmp_path / "kept").iterdir()) == ["notes.txt"]
    # a run killed with SIGKILL cannot remove its .lock: the stale file locks nothing
    (ok / ".lock").write_text("999999")
    train_critic(TrainConfig(output=str(ok), resume=True, **{**SMALL, "steps": 10, "save_every": 5}), r)
    assert not (ok / ".lock").exists()
