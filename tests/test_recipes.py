"""The recipes on real robosuite/mujoco envs: episode loop, seeding, splits, observation mapping,
rollout writing and resume, metrics, the report, the RoboCasa recipe's RoboCasa-free parts, and
one tiny end-to-end demo run."""

from __future__ import annotations

import json
import math
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("robosuite")
pytest.importorskip("lerobot")
pytestmark = [pytest.mark.sim, pytest.mark.lerobot, pytest.mark.slow]

from deas_vla.errors import DeasError  # noqa: E402
from deas_vla.recipes.report import format_table, write_report  # noqa: E402
from deas_vla.recipes.robocasa import policies as rc_policies  # noqa: E402
from deas_vla.recipes.robocasa import views as rc_views  # noqa: E402
from deas_vla.recipes.robosuite_env import (  # noqa: E402
    ENV_STATE_KEY,
    STATE_KEY,
    EnvConfig,
    RobosuiteEnv,
    groot_obs,
    run_episode,
    seeds,
    task_spec,
)
from deas_vla.recipes.scripted import ScriptedConfig, ScriptedPolicy  # noqa: E402
from deas_vla.recipes.stats import MethodResult, comparisons, mcnemar_p, wilson_interval  # noqa: E402
from tests.fixtures.tiny_models import lift_critic  # noqa: E402


@pytest.fixture(scope="module")
def lift() -> RobosuiteEnv:
    return RobosuiteEnv(EnvConfig(task="Lift", max_steps=40))


def test_seeding_fixes_the_scene_and_splits_are_disjoint(lift: RobosuiteEnv) -> None:
    a = lift.reset(7)[ENV_STATE_KEY].copy()
    b = lift.reset(8)[ENV_STATE_KEY].copy()
    c = lift.reset(7)[ENV_STATE_KEY].copy()
    np.testing.assert_array_equal(a, c)
    assert not np.allclose(a[:3], b[:3])
    policy = ScriptedPolicy("Lift", seed=3)
    runs = []
    for _ in range(2):
        policy.reseed(3)
        runs.append(run_episode(lift, lambda o: policy(o, 1)[0], seed=11, record=False))
    np.testing.assert_array_equal(runs[0].actions, runs[1].actions)
    assert len(runs[0]) == len(runs[1])
    split = {name: set(seeds(name, 5000, "Lift")) for name in ("collect", "bc", "dev", "eval")}
    names = list(split)
    for i, x in enumerate(names):
        for y in names[i + 1 :]:
            assert not split[x] & split[y], (x, y)
    assert not set(seeds("eval", 100, "Lift")) & set(seeds("eval", 100, "Stack"))
    with pytest.raises(DeasError, match="valid: collect, bc, eval, dev"):
        seeds("test", 3)
    with pytest.raises(DeasError, match="valid tasks: Lift, Stack, PickPlaceCan"):
        task_spec("Lfit")


def test_model_is_built_under_a_fixed_seed(lift: RobosuiteEnv) -> None:
    # robosuite samples the cube's size when it builds the model; without a fixed seed the same
    # episode seed gave other episodes in other processes (evaluation workers)
    np.random.seed(12345)
    np.random.random(7)
    other = RobosuiteEnv(EnvConfig(task="Lift", max_steps=40))
    np.testing.assert_array_equal(other.env.cube.size, lift.env.cube.size)
    state = np.random.get_state()[1].copy()
    RobosuiteEnv(EnvConfig(task="Lift", max_steps=40))
    np.testing.assert_array_equal(np.random.get_state()[1], state)  # the caller's global RNG is left alone


def test_pool_threads_never_oversubscribe_the_cores() -> None:
    from deas_vla.recipes.parallel import pool_threads

    assert pool_threads(2, 2, cpus=2) == 1  # --threads 2 --workers 2 on 2 cores: 1 each
    assert pool_threads(4, 2, cpus=16) == 4 and pool_threads(8, 2, cpus=16) == 8
    assert pool_threads(8, 3, cpus=16) == 5 and pool_threads(1, 8, cpus=2) == 1
    assert 1 <= pool_threads(64, 1) <= (os.cpu_count() or 1)


def test_unrecorded_episodes_render_cameras_only_where_the_policy_looks() -> None:
    """Evaluation (``record=False``) renders on the last step of each chunk only; the policy sees
    the very images an episode rendering every step shows it, and acts the same."""
    env = RobosuiteEnv(EnvConfig(task="Lift", cameras=("agentview",), camera_size=32, max_steps=30))
    renders = {"n": 0}
    render = env.env.sim.render

    def counting(*args, **kwargs):  # a spy on the real MuJoCo render
        renders["n"] += 1
        return render(*args, **kwargs)

    env.env.sim.render = counting
    policy = ScriptedPolicy("Lift", seed=3)
    seen: dict[bool, list[np.ndarray]] = {True: [], False: []}
    runs, counts = {}, {}
    for record in (True, False):

        def chunk_fn(obs, record=record):
            seen[record].append(obs["observation.images.agentview"].copy())
            return policy(obs, 1)[0][:6]  # chunks of 6: 30 steps are 5 decisions

        policy.reseed(3)
        renders["n"] = 0
        runs[record] = run_episode(env, chunk_fn, seed=11, record=record)
        counts[record] = renders["n"]
    assert len(runs[True]) == len(runs[False]) == 30
    np.testing.assert_array_equal(runs[True].actions, runs[False].actions)
    assert len(seen[True]) == len(seen[False]) == 5
    for a, b in zip(seen[True], seen[False], strict=True):
        np.testing.assert_array_equal(a, b)
    assert len({a.tobytes() for a in seen[False]}) == 5  # the arm moves: every decision's image differs
    assert counts[True] == 31 and counts[False] == 1 + 5  # reset + every step / reset + a chunk's last steps
    obs, *_ = env.step(np.zeros(7), observe=False)
    assert "observation.images.agentview" not in obs and STATE_KEY in obs
    assert "video.agentview" not in env.groot_obs()
    assert "observation.images.agentview" in env.step(np.zeros(7))[0]
    env.close()


def test_observation_mapping(lift: RobosuiteEnv) -> None:
    obs = lift.reset(0)
    raw = lift.raw
    expected = np.concatenate([raw["robot0_eef_pos"], raw["robot0_eef_quat"], raw["robot0_gripper_qpos"]])
    np.testing.assert_allclose(obs[STATE_KEY], expected, rtol=1e-6)
    np.testing.assert_allclose(obs[ENV_STATE_KEY], raw["object-state"], rtol=1e-6)
    assert obs[STATE_KEY].dtype == np.float32 and obs["task"] == "lift the red cube"
    g = groot_obs(raw, (), lift.task)
    assert g["state.eef_pos"].shape == (1, 3) and g["state.eef_quat"].shape == (1, 4)
    assert g["state.gripper_qpos"].shape == (1, 2) and g["state.object"].shape == (1, 10)
    assert g["annotation.human.action.task_description"] == ["lift the red cube"]
    feats = lift.features()
    assert feats[STATE_KEY]["shape"] == (9,) and feats[ENV_STATE_KEY]["shape"] == (10,)
    assert {"next.reward", "next.success", "next.done", "action"} <= set(feats)


def test_camera_images_are_upright_and_mapped_for_groot() -> None:
    env = RobosuiteEnv(EnvConfig(task="Lift", cameras=("agentview",), camera_size=16, max_steps=5))
    obs = env.reset(0)
    img = obs["observation.images.agentview"]
    assert img.shape == (16, 16, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img, env.raw["agentview_image"][::-1])
    assert env.groot_obs()["video.agentview"].shape == (1, 16, 16, 3)
    assert env.features()["observation.images.agentview"]["dtype"] == "video"
    # the RoboCasa mapping reads the same kind of raw dict (camera names are RoboCasa's there)
    views = {"agentview": "left_view"}
    lr = rc_views.to_lerobot(
        env.raw, "t", cameras=("agentview",), parts=(("gripper_qpos", "robot0_gripper_qpos", 2),), views=views
    )
    assert lr["observation.images.left_view"].shape == (16, 16, 3)
    env.close()


def test_episode_ends_at_success_or_time_limit(lift: RobosuiteEnv) -> None:
    nominal = ScriptedPolicy("Lift", ScriptedConfig(noise_scale=0.0))
    ep = run_episode(lift, lambda o: nominal(o, 1)[0], seed=0)
    assert ep.succeeded and len(ep) < lift.time_limit
    assert ep.success[-1] and not ep.success[:-1].any()
    assert ep.done[-1] and not ep.done[:-1].any() and ep.reward[-1] == 1.0 and ep.reward[:-1].sum() == 0
    assert len(ep.frames) == len(ep)
    idle = run_episode(lift, lambda o: np.zeros((16, 7), np.float32), seed=0)
    assert not idle.succeeded and len(idle) == lift.time_limit and idle.done[-1]
    with pytest.raises(DeasError, match=r"expected \(K, 7\)"):
        run_episode(lift, lambda o: np.zeros((4, 3)), seed=0)


def test_scripted_candidates_differ(lift: RobosuiteEnv) -> None:
    policy = ScriptedPolicy("Lift", seed=0)
    obs = lift.reset(1)
    cands = policy(obs, 6)
    assert cands.shape == (6, 16, 7) and cands.dtype == np.float32
    diffs = [np.abs(cands[i] - cands[j]).max() for i in range(6) for j in range(i + 1, 6)]
    assert min(diffs) > 1e-3
    assert np.abs(cands).max() <= 1.0
    quiet = ScriptedPolicy("Lift", ScriptedConfig(noise_scale=0.0))
    np.testing.assert_array_equal(quiet(obs, 2)[0], quiet(obs, 2)[1])
    np.testing.assert_array_equal(quiet(obs, 1)[0], quiet.nominal(obs))
    with pytest.raises(DeasError, match="one observation at a time"):
        policy({STATE_KEY: np.zeros((2, 9)), ENV_STATE_KEY: np.zeros((2, 10))}, 1)


def test_collect_writes_lerobot_v3_and_resumes(tmp_path: Path, lift: RobosuiteEnv) -> None:
    from functools import partial

    from deas_vla.data.load import load_rollouts
    from deas_vla.recipes.parallel import ExecutorOptions, episode_source
    from deas_vla.recipes.rollouts import ChunkPolicyRunner, collect

    root = tmp_path / "rollouts"
    runner = ChunkPolicyRunner(ScriptedPolicy("Lift"))
    first = collect(lift, runner, root, 3, policy_name="scripted", segment=2, progress=False)
    assert first.num_episodes == 3

    class Interrupting(ChunkPolicyRunner):
        calls = 0

        def __call__(self, obs):
            Interrupting.calls += 1
            if Interrupting.calls == 2:
                raise KeyboardInterrupt
            return super().__call__(obs)

    with pytest.raises(KeyboardInterrupt):
        collect(lift, Interrupting(ScriptedPolicy("Lift")), root, 6, policy_name="scripted", progress=False)
    kept = load_rollouts(root)
    assert kept.num_episodes == 3  # the interrupted episode is dropped, finished ones are kept
    done = collect(lift, runner, root, 5, policy_name="scripted", progress=False)
    assert done.resumed_from == 3 and done.num_episodes == 5

    r = load_rollouts(root, embedding_key=ENV_STATE_KEY)
    assert r.num_episodes == 5 and r.state_dim == 9 and r.embedding.shape[1] == 10 and r.action_dim == 7
    last = r.episode_starts + r.episode_lengths - 1
    assert r.done[last].all() and r.done.sum() == 5
    assert (r.success.sum()) == sum(done.successes) and not r.success[
        np.setdiff1d(np.arange(r.num_frames), last)
    ].any()
    meta = json.loads((root / "meta" / "deas_collection.json").read_text())
    assert meta["seeds"] == seeds("collect", 5, "Lift")
    # episode 3 (written after the resume) is the episode an uninterrupted run writes for its seed
    runner.reset(meta["seeds"][3])
    again = run_episode(lift, runner, meta["seeds"][3], record=False)
    s, n = r.episode_starts[3], r.episode_lengths[3]
    np.testing.assert_allclose(r.action[s : s + n], again.actions, atol=1e-6)
    with pytest.raises(DeasError, match="another collection"):
        collect(lift, runner, root, 6, policy_name="other", progress=False)
    # two local worker processes write what one process writes, in seed order
    pool = episode_source(ExecutorOptions(), partial(RobosuiteEnv, lift.config), runner, workers=2)
    pooled = collect(
        lift, runner, tmp_path / "pooled", 5, policy_name="scripted", episode_source=pool, progress=False
    )
    assert (pooled.successes, pooled.lengths) == (done.successes, done.lengths)
    np.testing.assert_array_equal(load_rollouts(tmp_path / "pooled").action, load_rollouts(root).action)


def _collect_then_die(root: str) -> None:
    """Child process: collect with commits every 2 episodes and die (``os._exit``: no finalisers,
    no ``finally`` blocks, what SIGKILL leaves behind) when the fourth episode starts."""
    import os

    from deas_vla.recipes.rollouts import ChunkPolicyRunner, collect

    class DiesAtFourthEpisode(ChunkPolicyRunner):
        episodes = 0

        def reset(self, seed: int) -> None:
            DiesAtFourthEpisode.episodes += 1
            if DiesAtFourthEpisode.episodes == 4:
                os._exit(3)
            super().reset(seed)

    env = RobosuiteEnv(EnvConfig(task="Lift", max_steps=40))
    collect(
        env,
        DiesAtFourthEpisode(ScriptedPolicy("Lift")),
        root,
        10,
        policy_name="scripted",
        segment=2,
        progress=False,
    )


@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded, use of fork:DeprecationWarning")
def test_hard_kill_rolls_back_to_the_last_commit(tmp_path: Path, lift: RobosuiteEnv) -> None:
    import multiprocessing

    if "fork" not in multiprocessing.get_all_start_methods():
        pytest.skip("needs fork (a spawned child re-imports robosuite and lerobot: ~20 s)")

    from deas_vla.data.load import load_rollouts
    from deas_vla.recipes.rollouts import ChunkPolicyRunner, collect

    root = tmp_path / "rollouts"
    proc = multiprocessing.get_context("fork").Process(target=_collect_then_die, args=(str(root),))
    proc.start()
    proc.join(180)
    assert proc.exitcode == 3
    info = json.loads((root / "meta" / "info.json").read_text())
    record = json.loads((root / "meta" / "deas_collection.json").read_text())
    assert info["total_episodes"] == 3 and len(record["seeds"]) == 2  # episode 2 saved, not committed
    res = collect(
        lift, ChunkPolicyRunner(ScriptedPolicy("Lift")), root, 4, policy_name="scripted", progress=False
    )
    assert res.resumed_from == 2 and res.num_episodes == 4
    r = load_rollouts(root)
    assert r.num_episodes == 4 and r.episode_lengths.sum() == sum(res.lengths)


def test_wilson_and_mcnemar() -> None:
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson_interval(150, 150)
    assert hi == 1.0 and lo == pytest.approx(0.9750, abs=1e-3)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(DeasError):
        wilson_interval(11, 10)
    base = [False] * 5 + [True] * 5
    better = [True] * 10
    assert mcnemar_p(base, better) == pytest.approx(2 / 2**5)
    assert mcnemar_p(base, base) == 1.0
    assert mcnemar_p([True, False], [False, True]) == 1.0


def test_report_table_and_plots(tmp_path: Path) -> None:
    seeds_ = list(range(10))
    results = [
        MethodResult("base", seeds_, [True, False] * 5, [50] * 10),
        MethodResult("deas-greedy", seeds_, [True] * 9 + [False], [40] * 10, score_spread=3.0),
    ]
    comp = comparisons(results)
    assert comp["deas-greedy"]["difference"] == pytest.approx(0.4)
    assert comp["deas-greedy"]["mcnemar_p"] == pytest.approx(
        mcnemar_p(results[0].successes, results[1].successes)
    )
    table = format_table(results)
    assert "deas-greedy" in table and "90.0%" in table and "+40.0" in table and "9/10" in table
    traces = [np.linspace(-10, 0, 30), np.linspace(-30, -20, 50)]
    paths = write_report(tmp_path, results, {"title": "t"}, traces, [True, False], ["a note"])
    for key in ("success_plot", "value_plot"):
        assert paths[key].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rec = json.loads(paths["results"].read_text())
    assert [r["method"] for r in rec["results"]] == ["base", "deas-greedy"]
    assert rec["results"][1]["ci95"][0] < 0.9 < rec["results"][1]["ci95"][1]
    first = rec["value_auroc_by_step"]["0"]
    assert (first["auroc"], first["episodes"], first["successes"]) == (1.0, 2, 1)
    assert first["interval"][0] < 0.5 < first["interval"][1] == 1.0  # 2 episodes: a perfect ranking says little
    assert rec["value_auroc_by_step"]["32"]["episodes"] == 1 and "48" in rec["value_auroc_by_step"]
    md = paths["report"].read_text()
    assert "t=0: 1.000 [0.21, 1.00] (2 episodes)" in md and "t=32: n/a (1 episodes)" in md
    assert "success_rates.png" in md and "value_traces.png" in md and "a note" in md
    # 10 episodes, 4 discordant: no true difference reaches 80% power (all 4 the same way give p 0.125)
    assert rec["detectable_vs_base"] == {"deas-greedy": None} and "deas-greedy none" in md
    assert rec["paired_vs_deas"] == {} and "`deas` against each other method" not in md
    # the targets compare deas with each baseline: paired, with its discordant counts
    named = [
        MethodResult("base", seeds_, [False] * 10, [50] * 10),
        MethodResult("qc", seeds_, [True] * 6 + [False] * 4, [50] * 10),
        MethodResult("deas", seeds_, [True] * 3 + [False] * 3 + [True] * 4, [50] * 10),
    ]
    rec = json.loads(write_report(tmp_path / "named", named, {"title": "t"})["results"].read_text())
    assert rec["paired_vs_deas"] == {
        "qc": {"difference": pytest.approx(0.1), "only_method": 4, "only_other": 3, "mcnemar_p": 1.0}
    }
    md = (tmp_path / "named" / "report.md").read_text()
    assert "`deas` against each other method" in md and "qc +10.0 (4 against 3, p 1.000)" in md
    with pytest.raises(DeasError, match="different seeds"):
        comparisons([results[0], MethodResult("x", [1], [True], [3])])


def test_report_gives_only_the_verdict_the_auroc_interval_supports(tmp_path: Path) -> None:
    from deas_vla.checkpoint import atomic_write_json
    from deas_vla.recipes.demo.cli import _diagnostic_notes, read_heldout

    def ev(auc: float, interval: list | None, pearson: float = 0.1) -> dict:
        atomic_write_json(
            {
                "v_start_auroc": auc,
                "v_start_auroc_interval": interval,
                "v_auroc_by_step": {"16": {"auroc": 0.81, "interval": [0.62, 0.92], "episodes": 9}},
                "episodes": 10,
                "success_rate": 0.3,
                "q_calibration": {"pearson": pearson, "mae": 10.5},
                "q_return_spearman": float("nan"),
                "support": [-54.8, 0.0],
            },
            tmp_path / "eval.json",
        )
        return read_heldout(tmp_path)  # NaN comes back as null

    def note(*args) -> str:
        return _diagnostic_notes([], {"deas": ev(*args)})[0]

    good = note(0.8, [0.55, 0.93])
    assert "10 held-out collection episodes (3 successful)" in good and "AUROC 0.800 [0.55, 0.93]" in good
    assert "V(s_16) 0.810 [0.62, 0.92] (9 running)" in good and "Spearman n/a" in good
    unsure = note(0.143, [0.03, 0.52])  # below 0.5, but the interval holds chance: no verdict
    assert "Below chance" not in unsure and "cannot tell" in unsure
    bad = note(0.05, [0.01, 0.31])
    assert "AUROC 0.050 [0.01, 0.31]" in bad and "Below chance" in bad and "--episodes" in bad
    undefined = note(float("nan"), None, float("nan"))  # one outcome only: null in eval.json
    assert "AUROC n/a" in undefined and "Pearson n/a" in undefined and "Below chance" not in undefined


def test_demo_end_to_end_tiny(tmp_path: Path) -> None:
    from deas_vla import Critic
    from deas_vla.data.load import load_rollouts
    from deas_vla.recipes.demo.cli import run_demo
    from deas_vla.recipes.demo.config import DemoConfig

    cfg = DemoConfig(
        quick=True,
        output=str(tmp_path / "demo"),
        episodes=4,
        eval_episodes=2,
        critic_steps=4,
        critic_width=32,
        critic_depth=1,
        batch_size=16,
        n=3,
        max_steps=32,
        workers=1,
        progress=False,
    )
    out = run_demo(cfg)
    run = out["run_dir"]
    assert load_rollouts(run / "rollouts").num_episodes == 4
    for name, h in (("critic_h16", 16), ("critic_h1", 1), ("critic_qc", 16)):
        critic = Critic.from_pretrained(run / name)
        assert critic.config.horizon == h and critic.config.embedding_fingerprint["key"] == ENV_STATE_KEY
    assert Critic.from_pretrained(run / "critic_qc").config.metadata["objective"] == "qc"
    rec = json.loads((run / "results.json").read_text())
    assert [r["method"] for r in rec["results"]] == ["base", "iql-h1", "qc", "deas", "deas-softmax"]
    assert [r["inference_cost"] for r in rec["results"]] == [1, 3, 3, 3, 3]
    assert all(r["episodes"] == 2 for r in rec["results"])
    assert rec["per_episode"]["base"]["seeds"] == seeds("eval", 2, "Lift")
    assert all(not math.isnan(r["success_rate"]) for r in rec["results"])
    for png in ("success_rates.png", "value_traces.png"):
        assert (run / png).read_bytes()[:4] == b"\x89PNG"
    assert (
        "DEAS best-of-N (greedy)" in out["table"]
        and "deas-vla demo --task Lift --policy scripted --quick" in (run / "report.md").read_text()
    )
    # a rerun with other critic settings redoes the critics only (the rollouts are kept); two
    # evaluation processes give the base policy exactly the outcomes one process gave
    stamp = (run / "rollouts" / "meta" / "info.json").stat().st_mtime
    assert json.loads((run / "critic_h16" / "train_config.json").read_text())["expectile"] == 0.9
    cfg.expectile = 0.7  # the DEAS and H=1 critics use it, the QC critic does not
    qc_stamp = (run / "critic_qc" / "model.safetensors").stat().st_mtime_ns
    cache = run / "evaluations"
    before = {p.name: p.stat().st_mtime_ns for p in cache.glob("*.json")}
    assert len(before) == 5
    run_demo(cfg)
    assert (run / "critic_qc" / "model.safetensors").stat().st_mtime_ns == qc_stamp
    # evaluated again: what the new critics guide, and the base policy for V traces by the new DEAS
    # critic; the QC method (its critic unchanged) comes from the evaluation cache
    redone = [
        json.loads(p.read_text())["method"]
        for p in cache.glob("*.json")
        if before.get(p.name) != p.stat().st_mtime_ns
    ]
    assert sorted(redone) == ["base", "deas", "deas-softmax", "iql-h1"]
    assert json.loads((run / "results.json").read_text())["per_episode"]["qc"] == rec["per_episode"]["qc"]
    cfg.critic_steps, cfg.workers = 5, 2
    for p in cache.glob("*.json"):
        p.unlink()  # evaluate everything again, now in two processes
    run_demo(cfg)
    assert (run / "rollouts" / "meta" / "info.json").stat().st_mtime == stamp
    for name in ("critic_h16", "critic_h1"):
        train_config = json.loads((run / name / "train_config.json").read_text())
        assert (train_config["steps"], train_config["expectile"]) == (5, 0.7)
    again = json.loads((run / "results.json").read_text())
    assert again["per_episode"]["base"] == rec["per_episode"]["base"]


def test_diffusion_base_policy_bc_and_guided(tmp_path: Path, lift: RobosuiteEnv) -> None:
    from deas_vla.data.load import load_rollouts
    from deas_vla.recipes.demo.diffusion import DiffusionChunkPolicy, train_policy, write_policy_config
    from deas_vla.recipes.rollouts import ChunkPolicyRunner, collect, successful_episodes
    from deas_vla.recipes.runners import SamplerRunner
    from deas_vla.sampler import ValueGuidedSampler

    data = collect(
        lift,
        ChunkPolicyRunner(ScriptedPolicy("Lift", ScriptedConfig(noise_scale=0.3))),
        tmp_path / "bc",
        3,
        split="bc",
        policy_name="scripted",
        progress=False,
    )
    assert any(data.successes)
    # the BC demos are the successful episodes, cut out by LeRobot's own delete_episodes
    demos, kept = successful_episodes(data.root, tmp_path / "demos")
    assert kept == sum(data.successes) and load_rollouts(demos).num_episodes == kept
    assert successful_episodes(data.root, tmp_path / "demos") == (demos, kept)  # reused
    config = write_policy_config(tmp_path / "config", state_dim=9, env_dim=10, action_dim=7, horizon=16)
    path = train_policy(tmp_path / "policy", [demos], 2, policy_config=config, batch_size=8, progress=False)
    info = json.loads((path / "train_info.json").read_text())
    assert (
        info["from"] == "config"
        and info["steps"] == 2
        and info["frames"] == sum(n for n, ok in zip(data.lengths, data.successes, strict=True) if ok)
    )
    policy = DiffusionChunkPolicy(path)
    policy.reseed(0)
    obs = lift.reset(5)
    a = policy(obs, 4)
    assert a.shape == (4, 16, 7) and np.isfinite(a).all()
    assert np.abs(a[0] - a[1]).max() > 1e-4  # fresh noise per candidate
    policy.reseed(0)
    np.testing.assert_allclose(policy(obs, 4), a, atol=1e-5)  # reproducible from the episode seed
    assert policy.policy.config.horizon == 16 and policy.policy.config.n_obs_steps == 1
    # the sampler wraps the LeRobot policy itself (its own adapter) and drives an episode
    critic = lift_critic()
    sampler = ValueGuidedSampler(
        policy.policy, critic, n=3, preprocessor=policy.preprocessor, postprocessor=policy.postprocessor
    )
    runner = SamplerRunner(sampler, policy)
    runner.reset(7)
    ep = run_episode(RobosuiteEnv(EnvConfig(task="Lift", max_steps=20)), runner, seed=7, record=False)
    assert len(ep) == 20 and len(runner.decisions) == 2 and runner.decisions[0]["diversity"] > 0
    # collected by two worker processes, the checkpoint travels as its folder (a pickled torch
    # model would go through shared memory) and gives the episodes this process gives
    from functools import partial

    from deas_vla.recipes.demo.workbench import SourceRunner
    from deas_vla.recipes.parallel import ExecutorOptions, episode_source

    short = RobosuiteEnv(EnvConfig(task="Lift", max_steps=12))
    source = SourceRunner(str(path), "Lift", 0)
    assert len(pickle.dumps(source)) < 2048
    pool = episode_source(ExecutorOptions(), partial(RobosuiteEnv, short.config), source, workers=2)
    pooled = collect(
        short, source, tmp_path / "pooled", 3, policy_name="diffusion", episode_source=pool, progress=False
    )
    here = collect(short, source, tmp_path / "here", 3, policy_name="diffusion", progress=False)
    np.testing.assert_allclose(load_rollouts(pooled.root).action, load_rollouts(here.root).action, atol=1e-5)
    # the RoboCasa recipe loads the same checkpoint as lerobot:<folder>
    loaded = rc_policies.load_policy(f"lerobot:{path}")
    assert type(loaded.policy).__name__ == "DiffusionPolicy" and not loaded.groot_actions
    assert rc_policies.AdapterChunkPolicy(loaded)(obs, 2).shape == (2, 16, 7)
    with pytest.raises(DeasError, match="not found"):
        rc_policies.load_policy(f"lerobot:{tmp_path / 'nothing'}")
    with pytest.raises(DeasError, match="no successful episode"):
        empty = collect(
            RobosuiteEnv(EnvConfig(task="Lift", max_steps=8)),
            ChunkPolicyRunner(lambda o, n: np.zeros((n, 16, 7), np.float32)),
            tmp_path / "empty",
            1,
            policy_name="idle",
            progress=False,
        )
        successful_episodes(empty.root, tmp_path / "none")
