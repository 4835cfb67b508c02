"""The demo's stages as data: folders that follow the settings, older run folders moved or refused
with a message, and a new fine-tune as one record (no robosuite episode runs here)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deas_vla.errors import DeasError
from deas_vla.recipes.demo.config import DemoConfig
from deas_vla.recipes.demo.stages import STAGES, critic_dir, finetune_stage, renamed_folders, stage_settings
from deas_vla.recipes.stage_cache import prepare_stages


def test_the_deas_critic_folder_follows_the_horizon_and_an_older_run_is_moved_not_redone(tmp_path: Path) -> None:
    cfg = DemoConfig(policy="diffusion", quick=True, horizon=8, output=str(tmp_path)).resolved()
    settings = cfg.stage_settings()
    assert critic_dir(cfg, "deas").name == "critic_h8" and "critic_h16" not in settings
    assert settings["critic_h8"]["horizon"] == 8 and settings["critic_h1"]["horizon"] == 1
    # a run made when the folder was critic_h16 whatever --horizon said
    run = cfg.run_dir
    (run / "critic_h16").mkdir(parents=True)
    (run / "critic_h16" / "model.safetensors").write_bytes(b"weights")
    old = {**settings, "critic_h16": settings["critic_h8"]}
    del old["critic_h8"]
    (run / "stages.json").write_text(json.dumps(old))
    assert prepare_stages(run, settings, renamed=renamed_folders(cfg)) == []
    assert (run / "critic_h8" / "model.safetensors").read_bytes() == b"weights" and not (run / "critic_h16").exists()
    assert "critic_h16" not in json.loads((run / "stages.json").read_text())
    # the default horizon keeps the folder name every run has used
    assert critic_dir(DemoConfig(quick=True).resolved(), "deas").name == "critic_h16"
    assert renamed_folders(DemoConfig(quick=True).resolved()) == {}


def test_a_moved_folder_whose_settings_differ_is_not_taken_over(tmp_path: Path) -> None:
    cfg = DemoConfig(policy="diffusion", quick=True, horizon=8, output=str(tmp_path)).resolved()
    settings, run = cfg.stage_settings(), cfg.run_dir
    (run / "critic_h16").mkdir(parents=True)
    (run / "stages.json").write_text(json.dumps({"critic_h16": {**settings["critic_h8"], "critic_steps": 1}}))
    prepare_stages(run, settings, renamed=renamed_folders(cfg))
    assert (run / "critic_h16").is_dir() and not (run / "critic_h8").exists()


def test_a_stage_record_cut_short_is_one_error_naming_it(tmp_path: Path) -> None:
    (tmp_path / "stages.json").write_text('{"rollouts": {"task": "Li')
    with pytest.raises(DeasError, match=r"stages.json: cannot read the record of what each stage was made with"):
        prepare_stages(tmp_path, {"rollouts": {"task": "Lift"}})
    (tmp_path / "stages.json").write_text("[1, 2]")
    with pytest.raises(DeasError, match=r"stages.json: not a record of stages"):
        prepare_stages(tmp_path, {"rollouts": {"task": "Lift"}})


def test_a_fine_tune_is_one_record(tmp_path: Path) -> None:
    cfg = DemoConfig(policy="diffusion", quick=True, output=str(tmp_path)).resolved()
    stage = finetune_stage("awr-2", lambda run: {"datasets": []}, mode="awr", critic="deas")
    assert stage.folder_in(cfg) == "policy_awr_2" and stage.uses == ("deas",) and stage.policy == "awr-2"
    assert stage.settings(cfg) == {**stage_settings(cfg)["critic_h16"], "finetune_steps": 2000, "finetune_lr": 3e-4}
    folders = [s.folder_in(cfg) for s in STAGES]
    assert len(folders) == len(set(folders))  # no two stages write one folder
    assert folders.index("critic_qc") > folders.index("policy_bc_all")  # QC bootstraps from the actor


def test_a_run_keeps_the_fine_tunes_it_does_not_run_and_drops_a_stale_one_it_runs(tmp_path: Path) -> None:
    """The share-0.75 fine-tunes stay when ``--methods base,distill`` runs without the share, and
    the record they were made with stays beside them: a later run that asks for one with other
    settings still finds it stale and drops it."""
    shared = DemoConfig(policy="diffusion", quick=True, output=str(tmp_path), finetune_demo_share=0.75).resolved()
    made = shared.stage_settings(needed_only=True)  # the default methods: awr among them
    run = shared.run_dir
    for name in made:
        (run / name).mkdir(parents=True)
    (run / "stages.json").write_text(json.dumps(made))
    distill = DemoConfig(policy="diffusion", quick=True, output=str(tmp_path), methods=("base", "distill"))
    needed = distill.resolved().stage_settings(needed_only=True)
    assert "policy_distill" in needed and "policy_awr" not in needed and "rollouts" in needed
    assert prepare_stages(run, needed) == []
    assert (run / "policy_awr").is_dir()
    record = json.loads((run / "stages.json").read_text())
    assert record["policy_awr"] == made["policy_awr"] and record["policy_distill"] == needed["policy_distill"]
    # asked for without the share, the share-0.75 awr is stale: dropped, and the new settings recorded
    awr = DemoConfig(policy="diffusion", quick=True, output=str(tmp_path), methods=("awr",)).resolved()
    assert prepare_stages(run, awr.stage_settings(needed_only=True)) == ["policy_awr"]
    assert not (run / "policy_awr").exists() and (run / "rollouts").is_dir()
    # every stage's settings, needed or not, are still what the record of all stages holds
    assert awr.stage_settings()["policy_awr"] == awr.stage_settings(needed_only=True)["policy_awr"]


# ---- --critic-encoder: which frozen features the pixel critics read ---------------------------------------
def _pixels(tmp_path: Path, **kw: object) -> DemoConfig:
    return DemoConfig(policy="diffusion", observation="pixels", quick=True, output=str(tmp_path), **kw).resolved()


def test_the_default_critic_encoder_keeps_every_stage_of_a_pixel_run(tmp_path: Path) -> None:
    from deas_vla.recipes.demo.stages import DemoRun, embed_spec, rollout_settings

    cfg = _pixels(tmp_path)
    settings = cfg.stage_settings()
    assert cfg.critic_encoder == "policy" and settings == _pixels(tmp_path, critic_encoder="policy").stage_settings()
    # the folders and settings runs made before the flag recorded
    assert {"embeddings", "critic_h16", "critic_h1"} <= set(settings)
    assert not any("efficientnet" in name or "critic_encoder" in s for name, s in settings.items())
    assert settings["embeddings"] == rollout_settings(cfg)
    assert settings["critic_h1"] == {
        **rollout_settings(cfg),
        "critic_steps": 1000,
        "critic_width": 256,
        "critic_depth": 3,
        "batch_size": 256,
        "expectile": 0.9,
        "horizon": 1,
    }
    assert renamed_folders(cfg) == {}
    run = DemoRun(cfg, env=None)  # type: ignore[arg-type]
    assert run.embeddings == cfg.run_dir / "embeddings"
    assert embed_spec(cfg) == f"policy:{cfg.run_dir / 'diffusion_policy'}"
    assert [s.label_in(cfg) for s in STAGES if s.folder_in(cfg) in ("embeddings", "critic_h16")] == [
        "embed rollouts (policy features)",
        "train DEAS critic (H=16)",
    ]


def test_efficientnet_features_get_their_own_embedding_and_critic_stages(tmp_path: Path) -> None:
    from deas_vla.recipes.demo.stages import DemoRun, embed_spec

    base, cfg = _pixels(tmp_path), _pixels(tmp_path, critic_encoder="efficientnet-lite0")
    before, settings = base.stage_settings(), cfg.stage_settings()
    mine = {"embeddings": "embeddings_efficientnet_lite0"} | {
        c: f"{c}_efficientnet_lite0" for c in ("critic_h16", "critic_h1", "critic_qc")
    }
    assert set(settings) == (set(before) - set(mine)) | set(mine.values())
    for old, new in mine.items():
        assert settings[new] == {**before[old], "critic_encoder": "efficientnet-lite0"}
    # the base policy and the rollouts are shared with the default's run; what reads a critic follows it
    assert cfg.run_dir == base.run_dir
    for name in ("bc_rollouts", "bc_demos", "diffusion_policy", "diffusion_config", "rollouts"):
        assert settings[name] == before[name]
    for name in ("scores", "policy_awr", "guided_rollouts"):
        assert settings[name] == {**before[name], "critic_encoder": "efficientnet-lite0"}
    assert critic_dir(cfg, "deas").name == "critic_h16_efficientnet_lite0"
    assert critic_dir(cfg, "h1").name == "critic_h1_efficientnet_lite0"
    assert DemoRun(cfg, env=None).embeddings == cfg.run_dir / "embeddings_efficientnet_lite0"  # type: ignore[arg-type]
    assert embed_spec(cfg) == "efficientnet-lite0"
    labels = {s.folder_in(cfg): s.label_in(cfg) for s in STAGES}
    assert labels["embeddings_efficientnet_lite0"] == "embed rollouts (EfficientNet-Lite0 features)"
    assert labels["critic_h16_efficientnet_lite0"] == "train DEAS critic (H=16) on EfficientNet-Lite0 features"
    # a run folder holding the default's stages: switching encoders, and back, drops none of them
    run, made = cfg.run_dir, [n for s in STAGES if s.needed(base) for n in s.outputs(base)]
    assert {"embeddings", "critic_h16", "critic_h1", "rollouts", "diffusion_policy"} <= set(made)
    for name in made:
        (run / name).mkdir(parents=True)
    (run / "stages.json").write_text(json.dumps(before))
    assert prepare_stages(run, settings, renamed=renamed_folders(cfg)) == []
    for name in mine.values():
        (run / name).mkdir(exist_ok=True)
    assert prepare_stages(run, before, renamed=renamed_folders(base)) == []
    assert all((run / name).is_dir() for name in [*made, *mine.values()])
    h8 = _pixels(tmp_path, critic_encoder="efficientnet-lite0", horizon=8)
    assert renamed_folders(h8) == {"critic_h8_efficientnet_lite0": "critic_h16_efficientnet_lite0"}


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--critic-encoder", "efficientnet-lite0"],
            "error: --critic-encoder efficientnet-lite0 needs --observation pixels (the critics of "
            "--observation state read the object poses)",
        ),
        (
            ["--policy", "diffusion", "--observation", "pixels", "--critic-encoder", "resnet18"],
            "error: unknown --critic-encoder 'resnet18'; valid: policy, efficientnet-lite0",
        ),
    ],
)
def test_a_critic_encoder_the_setting_cannot_use_is_refused_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture, args: list[str], message: str
) -> None:
    from deas_vla.cli import main

    assert main(["demo", "--quick", "--output", str(tmp_path / "out"), *args]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [message]
    assert not any(tmp_path.iterdir())


def test_the_report_says_which_features_the_critic_read(tmp_path: Path) -> None:
    from deas_vla.recipes.demo.cli import _critic_input

    folder = tmp_path / "run" / "critic_h16_efficientnet_lite0"
    folder.mkdir(parents=True)
    fp = {"source": "efficientnet", "id": "efficientnet-lite0", "image_keys": ["observation.images.agentview"]}
    (folder / "config.json").write_text(json.dumps({"embedding_fingerprint": {**fp, "dim": 1280}}))
    tc = {"embeddings": str(tmp_path / "run" / "embeddings_efficientnet_lite0")}
    assert _critic_input(folder, tc) == (
        "frozen ImageNet EfficientNet-Lite0 features of observation.images.agentview (--critic-encoder "
        "efficientnet-lite0, 1280-dim, cache embeddings_efficientnet_lite0)"
    )
    (folder / "config.json").write_text(json.dumps({"embedding_fingerprint": {"source": "policy", "dim": 256}}))
    assert _critic_input(folder, {"embeddings": str(tmp_path / "run" / "embeddings")}).startswith(
        f"the base policy's frozen features (policy:{tmp_path / 'run' / 'diffusion_policy'}"
    )


def test_the_camera_frame_the_policy_gets_at_inference_is_the_one_the_cache_encoded() -> None:
    """The evaluation hands the encoder the policy's batch (``(1, 3, H, W)`` float in [0, 1]); the
    encoder turns it back into exactly the recorded ``(H, W, 3)`` uint8 frame, channels first."""
    import numpy as np
    import torch

    from deas_vla.embeddings.base import as_uint8_images
    from deas_vla.recipes.robosuite_env import IMAGE_PREFIX, lerobot_policy_batch

    frame = np.arange(16 * 16 * 3, dtype=np.int64).reshape(16, 16, 3).__mod__(256).astype(np.uint8)
    key = IMAGE_PREFIX + "agentview"
    batch = lerobot_policy_batch({key: frame, "task": "lift"})
    assert torch.equal(as_uint8_images(batch[key], key), torch.from_numpy(frame).permute(2, 0, 1)[None])
