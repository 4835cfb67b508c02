"""The guided policy as LeRobot policy type ``deas`` (lerobot_policy_deas) and ``deas-vla guided``.

One module fixture builds what a user would have: PushT rollouts written with LeRobot's own
``LeRobotDataset`` writer, a random-weight Diffusion policy built from ``DiffusionConfig`` (tiny
dims) saved with ``save_pretrained`` plus its LeRobot processors (statistics of those rollouts), a
critic from ``deas_vla.train.train_critic`` (a few steps), and the folder ``deas-vla guided``
writes. LeRobot's own entry points then load and run it: ``register_third_party_plugins``,
``make_policy`` / ``make_pre_post_processors`` (with lerobot-eval's overrides), and
``lerobot-eval`` itself as a subprocess on batched PushT environments.
"""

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

pytest.importorskip("lerobot")
pytest.importorskip(
    "gym_pusht",
    reason="gym-pusht is not installed (pip install 'lerobot[pusht]==0.6.1'): no PushT environment",
)
pytest.importorskip(
    "lerobot_policy_deas", reason="the plugin is not installed (pip install -e ./lerobot_policy_deas)"
)

from deas_vla import cli  # noqa: E402
from deas_vla.critic import Critic, CriticConfig  # noqa: E402
from deas_vla.errors import DeasError  # noqa: E402

pytestmark = [pytest.mark.lerobot]

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
EPISODE_STEPS = 30
HORIZON = 8  # the critic's H; the Diffusion chunk is horizon 16 - n_obs_steps 2 + 1 = 15 steps
ENV_ARGS = [
    "--env.type=pusht",
    "--env.obs_type=environment_state_agent_pos",
    f"--env.episode_length={EPISODE_STEPS}",
    "--env.visualization_width=96",
    "--env.visualization_height=96",
]
FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (2,), "names": None},
    "observation.environment_state": {"dtype": "float32", "shape": (16,), "names": None},
    "action": {"dtype": "float32", "shape": (2,), "names": None},
    "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
    "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    "next.done": {"dtype": "bool", "shape": (1,), "names": None},
}


def _pusht(n_envs: int = 1):
    import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
    import gymnasium as gym

    def make():
        return gym.make(
            "gym_pusht/PushT-v0", obs_type="environment_state_agent_pos", max_episode_steps=EPISODE_STEPS
        )

    return gym.vector.SyncVectorEnv([make] * n_envs)


def _write_rollouts(root: Path, episodes: int = 6) -> Path:
    """A noisy random-walk PushT policy, written with LeRobot's v3.0 writer."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset.create(
        "local/pusht_rollouts", fps=10, features=FEATURES, root=root, use_videos=False
    )
    env = _pusht().envs[0]
    rng = np.random.default_rng(0)
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        target = rng.uniform(100, 400, 2)
        for _ in range(EPISODE_STEPS):
            target = np.clip(target + rng.normal(0, 25, 2), 0, 512)
            action = target.astype(np.float32)
            nxt, reward, terminated, truncated, info = env.step(action)
            dataset.add_frame(
                {
                    "observation.state": obs["agent_pos"].astype(np.float32),
                    "observation.environment_state": obs["environment_state"].astype(np.float32),
                    "action": action,
                    "next.reward": np.array([reward], np.float32),
                    "next.success": np.array([info["is_success"]]),
                    "next.done": np.array([terminated or truncated]),
                    "task": "push the T into the target",
                }
            )
            obs = nxt
            if terminated or truncated:
                break
        dataset.save_episode()
    dataset.finalize()
    return root


def _write_base(folder: Path, dataset: Path) -> Path:
    """A random-weight Diffusion policy (DDIM: deterministic given its initial noise) + its processors."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    from tests.fixtures.tiny_models import tiny_diffusion_config

    inputs = {"observation.state": (2,), "observation.environment_state": (16,)}
    cfg = tiny_diffusion_config(inputs, 2, num_inference_steps=4, noise_scheduler_type="DDIM")
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg)
    stats = LeRobotDataset("local/pusht_rollouts", root=dataset).meta.stats
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    policy.save_pretrained(folder)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from deas_vla.train import TrainConfig, train_critic

    root = tmp_path_factory.mktemp("pusht")
    rollouts = _write_rollouts(root / "rollouts")
    base = _write_base(root / "base", rollouts)
    critic = train_critic(
        TrainConfig(
            dataset=str(rollouts),
            embedding_key="observation.environment_state",
            output=str(root / "critic"),
            horizon=HORIZON,
            steps=10,
            batch_size=16,
            q_hidden=(32, 32),
            v_hidden=(32, 32),
            save_every=1000,
            eval_every=1000,
            progress=False,
        )
    )
    guided = root / "guided"
    argv = ["guided", "--policy", str(base), "--critic", str(critic), "--n", "4", "--output", str(guided)]
    assert cli.main(argv) == 0
    return {"root": root, "rollouts": rollouts, "base": base, "critic": Path(critic), "guided": guided}


def _eval_style(guided: Path, overrides: list[str] = ()):
    """Policy and processors exactly as lerobot-eval builds them for ``--policy.path=guided``."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.configs import PushtEnv
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    cfg = PreTrainedConfig.from_pretrained(guided, cli_overrides=list(overrides))
    cfg.pretrained_path = guided
    policy = make_policy(cfg, env_cfg=PushtEnv(obs_type="environment_state_agent_pos"))
    policy.eval()
    pre, post = make_pre_post_processors(
        cfg,
        pretrained_path=str(guided),
        preprocessor_overrides={
            "device_processor": {"device": str(policy.config.device)},
            "rename_observations_processor": {"rename_map": {}},
        },
    )
    return policy, pre, post


def _raw_obs(env, obs) -> dict:
    """What lerobot-eval's rollout hands the preprocessor: preprocess_observation + task."""
    from lerobot.envs import preprocess_observation

    batch = preprocess_observation(obs)
    batch["task"] = [""] * env.num_envs
    return batch


# ---- plugin discovery and the command ------------------------------------------------------------
def test_lerobot_discovers_the_plugin_by_its_distribution_name(caplog):
    """register_third_party_plugins imports installed distributions named ``lerobot_policy_*`` by that
    name; the type then resolves to the plugin's modeling_* / processor_* siblings."""
    import importlib.metadata

    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import _make_processors_from_policy_config, get_policy_class
    from lerobot.utils.import_utils import register_third_party_plugins

    names = {d.metadata.get("Name") for d in importlib.metadata.distributions()}
    assert "lerobot_policy_deas" in names
    with caplog.at_level("INFO"):
        register_third_party_plugins()
    assert "Imported third-party plugin: lerobot_policy_deas" in caplog.text
    assert "deas" in PreTrainedConfig.get_known_choices()
    assert get_policy_class("deas").__module__ == "lerobot_policy_deas.modeling_deas"
    config = PreTrainedConfig.get_choice_class("deas")(device="cpu")
    pre, post = _make_processors_from_policy_config(config)
    assert [type(s).__name__ for s in post.steps] == ["DeviceProcessorStep"]


def test_guided_command_comes_from_the_plugin_and_other_commands_do_not_load_it():
    """The plugin registers `guided` under deas-vla's entry-point group; the core never imports the
    plugin, and a command line naming another command loads neither the plugin nor lerobot."""
    code = (
        "import sys, deas_vla; from deas_vla import cli; cli.build_parser('score'); cli.parse(['inspect', '--dataset', 'x']); "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('lerobot', 'lerobot_policy_deas')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    command, cfg = cli.parse(["guided", "--policy", "p", "--critic", "c"])
    assert command.run.__module__ == "lerobot_policy_deas.guided" and cfg.output == "guided"


def test_guided_folder_holds_config_processors_base_and_critic(built):
    guided = built["guided"]
    config = json.loads((guided / "config.json").read_text())
    assert config["type"] == "deas"
    assert (config["base_policy_path"], config["critic_path"]) == ("base", "critic")
    assert (config["n"], config["selection"], config["execute_steps"], config["seed"]) == (
        4,
        "greedy",
        None,
        None,
    )
    assert (config["base_policy_type"], config["action_dim"], config["critic_horizon"]) == (
        "diffusion",
        2,
        HORIZON,
    )
    assert json.loads(config["critic_embedding"])["key"] == "observation.environment_state"
    for name in (
        "policy_preprocessor.json",
        "policy_postprocessor.json",
        "base/config.json",
        "base/model.safetensors",
    ):
        assert (guided / name).is_file(), name
    assert sorted(p.name for p in (guided / "critic").iterdir()) == [
        "README.md",
        "config.json",
        "model.safetensors",
    ]
    base_files = sorted(p.name for p in built["base"].iterdir())
    assert sorted(p.name for p in (guided / "base").iterdir()) == base_files
    steps = [
        s["registry_name"] for s in json.loads((guided / "policy_preprocessor.json").read_text())["steps"]
    ]
    assert steps == ["rename_observations_processor", "to_batch_processor", "device_processor"]
    assert not any((guided.parent).glob(".guided.tmp-*"))


def test_no_copy_records_absolute_paths(built, tmp_path):
    out = tmp_path / "linked"
    argv = [
        "guided",
        "--policy",
        str(built["base"]),
        "--critic",
        str(built["critic"]),
        "--no-copy",
        "--output",
        str(out),
    ]
    assert cli.main(argv + ["--selection", "softmax", "--temperature", "0.5", "--seed", "3"]) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["base_policy_path"] == str(built["base"].resolve())
    assert config["critic_path"] == str(built["critic"].resolve())
    assert (config["selection"], config["temperature"], config["seed"]) == ("softmax", 0.5, 3)
    assert not (out / "base").exists() and not (out / "critic").exists()


def test_save_pretrained_from_pretrained_round_trip(built, tmp_path):
    from lerobot_policy_deas import DeasPolicy

    first = DeasPolicy.from_pretrained(built["guided"])
    first.save_pretrained(tmp_path / "saved")
    second = DeasPolicy.from_pretrained(tmp_path / "saved")
    a, b = (
        json.loads((built["guided"] / "config.json").read_text()),
        json.loads((tmp_path / "saved/config.json").read_text()),
    )
    assert a == b
    assert (tmp_path / "saved/policy_preprocessor.json").is_file() and (
        tmp_path / "saved/critic/model.safetensors"
    ).is_file()
    env = _pusht(2)
    obs, _ = env.reset(seed=[0, 1])
    batch = _raw_obs(env, obs)
    chunks = []
    for policy in (first, second):
        policy.reset()
        torch.manual_seed(11)  # seed None: candidates come from torch's global RNG
        chunks.append(policy.predict_action_chunk(dict(batch)))
    assert chunks[0].shape == (2, HORIZON, 2)
    torch.testing.assert_close(chunks[0], chunks[1])


# ---- who normalises what -------------------------------------------------------------------------
def test_one_candidate_is_exactly_the_base_policy_through_its_own_processors(built):
    """n = 1: LeRobot's loop through the guided pipelines gives the very action that the base policy
    gives through *its* pipelines (same initial noise; DDIM is deterministic after it)."""
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_deas import DeasPolicy

    policy, pre, post = _eval_style(built["guided"], ["--n=1", "--seed=7"])
    assert isinstance(policy, DeasPolicy) and policy.sampler.n == 1
    base = DiffusionPolicy.from_pretrained(built["base"]).eval()
    base_pre, base_post = make_pre_post_processors(base.config, pretrained_path=str(built["base"]))
    env = _pusht(2)
    obs, _ = env.reset(seed=[3, 4])
    batch = _raw_obs(env, obs)
    policy.reset()
    base.reset()
    with torch.inference_mode():
        guided_action = post(policy.select_action(pre(dict(batch))))
        noise = torch.randn((2, base.config.horizon, 2), generator=torch.Generator().manual_seed(7))
        base_action = base_post(base.select_action(base_pre(dict(batch)), noise=noise))
    assert guided_action.shape == (2, 2) and guided_action.device.type == "cpu"
    torch.testing.assert_close(guided_action, base_action, rtol=1e-5, atol=1e-4)


def test_candidates_are_in_the_environment_scale_and_the_critic_reads_raw_values(built):
    """n = 4, batched: every action LeRobot's loop gets is unnormalised once (inside the action data
    range, far outside [-1, 1]); the critic's scores are those of the raw observation."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    policy, pre, post = _eval_style(built["guided"])
    stats = LeRobotDataset("local/pusht_rollouts", root=built["rollouts"]).meta.stats["action"]
    low, high = torch.as_tensor(stats["min"]).float(), torch.as_tensor(stats["max"]).float()
    assert float((high - low).min()) > 100  # PushT actions are pixel targets in [0, 512]
    env = _pusht(2)
    obs, _ = env.reset(seed=[5, 6])
    policy.reset()
    for step in range(HORIZON + 2):  # two decisions (execute_steps = min(H, n_action_steps) = 8)
        batch = _raw_obs(env, obs)
        with torch.inference_mode():
            action = post(policy.select_action(pre(dict(batch))))
        assert action.shape == (2, 2)
        assert bool(((action >= low - 1e-3) & (action <= high + 1e-3)).all()), (step, action)
        if step % HORIZON == 0:  # a decision was taken on this observation
            result = policy.sampler.last_result
            assert result.candidates.shape == (2, 4, HORIZON, 2) and result.scores.shape == (2, 4)
            torch.testing.assert_close(
                result.chunk, result.candidates[torch.arange(2), result.scores.argmax(1)]
            )
            torch.testing.assert_close(action, result.chunk[:, 0])
            critic = policy.critic
            raw = critic.score(
                batch["observation.environment_state"], batch["observation.state"], result.candidates
            )
            torch.testing.assert_close(result.scores, raw)
            normalised = policy.base_preprocessor(dict(batch))
            scaled = critic.score(
                normalised["observation.environment_state"],
                normalised["observation.state"],
                result.candidates,
            )
            assert not torch.allclose(scaled, raw)  # feeding it the base's normalised view would change Q
        obs, *_ = env.step(action.numpy())


# ---- bad guided folders --------------------------------------------------------------------------
def _copy(built, tmp_path) -> Path:
    return Path(shutil.copytree(built["guided"], tmp_path / "guided"))


def _load(folder: Path):
    from lerobot_policy_deas import DeasPolicy

    return DeasPolicy.from_pretrained(folder)


def _critic(folder: Path, *, action_dim: int = 2, key: str = "observation.environment_state") -> None:
    shutil.rmtree(folder)
    cfg = CriticConfig(
        embedding_dim=16,
        state_dim=2,
        action_dim=action_dim,
        horizon=HORIZON,
        q_hidden=(8,),
        v_hidden=(8,),
        embedding_fingerprint={"source": "column", "key": key, "dim": 16},
    )
    Critic(cfg).save_pretrained(folder)


@pytest.mark.parametrize(
    ("damage", "file", "words"),
    [
        (lambda g: shutil.rmtree(g / "base"), "base", "not found"),
        (lambda g: (g / "base/model.safetensors").unlink(), "base/model.safetensors", "not found"),
        (
            lambda g: (g / "base/policy_preprocessor.json").unlink(),
            "base/policy_preprocessor.json",
            "not found",
        ),
        (lambda g: shutil.rmtree(g / "critic"), "critic", "critic folder not found"),
        (lambda g: (g / "critic/model.safetensors").unlink(), "critic/model.safetensors", "not found"),
        (lambda g: _critic(g / "critic", action_dim=3), "critic/config.json", "action dim 3"),
        (
            lambda g: _critic(g / "critic", key="observation.state"),
            "critic/config.json",
            "embedding fingerprint",
        ),
    ],
    ids=[
        "no-base",
        "no-base-weights",
        "no-base-processor",
        "no-critic",
        "no-critic-weights",
        "action-dim",
        "fingerprint",
    ],
)
def test_a_missing_or_mismatched_part_fails_at_load_naming_the_file(built, tmp_path, damage, file, words):
    guided = _copy(built, tmp_path)
    damage(guided)
    with pytest.raises(DeasError) as info:
        _load(guided)
    message = str(info.value)
    assert "\n" not in message
    assert str(guided / file) in message and words in message, message


def test_an_unknown_base_type_names_the_valid_ones(built, tmp_path):
    guided = _copy(built, tmp_path)
    path = guided / "base/config.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "type": "difusion"}))
    with pytest.raises(
        DeasError, match=r"unknown base policy type 'difusion'; valid LeRobot policy types: \[.*'diffusion'"
    ):
        _load(guided)


def test_lerobot_own_errors_are_not_hidden(built, tmp_path):
    guided = _copy(built, tmp_path)
    path = guided / "base/config.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "bogus_field": 1}))
    with pytest.raises(Exception, match="bogus_field") as info:  # draccus, through LeRobot's config parser
        _load(guided)
    assert not isinstance(info.value, DeasError)


def test_guided_command_errors_are_one_line(built, tmp_path, capsys):
    base, critic = str(built["base"]), str(built["critic"])
    assert (
        cli.main(
            [
                "guided",
                "--policy",
                str(tmp_path / "nope"),
                "--critic",
                critic,
                "--output",
                str(tmp_path / "g"),
            ]
        )
        == 2
    )
    assert cli.main(["guided", "--policy", base, "--critic", critic, "--output", str(built["guided"])]) == 2
    wrong = tmp_path / "critic3"
    wrong.mkdir()
    _critic(wrong, action_dim=3)
    assert (
        cli.main(["guided", "--policy", base, "--critic", str(wrong), "--output", str(tmp_path / "g")]) == 2
    )
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3 and all(line.startswith("error: ") for line in lines), lines
    assert "nope: --policy is not a folder" in lines[0]
    assert "already exists; pass --overwrite" in lines[1]
    assert str(wrong / "config.json") in lines[2] and "action dim 3" in lines[2]
    assert not (tmp_path / "g").exists()


# ---- LeRobot's own evaluation --------------------------------------------------------------------
@pytest.mark.slow
def test_lerobot_eval_runs_the_guided_policy_on_batched_pusht(built):
    out = built["root"] / "eval"
    cmd = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={built['guided']}",
        *ENV_ARGS,
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        # LeRobot 0.6.1's default AsyncVectorEnv (forkserver) workers never import gym_pusht and fail with
        # "Namespace gym_pusht not found", with any policy: the batched envs run in one process here.
        "--eval.use_async_envs=false",
        "--policy.device=cpu",
        f"--output_dir={out}",
    ]
    env = {**os.environ, "MUJOCO_GL": "egl", "TQDM_DISABLE": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env, cwd=built["root"])
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    assert "Imported third-party plugin: lerobot_policy_deas" in log
    assert "'base_policy_type': 'diffusion'" in log and "pusht_deas" in log  # the config LeRobot ran
    assert "Overall Aggregated Metrics" in log
    info = json.loads((out / "eval_info.json").read_text())
    overall, per_task = info["overall"], info["per_task"][0]["metrics"]
    assert overall["n_episodes"] == 2 and len(per_task["sum_rewards"]) == 2
    assert overall["pc_success"] == pytest.approx(100 * np.mean(per_task["successes"]))
    assert overall["avg_sum_reward"] == pytest.approx(np.mean(per_task["sum_rewards"]))
    assert f"'pc_success': {overall['pc_success']}" in log


# ---- guided: what is checked when the folder is written (issue 31, cases 7 and 8) ------------------
def _critic_of(folder: Path, *, state_dim: int = 2, embedding_dim: int = 16, horizon: int = HORIZON) -> Path:
    cfg = CriticConfig(
        embedding_dim=embedding_dim,
        state_dim=state_dim,
        action_dim=2,
        horizon=horizon,
        q_hidden=(8,),
        v_hidden=(8,),
        embedding_fingerprint={"source": "column", "key": "observation.environment_state", "dim": embedding_dim},
    )
    Critic(cfg).save_pretrained(folder)
    return folder


@pytest.mark.parametrize(
    ("widths", "words"),
    [
        ({"state_dim": 3}, "reads the state 'observation.state' as 3 values per observation, but the base policy"),
        ({"embedding_dim": 12}, "reads the embedding column 'observation.environment_state' as 12 values"),
    ],
    ids=["state", "embedding"],
)
def test_a_critic_whose_input_widths_do_not_fit_the_policy_is_refused_when_written(
    built, tmp_path, capsys, widths, words
):
    critic = _critic_of(tmp_path / "critic", **widths)
    out = tmp_path / "g"
    assert cli.main(["guided", "--policy", str(built["base"]), "--critic", str(critic), "--output", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {critic / 'config.json'}: ") and words in lines[0], lines
    assert not out.exists() and not list(tmp_path.glob(".g.tmp-*"))


def test_guided_errors_name_the_users_critic_not_the_temporary_copy(built, tmp_path, capsys):
    critic = _critic_of(tmp_path / "long", horizon=20)  # longer than the base policy's 15-step chunks
    out = tmp_path / "g"
    assert cli.main(["guided", "--policy", str(built["base"]), "--critic", str(critic), "--output", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and str(critic / "config.json") in lines[0] and "horizon" in lines[0], lines
    assert ".tmp-" not in lines[0] and not out.exists()


def test_a_killed_guided_run_leaves_a_temporary_folder_the_next_run_removes(built, tmp_path):
    import signal
    import time

    out = tmp_path / "g"
    argv = ["guided", "--policy", str(built["base"]), "--critic", str(built["critic"]), "--output", str(out)]
    code = f"import sys; from deas_vla.cli import main; sys.exit(main({argv!r}))"
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while not list(tmp_path.glob(".g.tmp-*")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    left = list(tmp_path.glob(".g.tmp-*"))
    assert left == [tmp_path / f".g.tmp-{proc.pid}"], "the run finished before it could be killed"
    assert cli.main(argv + ["--overwrite"]) == 0
    assert (out / "config.json").is_file() and not list(tmp_path.glob(".g.tmp-*"))


def test_a_guided_config_cut_short_is_one_error_naming_the_file(built, tmp_path):
    guided = _copy(built, tmp_path)
    text = (guided / "config.json").read_text()
    (guided / "config.json").write_text(text[: len(text) // 2])
    with pytest.raises(DeasError, match=r"guided/config.json: not readable JSON \(") as info:
        _load(guided)
    assert "\n" not in str(info.value)


def test_a_guided_path_that_is_a_symlink_loop_is_not_tried_as_a_hub_repo(tmp_path):
    (tmp_path / "a").symlink_to(tmp_path / "b")
    (tmp_path / "b").symlink_to(tmp_path / "a")
    with pytest.raises(DeasError, match=r"a: cannot be followed \(Too many levels of symbolic links\)"):
        _load(tmp_path / "a")
