"""train-critic and the critic folder under faults: each bad input or fault is one clear error, nothing lost.

Real processes and files: a diverging run, two concurrent runs on one output, a full disk (ENOSPC
injected where the checkpoint writer calls safetensors), damaged checkpoints, moved runs, umask,
files left by a kill, strict JSON, and critic folders with bad configs or weights.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

import deas_vla.checkpoint as checkpoint
from deas_vla.cli import main
from deas_vla.critic import Critic, CriticConfig
from deas_vla.errors import DeasError
from deas_vla.objective import Learner
from deas_vla.train import TrainConfig, train_critic
from tests.fixtures.problems import countdown_rollouts

REPO = Path(__file__).parent.parent
SMALL = dict(horizon=4, batch_size=16, q_hidden=(16,), v_hidden=(16,), val_fraction=0.2, progress=False)


def _cfg(out: Path, **kw) -> TrainConfig:
    return TrainConfig(output=str(out), **{**SMALL, "steps": 40, "save_every": 20, "eval_every": 1000, **kw})


def _data():
    return countdown_rollouts(num_episodes=20, max_len=16)


def test_a_diverging_run_stops_naming_the_step_and_keeps_the_last_finite_checkpoint(
    tmp_path, monkeypatch
) -> None:
    calls = {"n": 0}
    forward = Learner.forward

    def diverge_after_25(self, batch):  # the loss of a run whose weights blew up at step 26
        loss, stats = forward(self, batch)
        calls["n"] += 1
        return (loss * float("nan") if calls["n"] > 25 else loss), stats

    monkeypatch.setattr(Learner, "forward", diverge_after_25)
    out = tmp_path / "run"
    with pytest.raises(
        DeasError, match=r"diverged: the loss became non-finite at step 26 .*step-00000020 is kept"
    ):
        train_critic(_cfg(out), _data())
    assert not (out / "model.safetensors").exists()
    kept = load_file(out / "checkpoints" / "step-00000020" / "model.safetensors")
    assert all(torch.isfinite(v).all() for v in kept.values())
    assert not (out / "checkpoints" / "step-00000040").exists()


@pytest.mark.parametrize(
    "flags",
    [["--sigma-ratio", "inf"], ["--weight-decay", "inf"], ["--lr", "nan"], ["--v-min=-inf", "--v-max", "0"]],
)
def test_non_finite_float_flags_are_refused(flags, tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["train-critic", "--dataset", str(tmp_path), "--output", str(tmp_path / "o"), *flags])
    assert exit_.value.code == 2
    assert "finite" in capsys.readouterr().err


def test_out_of_range_floats_are_refused_by_the_config() -> None:
    for kw, flag in (
        ({"sigma_ratio": float("inf")}, "--sigma-ratio"),
        ({"lr": 1e30}, "--lr"),
        ({"v_min": -1e38, "v_max": 3e38}, "--v-min"),
    ):
        with pytest.raises(DeasError, match=flag):
            TrainConfig(dataset="d", **kw).validate()


def test_rewards_near_the_float32_limit_are_refused_with_the_reward_range(tmp_path) -> None:
    r = _data()
    r.reward = np.full(r.num_frames, 1e37, dtype=np.float32)
    with pytest.raises(DeasError, match=r"rewards in \[1e\+37, 1e\+37\].*too large for float32"):
        train_critic(_cfg(tmp_path / "o", reward="reward"), r)


_LONG = """
import torch
torch.set_num_threads(1)
from tests.fixtures.problems import countdown_rollouts
from deas_vla.train import TrainConfig, train_critic
train_critic(TrainConfig(output={out!r}, steps=100000, save_every=100000, horizon=4, batch_size=8,
                         q_hidden=(8,), v_hidden=(8,), val_fraction=0.0, progress=False),
             countdown_rollouts(num_episodes=10, max_len=12))
"""


def test_a_second_run_on_the_same_output_is_refused(tmp_path) -> None:
    out = tmp_path / "shared"
    first = subprocess.Popen([sys.executable, "-c", _LONG.format(out=str(out))], cwd=REPO)
    try:
        deadline = time.time() + 120
        while not (out / "train_config.json").exists():
            assert first.poll() is None and time.time() < deadline, "the first run did not start"
            time.sleep(0.2)
        with pytest.raises(DeasError, match=rf"another train-critic run \(pid {first.pid}\)"):
            train_critic(_cfg(out), _data())
    finally:
        first.kill()
        first.wait()
    # the lock dies with its process: a new run may now use the folder (after --resume or a new folder)
    train_critic(_cfg(tmp_path / "fresh"), _data())


def test_output_under_a_file_or_unwritable_is_refused_before_loading(tmp_path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(DeasError, match="is a file, not a folder"):
        train_critic(_cfg(tmp_path / "file" / "run", dataset="/nonexistent"))
    with pytest.raises(DeasError, match="not writable"):
        train_critic(_cfg(Path("/proc/self/deas-run"), dataset="/nonexistent"))


def _fail_writes(monkeypatch, when) -> None:
    real = checkpoint.save_file

    def save_file(tensors, path, metadata=None):
        if when(str(path)):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(tensors, path, metadata=metadata)

    monkeypatch.setattr(checkpoint, "save_file", save_file)


def test_disk_full_while_checkpointing_names_the_path_and_keeps_the_previous_one(
    tmp_path, monkeypatch
) -> None:
    out = tmp_path / "run"
    _fail_writes(monkeypatch, lambda p: ".tmp-step-00000040" in p)
    with pytest.raises(
        DeasError,
        match=r"step 40 \(No space left on device\); the previous checkpoint .*step-00000020 is intact",
    ):
        train_critic(_cfg(out), _data())
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step-00000020"]
    monkeypatch.undo()
    train_critic(_cfg(out, resume=True), _data())  # resumes from the intact checkpoint
    assert (out / "model.safetensors").is_file()


def test_disk_full_while_saving_the_critic_keeps_the_checkpoint(tmp_path, monkeypatch) -> None:
    out = tmp_path / "run"
    _fail_writes(monkeypatch, lambda p: Path(p).name.startswith(".model.safetensors"))
    with pytest.raises(DeasError, match=r"cannot write the trained critic .*step-00000040 is intact"):
        train_critic(_cfg(out), _data())
    assert not (out / "model.safetensors").exists() and not list(out.glob(".*.tmp"))


def _damage(kind: str, ckpt: Path) -> None:
    if kind == "missing optimizer":
        (ckpt / "optimizer.safetensors").unlink()
    elif kind == "truncated model":
        data = (ckpt / "model.safetensors").read_bytes()
        (ckpt / "model.safetensors").write_bytes(data[: len(data) // 2])
    elif kind == "state without step":
        (ckpt / "state.json").write_text(json.dumps({"optimizer": {}}))
    elif kind == "step of wrong type":
        state = json.loads((ckpt / "state.json").read_text())
        (ckpt / "state.json").write_text(json.dumps({**state, "step": "40"}))
    elif kind == "wrong shape":
        tensors = load_file(ckpt / "target.safetensors")
        tensors["weights.0"] = torch.zeros(1, 2, 3)
        save_file(tensors, ckpt / "target.safetensors")


@pytest.mark.parametrize(
    "kind",
    ["missing optimizer", "truncated model", "state without step", "step of wrong type", "wrong shape"],
)
def test_resume_falls_back_past_a_damaged_newest_checkpoint(kind, tmp_path, capsys) -> None:
    torch.set_num_threads(1)
    straight = tmp_path / "straight"
    train_critic(_cfg(straight, steps=60), _data())
    out = tmp_path / "damaged"
    train_critic(_cfg(out, steps=40), _data())
    _damage(kind, out / "checkpoints" / "step-00000040")
    train_critic(_cfg(out, steps=60, resume=True), _data())
    log = capsys.readouterr().out
    assert "skipping damaged checkpoint" in log and "step-00000040" in log
    assert "resumed from" in log and "step-00000020 at step 20" in log
    a, b = load_file(straight / "model.safetensors"), load_file(out / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)  # resumed from 20: same weights as never stopped


def test_resume_with_every_checkpoint_damaged_says_what_is_damaged(tmp_path) -> None:
    out = tmp_path / "run"
    train_critic(_cfg(out, steps=40), _data())
    for ckpt in (out / "checkpoints").iterdir():
        (ckpt / "optimizer.safetensors").unlink()
    with pytest.raises(
        DeasError, match=r"no usable checkpoint.*step-00000040/optimizer.safetensors: missing"
    ):
        train_critic(_cfg(out, steps=60, resume=True), _data())


def test_resume_compares_resolved_paths_and_allows_a_moved_run(tmp_path, monkeypatch) -> None:
    from deas_vla.data.synthetic import write_synthetic_lerobot_v3

    monkeypatch.chdir(tmp_path)
    write_synthetic_lerobot_v3(tmp_path / "data", 12, dim=1, max_steps=20)
    kw = dict(SMALL, steps=20, save_every=10, embedding_key=None, state_key="observation.state")
    train_critic(TrainConfig(dataset="./data", output="run", **{**kw, "steps": 10}))
    shutil.move("run", "moved")
    train_critic(TrainConfig(dataset=str(tmp_path / "data") + "/", output="./moved/", resume=True, **kw))
    assert Critic.from_pretrained("moved").config.horizon == 4


def test_files_honour_the_umask_and_leftovers_of_a_kill_are_swept(tmp_path) -> None:
    out = tmp_path / "run"
    old = os.umask(0o022)
    try:
        train_critic(_cfg(out, steps=20), _data())
        leftovers = [out / "checkpoints" / ".tmp-step-00000030-abc", out / ".model.safetensors.x1.tmp"]
        leftovers[0].mkdir()
        (leftovers[0] / "model.safetensors").write_bytes(b"partial")
        leftovers[1].write_bytes(b"partial")
        train_critic(_cfg(out, steps=40, resume=True), _data())
    finally:
        os.umask(old)
    assert not any(p.exists() for p in leftovers)
    assert (out / "model.safetensors").stat().st_mode & 0o777 == 0o644
    assert (out / "checkpoints" / "step-00000040").stat().st_mode & 0o777 == 0o755


def test_metrics_and_eval_are_strict_json(tmp_path) -> None:
    out = tmp_path / "run"
    train_critic(_cfg(out, steps=20, eval_every=10), _data())  # every episode succeeds: AUROC undefined

    def refuse(name):
        raise AssertionError(f"non-JSON constant {name}")

    rows = [
        json.loads(line, parse_constant=refuse) for line in (out / "metrics.jsonl").read_text().splitlines()
    ]
    assert any(r.get("heldout/v_start_auroc", 0) is None for r in rows)
    assert json.loads((out / "eval.json").read_text(), parse_constant=refuse)["v_start_auroc"] is None


def test_heldout_episodes_too_short_for_a_chunk_are_reported(tmp_path, capsys) -> None:
    r = countdown_rollouts(num_episodes=20, min_len=2, max_len=16, seed=3)
    train_critic(_cfg(tmp_path / "run", steps=5, val_fraction=0.1, save_every=5), r)
    log = capsys.readouterr().out
    assert "held-out" in log


# ---- the critic folder -------------------------------------------------------------------------
@pytest.fixture
def critic_dir(tmp_path) -> Path:
    c = Critic(
        CriticConfig(embedding_dim=2, state_dim=3, action_dim=2, horizon=4, q_hidden=(8,), v_hidden=(8,))
    )
    return c.save_pretrained(tmp_path / "critic") or tmp_path / "critic"


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("q_hidden", ["a"], r"field 'q_hidden'\[0\] must be an integer"),
        ("num_q", 2.5, r"field 'num_q' must be an integer, got 2.5"),
        ("state_dim", 10**12, r"state_dim"),
        ("v_min", "low", r"field 'v_min' must be a number"),
        ("format_version", 99, r"newer than this deas-vla reads"),
        ("colour", "red", r"unknown field\(s\) \['colour'\]"),
    ],
)
def test_critic_config_of_wrong_types_or_sizes_is_one_error_naming_the_field(
    critic_dir, field, value, message
) -> None:
    cfg = json.loads((critic_dir / "config.json").read_text())
    (critic_dir / "config.json").write_text(json.dumps({**cfg, field: value}))
    with pytest.raises(DeasError, match=message) as err:
        Critic.from_pretrained(critic_dir)
    assert "config.json" in str(err.value)


def test_critic_folder_damage_is_one_error_naming_the_file(critic_dir) -> None:
    (critic_dir / "config.json").write_bytes(b"\xff\xfe\x00{")
    with pytest.raises(DeasError, match=r"config.json: not valid UTF-8 JSON"):
        Critic.from_pretrained(critic_dir)


def test_non_finite_weights_are_refused_on_load_and_never_saved(critic_dir, tmp_path) -> None:
    state = load_file(critic_dir / "model.safetensors")
    state["v.weights.0"][0, 0, 0] = float("nan")
    save_file(state, critic_dir / "model.safetensors")
    with pytest.raises(DeasError, match=r"model.safetensors: non-finite weights in \['v.weights.0'\]"):
        Critic.from_pretrained(critic_dir)
    c = Critic(
        CriticConfig(embedding_dim=0, state_dim=1, action_dim=1, horizon=2, q_hidden=(4,), v_hidden=(4,))
    )
    with torch.no_grad():
        c.q.weights[0].fill_(float("inf"))
    with pytest.raises(DeasError, match="refusing to save a critic with non-finite weights"):
        c.save_pretrained(tmp_path / "bad")
    assert not (tmp_path / "bad" / "model.safetensors").exists()


def test_critic_hub_api_offline_local_folder_and_model_card(critic_dir, monkeypatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    c = Critic.from_pretrained(str(critic_dir), revision="main")
    assert (
        c.config.format_version == 1
        and json.loads((critic_dir / "config.json").read_text())["format_version"] == 1
    )
    card = (critic_dir / "README.md").read_text()
    assert "library_name: deas-vla" in card and "horizon H = 4" in card
    with pytest.raises(DeasError, match=r"deas/no-such-critic: no such critic folder"):
        Critic.from_pretrained("deas/no-such-critic")


# ---- the resume scaffold (deas_vla.checkpoint.RunFolder) ---------------------------------------------
def test_run_folder_locks_resumes_saves_and_cleans_up(tmp_path) -> None:
    out = tmp_path / "run"
    settings = {"lr": 0.1, "steps": 10}

    def folder(resume: bool, **kw) -> checkpoint.RunFolder:
        return checkpoint.RunFolder(out, "finetune", "cfg.json", {**settings, **kw}, resume, {"steps"})

    with folder(False) as run:
        assert run.resume_from(lambda c: checkpoint.load_checkpoint(c)) == 0
        with pytest.raises(DeasError, match=rf"another finetune run \(pid {os.getpid()}\)"):
            folder(False).__enter__()
        run.write_config()
        run.save(5, {"model": {"w": torch.ones(2)}}, {"step": 5})
        assert (out / ".lock").read_text() == str(os.getpid())
    assert not (out / ".lock").exists()
    with folder(True, steps=20) as run:  # steps may change on --resume
        seen = []
        assert run.resume_from(lambda c: seen.append(c) or checkpoint.load_checkpoint(c)) == 5
        assert seen == [out / "checkpoints" / "step-00000005"] and run.last == seen[0]
    with pytest.raises(DeasError, match=r"changed settings \['lr'\]"):
        folder(True, lr=0.2).__enter__()
    assert not (out / ".lock").exists()  # a refusal on entering releases the lock too
    with pytest.raises(DeasError, match=r"already holds checkpoints"):
        folder(False).__enter__()
    # a failed fresh run removes the folder it made, a failure in a folder it found keeps it
    fresh = tmp_path / "fresh"
    with pytest.raises(RuntimeError), checkpoint.RunFolder(fresh, "x", "c.json", {}, False, set()):
        raise RuntimeError("data unreadable")
    assert not fresh.exists()
    with pytest.raises(RuntimeError), folder(True):
        raise RuntimeError("data unreadable")
    assert sorted(p.name for p in out.iterdir()) == ["cfg.json", "checkpoints"]


def test_run_folder_write_failures_name_the_intact_checkpoint(tmp_path, monkeypatch) -> None:
    with checkpoint.RunFolder(tmp_path / "run", "x", "c.json", {}, False, set()) as run:
        run.save(1, {"model": {"w": torch.ones(1)}}, {"step": 1})
        _fail_writes(monkeypatch, lambda p: True)
        with pytest.raises(DeasError, match=r"checkpoint of step 2 \(No space left.*step-00000001 is intact"):
            run.save(2, {"model": {"w": torch.ones(1)}}, {"step": 2})
        with pytest.raises(
            DeasError, match=r"cannot write the final policy \(No space left.*step-00000001 is intact"
        ):
            with run.writing("the final policy"):
                checkpoint.atomic_save_safetensors(
                    {"w": torch.ones(1)}, tmp_path / "run" / "model.safetensors"
                )


def test_settings_newer_than_the_saved_file_take_their_defaults_on_resume(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    train_critic(_cfg(out, steps=20), _data())
    saved = json.loads((out / "train_config.json").read_text())
    for key in ("bootstrap", "policy_chunks"):  # a run folder from before --bootstrap existed
        del saved[key]
    (out / "train_config.json").write_text(json.dumps(saved))
    train_critic(_cfg(out, steps=40, resume=True), _data())
    assert "resumed from" in capsys.readouterr().out
    # a folder whose run wrote no checkpoint starts afresh under the new settings
    shutil.rmtree(out / "checkpoints")
    train_critic(_cfg(out, steps=20, resume=True, q_hidden=(8,)), _data())
    assert Critic.from_pretrained(out).config.q_hidden == (8,)


def test_a_checkpoint_with_tied_weights_saves_and_loads_back(tmp_path):
    from safetensors.torch import load_file

    from deas_vla.checkpoint import save_checkpoint

    tied = torch.nn.Linear(3, 4)
    model = torch.nn.ModuleDict({"embed": tied, "head": torch.nn.Linear(3, 4)})
    model["head"].weight = tied.weight  # an lm_head tied to its embedding, as VLM backbones do
    final = save_checkpoint(tmp_path, 1, {"model": model.state_dict()}, {"step": 1})
    loaded = load_file(str(final / "model.safetensors"))
    assert torch.equal(loaded["embed.weight"], loaded["head.weight"])
    other = torch.nn.ModuleDict({"embed": torch.nn.Linear(3, 4), "head": torch.nn.Linear(3, 4)})
    other["head"].weight = other["embed"].weight
    other.load_state_dict(loaded)
    assert torch.equal(other["head"].weight, tied.weight) and other["head"].weight is other["embed"].weight
