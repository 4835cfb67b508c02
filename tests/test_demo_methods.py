"""The evaluated-method table, its statistics (McNemar on known counts), the QC critic's chunk table, and
the demo's ``--methods`` / ``--rounds`` / ``--observation`` on real robosuite and lerobot."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("robosuite")
pytest.importorskip("lerobot")
pytestmark = [pytest.mark.sim, pytest.mark.lerobot]

from deas_vla.critic import Critic, CriticConfig  # noqa: E402
from deas_vla.errors import DeasError  # noqa: E402
from deas_vla.recipes.methods import (  # noqa: E402
    ACTOR,
    METHODS,
    Method,
    MethodInputs,
    PolicyHandle,
    build_runner,
    select_methods,
)
from deas_vla.recipes.qc import policy_chunk_table, sampler_for  # noqa: E402
from deas_vla.recipes.robosuite_env import ENV_STATE_KEY, STATE_KEY  # noqa: E402
from deas_vla.recipes.stats import MethodResult, comparisons, discordant, mcnemar_exact, mcnemar_p  # noqa: E402


# ---- statistics -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("only_a", "only_b", "p"),
    [
        (0, 0, 1.0),  # no discordant pair
        (0, 5, 0.0625),  # 2 / 2^5
        (5, 0, 0.0625),
        (1, 9, 0.021484375),  # 2 (1 + 10) / 2^10
        (3, 7, 0.34375),  # 2 (1 + 10 + 45 + 120) / 2^10
        (5, 5, 1.0),  # capped at 1
        (2, 12, 0.012939453125),  # 2 (1 + 14 + 91) / 2^14
        (0, 20, 2 / 2**20),
    ],
)
def test_mcnemar_exact_on_known_counts(only_a: int, only_b: int, p: float) -> None:
    assert mcnemar_exact(only_a, only_b) == pytest.approx(p, rel=1e-12)


def test_mcnemar_matches_scipy_binomtest_and_pairs_outcomes() -> None:
    scipy_stats = pytest.importorskip("scipy.stats")
    for a, b in [(1, 9), (4, 11), (7, 3), (10, 25)]:
        ref = scipy_stats.binomtest(min(a, b), a + b, 0.5).pvalue
        assert mcnemar_exact(a, b) == pytest.approx(ref, rel=1e-9)
    base = [True, True, False, False, True, False]
    other = [True, False, True, True, True, True]
    assert discordant(base, other) == (1, 3)
    assert mcnemar_p(base, other) == mcnemar_exact(1, 3) == 0.625
    with pytest.raises(DeasError, match=">= 0"):
        mcnemar_exact(-1, 2)
    with pytest.raises(DeasError, match="same length"):
        discordant([True], [True, False])
    seeds = list(range(6))
    comp = comparisons(
        [MethodResult("base", seeds, base, [1] * 6), MethodResult("qc", seeds, other, [1] * 6, cost=10)]
    )
    assert comp["qc"] == {
        "difference": pytest.approx(2 / 6),
        "only_reference": 1,
        "only_method": 3,
        "mcnemar_p": 0.625,
    }


# ---- the method table -------------------------------------------------------------------------------
def test_method_table_costs_and_selection() -> None:
    table = [
        "base",
        "filtered-bc",
        "filtered-bc-lerobot",
        "bc-demos",
        "bc-all",
        "awr",
        "advantage-filtered",
        "advantage-conditioned",
        "distill",
        "iql-h1",
        "qc",
        "deas",
        "deas-softmax",
        "deas-base",
        "finetuned",
        "finetuned-deas",
    ]
    assert list(METHODS) == table
    costs = {m.name: m.cost(10) for m in METHODS.values()}
    ten_x = ("iql-h1", "qc", "deas", "deas-softmax", "deas-base", "finetuned-deas")
    one_x = [name for name in table if name not in ten_x]
    assert [n for n, c in costs.items() if c == 1] == one_x
    assert METHODS["qc"].critic == "qc" and METHODS["iql-h1"].selection == "first-action"
    # the RL methods run over the actor (bc-all where fine-tuned), deas-base over the base policy
    assert {m.name for m in METHODS.values() if m.policy == ACTOR} == {"iql-h1", "qc", "deas", "deas-softmax"}
    assert METHODS["deas-base"].policy == "base" and METHODS["deas-base"].critic == "deas"
    # base always comes first; table order, each once; the old name deas-greedy is deas
    assert [m.name for m in select_methods(["qc", "deas-greedy", "qc"])] == ["base", "qc", "deas"]
    with pytest.raises(DeasError, match=r"unknown method 'nope' in --methods; valid: base, filtered-bc"):
        select_methods(["base", "nope"])
    with pytest.raises(ValueError, match="selection"):
        Method("x", "x", critic="deas", selection="best")
    with pytest.raises(ValueError, match="critic goes with"):
        Method("x", "x", critic=None, selection="greedy")


def _critic(horizon: int = 16, width: int = 16) -> Critic:
    return Critic(
        CriticConfig(
            embedding_dim=10,
            state_dim=9,
            action_dim=7,
            horizon=horizon,
            q_hidden=(width,),
            v_hidden=(width,),
            embedding_fingerprint={"source": "column", "key": ENV_STATE_KEY, "dim": 10},
        )
    )


def test_build_runner_from_the_table() -> None:
    from deas_vla.recipes.runners import BaseRunner, FirstActionRunner, SamplerRunner
    from deas_vla.recipes.scripted import ScriptedPolicy

    policy = PolicyHandle(chunk=ScriptedPolicy("Lift"))
    inputs = MethodInputs(policies={"base": policy}, critics={"deas": _critic(), "h1": _critic(1)}, n=4)
    assert isinstance(build_runner(METHODS["base"], inputs), BaseRunner)
    greedy = build_runner(METHODS["deas"], inputs)  # no actor given: over the base policy
    assert isinstance(greedy, SamplerRunner) and greedy.sampler.n == 4
    actor = PolicyHandle(chunk=ScriptedPolicy("Lift", seed=3))
    with_actor = MethodInputs(policies={"base": policy, ACTOR: actor}, critics={"deas": _critic()}, n=4)
    assert build_runner(METHODS["deas"], with_actor).policy is actor.chunk
    assert build_runner(METHODS["deas-base"], with_actor).policy is policy.chunk
    assert build_runner(METHODS["deas-softmax"], inputs).sampler.selection == "softmax"
    assert isinstance(build_runner(METHODS["iql-h1"], inputs), FirstActionRunner)
    with pytest.raises(DeasError, match=r"method qc needs the 'qc' critic \(have: deas, h1\)"):
        build_runner(METHODS["qc"], inputs)
    with pytest.raises(DeasError, match="needs the policy 'bc-all'"):
        build_runner(Method("x", "x", policy="bc-all"), inputs)


# ---- the QC critic's chunk table (its target: tests/test_qc_trainer.py) ---------------------------
def test_policy_chunk_table_batched_and_frame_by_frame() -> None:
    from deas_vla.recipes.scripted import ScriptedPolicy

    obs = {STATE_KEY: np.zeros((5, 9), np.float32), ENV_STATE_KEY: np.zeros((5, 10), np.float32)}
    obs[STATE_KEY][:, :3] = [0.0, 0.0, 1.0]
    obs[ENV_STATE_KEY][:, :3] = [0.0, 0.0, 0.83]
    table = policy_chunk_table(
        sampler_for(ScriptedPolicy("Lift"), seed=1), obs, np.array([0, 2, 4]), 4, 16, block=2
    )
    assert table.shape == (3, 4, 16, 7) and table.dtype == np.float32
    assert np.abs(table[0, 0] - table[0, 1]).max() > 1e-4  # candidates differ
    again = policy_chunk_table(sampler_for(ScriptedPolicy("Lift"), seed=1), obs, np.array([0, 2, 4]), 4, 16)
    np.testing.assert_array_equal(table, again)  # reproducible from the seed

    class Batched:
        calls: list[int] = []

        def sample_batch(self, o, k, generator=None):
            Batched.calls.append(len(o[STATE_KEY]))
            return np.ones((len(o[STATE_KEY]), k, 20, 7), np.float32)

    t = policy_chunk_table(sampler_for(Batched(), batch_size=2), obs, np.arange(5), 3, 16)
    assert t.shape == (5, 3, 16, 7) and Batched.calls == [2, 2, 1]  # one call per batch, cut to H
    with pytest.raises(DeasError, match="the critic needs H = 32"):
        policy_chunk_table(sampler_for(Batched()), obs, np.arange(2), 1, 32)


# ---- the demo's options ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--methods", "base,nope"],
            "error: unknown method 'nope' in --methods; valid: base, filtered-bc, filtered-bc-lerobot, bc-demos, bc-all",
        ),
        (["--rounds", "0"], "error: --rounds must be >= 1, got 0"),
        (["--rounds", "2"], "error: --rounds 2 needs --policy diffusion --observation state"),
        (["--observation", "rgb"], "error: unknown --observation 'rgb'; valid: state, pixels"),
        (["--observation", "pixels"], "error: --observation pixels needs --policy diffusion"),
        (
            ["--policy", "diffusion", "--observation", "pixels", "--methods", "qc"],
            "error: --methods qc: not in the pixel setting",
        ),
        (["--methods", "awr"], "error: --methods awr: fine-tuned methods need --policy diffusion"),
        (["--methods", "finetuned"], "error: --methods finetuned: evaluated by --rounds only"),
        (["--policy", "diffusion", "--finetune-steps", "0"], "error: --finetune-steps must be >= 1, got 0"),
        (["--policy", "diffusion", "--finetune-demo-share", "1"], "error: --finetune-demo-share must be in (0, 1)"),
        (["--qc-samples", "0"], "error: --qc-samples must be >= 1, got 0"),
        (["--expectile", "1"], "error: --expectile must be in (0, 1), got 1.0"),
        (["--max-steps", "-5"], "error: --max-steps must be > --horizon (16)"),
        (["--max-steps", "16"], "error: --max-steps must be > --horizon (16)"),
        (["--horizon", "0"], "error: --horizon must be >= 1, got 0"),
        (["--batch-size", "0"], "error: --batch-size must be >= 1, got 0"),
        (["--critic-seed", "-1"], "error: --critic-seed must be >= 0, got -1"),
        (["--seed", "-1"], "error: --seed must be >= 0, got -1"),
        (["--temperature", "-1"], "error: --temperature must be a finite number > 0, got -1.0"),
        (["--critic-width", "0"], "error: --critic-width must be >= 1, got 0"),
        (["--policy", "diffusion", "--horizon", "12"], "error: --horizon 12: the diffusion base policy's U-Net"),
    ],
)
def test_demo_refuses_bad_options_with_one_error_line(
    args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from deas_vla.cli import main

    assert main(["demo", "--quick", "--output", str(tmp_path), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(message), err
    assert not any(tmp_path.iterdir())  # refused before any work


def test_a_bad_flag_leaves_an_existing_run_untouched(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from deas_vla.cli import main

    run = tmp_path / "Lift-scripted-quick"
    for name in ("critic_h1", "critic_qc", "rollouts"):
        (run / name).mkdir(parents=True)
        (run / name / "model.safetensors").write_bytes(b"kept")
    (run / "stages.json").write_text(json.dumps({"critic_h1": {"max_steps": None}}))
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    for bad in (["--max-steps", "-5"], ["--temperature", "-1"], ["--batch-size", "0"]):
        assert main(["demo", "--quick", "--output", str(tmp_path), *bad]) == 2
        assert capsys.readouterr().err.startswith("error: ")
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before


def test_policy_sources_name_the_actor_only_when_a_method_runs_over_it(tmp_path: Path) -> None:
    from deas_vla.recipes.demo.config import DemoConfig
    from deas_vla.recipes.demo.workbench import policy_sources

    def sources(*methods: str) -> dict[str, str]:
        cfg = DemoConfig(policy="diffusion", quick=True, output=str(tmp_path), methods=methods)
        return policy_sources(cfg.resolved())

    run = tmp_path / "Lift-diffusion-quick"
    # no method runs over the bc-all actor: it is neither trained nor named (this raised KeyError)
    assert sources("filtered-bc", "awr", "deas-base") == {
        "base": str(run / "diffusion_policy"),
        "filtered-bc": str(run / "policy_filtered_bc"),
        "awr": str(run / "policy_awr"),
    }
    assert sources("deas")[ACTOR] == str(run / "policy_bc_all")
    scripted = DemoConfig(quick=True, output=str(tmp_path), methods=("deas",)).resolved()
    assert policy_sources(scripted) == {"base": "scripted", ACTOR: "scripted"}


def test_demo_methods_trains_only_the_critics_they_use(tmp_path: Path) -> None:
    from deas_vla.recipes.demo.cli import demo_command, run_demo
    from deas_vla.recipes.demo.config import DemoConfig

    cfg = DemoConfig(
        quick=True,
        output=str(tmp_path / "demo"),
        methods=("qc",),
        episodes=4,
        eval_episodes=2,
        critic_steps=3,
        critic_width=32,
        critic_depth=1,
        batch_size=16,
        n=3,
        qc_samples=2,
        max_steps=32,
        workers=1,
        progress=False,
    )
    assert "--methods qc" in demo_command(cfg)
    out = run_demo(cfg)
    run = out["run_dir"]
    assert (run / "critic_qc" / "model.safetensors").is_file() and (
        run / "critic_qc" / "policy_chunks.safetensors"
    ).is_file()
    assert not (run / "critic_h16").exists() and not (run / "critic_h1").exists()
    rec = json.loads((run / "results.json").read_text())
    assert [(r["method"], r["inference_cost"]) for r in rec["results"]] == [("base", 1), ("qc", 3)]
    assert "qc" in rec["paired_vs_base"] and "value_plot" not in out["paths"]  # V traces need the DEAS critic
    assert not (run / "value_traces.png").exists()
    lines = out["table"].splitlines()
    assert lines[1].split()[-2:] == ["len", "cost"] and lines[-1].endswith("3x")
    assert "QC critic" in (run / "report.md").read_text()
    # the chunk table is reused by a rerun that retrains the critic
    stamp = (run / "critic_qc" / "policy_chunks.safetensors").stat().st_mtime_ns
    (run / "critic_qc" / "eval.json").unlink()
    run_demo(cfg)
    assert (run / "critic_qc" / "policy_chunks.safetensors").stat().st_mtime_ns == stamp
    # --critic-seed: its own value as --seed changes nothing; another retrains the critic (and its
    # chunk table) under that seed on the same rollouts
    rollouts = (run / "rollouts" / "meta" / "info.json").stat().st_mtime_ns
    weights = (run / "critic_qc" / "model.safetensors").read_bytes()
    cfg.critic_seed = 0
    run_demo(cfg)
    assert (run / "critic_qc" / "policy_chunks.safetensors").stat().st_mtime_ns == stamp
    assert (run / "critic_qc" / "model.safetensors").read_bytes() == weights
    cfg.critic_seed = 1
    assert "--critic-seed 1" in demo_command(cfg)
    run_demo(cfg)
    assert json.loads((run / "critic_qc" / "train_config.json").read_text())["seed"] == 1
    assert (run / "critic_qc" / "model.safetensors").read_bytes() != weights
    assert (run / "rollouts" / "meta" / "info.json").stat().st_mtime_ns == rollouts
