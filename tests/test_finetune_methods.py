"""Fine-tuning methods that turn the critic into weights: advantage conditioning (RECAP-style) on real
LeRobot Diffusion / ACT / SmolVLA policies, its processor step saved and loaded by LeRobot, and its
bad input."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from deas_vla import DeasError

pytest.importorskip("lerobot")
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _train_batch(policy, batch: int = 4, seed: int = 1) -> dict[str, torch.Tensor]:
    """A raw training batch as LeRobotDataset + collate give it (observation history, action chunk, pads)."""
    cfg = policy.config
    g = torch.Generator().manual_seed(seed)
    steps = int(getattr(cfg, "n_obs_steps", 1) or 1)
    out: dict[str, torch.Tensor] = {}
    for key, ft in cfg.input_features.items():
        shape = (batch, steps, *ft.shape) if steps > 1 else (batch, *ft.shape)
        out[key] = torch.rand(shape, generator=g) if "image" in key else torch.randn(shape, generator=g)
    horizon = int(getattr(cfg, "horizon", None) or cfg.chunk_size)
    out["action"] = torch.randn(batch, horizon, cfg.output_features["action"].shape[0], generator=g)
    out["action_is_pad"] = torch.zeros(batch, horizon, dtype=torch.bool)
    return out


def _last_obs(batch: dict[str, torch.Tensor], steps: int) -> dict[str, torch.Tensor]:
    return {k: (v[:, -1] if steps > 1 else v) for k, v in batch.items() if k.startswith("observation.")}


@pytest.mark.parametrize("kind", ["diffusion", "act"])
def test_zero_initialised_state_feature_leaves_the_base_outputs_unchanged(kind):
    from deas_vla.conditioning import LABEL_KEY, insert_step, widened_policy
    from tests.fixtures.tiny_models import make_act, make_diffusion

    base, pre, _ = make_diffusion() if kind == "diffusion" else make_act()
    cond_pre = insert_step(copy.deepcopy(pre), "state")
    batch = _train_batch(base)
    wide = widened_policy(base, cond_pre, batch)
    state = wide.config.input_features["observation.state"].shape[0]
    assert state == base.config.input_features["observation.state"].shape[0] + 1
    base.eval(), wide.eval()
    steps = int(getattr(base.config, "n_obs_steps", 1) or 1)
    for label in (1.0, 0.0):  # either label: the base's outputs, before any training
        obs = _last_obs(batch, steps)
        base.reset(), wide.reset()
        torch.manual_seed(5)
        want = base.select_action(pre(dict(obs)))
        torch.manual_seed(5)
        got = wide.select_action(cond_pre({**obs, LABEL_KEY: torch.full((len(want),), label)}))
        assert torch.allclose(got, want, atol=1e-6), float((got - want).abs().max())
        torch.manual_seed(3)
        loss_base = base.forward(pre(dict(batch)))[0]
        torch.manual_seed(3)
        loss_wide = wide.forward(cond_pre({**batch, LABEL_KEY: torch.full((4,), label)}))[0]
        assert abs(float(loss_base.detach()) - float(loss_wide.detach())) < 1e-6
    # the label's columns are the only new weights, and they are zero
    have = base.state_dict()
    grown = [k for k, v in wide.state_dict().items() if v.shape != have[k].shape]
    assert grown
    for k in grown:
        w = wide.state_dict()[k]
        zero_cols = (w.reshape(w.shape[0], w.shape[1], -1).abs().amax(dim=(0, 2)) == 0).sum()
        assert int(zero_cols) == w.shape[1] - have[k].shape[1]
    # and they learn: one gradient step makes the two labels act differently
    wide.train()
    opt = torch.optim.SGD(wide.parameters(), lr=1.0)
    flags = torch.tensor([1.0, 0.0, 1.0, 0.0])
    torch.manual_seed(7)
    wide.forward(cond_pre({**batch, LABEL_KEY: flags}))[0].backward()
    params = dict(wide.named_parameters())
    assert all(float(params[k].grad.abs().sum()) > 0 for k in grown)
    opt.step()
    wide.eval()
    obs = _last_obs(batch, steps)
    outs = []
    for label in (1.0, 0.0):
        wide.reset()
        torch.manual_seed(5)
        outs.append(wide.select_action(cond_pre({**obs, LABEL_KEY: torch.full((4,), label)})))
    assert not torch.allclose(outs[0], outs[1])


def test_the_step_is_saved_in_the_preprocessor_and_lerobot_loads_it_back(tmp_path):
    from lerobot.policies.factory import make_pre_post_processors

    from deas_vla.conditioning import LABEL_KEY, check_condition, insert_step, read_condition, widened_policy
    from deas_vla.conditioning_step import AdvantageConditionStep
    from tests.fixtures.tiny_models import make_diffusion

    base, pre, post = make_diffusion()
    cond_pre = insert_step(copy.deepcopy(pre), "state")
    wide = widened_policy(base, cond_pre, _train_batch(base))
    wide.save_pretrained(tmp_path)
    cond_pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    assert read_condition(tmp_path) == {"route": "state", "inference_label": "positive"}
    loaded, _ = make_pre_post_processors(wide.config, pretrained_path=str(tmp_path))
    assert any(isinstance(s, AdvantageConditionStep) for s in loaded.steps)
    obs = {"observation.state": torch.randn(2, 3), "observation.environment_state": torch.randn(2, 5)}
    # no label in the batch (inference): conditioned on positive, i.e. +1 after normalisation
    got = loaded(dict(obs))["observation.state"]
    want = cond_pre({**obs, LABEL_KEY: torch.ones(2)})["observation.state"]
    assert got.shape == (2, 4) and torch.equal(got, want) and torch.all(got[:, -1] == 1.0)
    assert torch.all(cond_pre({**obs, LABEL_KEY: torch.zeros(2)})["observation.state"][:, -1] == -1.0)
    # asking for conditioning must fit how the policy was trained
    assert check_condition(tmp_path, "positive")["route"] == "state"
    with pytest.raises(DeasError, match="trained with advantage conditioning"):
        check_condition(tmp_path, None)
    plain = tmp_path / "plain"
    base.save_pretrained(plain)
    pre.save_pretrained(plain)
    assert check_condition(plain, None) is None
    with pytest.raises(DeasError, match="trained without advantage conditioning"):
        check_condition(plain, "positive")
    with pytest.raises(DeasError, match="--condition must be one of"):
        check_condition(tmp_path, "good")


def test_the_task_text_label_reaches_smolvla_tokens(tmp_path, monkeypatch):
    from deas_vla.conditioning import LABEL_KEY, find_route, insert_step
    from tests.fixtures import tiny_models

    monkeypatch.setattr(tiny_models, "WORDS", [*tiny_models.WORDS, "Advantage:", "positive", "negative"])
    vlm = tiny_models.write_tiny_smolvlm(tmp_path / "vlm")
    policy, pre, _ = tiny_models.make_smolvla(vlm)
    assert find_route(pre, policy.config, "tiny smolvla") == "task"
    cond_pre = insert_step(copy.deepcopy(pre), "task")
    obs = tiny_models.lerobot_obs(2, state_dim=4, image_size=32, task=True)
    tokenizer = next(s for s in pre.steps if type(s).__name__ == "TokenizerProcessorStep").input_tokenizer
    key = "observation.language.tokens"
    plain = pre(copy.deepcopy(obs))[key]
    pos = cond_pre({**copy.deepcopy(obs), LABEL_KEY: torch.tensor([1.0, 0.0])})[key]
    inferred = cond_pre(copy.deepcopy(obs))[key]  # no label: the inference label, positive
    words = [tokenizer.convert_ids_to_tokens(row.tolist()) for row in pos]
    assert "Advantage:" in words[0] and "positive" in words[0] and "negative" not in words[0]
    assert "negative" in words[1] and "positive" not in words[1]
    assert not torch.equal(pos[0], plain[0])
    assert torch.equal(inferred[0], pos[0])
    # the tokens the model reads change its output
    policy.eval()
    base_tokens = cond_pre({**copy.deepcopy(obs), LABEL_KEY: torch.tensor([1.0, 1.0])})
    neg_tokens = cond_pre({**copy.deepcopy(obs), LABEL_KEY: torch.tensor([0.0, 0.0])})
    noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim)
    a = policy.predict_action_chunk(base_tokens, noise=noise)
    b = policy.predict_action_chunk(neg_tokens, noise=noise)
    assert not torch.allclose(a, b)


def test_labels_follow_the_quantile_asked_for():
    from deas_vla.conditioning import advantage_labels

    adv = np.random.default_rng(0).normal(size=1001)
    for p in (0.1, 0.3, 0.5, 0.9):
        labels = advantage_labels(adv, p)
        assert labels.sum() == np.ceil(p * adv.size)
        assert labels[adv >= np.quantile(adv, 1 - p) + 1e-9].all()
        assert adv[labels == 1].min() > adv[labels == 0].max()


@pytest.mark.parametrize("fraction", [0.0, 1.0, -0.2, 1.5, float("nan")])
def test_a_threshold_outside_zero_one_is_refused(fraction):
    from deas_vla.conditioning import advantage_labels

    with pytest.raises(DeasError, match=r"must be in \(0, 1\)"):
        advantage_labels(np.arange(10.0), fraction)


def test_a_policy_with_neither_task_text_nor_state_is_refused():
    from deas_vla.conditioning import find_route
    from tests.fixtures.tiny_models import make_diffusion

    policy, pre, _ = make_diffusion()
    cfg = copy.deepcopy(policy.config)
    del cfg.input_features["observation.state"]
    with pytest.raises(DeasError, match="neither a task text"):
        find_route(pre, cfg, "ckpt/")


# ---- through `deas-vla finetune` ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def ft_data(tmp_path_factory):
    from deas_vla.finetune import FinetuneConfig, finetune
    from tests.test_finetune import policy_config, write_dataset, write_scores

    tmp = tmp_path_factory.mktemp("conditioned")
    rollouts = write_dataset(tmp / "rollouts", [12, 14, 9, 16], [True, False, True, False], 0)
    experts = write_dataset(tmp / "experts", [10, 12], [True, True], 1)
    adv = np.random.default_rng(3).normal(size=12 + 14 + 9 + 16)
    scores = write_scores(rollouts, tmp / "scores", adv)
    config = policy_config(tmp / "cfg", "diffusion")
    # DDIM: deterministic given the initial noise, so a guided policy's action can be compared exactly
    config.write_text(json.dumps({**json.loads(config.read_text()), "noise_scheduler_type": "DDIM"}))
    base = finetune(
        FinetuneConfig(
            dataset=[str(experts)],
            policy_config=str(config),
            mode="bc",
            steps=2,
            batch_size=8,
            progress=False,
            device="cpu",
            output=str(tmp / "base"),
        )
    )
    return {"tmp": tmp, "rollouts": rollouts, "experts": experts, "scores": scores, "adv": adv, "base": base}


def _conditioned_cfg(d, out, **kw):
    from deas_vla.finetune import FinetuneConfig

    base = dict(
        dataset=[str(d["experts"]), str(d["rollouts"])],
        scores=[str(d["scores"])],
        policy=str(d["base"]),
        mode="advantage-conditioned",
        positive_fraction=0.25,
        steps=3,
        batch_size=8,
        progress=False,
        log_every=1,
        device="cpu",
        output=str(out),
    )
    return FinetuneConfig(**{**base, **kw})


def test_finetune_advantage_conditioned_trains_on_all_frames_and_conditions_at_inference(ft_data):
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    from deas_vla.conditioning import LABEL_KEY, read_condition
    from deas_vla.finetune import finetune

    out = finetune(_conditioned_cfg(ft_data, ft_data["tmp"] / "cond"))
    assert read_condition(out) == {"route": "state", "inference_label": "positive"}
    notes = json.loads((out / "weights.json").read_text())
    cond = next(n["conditioning"] for n in notes["datasets"] if "conditioning" in n)
    # drawn frames (not the last 3 of an episode: the tiny config's drop_n_last_frames): the experts,
    # positive, and the rollouts, positive where A is in the top 25% of the rollouts' advantages
    from deas_vla.weights import advantage_positive

    def drawn(lengths):
        return np.concatenate([np.arange(n) < n - 3 for n in lengths])

    roll = advantage_positive(ft_data["adv"], 0.25)[drawn([12, 14, 9, 16])]
    n_exp = int(drawn([10, 12]).sum())
    assert cond["route"] == "state" and cond["positive_fraction"] == 0.25
    assert notes["stats"]["zero_fraction"] == 0.0 and notes["stats"]["drawn_frames"] == n_exp + len(roll)
    assert cond["positive_share"] == pytest.approx((n_exp + roll.sum()) / (n_exp + len(roll)))
    policy = DiffusionPolicy.from_pretrained(str(out)).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(out))
    assert policy.config.input_features["observation.state"].shape == (4,)
    obs = {"observation.state": torch.randn(2, 3), "observation.environment_state": torch.randn(2, 5)}
    policy.reset()
    torch.manual_seed(0)
    inferred = policy.select_action(pre(dict(obs)))  # the dataset's 3-dim state: the step adds +1
    policy.reset()
    torch.manual_seed(0)
    positive = policy.select_action(pre({**obs, LABEL_KEY: torch.ones(2)}))
    assert inferred.shape == (2, 2) and torch.equal(inferred, positive)


def test_advantage_conditioned_bad_input_is_one_error_line_and_writes_nothing(ft_data, capsys):
    from deas_vla.cli import main

    def error(argv: list[str]) -> str:
        capsys.readouterr()
        assert main(argv) != 0
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: "), err
        return err[0]

    common = [
        "finetune",
        "--policy",
        str(ft_data["base"]),
        "--dataset",
        str(ft_data["rollouts"]),
        "--steps",
        "1",
    ]
    for fraction in ("1.0", "0", "1.5"):
        out = ft_data["tmp"] / f"bad_{fraction}"
        line = error(
            [
                *common,
                "--scores",
                str(ft_data["scores"]),
                "--mode",
                "advantage-conditioned",
                "--positive-fraction",
                fraction,
                "--output",
                str(out),
            ]
        )
        assert "(0, 1)" in line and not out.exists()
    out = ft_data["tmp"] / "bad_noscores"
    assert "needs --scores" in error([*common, "--mode", "advantage-conditioned", "--output", str(out)])
    assert not out.exists()
    # a policy already conditioned is not conditioned twice
    from deas_vla.finetune import finetune

    first = finetune(_conditioned_cfg(ft_data, ft_data["tmp"] / "cond_once", steps=1))
    out = ft_data["tmp"] / "cond_twice"
    line = error(
        [
            "finetune",
            "--policy",
            str(first),
            "--dataset",
            str(ft_data["rollouts"]),
            "--scores",
            str(ft_data["scores"]),
            "--mode",
            "advantage-conditioned",
            "--steps",
            "1",
            "--output",
            str(out),
        ]
    )
    assert "already trained with advantage conditioning" in line
    assert not (out / "model.safetensors").exists() and not (out / "checkpoints").exists()


def test_a_guided_folder_on_a_conditioned_policy_conditions_at_inference(ft_data, tmp_path):
    """``deas-vla guided`` over an advantage-conditioned checkpoint: with one candidate, the guided
    policy's action is the checkpoint's own action conditioned on positive (its preprocessor adds the
    label; the critic reads the dataset's raw 3-dim state), not the one conditioned on negative."""
    pytest.importorskip("lerobot_policy_deas")
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    from deas_vla import cli
    from deas_vla.conditioning import LABEL_KEY
    from deas_vla.critic import Critic, CriticConfig
    from deas_vla.finetune import finetune
    from lerobot_policy_deas import DeasPolicy

    cond = finetune(_conditioned_cfg(ft_data, tmp_path / "cond", steps=4, lr=0.05))
    critic = tmp_path / "critic"
    Critic(
        CriticConfig(
            embedding_dim=5,
            state_dim=3,
            action_dim=2,
            horizon=4,
            q_hidden=(8,),
            v_hidden=(8,),
            embedding_fingerprint={"source": "column", "key": "observation.environment_state", "dim": 5},
        )
    ).save_pretrained(critic)
    guided = tmp_path / "guided"
    argv = ["guided", "--policy", str(cond), "--critic", str(critic), "--n", "1", "--seed", "7"]
    assert cli.main([*argv, "--output", str(guided)]) == 0
    policy = DeasPolicy.from_pretrained(guided)
    base = DiffusionPolicy.from_pretrained(str(cond)).eval()
    pre, _ = make_pre_post_processors(base.config, pretrained_path=str(cond))
    obs = {"observation.state": torch.randn(2, 3), "observation.environment_state": torch.randn(2, 5)}
    policy.reset()
    with torch.inference_mode():
        got = policy.select_action(dict(obs))
        actions = {}
        for name, label in (("positive", 1.0), ("negative", 0.0)):
            base.reset()
            noise = torch.randn((2, base.config.horizon, 2), generator=torch.Generator().manual_seed(7))
            batch = pre({**obs, LABEL_KEY: torch.full((2,), label)})
            actions[name] = _post(cond, base.select_action(batch, noise=noise))
    torch.testing.assert_close(got, actions["positive"], rtol=1e-5, atol=1e-5)
    assert float((actions["positive"] - actions["negative"]).abs().max()) > 1e-4


def _post(folder, action):
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    cfg = DiffusionPolicy.from_pretrained(str(folder)).config
    return make_pre_post_processors(cfg, pretrained_path=str(folder))[1](action)


# ---- the anchor: LeRobot's own update ------------------------------------------------------------------
def test_update_step_is_lerobot_trains_update_policy_on_the_same_batches():
    """``deas-vla finetune``'s gradient step against ``lerobot-train``'s ``update_policy``: the same
    tiny Diffusion policy, optimiser and scheduler presets (warm-up + cosine), batches and noise give
    bit-identical weights and learning rates after several steps, so a difference between the two
    fine-tunes comes from what they feed the step (data, sampling, normalisation), not the step."""
    from accelerate import Accelerator
    from lerobot.scripts.lerobot_train import update_policy
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    from deas_vla.finetune import FinetuneConfig
    from deas_vla.finetune.loop import update_step
    from deas_vla.finetune.policy import build_optimizer
    from tests.fixtures.tiny_models import make_diffusion

    ours, pre, _ = make_diffusion()
    theirs = copy.deepcopy(ours)
    cfg = FinetuneConfig(dataset=["unused"], policy="unused", steps=6, lr=3e-3)
    accelerator = Accelerator(cpu=True)
    opt_a, sched_a, clip = build_optimizer(ours, cfg)
    opt_b, sched_b, _ = build_optimizer(theirs, cfg)
    assert sched_a is not None and clip > 0  # the presets: warm-up + cosine, clipping at 10
    metrics = {k: AverageMeter(k, ":.3f") for k in ("loss", "grad_norm", "lr", "update_s")}
    tracker = MetricsTracker(4, 100, 2, metrics, accelerator=accelerator)
    ours.train()
    for step in range(6):
        batch = pre(_train_batch(ours, seed=step))
        torch.manual_seed(100 + step)
        update_step(ours, dict(batch), opt_a, accelerator, sched_a, clip)
        torch.manual_seed(100 + step)
        tracker, _ = update_policy(
            tracker, theirs, dict(batch), opt_b, clip, accelerator, lr_scheduler=sched_b
        )
        assert opt_a.param_groups[0]["lr"] == opt_b.param_groups[0]["lr"]
    changed = 0
    for (name, a), b in zip(ours.state_dict().items(), theirs.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
        changed += 1
    assert changed and not torch.equal(
        next(iter(ours.parameters())), next(iter(make_diffusion()[0].parameters()))
    )


# ---- the demo's records ------------------------------------------------------------------------------
def test_the_demo_builds_the_new_methods_from_their_own_stages():
    from deas_vla.recipes.demo.config import DemoConfig
    from deas_vla.recipes.demo.stages import finetuned_policies, stage_settings
    from deas_vla.recipes.demo.workbench import policy_sources
    from deas_vla.recipes.methods import METHODS

    new = ("advantage-filtered", "advantage-conditioned", "distill")
    cfg = DemoConfig(policy="diffusion", quick=True, methods=new).resolved()
    assert cfg.policies_needed() == ["base", *new]
    assert cfg.critics_needed() == ["deas"]  # the labels, the filter and the guided collection need the DEAS critic
    assert {METHODS[name].cost(10) for name in new} == {1}
    folders = finetuned_policies()
    sources = policy_sources(cfg)
    for name in new:
        assert sources[name].endswith(folders[name])
    settings = stage_settings(cfg)
    # distill's data depends on N (best-of-N at collection), the conditioned policy on the DEAS critic
    assert settings["policy_distill"]["n"] == settings["guided_rollouts"]["n"] == cfg.n
    assert settings["policy_advantage_conditioned"]["horizon"] == cfg.horizon
    # the filtered and the conditioned policy train on the same scores of the same rollouts
    assert settings["policy_advantage_filtered"] == settings["policy_advantage_conditioned"] == settings["policy_awr"]
    anchor = DemoConfig(policy="diffusion", quick=True, methods=("filtered-bc", "filtered-bc-lerobot")).resolved()
    both = stage_settings(anchor)
    # the anchor trains on filtered-bc's data by lerobot-train; filtered-bc's own settings are unchanged
    assert both["policy_filtered_bc_lerobot"] == both["policy_filtered_bc"] | {"trainer": "lerobot-train"}
    assert policy_sources(anchor)["filtered-bc-lerobot"].endswith("policy_filtered_bc_lerobot")
    # the control bc-demos trains on the demos alone: it depends on the base, not on the rollouts
    control = stage_settings(DemoConfig(policy="diffusion", quick=True, methods=("bc-demos",)).resolved())
    assert control["policy_bc_demos"] == control["diffusion_policy"] | {
        "finetune_steps": 2000,
        "finetune_lr": 3e-4,
    }
    assert "episodes" not in control["policy_bc_demos"] and "episodes" in control["rollouts"]
    # --finetune-demo-share: every fine-tune's data depends on it; left out, the settings are as before
    shared = DemoConfig(policy="diffusion", quick=True, methods=("awr",), finetune_demo_share=0.5).resolved()
    plain = DemoConfig(policy="diffusion", quick=True, methods=("awr",)).resolved()
    assert stage_settings(shared)["policy_awr"] == stage_settings(plain)["policy_awr"] | {"finetune_demo_share": 0.5}
    scripted = DemoConfig(policy="scripted", quick=True, methods=("distill",))
    with pytest.raises(DeasError, match="fine-tuned methods need --policy diffusion"):
        scripted.resolved()


def test_the_labels_score_writes_follow_the_quantile_asked_for(ft_data):
    """``deas-vla score``'s table (``score_table``, what it writes to scores.parquet): the share of
    frames in ``advantage_positive`` is the fraction asked for, and they are the top advantages."""
    from deas_vla.data.load import load_rollouts
    from deas_vla.score import score_table

    r = load_rollouts(ft_data["rollouts"], extra_keys=("index",))
    adv = ft_data["adv"]
    for p in (0.1, 0.3, 0.6):
        columns, summary = score_table(
            r, r.extra["index"].astype(np.int64), adv, np.zeros_like(adv), positive_fraction=p
        )
        positive = np.asarray(columns["advantage_positive"], dtype=bool)
        assert positive.sum() == np.ceil(p * len(adv))
        assert adv[positive].min() > adv[~positive].max()


def test_the_lerobot_train_anchor_fine_tunes_the_base_with_lerobots_own_loop(ft_data, tmp_path):
    """``filtered-bc-lerobot``'s trainer runs the real ``lerobot-train --policy.path=<base>`` on the
    merged datasets: a LeRobot checkpoint with LeRobot's choice of statistics (the merged data's,
    not the base's); a run that fails is one error naming its log, with nothing left at the output."""
    from safetensors.torch import load_file

    from deas_vla.recipes.demo.diffusion import TRAIN_INFO, DiffusionChunkPolicy, train_policy_lerobot

    d = ft_data
    out = train_policy_lerobot(
        tmp_path / "anchor", [d["experts"], d["rollouts"]], 2, policy=d["base"], lr=1e-4, batch_size=8
    )
    info = json.loads((out / TRAIN_INFO).read_text())
    assert info["trainer"] == "lerobot-train" and info["frames"] == 10 + 12 + 12 + 14 + 9 + 16
    assert not (tmp_path / "anchor_lerobot_train").exists() and (tmp_path / "anchor_lerobot_train.log").is_file()

    def stats(folder):
        (f,) = Path(folder).glob("policy_preprocessor_step_*_normalizer_processor.safetensors")
        return load_file(f)

    ours, theirs = stats(d["base"]), stats(out)
    merged = json.loads((Path(info["merged"]) / "meta" / "stats.json").read_text())
    for key in ("action.mean", "observation.state.mean"):
        torch.testing.assert_close(theirs[key], torch.tensor(merged[key.rsplit(".", 1)[0]]["mean"]).float())
        assert not torch.equal(ours[key], theirs[key])  # recomputed on the merged data, not the base's
    loaded = DiffusionChunkPolicy(out)  # LeRobot's from_pretrained + make_pre_post_processors
    assert loaded.policy.config.type == "diffusion"
    with pytest.raises(DeasError, match=r"lerobot-train exited with .*log: .*broken_lerobot_train\.log"):
        train_policy_lerobot(tmp_path / "broken", [d["experts"]], 2, policy=tmp_path / "missing", lr=1e-4)
    assert not (tmp_path / "broken").exists()
