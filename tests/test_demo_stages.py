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
