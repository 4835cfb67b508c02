"""`deas-vla finetune`: weighted BC of real LeRobot Diffusion / ACT policies on datasets written by lerobot."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from deas_vla import DeasError

pytest.importorskip("lerobot")
pytestmark = pytest.mark.usefixtures("one_torch_thread")

REPO = Path(__file__).resolve().parents[1]

FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (3,), "names": None},
    "observation.environment_state": {"dtype": "float32", "shape": (5,), "names": None},
    "action": {"dtype": "float32", "shape": (2,), "names": None},
    "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
    "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    "next.done": {"dtype": "bool", "shape": (1,), "names": None},
}


def write_dataset(root: Path, lengths: list[int], succeed: list[bool], seed: int) -> Path:
    """A LeRobot v3.0 folder written by lerobot's own writer (state, environment state, 2-D actions)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create("deas/finetune", fps=10, features=FEATURES, root=root, use_videos=False)
    for n, ok in zip(lengths, succeed, strict=True):
        for t in range(n):
            last = t == n - 1
            ds.add_frame(
                {
                    "observation.state": rng.normal(size=3).astype(np.float32),
                    "observation.environment_state": rng.normal(size=5).astype(np.float32),
                    "action": rng.uniform(-1, 1, 2).astype(np.float32),
                    "next.reward": np.array([float(last and ok)], np.float32),
                    "next.success": np.array([last and ok]),
                    "next.done": np.array([last]),
                    "task": "lift",
                }
            )
        ds.save_episode()
    ds.finalize()
    return root


def write_scores(
    dataset: Path, out: Path, adv: np.ndarray, *, success=True, critic_hash="fake", columns_set=None
) -> Path:
    """A scores file as `deas-vla score` writes it, with a chosen advantage vector (``q = adv, v = 0``)
    and, in ``columns_set``, columns replaced by chosen values."""
    from deas_vla.data.load import load_rollouts
    from deas_vla.score import SCORES_VERSION, _write_parquet, dataset_fingerprint, score_table

    r = load_rollouts(dataset, extra_keys=("index",))
    index = r.extra["index"].astype(np.int64)
    finite = np.nan_to_num(adv, nan=0.0, posinf=0.0)
    columns, summary = score_table(r, index, finite, np.zeros_like(finite))
    columns["advantage"] = adv
    if success is None:
        columns["success"] = None
    elif success is False:
        columns["success"] = np.zeros(len(adv), dtype=bool)
        columns["weight_filtered"] = np.zeros(len(adv))
    columns.update(columns_set or {})
    meta = {
        "version": SCORES_VERSION,
        "dataset": dataset_fingerprint(r, index),
        "critic": {"path": "elsewhere", "weights_hash": critic_hash},
        **summary,
    }
    out.mkdir(parents=True, exist_ok=True)
    _write_parquet(columns, out / "scores.parquet", meta)
    return out


def policy_config(folder: Path, kind: str) -> Path:
    """A LeRobot config.json with its "type", from the config class, tiny dims."""
    if kind == "diffusion":
        from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

        cfg = DiffusionConfig(
            n_obs_steps=2,
            horizon=8,
            n_action_steps=4,
            drop_n_last_frames=3,
            down_dims=(16, 32),
            diffusion_step_embed_dim=16,
            kernel_size=3,
            n_groups=4,
            num_train_timesteps=20,
            num_inference_steps=4,
            pretrained_backbone_weights=None,
            device="cpu",
        )
    else:
        from lerobot.policies.act.configuration_act import ACTConfig

        cfg = ACTConfig(
            chunk_size=5,
            n_action_steps=5,
            dim_model=16,
            n_heads=2,
            dim_feedforward=32,
            n_encoder_layers=1,
            n_decoder_layers=1,
            n_vae_encoder_layers=1,
            latent_dim=4,
            pretrained_backbone_weights=None,
            device="cpu",
        )
    folder.mkdir(parents=True, exist_ok=True)
    cfg._save_pretrained(folder)
    return folder / "config.json"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("finetune")
    rollouts = write_dataset(
        tmp / "rollouts", [12, 14, 9, 16, 11, 13], [True, False, True, False, False, True], 0
    )
    experts = write_dataset(tmp / "experts", [10, 12, 11], [True, True, True], 1)
    other = write_dataset(tmp / "other", [8, 9], [True, False], 2)
    n = 12 + 14 + 9 + 16 + 11 + 13
    adv = np.random.default_rng(3).normal(size=n)
    scores = write_scores(rollouts, tmp / "scores", adv)
    return {
        "tmp": tmp,
        "rollouts": rollouts,
        "experts": experts,
        "other": other,
        "adv": adv,
        "scores": scores,
        "diffusion": policy_config(tmp / "cfg_diffusion", "diffusion"),
        "act": policy_config(tmp / "cfg_act", "act"),
    }


def _cfg(data, **kw):
    from deas_vla.finetune import FinetuneConfig

    base = dict(
        dataset=[str(data["rollouts"])], steps=2, batch_size=8, progress=False, log_every=1, device="cpu"
    )
    return FinetuneConfig(**{**base, **kw})


def _load(path: Path):
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = json.loads((path / "config.json").read_text())
    policy = get_policy_class(cfg["type"]).from_pretrained(str(path)).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    return policy, pre, post


def _obs(batch: int = 2, n_obs: int | None = None) -> dict:
    g = torch.Generator().manual_seed(0)
    return {
        "observation.state": torch.randn(batch, 3, generator=g),
        "observation.environment_state": torch.randn(batch, 5, generator=g),
    }


# ---- sampling ----------------------------------------------------------------------------------
def test_frequencies_follow_the_weights_and_zero_weight_is_never_drawn():
    from deas_vla.finetune import step_batch

    w = np.array([0.0, 1.0, 2.0, 0.0, 4.0, 1.0, 0.0, 8.0])
    cdf = torch.from_numpy(np.cumsum(w))
    rows = torch.cat([step_batch(cdf, 256, seed=5, step=s) for s in range(200)])
    counts = np.bincount(rows.numpy(), minlength=len(w))
    assert counts[w == 0].tolist() == [0, 0, 0]
    expected = w / w.sum() * len(rows)
    assert np.abs(counts - expected)[w > 0].max() < 4 * np.sqrt(expected[w > 0]).max()  # within 4 sigma
    # a pure function of (seed, step): what resume relies on
    assert torch.equal(step_batch(cdf, 64, 5, 17), step_batch(cdf, 64, 5, 17))
    assert not torch.equal(step_batch(cdf, 64, 5, 17), step_batch(cdf, 64, 5, 18))


@pytest.fixture
def loaded(monkeypatch) -> list[int]:
    """Every dataset row ``finetune`` loads, in order (``FrameSource.__getitem__`` recorded)."""
    from deas_vla.finetune import FrameSource

    rows: list[int] = []
    original = FrameSource.__getitem__

    def record(self, row):
        rows.append(int(row))
        return original(self, row)

    monkeypatch.setattr(FrameSource, "__getitem__", record)
    return rows


def test_act_weighted_sampling_never_loads_a_zero_weight_frame(data, loaded):
    """ACT from scratch on experts (weight 0) + rollouts (advantage-filtered): count every frame loaded."""
    from deas_vla import finetune as ft

    out = ft.finetune(
        _cfg(
            data,
            dataset=[str(data["experts"]), str(data["rollouts"])],
            policy_config=str(data["act"]),
            scores=[str(data["scores"])],
            mode="advantage-filtered",
            expert_weight=0.0,
            steps=25,
            batch_size=16,
            output=str(data["tmp"] / "act"),
        )
    )
    n_experts = 10 + 12 + 11
    adv = data["adv"]
    positive = np.flatnonzero(adv >= np.sort(adv)[len(adv) - int(np.ceil(0.3 * len(adv)))]) + n_experts
    counts = np.bincount(loaded, minlength=n_experts + len(adv))
    assert len(loaded) == 25 * 16
    assert counts[:n_experts].sum() == 0  # experts: weight 0
    zero = np.setdiff1d(np.arange(n_experts, n_experts + len(adv)), positive)
    assert counts[zero].sum() == 0  # rollouts outside the top 30%
    assert (counts[positive] > 0).sum() >= 0.8 * len(positive)
    stats = json.loads((out / "weights.json").read_text())["stats"]
    assert stats["ess"] == pytest.approx(len(positive)) and stats["zero_fraction"] > 0.5
    policy, pre, post = _load(out)
    with torch.no_grad():
        action = post(policy.select_action(pre(_obs())))
    assert action.shape == (2, 2) and torch.isfinite(action).all()
    scalars = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert {"loss", "weights/ess", "batch/ess_fraction", "weights/mean", "frames_per_s"} <= set(scalars[-1])


def test_dataset_share_sets_each_datasets_part_of_every_batch(data, loaded, capsys):
    """``--dataset-share 3 --dataset-share 1``: 75% of the drawn frames are the experts' whatever the
    datasets' sizes (33 and 75 frames), and weights.json and the log say each dataset's share; a
    share for a dataset with nothing to draw, or a count that does not match, is one error line."""
    from deas_vla import finetune as ft
    from deas_vla.cli import main

    both = [str(data["experts"]), str(data["rollouts"])]
    out = ft.finetune(
        _cfg(
            data,
            dataset=both,
            policy_config=str(data["act"]),
            dataset_share=[3.0, 1.0],
            cache_frames=False,
            steps=20,
            batch_size=32,
            output=str(data["tmp"] / "share"),
        )
    )
    from_experts = np.mean(np.asarray(loaded) < 10 + 12 + 11)
    assert len(loaded) == 20 * 32 and abs(from_experts - 0.75) < 4 * np.sqrt(0.75 * 0.25 / len(loaded))
    notes = json.loads((out / "weights.json").read_text())["datasets"]
    assert [n["batch_share"] for n in notes] == [0.75, 0.25]
    # the effective sample size is that of the draws: 33 frames at 0.75 / 33 each, 75 at 0.25 / 75
    p = np.r_[np.full(33, 0.75 / 33), np.full(75, 0.25 / 75)]
    stats = json.loads((out / "weights.json").read_text())["stats"]
    assert stats["ess"] == pytest.approx(p.sum() ** 2 / (p**2).sum())
    assert "each batch draws 75% from experts, 25% from rollouts" in capsys.readouterr().out
    # without shares: in proportion to frames (x weights), as before
    plain = ft.finetune(
        _cfg(data, dataset=both, policy_config=str(data["act"]), steps=1, output=str(data["tmp"] / "no_share"))
    )
    notes = json.loads((plain / "weights.json").read_text())["datasets"]
    assert [n["batch_share"] for n in notes] == pytest.approx([33 / 108, 75 / 108])
    base = ["finetune", "--policy-config", str(data["act"]), "--no-progress", "--steps", "1"]
    for flags, message in [
        (["--dataset", both[0], "--dataset", both[1], "--dataset-share", "1"], "1 value(s) for 2 --dataset(s)"),
        (["--dataset", both[0], "--dataset-share", "-1"], "finite numbers >= 0 with a positive sum"),
        (
            ["--dataset", both[0], "--dataset", both[1], "--scores", str(data["scores"]), "--mode",
             "advantage-filtered", "--expert-weight", "0", "--dataset-share", "1", "--dataset-share", "1"],
            f"gives --dataset {both[0]} 50% of each batch, but none of its frames can be drawn",
        ),
    ]:  # fmt: skip
        target = data["tmp"] / f"share_bad_{len(flags)}"
        assert main([*base, *flags, "--output", str(target)]) == 2, flags
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("error: ") and message in err[-1], (flags, err)
        assert not (target / "model.safetensors").exists()


# ---- from scratch, then fine-tuned from the checkpoint -----------------------------------------------
def test_diffusion_from_scratch_then_awr_finetune_reloads_and_predicts(data):
    from safetensors.torch import load_file

    from deas_vla import Critic, ValueGuidedSampler
    from deas_vla.finetune import finetune
    from deas_vla.score import ScoreConfig, score_dataset
    from deas_vla.train import TrainConfig, train_critic

    tmp = data["tmp"]
    base = finetune(_cfg(data, policy_config=str(data["diffusion"]), steps=3, output=str(tmp / "base")))
    # a real critic and its scores
    train_critic(
        TrainConfig(
            dataset=str(data["rollouts"]),
            output=str(tmp / "critic"),
            horizon=3,
            steps=10,
            batch_size=8,
            q_hidden=(16,),
            v_hidden=(16,),
            num_bins=11,
            val_fraction=0.0,
            progress=False,
        )
    )
    score_dataset(
        ScoreConfig(
            dataset=str(data["rollouts"]),
            critic=str(tmp / "critic"),
            output=str(tmp / "real"),
            progress=False,
        )
    )
    out = finetune(
        _cfg(
            data,
            dataset=[str(data["experts"]), str(data["rollouts"])],
            policy=str(base),
            scores=[str(tmp / "real")],
            critic=str(tmp / "critic"),
            mode="awr",
            steps=3,
            output=str(tmp / "awr"),
        )
    )
    before, after = load_file(str(base / "model.safetensors")), load_file(str(out / "model.safetensors"))
    assert before.keys() == after.keys() and any(not torch.equal(before[k], after[k]) for k in before)
    # the base checkpoint's normalisation stats travel with the fine-tuned policy
    stats = [p.name for p in out.glob("policy_preprocessor_step_*normalizer*.safetensors")]
    assert stats and load_file(str(out / stats[0])).keys() == load_file(str(base / stats[0])).keys()
    policy, pre, post = _load(out)
    torch.manual_seed(0)
    with torch.no_grad():
        action = post(policy.select_action(pre(_obs())))
    assert action.shape == (2, 2) and torch.isfinite(action).all()
    sampler = ValueGuidedSampler(
        policy, Critic.from_pretrained(tmp / "critic"), n=3, preprocessor=pre, postprocessor=post
    )
    sampler.reset()
    assert sampler.select_action(_obs(1)).shape[-1] == 2
    saved = json.loads((out / "finetune_config.json").read_text())
    assert saved["mode"] == "awr" and saved["policy"] == str(base)


def _resume_kw(data) -> dict:
    return dict(
        dataset=[str(data["experts"]), str(data["rollouts"])],
        policy_config=str(data["diffusion"]),
        scores=[str(data["scores"])],
        mode="awr",
        steps=6,
        save_every=3,
    )


@pytest.fixture(scope="module")
def whole(data) -> Path:
    """The 6-step run that interrupted and resumed runs must end equal to."""
    from deas_vla.finetune import finetune

    return finetune(_cfg(data, **_resume_kw(data), output=str(data["tmp"] / "whole")))


def _same_weights(a: Path, b: Path) -> bool:
    from safetensors.torch import load_file

    x, y = load_file(str(a / "model.safetensors")), load_file(str(b / "model.safetensors"))
    return x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)


def _cut_after_step_3(data, out: Path, monkeypatch) -> None:
    """The run of :func:`_resume_kw` interrupted right after its step-3 checkpoint."""
    from deas_vla.finetune import loop as ft

    original = ft._save

    def killed_after_step_3(run, core, optimizer, scheduler, step):
        path = original(run, core, optimizer, scheduler, step)
        if step == 3:
            raise KeyboardInterrupt
        return path

    monkeypatch.setattr(ft, "_save", killed_after_step_3)
    with pytest.raises(KeyboardInterrupt):
        ft.finetune(_cfg(data, **_resume_kw(data), output=str(out)))
    monkeypatch.setattr(ft, "_save", original)


def test_resume_is_bit_identical_on_cpu(data, whole, monkeypatch):
    from deas_vla.finetune import finetune

    cut = data["tmp"] / "cut"
    _cut_after_step_3(data, cut, monkeypatch)
    assert not (cut / "model.safetensors").exists()
    with pytest.raises(DeasError, match="pass --resume"):
        finetune(_cfg(data, **_resume_kw(data), output=str(cut)))
    resumed = finetune(_cfg(data, **_resume_kw(data), output=str(cut), resume=True))
    assert _same_weights(whole, resumed)


def test_a_checkpoint_write_past_ulimit_f_keeps_the_previous_one_and_resume_ends_bit_identical(
    data, whole, monkeypatch
):
    """A real ``ulimit -f`` below the size of model.safetensors: the resumed run's step-6 checkpoint
    cannot be written (EFBIG); one error line names it and the intact step-3 checkpoint, nothing
    half-written is left, and a later --resume ends with the weights of a run never stopped."""
    from deas_vla.finetune import finetune

    out = data["tmp"] / "ulimit"
    _cut_after_step_3(data, out, monkeypatch)
    step3 = out / "checkpoints" / "step-00000003"
    before = {f.name: f.read_bytes() for f in step3.iterdir()}
    limit_kb = (step3 / "model.safetensors").stat().st_size // 2048
    kw = _resume_kw(data)
    args = ["finetune", "--policy-config", kw["policy_config"], "--scores", kw["scores"][0]]
    args += [x for d in kw["dataset"] for x in ("--dataset", d)]
    args += ["--mode", "awr", "--steps", "6", "--save-every", "3", "--batch-size", "8", "--log-every", "1"]
    args += ["--device", "cpu", "--no-progress", "--resume", "--output", str(out)]
    proc = subprocess.run(
        ["bash", "-c", f'ulimit -f {limit_kb} && exec "$0" -m deas_vla.cli "$@"', sys.executable, *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 2, proc.stderr[-3000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "cannot write the checkpoint of step 6 (File too large)" in last, (
        last
    )
    assert f"the previous checkpoint {step3} is intact" in last and "SafetensorError" not in proc.stderr
    assert {f.name: f.read_bytes() for f in step3.iterdir()} == before
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step-00000003"]
    assert not (out / ".lock").exists() and not (out / "model.safetensors").exists()
    leftover = out / ".final.killed.tmp"  # what a run killed while writing its final files leaves
    leftover.mkdir()
    resumed = finetune(_cfg(data, **kw, output=str(out), resume=True))
    assert _same_weights(whole, resumed) and not leftover.exists()


# ---- bad input ----------------------------------------------------------------------------------
def test_scores_of_another_dataset_or_critic_are_refused_naming_both(data):
    from deas_vla.finetune import finetune

    tmp = data["tmp"]
    other = write_scores(data["other"], tmp / "other_scores", np.zeros(17))
    cfg = _cfg(data, policy_config=str(data["diffusion"]), scores=[str(other)], output=str(tmp / "x1"))
    with pytest.raises(DeasError, match="belongs to another dataset") as err:
        finetune(cfg)
    assert str(data["other"]) in str(err.value) and str(data["rollouts"]) in str(err.value)
    if (tmp / "critic").is_dir():  # written by the fine-tuning test above
        cfg = _cfg(
            data,
            policy_config=str(data["diffusion"]),
            scores=[str(data["scores"])],
            critic=str(tmp / "critic"),
            output=str(tmp / "x2"),
        )
        with pytest.raises(DeasError, match="was written by the critic elsewhere, not by --critic"):
            finetune(cfg)


@pytest.mark.parametrize(
    "case, message",
    [
        ("nan", "NaN/inf"),
        ("inf", "NaN/inf"),
        ("all_zero", "every frame has weight 0"),
        ("no_success", "--mode filtered needs success labels"),
        ("loss_weighting", "takes no reduction='none'"),
    ],
)
def test_bad_weights_are_one_clear_error(data, case, message):
    from deas_vla.finetune import finetune

    tmp = data["tmp"]
    adv = data["adv"].copy()
    mode, weighting, success = "awr", "sample", True
    if case == "nan":
        adv[5] = np.nan
    elif case == "inf":
        adv[7] = np.inf
    elif case == "all_zero":
        mode, success = "filtered", False
    elif case == "no_success":
        mode, success = "filtered", None
    elif case == "loss_weighting":
        weighting = "loss"
    scores = write_scores(data["rollouts"], tmp / f"scores_{case}", adv, success=success)
    cfg = _cfg(
        data,
        policy_config=str(data["diffusion"]),
        scores=[str(scores)],
        mode=mode,
        weighting=weighting,
        output=str(tmp / f"bad_{case}"),
    )
    with pytest.raises(DeasError, match=message):
        finetune(cfg)
    assert not (tmp / f"bad_{case}" / "model.safetensors").exists()


def test_bad_flags_and_policies_give_one_error_line(data, capsys):
    from deas_vla.cli import main

    tmp = data["tmp"]
    (tmp / "not_a_policy").mkdir(exist_ok=True)
    (tmp / "typeless").mkdir(exist_ok=True)
    (tmp / "typeless" / "config.json").write_text(json.dumps({"horizon": 8}))
    base = ["finetune", "--dataset", str(data["rollouts"]), "--no-progress", "--output", str(tmp / "flags")]
    cases = [
        (["--policy", str(tmp / "not_a_policy")], "config.json: not found (the policy named by --policy"),
        (["--policy-config", str(tmp / "typeless" / "config.json")], 'no "type" field'),
        (["--policy-config", str(data["diffusion"]), "--beta", "0"], "--beta must be > 0"),
        (["--policy-config", str(data["diffusion"]), "--beta", "-1"], "--beta must be > 0"),
        (
            ["--policy-config", str(data["diffusion"]), "--positive-fraction", "0"],
            "--positive-fraction must be in (0, 1]",
        ),
        (
            ["--policy-config", str(data["diffusion"]), "--positive-fraction", "2"],
            "--positive-fraction must be in (0, 1]",
        ),
        ([], "exactly one of --policy"),
    ]
    for flags, message in cases:
        capsys.readouterr()
        assert main([*base, *flags]) == 2, flags
        err = capsys.readouterr().err.strip().splitlines()
        assert err and err[-1].startswith("error: ") and message in err[-1], (flags, err)
    assert not (tmp / "flags" / "model.safetensors").exists()


# ---- the frame cache ------------------------------------------------------------------------------
class _CountingDataset:
    """A LeRobotDataset seen through FrameSource's eyes (``meta``, ``len``, ``[i]``), counting reads."""

    def __init__(self, ds) -> None:
        self.ds, self.meta, self.reads = ds, ds.meta, []

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> dict:
        self.reads.append(int(i))
        return self.ds[i]


def test_frame_cache_keeps_decoded_video_frames_as_uint8_within_its_budget(tmp_path):
    """A video dataset written by lerobot: each frame is decoded once while the budget lasts, and a
    cached item equals a fresh read exactly (images as float32 in [0, 1], everything else as is)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from deas_vla.finetune import FrameSource
    from deas_vla.finetune.data import _pack_image, _unpack_image
    from tests.test_embeddings import FRONT, WRIST, episode_frames, write_camera_dataset

    root = write_camera_dataset(tmp_path / "video", episode_frames([4, 5]))
    fresh = LeRobotDataset("local/video", root=root, delta_timestamps={"action": [0.0, 0.1]})
    frame_bytes = 3 * 32 * 32 + 3 * 24 * 32  # both cameras as uint8

    def items_equal(a: dict, b: dict) -> bool:
        assert a.keys() == b.keys()
        return all(
            torch.equal(a[k], b[k]) and a[k].dtype == b[k].dtype if torch.is_tensor(a[k]) else a[k] == b[k]
            for k in a
        )

    counted = _CountingDataset(
        LeRobotDataset("local/video", root=root, delta_timestamps={"action": [0.0, 0.1]})
    )
    source = FrameSource([counted], cache=True, camera_cache_mb=1)
    for _ in range(2):
        for row in range(len(source)):
            got_row, item = source[row]
            assert got_row == row and items_equal(item, fresh[row])
            assert item[FRONT].dtype == torch.float32 and item[FRONT].shape == (3, 32, 32)
    assert counted.reads == list(range(9))  # the second pass decoded nothing
    assert source.camera_bytes == 9 * frame_bytes

    # a budget of 4 frames: rows 0..3 are kept, the rest is decoded on every read
    counted = _CountingDataset(fresh)
    source = FrameSource([counted], cache=True, camera_cache_mb=4.5 * frame_bytes / 2**20)
    for _ in range(2):
        for row in range(9):
            assert items_equal(source[row][1], fresh[row])
    assert counted.reads == list(range(9)) + list(range(4, 9))
    assert source.camera_bytes == 4 * frame_bytes

    counted = _CountingDataset(fresh)
    source = FrameSource([counted], cache=True, camera_cache_mb=0)
    source[0], source[0]
    assert counted.reads == [0, 0] and source.camera_bytes == 0

    # an image that is not k / 255 stays float: the cache never rounds a value
    x = torch.full((3, 2, 2), 0.5)
    assert _pack_image(x) is x
    k = torch.arange(12, dtype=torch.float32).reshape(3, 2, 2) / 255
    assert _pack_image(k).values.dtype == torch.uint8
    raw = torch.zeros((3, 2, 2), dtype=torch.uint8)  # an image already stored as integers stays so
    assert _pack_image(raw) is raw and _unpack_image(raw) is raw
    assert WRIST in fresh.meta.camera_keys


def test_camera_cache_flag_is_checked_and_a_run_saved_without_it_resumes(data):
    """``--camera-cache-mb`` below 0 is refused; a run whose saved config predates the flag (or had
    other cache settings) resumes, since the cache never changes what a batch holds."""
    from deas_vla.finetune import CONFIG_FILE, finetune

    with pytest.raises(DeasError, match="--camera-cache-mb must be >= 0"):
        _cfg(data, policy_config=str(data["act"]), camera_cache_mb=-1).validate()
    out = data["tmp"] / "act-cache-resume"
    finetune(_cfg(data, policy_config=str(data["act"]), steps=2, save_every=1, output=str(out)))
    saved = json.loads((out / CONFIG_FILE).read_text())
    del saved["camera_cache_mb"]  # as written before the flag existed
    (out / CONFIG_FILE).write_text(json.dumps(saved))
    finetune(
        _cfg(
            data,
            policy_config=str(data["act"]),
            steps=3,
            save_every=1,
            output=str(out),
            resume=True,
            cache_frames=False,
            camera_cache_mb=0,
        )
    )
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert max(steps) == 3


# ---- hardening: huge weights, outputs over inputs, two runs, damaged files ------------------------------
def test_weight_statistics_and_sampling_stay_finite_and_exact_for_huge_weights():
    from deas_vla.finetune.data import step_batch
    from deas_vla.finetune.frame_weights import scale_to_unit
    from deas_vla.weights import effective_sample_size, weight_stats

    huge = np.full(1000, 1e306)
    with np.errstate(over="ignore"):
        assert not np.isfinite(np.cumsum(huge)[-1])  # what sampling by the raw weights would sum to
    stats = weight_stats(huge)
    assert stats["mean"] == pytest.approx(1e306) and stats["std"] == 0.0
    assert stats["ess"] == pytest.approx(1000) and effective_sample_size(huge) == pytest.approx(1000)
    assert np.isfinite(np.cumsum(scale_to_unit(huge))[-1])
    # scaling by a power of two is exact: the same rows are drawn as from the unscaled weights
    w = np.random.default_rng(0).exponential(size=500) * (np.arange(500) % 3 > 0)
    raw, scaled = torch.from_numpy(np.cumsum(w)), torch.from_numpy(np.cumsum(scale_to_unit(w * 1e300)))
    for step in range(20):
        assert torch.equal(step_batch(raw, 64, 3, step), step_batch(scaled, 64, 3, step))


@pytest.mark.parametrize("case", ["weight_awr_1e308", "expert_weight_1e307"])
def test_huge_weights_sample_by_the_weights_and_report_finite_statistics(data, case, loaded):
    """``weight_awr`` of 1e308 (the cumulative sum overflowed: every draw was the last row, a frame
    the episode-tail mask had set to 0) and ``--expert-weight 1e306``."""
    from deas_vla.finetune import finetune

    tmp = data["tmp"]
    n_experts, n = 10 + 12 + 11, len(data["adv"])
    if case == "weight_awr_1e308":
        scores = write_scores(
            data["rollouts"], tmp / "scores_huge", data["adv"], columns_set={"weight_awr": np.full(n, 1e308)}
        )
        kw = dict(dataset=[str(data["rollouts"])], scores=[str(scores)])
    else:
        kw = dict(dataset=[str(data["experts"]), str(data["rollouts"])], scores=[str(data["scores"])])
        kw["expert_weight"] = 1e307  # 24 drawable expert frames: the sum overflows
    out = finetune(
        _cfg(
            data,
            policy_config=str(data["diffusion"]),
            mode="awr",
            batch_size=16,
            output=str(tmp / case),
            **kw,
        )
    )
    stats = json.loads((out / "weights.json").read_text())["stats"]
    assert all(v is not None and np.isfinite(v) for v in stats.values()), stats
    logged = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["batch/weight_mean"]) and np.isfinite(r["weights/mean"]) for r in logged)
    assert stats["ess"] > 0.5 * stats["drawn_frames"] if case == "weight_awr_1e308" else stats["ess"] > 20
    drawn = np.array(loaded)
    assert len(np.unique(drawn)) > 8  # not one row over and over
    if case == "weight_awr_1e308":
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        eps = LeRobotDataset("local/rollouts", root=data["rollouts"]).meta.episodes
        tails = {e - 1 - k for e in eps["dataset_to_index"] for k in range(3)}  # drop_n_last_frames=3
        assert not tails & set(drawn.tolist())
    else:
        assert drawn.max() < n_experts  # experts weigh 1e307 against rollouts' AWR weights near 1


@pytest.fixture(scope="module")
def base(data) -> Path:
    """A tiny Diffusion checkpoint written by finetune under umask 022."""
    from deas_vla.finetune import finetune

    old = os.umask(0o022)
    try:
        return finetune(
            _cfg(data, policy_config=str(data["diffusion"]), steps=1, output=str(data["tmp"] / "base1"))
        )
    finally:
        os.umask(old)


def test_written_files_honour_the_umask(base):
    """safetensors creates its files 0600; the policy and its checkpoints are readable as the umask says."""
    files = [base / "model.safetensors", *base.glob("policy_*.safetensors"), *base.glob("checkpoints/*/*")]
    assert len(files) >= 5
    assert {oct(f.stat().st_mode & 0o777) for f in files} == {"0o644"}


def _error_line(capsys, argv: list[str]) -> str:
    from deas_vla.cli import main

    capsys.readouterr()
    assert main(argv) == 2, argv
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("error: "), err
    return err[-1]


def test_output_over_an_input_is_refused_and_nothing_is_overwritten(data, base, capsys):
    weights = (base / "model.safetensors").read_bytes()
    config = data["diffusion"].read_bytes()
    run = ["finetune", "--dataset", str(data["rollouts"]), "--no-progress", "--steps", "1"]
    line = _error_line(capsys, [*run, "--policy", str(base), "--output", str(base)])
    assert f"--output {base}: is the --policy folder" in line
    line = _error_line(capsys, [*run, "--policy", str(base), "--output", str(base) + "/"])
    assert "is the --policy folder" in line
    line = _error_line(
        capsys, [*run, "--policy-config", str(data["diffusion"]), "--output", str(data["diffusion"].parent)]
    )
    assert "is the --policy-config folder" in line
    inside = data["rollouts"] / "finetuned"
    line = _error_line(capsys, [*run, "--policy", str(base), "--output", str(inside)])
    assert f"is inside --dataset {data['rollouts']}" in line and not inside.exists()
    assert (base / "model.safetensors").read_bytes() == weights and data["diffusion"].read_bytes() == config
    assert sorted(p.name for p in (base / "checkpoints").iterdir()) == ["step-00000001"]


def test_a_second_run_on_one_output_is_refused_while_the_first_holds_it(data, tmp_path):
    """A real process holds ``<output>/.lock`` (as a running finetune does); the lock dies with it."""
    from deas_vla.finetune import finetune

    out = tmp_path / "busy"
    out.mkdir()
    code = (
        "import sys, time; from pathlib import Path; from deas_vla.checkpoint import OutputLock; "
        "lock = OutputLock(Path(sys.argv[1]), 'finetune'); print('locked', flush=True); time.sleep(300)"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", code, str(out)], cwd=REPO, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(DeasError, match=rf"another finetune run \(pid {holder.pid}\) is writing"):
            finetune(_cfg(data, policy_config=str(data["act"]), steps=1, output=str(out)))
        assert not (out / "finetune_config.json").exists()
    finally:
        holder.kill()
        holder.wait()
    finetune(_cfg(data, policy_config=str(data["act"]), steps=1, output=str(out)))
    assert (out / "model.safetensors").is_file() and not (out / ".lock").exists()


@pytest.mark.parametrize("name", ["model.safetensors", "normalizer"])
def test_a_cut_short_safetensors_file_of_the_policy_is_one_error_naming_it(
    data, base, name, tmp_path, capsys
):
    damaged = tmp_path / "damaged"
    shutil.copytree(base, damaged, ignore=shutil.ignore_patterns("checkpoints"))
    file = (
        damaged / name
        if name == "model.safetensors"
        else next(damaged.glob("policy_pre*normalizer*.safetensors"))
    )
    file.write_bytes(file.read_bytes()[: file.stat().st_size // 2])
    argv = ["finetune", "--dataset", str(data["rollouts"]), "--policy", str(damaged), "--no-progress"]
    line = _error_line(capsys, [*argv, "--output", str(tmp_path / "out")])
    assert f"{file}: unreadable safetensors file" in line and "cut short" in line


def test_a_dataset_lerobot_cannot_read_is_one_error_naming_the_file(data, tmp_path, capsys):
    damaged = tmp_path / "damaged_dataset"
    shutil.copytree(data["rollouts"], damaged)
    file = next((damaged / "data").rglob("*.parquet"))
    file.write_bytes(file.read_bytes()[: file.stat().st_size // 2])
    argv = ["finetune", "--dataset", str(damaged), "--policy-config", str(data["diffusion"]), "--no-progress"]
    line = _error_line(capsys, [*argv, "--output", str(tmp_path / "out")])
    assert f"--dataset {damaged}: LeRobot cannot open it ({file} is damaged" in line


def test_device_flag_is_checked(data, capsys):
    argv = ["finetune", "--dataset", str(data["rollouts"]), "--policy-config", str(data["diffusion"])]
    argv += ["--no-progress", "--output", str(data["tmp"] / "device")]
    assert "--device must be one of ['cpu', 'cuda']" in _error_line(capsys, [*argv, "--device", "mps"])
    if not torch.cuda.is_available():  # accelerate used to fall back to the CPU without a word
        assert "--device cuda: torch sees no CUDA GPU" in _error_line(capsys, [*argv, "--device", "cuda"])
    assert not (data["tmp"] / "device").exists()


def _mount_tmpfs(folder: Path, size: str) -> bool:
    """A real small filesystem at ``folder`` (root only); False where it cannot be mounted."""
    folder.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    return (
        subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)]).returncode == 0
    )


def test_a_full_disk_while_checkpointing_keeps_the_previous_checkpoint_and_resume_ends_bit_identical(
    data, whole, tmp_path, monkeypatch
):
    """ENOSPC on a real 8 MiB tmpfs filled up after the step-3 checkpoint (root only, else skipped)."""
    from deas_vla.finetune import finetune

    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, "8m"):
        pytest.skip("needs root and mount to make a real small filesystem")
    try:
        out = disk / "run"
        _cut_after_step_3(data, out, monkeypatch)
        step3 = out / "checkpoints" / "step-00000003"
        before = {f.name: f.read_bytes() for f in step3.iterdir()}
        st = os.statvfs(disk)
        (disk / "filler").write_bytes(b"\0" * (st.f_bavail * st.f_frsize - 256 * 1024))
        with pytest.raises(
            DeasError, match=r"cannot write the checkpoint of step 6 \(No space left on device\)"
        ):
            finetune(_cfg(data, **_resume_kw(data), output=str(out), resume=True))
        assert {f.name: f.read_bytes() for f in step3.iterdir()} == before
        assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step-00000003"]
        (disk / "filler").unlink()
        resumed = finetune(_cfg(data, **_resume_kw(data), output=str(out), resume=True))
        assert _same_weights(whole, resumed)
    finally:
        subprocess.run(["umount", str(disk)])
