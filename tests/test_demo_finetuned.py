"""The demo's paper protocol on a real (tiny) LeRobot Diffusion base policy and real robosuite:
BC demos = the successful scripted episodes, the base trained by ``finetune`` from a fresh config,
the rollouts scored by the DEAS critic, ``filtered-bc`` / ``bc-all`` / ``awr`` fine-tuned from the
base checkpoint, the RL methods over the ``bc-all`` actor, and ``--rounds 2`` (guided collection,
critic on all rollouts, fine-tune, evaluate) resuming from its last finished stage."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("robosuite")
pytest.importorskip("lerobot")
pytestmark = [pytest.mark.sim, pytest.mark.lerobot, pytest.mark.slow]


def _cfg(tmp_path: Path, **kw):
    from deas_vla.recipes.demo.config import DemoConfig

    return DemoConfig(
        policy="diffusion",
        quick=True,
        output=str(tmp_path / "demo"),
        episodes=3,
        eval_episodes=1,
        bc_episodes=3,
        # the BC seeds' scripted successes end by step 37; the tiny policies never succeed, so every
        # other episode runs to this limit (100 by default for Lift)
        max_steps=48,
        bc_steps=3,
        finetune_steps=2,
        critic_steps=3,
        critic_width=32,
        critic_depth=1,
        batch_size=16,
        n=3,
        qc_samples=2,
        workers=1,
        progress=False,
        **kw,
    )


def test_diffusion_protocol_and_two_rounds(tmp_path: Path) -> None:
    from deas_vla import Critic
    from deas_vla.data.load import load_rollouts
    from deas_vla.recipes.demo.cli import demo_command, run_demo
    from deas_vla.score import read_scores

    cfg = _cfg(tmp_path, rounds=2, finetune_demo_share=0.25)
    assert "--rounds 2" in demo_command(cfg)
    out = run_demo(cfg)
    run = out["run_dir"]
    # the BC demos are the successful scripted episodes only
    bc = json.loads((run / "bc_rollouts" / "meta" / "deas_collection.json").read_text())
    demos = load_rollouts(run / "bc_demos")
    assert demos.num_episodes == sum(bc["successes"]) >= 1
    # the base policy and every fine-tune are `finetune` outputs (LeRobot checkpoints)
    base = json.loads((run / "diffusion_policy" / "train_info.json").read_text())
    assert base["from"] == "config" and base["datasets"] == [str(run / "bc_demos")]
    for folder, mode in (("policy_bc_all", "bc"), ("policy_filtered_bc", "bc"), ("policy_awr", "awr")):
        info = json.loads((run / folder / "train_info.json").read_text())
        assert info["from"] == str(run / "diffusion_policy") and info["mode"] == mode, folder
        assert (run / folder / "model.safetensors").is_file()
    assert json.loads((run / "policy_awr" / "train_info.json").read_text())["scores"] == [str(run / "scores")]
    # --finetune-demo-share: a quarter of every batch from the demos, whatever the datasets' sizes
    for folder in ("policy_awr", "policy_bc_all"):
        shares = json.loads((run / folder / "train_info.json").read_text())["batch_shares"]
        assert shares == pytest.approx([0.25, 0.75]), folder
    scores = read_scores(run / "scores")
    assert scores.num_frames == load_rollouts(run / "rollouts").num_frames
    # the QC critic's policy chunks come from the actor (bc-all)
    from deas_vla.train import PolicyChunks

    assert PolicyChunks.read_info(run / "critic_qc" / "policy_chunks.safetensors")["frames"] > 0
    rec = json.loads((run / "results.json").read_text())
    assert [(r["method"], r["inference_cost"]) for r in rec["results"]] == [
        ("base", 1),
        ("filtered-bc", 1),
        ("bc-all", 1),
        ("awr", 1),
        ("iql-h1", 3),
        ("qc", 3),
        ("deas", 3),
        ("deas-softmax", 3),
        ("deas-base", 3),
    ]
    report = (run / "report.md").read_text()
    assert "fine-tuned policies" in report and "## Rounds" in report
    # rounds: round 2 collected with round 1's policy guided, retrained on both collections
    rounds = json.loads((run / "rounds.json").read_text())
    assert rounds["first_policy"] in ("base", "filtered-bc", "bc-all", "awr")
    assert [r["round"] for r in rounds["rounds"]] == [1, 2]
    assert [r["method"] for r in rounds["rounds"][1]["results"]] == ["base", "finetuned", "finetuned-deas"]
    # one evaluation cache entry per policy + critic + selection: 9 methods, round 2 alone and guided;
    # round 1 alone repeats its policy's row, and guided repeats deas-base when that policy is base.
    # The 4 policies' dev-seed episodes (to choose round 1's) join their entries beside the eval seed.
    from deas_vla.recipes.robosuite_env import seeds

    entries = [json.loads(p.read_text()) for p in (run / "evaluations").glob("*.json")]
    assert len(entries) == 9 + (rounds["first_policy"] != "base") + 2
    both = sorted(seeds("eval", 1, "Lift") + seeds("dev", 1, "Lift"))
    kept = {e["method"]: sorted(map(int, e["episodes"])) for e in entries}
    assert [kept[name] for name in ("base", "filtered-bc", "bc-all", "awr")] == [both] * 4
    r2 = run / "round_2"
    assert load_rollouts(r2 / "rollouts").num_episodes == 3
    assert load_rollouts(r2 / "all_rollouts").num_episodes == 6
    assert Critic.from_pretrained(r2 / "critic_h16").config.horizon == 16
    info = json.loads((r2 / "policy" / "train_info.json").read_text())
    assert info["mode"] == "awr" and info["scores"] == [str(r2 / "scores")]
    assert (run / "rounds_success.png").read_bytes()[:4] == b"\x89PNG"
    assert "fine-tuned alone (1x)" in out["table"] and "round 2:" in out["table"]
    # an interrupted round resumes from its last finished stage: nothing before the fine-tune is redone
    stamps = {
        p: (r2 / p).stat().st_mtime_ns for p in ("rollouts/meta/info.json", "critic_h16/model.safetensors")
    }
    (r2 / "policy" / "train_info.json").unlink()
    base_stamp = (run / "policy_awr" / "model.safetensors").stat().st_mtime_ns
    again = run_demo(cfg)
    assert {p: (r2 / p).stat().st_mtime_ns for p in stamps} == stamps
    assert (run / "policy_awr" / "model.safetensors").stat().st_mtime_ns == base_stamp
    assert (r2 / "policy" / "train_info.json").is_file()
    first = json.loads((run / "rounds.json").read_text())["rounds"][0]["per_episode"]
    assert first == rounds["rounds"][0]["per_episode"]
    assert again["rounds"]["first"] == rounds["first_policy"]

    # the round's guided collection policy pickles as its folders (what --executor ray sends to each
    # worker), and the copy, loaded there, acts as the original does
    import pickle

    import numpy as np

    from deas_vla.recipes.demo.workbench import SourceRunner
    from deas_vla.recipes.robosuite_env import RobosuiteEnv, run_episode

    env = RobosuiteEnv(cfg.resolved().env_config())
    runner = SourceRunner(str(run / "policy_awr"), "Lift", 0, critic=str(r2 / "critic_h16"), n=3)
    runner.reset(7)
    ep = run_episode(env, runner, 7, record=False)
    blob = pickle.dumps(runner)
    assert b"policy_awr" in blob and len(blob) < 4096  # folders, not weights
    copy = pickle.loads(blob)
    copy.reset(7)
    np.testing.assert_allclose(run_episode(env, copy, 7, record=False).actions, ep.actions, atol=1e-6)

    # advantage-filtered on the same folder, without the share: only its fine-tune and evaluation are
    # new (the share-0.25 fine-tunes it does not run stay); of the rollouts it draws only the frames
    # the scores label positive
    from dataclasses import replace

    critic_stamp = (run / "critic_h16" / "model.safetensors").stat().st_mtime_ns
    filtered = run_demo(replace(cfg, rounds=1, methods=("base", "advantage-filtered"), finetune_demo_share=None))
    assert [r.name for r in filtered["results"]] == ["base", "advantage-filtered"]
    assert (run / "critic_h16" / "model.safetensors").stat().st_mtime_ns == critic_stamp
    assert (run / "policy_awr" / "model.safetensors").stat().st_mtime_ns == base_stamp
    folder = run / "policy_advantage_filtered"
    info = json.loads((folder / "train_info.json").read_text())
    assert info["from"] == str(run / "diffusion_policy") and info["mode"] == "advantage-filtered"
    assert info["scores"] == [str(run / "scores")]
    weights = json.loads((folder / "weights.json").read_text())
    assert [d["scores"] for d in weights["datasets"]] == [None, str(run / "scores" / "scores.parquet")]
    assert 0 < weights["stats"]["zero_fraction"] < 1  # the rollout frames labelled negative are never drawn
