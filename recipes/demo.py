"""``deas-vla demo``: the whole loop on a real robosuite task, on a laptop CPU.

rollouts of an imperfect base chunk policy -> LeRobot v3.0 dataset -> DEAS critic (H = 16) and an
H = 1 critic -> evaluation on fresh seeds of the base policy, best-of-N (greedy and softmax) and
the single-step baseline -> table, ``report.md`` and plots.

Base policies: ``scripted`` (the noisy reach-grasp-lift program of
:mod:`deas_vla.recipes.scripted`) or ``diffusion``: a LeRobot ``DiffusionPolicy`` trained here by
behaviour cloning on the successful episodes of scripted rollouts made on their own seeds
(``bc``), then rolled out itself to make the critic's data, as a fine-tuned VLA would be.

Every stage writes into ``<output>/<task>-<policy>/`` and is skipped (or resumed) when a rerun
finds it done, so an interrupted demo picks up where it stopped. Seeds: collection, BC demos and
evaluation use disjoint fixed ranges (:func:`deas_vla.recipes.robosuite_env.seeds`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deas_vla.config import Command, command_line, option
from deas_vla.errors import DeasError, require
from deas_vla.recipes.robosuite_env import (
    ENV_STATE_KEY,
    STATE_KEY,
    TASKS,
    EnvConfig,
    RobosuiteEnv,
    as_policy_batch,
    seeds,
)

POLICIES = ("scripted", "diffusion")


@dataclass
class DemoConfig:
    """Settings of one demo run; ``None`` fields take the ``--quick`` or full preset."""

    task: str = option("Lift", help="robosuite task", choices=TASKS)
    policy: str = option("scripted", help="base chunk policy", choices=POLICIES)
    quick: bool = option(False, help="small settings: minutes on 2 CPU cores")
    output: str = option("runs/demo", help="output folder")
    episodes: int | None = option(None, help="rollouts for the critic (quick 100, full 300)")
    eval_episodes: int | None = option(None, help="evaluation episodes per method (quick 40, full 150)")
    bc_episodes: int | None = option(None, help="scripted rollouts for diffusion BC (quick 40, full 150)")
    bc_steps: int | None = option(None, help="diffusion BC gradient steps (quick 1000, full 4000)")
    critic_steps: int | None = option(None, help="critic gradient steps (quick 1000, full 3000)")
    critic_width: int | None = option(None, help="critic MLP width (quick and full 256)")
    critic_depth: int | None = option(None, help="critic MLP depth (quick and full 3)")
    batch_size: int = option(256, help="critic batch size")
    horizon: int = option(16, help="action chunk length H of the DEAS critic")
    n: int = option(10, help="candidates per decision")
    temperature: float = option(1.0, help="softmax temperature")
    max_steps: int | None = option(None, help="episode time limit (default: per task)")
    threads: int = option(1, help="torch CPU threads per process")
    workers: int = option(2, help="evaluation processes")
    seed: int = option(0, help="training seed")
    eval_split: str = option(
        "eval", help="seeds to evaluate on: eval (the reported ones) or dev (for choosing settings)", choices=("eval", "dev")
    )
    progress: bool = option(True, help="progress bars")

    def resolved(self) -> DemoConfig:
        """A copy with every ``None`` filled from the preset (``--quick``: minutes on 2 cores)."""
        if self.task not in TASKS:
            raise DeasError(f"unknown task {self.task!r}; valid tasks: {', '.join(TASKS)}")
        if self.policy not in POLICIES:
            raise DeasError(f"unknown base policy {self.policy!r}; valid: {', '.join(POLICIES)}")
        quick = {
            "episodes": 100,
            "eval_episodes": 40,
            "bc_episodes": 40,
            "bc_steps": 1000,
            "critic_steps": 1000,
            "critic_width": 256,
            "critic_depth": 3,
        }
        full = {
            "episodes": 300,
            "eval_episodes": 150,
            "bc_episodes": 150,
            "bc_steps": 4000,
            "critic_steps": 3000,
            "critic_width": 256,
            "critic_depth": 3,
        }
        preset = quick if self.quick else full
        out = dataclasses.replace(self, **{k: v for k, v in preset.items() if getattr(self, k) is None})
        if out.eval_split not in ("eval", "dev"):
            raise DeasError(f"--eval-split must be 'eval' or 'dev', got {out.eval_split!r}")
        for name in (
            "episodes",
            "eval_episodes",
            "bc_episodes",
            "bc_steps",
            "critic_steps",
            "n",
            "threads",
            "workers",
        ):
            if getattr(out, name) < 1:
                raise DeasError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(out, name)}")
        return out

    @property
    def run_dir(self) -> Path:
        """``<output>/<task>-<policy>[-quick]``: a quick run never replaces a full run's stages."""
        return Path(self.output) / f"{self.task}-{self.policy}{'-quick' if self.quick else ''}"

    def stage_settings(self) -> dict[str, dict[str, Any]]:
        """What each stage's output depends on (each includes the stages before it)."""
        env = {"task": self.task, "max_steps": self.max_steps, "policy": self.policy, "seed": self.seed}
        bc = {**env, "bc_episodes": self.bc_episodes, "bc_steps": self.bc_steps, "horizon": self.horizon}
        rollouts = {**(bc if self.policy == "diffusion" else env), "episodes": self.episodes}
        critic = {
            **rollouts,
            "critic_steps": self.critic_steps,
            "critic_width": self.critic_width,
            "critic_depth": self.critic_depth,
            "batch_size": self.batch_size,
        }
        return {
            "bc_demos": env | {"bc_episodes": self.bc_episodes},
            "diffusion_policy": bc,
            "rollouts": rollouts,
            "critic_h16": critic | {"horizon": self.horizon},
            "critic_h1": critic | {"horizon": 1},
        }


STAGES_FILE = "stages.json"


def prepare_stages(cfg: DemoConfig) -> None:
    """Delete the output of every stage whose settings changed since the last run in ``cfg.run_dir``
    (it is redone), keep the others (they are reused or resumed)."""
    import shutil

    run = cfg.run_dir
    path = run / STAGES_FILE
    old = json.loads(path.read_text()) if path.is_file() else {}
    new = cfg.stage_settings()
    for name, settings in new.items():
        if name in old and old[name] != settings and (run / name).exists():
            shutil.rmtree(run / name)
    run.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(new, indent=2))


# ---- the diffusion base policy --------------------------------------------------------------------
def _diffusion_config(state_dim: int, env_dim: int, action_dim: int, horizon: int) -> Any:
    cfg_mod = require(
        "lerobot.policies.diffusion.configuration_diffusion", "lerobot", "the diffusion base policy"
    )
    types = require("lerobot.configs.types", "lerobot", "the diffusion base policy")
    ft, pf = types.FeatureType, types.PolicyFeature
    return cfg_mod.DiffusionConfig(
        input_features={STATE_KEY: pf(ft.STATE, (state_dim,)), ENV_STATE_KEY: pf(ft.ENV, (env_dim,))},
        output_features={"action": pf(ft.ACTION, (action_dim,))},
        n_obs_steps=1,
        horizon=horizon,
        n_action_steps=horizon,
        drop_n_last_frames=0,
        down_dims=(32, 64, 128),
        diffusion_step_embed_dim=32,
        noise_scheduler_type="DDIM",
        num_train_timesteps=100,
        num_inference_steps=10,
        optimizer_lr=1e-3,
        device="cpu",
    )


def _chunk_targets(action: np.ndarray, starts: np.ndarray, lengths: np.ndarray, horizon: int):
    """Rows of every frame of the given episodes and their ``(T, H, A)`` action chunks, padded by
    repeating the episode's last action, with the ``(T, H)`` pad mask."""
    rows, chunks, pads = [], [], []
    for s, n in zip(starts, lengths, strict=True):
        idx = np.arange(n)[:, None] + np.arange(horizon)[None, :]
        pads.append(idx >= n)
        chunks.append(action[s + np.minimum(idx, n - 1)])
        rows.append(s + np.arange(n))
    return np.concatenate(rows), np.concatenate(chunks), np.concatenate(pads)


def train_diffusion_bc(
    dataset: str | Path,
    output: str | Path,
    steps: int,
    horizon: int = 16,
    batch_size: int = 64,
    seed: int = 0,
    progress: bool = True,
) -> Path:
    """Behaviour-clone a small LeRobot ``DiffusionPolicy`` on the successful episodes of ``dataset``.

    Saves the policy and its pre/post processors at ``output`` (LeRobot's ``save_pretrained``:
    config.json + model.safetensors + processor files) and returns that folder.
    """
    import torch
    from tqdm.auto import tqdm

    from deas_vla.data.load import load_rollouts

    factory = require("lerobot.policies.factory", "lerobot", "the diffusion base policy")
    modeling = require(
        "lerobot.policies.diffusion.modeling_diffusion", "lerobot", "the diffusion base policy"
    )
    r = load_rollouts(dataset, embedding_key=ENV_STATE_KEY)
    ep_success = np.logical_or.reduceat(r.success, r.episode_starts) if r.success is not None else None
    if ep_success is None or not ep_success.any():
        raise DeasError(f"{dataset}: no successful episode to behaviour-clone (next.success never true)")
    keep = np.flatnonzero(ep_success)
    rows, chunks, pads = _chunk_targets(r.action, r.episode_starts[keep], r.episode_lengths[keep], horizon)
    state, env_state = r.state[rows], r.embedding[rows]
    cfg = _diffusion_config(r.state_dim, r.embedding.shape[1], r.action_dim, horizon)

    def stats(x: np.ndarray) -> dict[str, np.ndarray]:
        x = x.reshape(-1, x.shape[-1]).astype(np.float32)
        return {"mean": x.mean(0), "std": x.std(0) + 1e-6, "min": x.min(0), "max": x.max(0)}

    dataset_stats = {STATE_KEY: stats(state), ENV_STATE_KEY: stats(env_state), "action": stats(chunks)}
    torch.manual_seed(seed)
    policy = modeling.DiffusionPolicy(cfg)
    pre, post = factory.make_pre_post_processors(cfg, dataset_stats=dataset_stats)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.optimizer_lr, weight_decay=cfg.optimizer_weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps)
    gen = np.random.default_rng(seed)
    tensors = {
        STATE_KEY: torch.from_numpy(state[:, None].astype(np.float32)),
        ENV_STATE_KEY: torch.from_numpy(env_state[:, None].astype(np.float32)),
        "action": torch.from_numpy(chunks.astype(np.float32)),
        "action_is_pad": torch.from_numpy(pads),
    }
    policy.train()
    bar = tqdm(range(steps), desc="train diffusion (BC)", disable=not progress, leave=False)
    for _ in bar:
        pick = torch.from_numpy(gen.integers(0, len(rows), batch_size))
        batch = pre({k: v[pick] for k, v in tensors.items()})
        loss, _ = policy.forward(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        bar.set_postfix(loss=f"{loss.item():.3f}")
    bar.close()
    policy.eval()
    out = Path(output)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    (out / "bc_info.json").write_text(
        json.dumps(
            {"dataset": str(dataset), "episodes": int(len(keep)), "frames": int(len(rows)), "steps": steps}
        )
    )
    return out


class DiffusionChunkPolicy:
    """A trained LeRobot diffusion policy as ``f(obs, n) -> (n, H, A)`` for rollouts and the base runs.

    Sampling goes through the same adapter the sampler builds for it, with a per-episode generator.
    """

    def __init__(self, path: str | Path) -> None:
        import torch

        from deas_vla.adapters.lerobot import make_lerobot_adapter

        factory = require("lerobot.policies.factory", "lerobot", "the diffusion base policy")
        modeling = require(
            "lerobot.policies.diffusion.modeling_diffusion", "lerobot", "the diffusion base policy"
        )
        self.policy = modeling.DiffusionPolicy.from_pretrained(str(path)).eval()
        self.preprocessor, self.postprocessor = factory.make_pre_post_processors(
            self.policy.config, pretrained_path=str(path)
        )
        self.adapter = make_lerobot_adapter(
            self.policy, preprocessor=self.preprocessor, postprocessor=self.postprocessor
        )
        self.generator = torch.Generator().manual_seed(0)

    def reseed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))
        self.adapter.reset()

    def __call__(self, obs: dict[str, Any], n: int = 1, generator: Any = None) -> np.ndarray:
        batch = obs if _is_batched(obs) else as_policy_batch(obs)
        chunks = self.adapter.sample_chunks(batch, n, generator or self.generator)
        return chunks[0].numpy()


def _is_batched(obs: dict[str, Any]) -> bool:
    x = obs.get(STATE_KEY)
    return hasattr(x, "ndim") and x.ndim == 2 and not isinstance(x, np.ndarray)


# ---- stages -------------------------------------------------------------------------------------
def _critic_done(path: Path) -> bool:
    return (path / "model.safetensors").is_file() and (path / "eval.json").is_file()


def train_stage_critic(cfg: DemoConfig, dataset: Path, out: Path, horizon: int) -> Path:
    """Train (or resume, or reuse) a critic of ``horizon`` on ``dataset``."""
    from deas_vla.train import TrainConfig, train_critic

    if _critic_done(out):
        return out
    widths = (cfg.critic_width,) * cfg.critic_depth
    tc = TrainConfig(
        dataset=str(dataset),
        output=str(out),
        embedding_key=ENV_STATE_KEY,
        horizon=horizon,
        steps=cfg.critic_steps,
        batch_size=cfg.batch_size,
        q_hidden=widths,
        v_hidden=widths,
        seed=cfg.seed,
        save_every=max(250, cfg.critic_steps // 4),
        eval_every=cfg.critic_steps,
        resume=(out / "train_config.json").is_file(),
        progress=cfg.progress,
    )
    return train_critic(tc)


def run_demo(cfg: DemoConfig) -> dict[str, Any]:
    """Run every stage of the demo; returns the report paths, the table and the timings."""
    import torch

    from deas_vla.recipes.evaluate import format_table, write_report
    from deas_vla.recipes.rollouts import ChunkPolicyRunner, collect
    from deas_vla.recipes.scripted import ScriptedPolicy

    command = demo_command(cfg)
    cfg = cfg.resolved()
    torch.set_num_threads(cfg.threads)
    run = cfg.run_dir
    prepare_stages(cfg)
    (run / "demo_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
    timings_file = run / "timings.json"
    saved: dict[str, float] = json.loads(timings_file.read_text()) if timings_file.is_file() else {}
    timings: dict[str, str] = {}
    t_all = time.perf_counter()
    env = RobosuiteEnv(EnvConfig(task=cfg.task, max_steps=cfg.max_steps))
    say = print if cfg.progress else (lambda *a, **k: None)

    def timed(name: str, t0: float, reused: bool = False) -> None:
        """Stage wall time; a stage reused from an earlier run keeps the time it took then."""
        if reused and name in saved:
            timings[name] = f"{saved[name]:.0f} s (earlier run, reused)"
        else:
            saved[name] = round(time.perf_counter() - t0, 1)
            timings[name] = f"{saved[name]:.0f} s"
        timings_file.write_text(json.dumps(saved, indent=2))
        say(f"[demo] {name}: {timings[name]}")

    bc_info: dict[str, Any] = {}
    if cfg.policy == "scripted":
        policy: Any = ScriptedPolicy(cfg.task, seed=cfg.seed)
    else:
        t0 = time.perf_counter()
        bc_data = run / "bc_demos"
        res = collect(
            env,
            ChunkPolicyRunner(ScriptedPolicy(cfg.task, seed=cfg.seed)),
            bc_data,
            cfg.bc_episodes,
            split="bc",
            policy_name="scripted",
            progress=cfg.progress,
            desc="collect BC demos (scripted)",
        )
        bc_info["demos_success_rate"] = res.success_rate
        timed("collect BC demos", t0, reused=res.resumed_from >= cfg.bc_episodes)
        t0 = time.perf_counter()
        bc_dir = run / "diffusion_policy"
        bc_reused = (bc_dir / "bc_info.json").is_file()
        if not bc_reused:
            train_diffusion_bc(
                bc_data, bc_dir, cfg.bc_steps, cfg.horizon, seed=cfg.seed, progress=cfg.progress
            )
        bc_info.update(json.loads((bc_dir / "bc_info.json").read_text()))
        timed("train diffusion policy (BC)", t0, reused=bc_reused)
        policy = DiffusionChunkPolicy(bc_dir)

    t0 = time.perf_counter()
    data = run / "rollouts"
    col = collect(
        env,
        ChunkPolicyRunner(policy),
        data,
        cfg.episodes,
        split="collect",
        policy_name=cfg.policy,
        progress=cfg.progress,
        desc=f"collect rollouts ({cfg.policy})",
    )
    timed("collect rollouts", t0, reused=col.resumed_from >= cfg.episodes)

    t0 = time.perf_counter()
    reused = _critic_done(run / "critic_h16")
    critic_dir = train_stage_critic(cfg, data, run / "critic_h16", cfg.horizon)
    timed(f"train DEAS critic (H={cfg.horizon})", t0, reused)
    t0 = time.perf_counter()
    reused = _critic_done(run / "critic_h1")
    h1_dir = train_stage_critic(cfg, data, run / "critic_h1", 1)
    timed("train H=1 critic", t0, reused)

    eval_seeds = seeds(cfg.eval_split, cfg.eval_episodes, cfg.task)
    t0 = time.perf_counter()
    results, traces, trace_success = evaluate_all(cfg, eval_seeds)
    timed("evaluate", t0)

    heldout = json.loads((critic_dir / "eval.json").read_text())
    heldout_h1 = json.loads((h1_dir / "eval.json").read_text())
    timings["total (this run)"] = f"{time.perf_counter() - t_all:.0f} s"
    meta = {
        "title": f"deas-vla demo: {cfg.task}, {cfg.policy} base policy" + (" (quick)" if cfg.quick else ""),
        "command": f"`{command}`",
        "environment": f"robosuite {cfg.task} (Panda, OSC pose, 20 Hz), time limit {env.time_limit} steps",
        "data": f"{cfg.episodes} rollouts of the base policy on collection seeds, success rate "
        f"{col.success_rate:.1%}",
        "critic": f"DEAS H={cfg.horizon}, gamma1=0.9, gamma2=0.99, expectile 0.7, per-step cost reward, "
        f"{cfg.critic_steps} steps x batch {cfg.batch_size}, MLP {cfg.critic_depth}x{cfg.critic_width}; "
        "baseline: same trainer with H=1",
        "selection": f"N={cfg.n} candidates per decision; softmax temperature {cfg.temperature}; whole chunk executed",
        "evaluation": f"{cfg.eval_episodes} episodes per method on {cfg.eval_split} seeds {eval_seeds[0]}..{eval_seeds[-1]} "
        "(disjoint from collection seeds; the same seeds for every method)",
        "wall time": ", ".join(f"{k} {v}" for k, v in timings.items()),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch threads {cfg.threads}, "
        f"{cfg.workers} evaluation processes",
    }
    if bc_info:
        meta["diffusion base policy"] = (
            f"LeRobot DiffusionPolicy (DDIM 10 steps, U-Net 32/64/128) behaviour-cloned for {bc_info['steps']} "
            f"steps on {bc_info['episodes']} successful scripted episodes ({bc_info['frames']} frames) from "
            f"{cfg.bc_episodes} BC-seed rollouts"
        )
    notes = _diagnostic_notes(results, heldout, heldout_h1)
    paths = write_report(run, results, meta, traces, trace_success, notes)
    table = format_table(results, title=meta["title"])
    return {"paths": paths, "table": table, "timings": timings, "results": results, "run_dir": run}


# ---- evaluation, in worker processes ------------------------------------------------------------
METHODS = ("base", "deas-greedy", "deas-softmax", "iql-h1")
_WORKER: dict[str, Any] = {}


def build_runners(cfg: DemoConfig) -> tuple[RobosuiteEnv, dict[str, Any], Any]:
    """The env, one runner per method (base, DEAS greedy / softmax, H=1) and the DEAS critic,
    built from what the earlier stages saved in ``cfg.run_dir``."""
    from deas_vla import Critic
    from deas_vla.recipes.evaluate import BaseRunner, FirstActionRunner, SamplerRunner
    from deas_vla.recipes.scripted import ScriptedPolicy
    from deas_vla.sampler import ValueGuidedSampler

    run = cfg.run_dir
    env = RobosuiteEnv(EnvConfig(task=cfg.task, max_steps=cfg.max_steps))
    if cfg.policy == "scripted":
        policy: Any = ScriptedPolicy(cfg.task, seed=cfg.seed)
        sampler_policy, kwargs = policy, {}
    else:
        policy = DiffusionChunkPolicy(run / "diffusion_policy")
        sampler_policy = policy.policy
        kwargs = {"preprocessor": policy.preprocessor, "postprocessor": policy.postprocessor}
    critic = Critic.from_pretrained(run / "critic_h16")
    runners: dict[str, Any] = {"base": BaseRunner(policy)}
    for selection in ("greedy", "softmax"):
        sampler = ValueGuidedSampler(
            sampler_policy, critic, n=cfg.n, selection=selection, temperature=cfg.temperature, **kwargs
        )
        runners[f"deas-{selection}"] = SamplerRunner(sampler, policy)
    runners["iql-h1"] = FirstActionRunner(policy, Critic.from_pretrained(run / "critic_h1"), cfg.n)
    return env, runners, critic


def _worker_init(cfg: DemoConfig) -> None:
    import torch

    torch.set_num_threads(cfg.threads)
    _WORKER["env"], _WORKER["runners"], _WORKER["critic"] = build_runners(cfg)


def _worker_run(job: tuple[str, tuple[int, ...]]) -> dict[str, Any]:
    """Evaluate one method on some seeds in this worker; V traces for the base policy."""
    from deas_vla.recipes.evaluate import evaluate_method, value_traces

    method, job_seeds = job
    runner = _WORKER["runners"][method]
    runner.decisions = []
    keep = method == "base"
    res, eps = evaluate_method(_WORKER["env"], runner, method, job_seeds, progress=False, keep_episodes=keep)
    return {
        "method": method,
        "successes": res.successes,
        "lengths": res.lengths,
        "seconds": res.seconds,
        "decisions": runner.decisions,
        "traces": value_traces(_WORKER["critic"], eps, ENV_STATE_KEY) if keep else [],
    }


def evaluate_all(cfg: DemoConfig, eval_seeds: list[int]) -> tuple[list[Any], list[np.ndarray], list[bool]]:
    """Every method on ``eval_seeds``, in ``cfg.workers`` processes (1: in this one). Seeds are
    split into jobs of a few episodes; results are put back in seed order, so the outcome does not
    depend on the number of workers."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from tqdm.auto import tqdm

    from deas_vla.recipes.evaluate import MethodResult

    size = max(1, min(5, len(eval_seeds) // (2 * cfg.workers) or 1))
    jobs = [(m, tuple(eval_seeds[i : i + size])) for m in METHODS for i in range(0, len(eval_seeds), size)]
    bar = tqdm(
        total=len(METHODS) * len(eval_seeds),
        desc="evaluate (4 methods)",
        disable=not cfg.progress,
        leave=False,
    )
    outs: list[dict[str, Any]] = []
    if cfg.workers == 1:
        _worker_init(cfg)
        for job in jobs:
            outs.append(_worker_run(job))
            bar.update(len(job[1]))
    else:
        with ProcessPoolExecutor(
            cfg.workers, mp_context=get_context("spawn"), initializer=_worker_init, initargs=(cfg,)
        ) as pool:
            for job, out in zip(jobs, pool.map(_worker_run, jobs), strict=True):
                outs.append(out)
                bar.update(len(job[1]))
    bar.close()
    results = []
    traces: list[np.ndarray] = []
    for m in METHODS:
        mine = [o for o in outs if o["method"] == m]
        r = MethodResult(
            name=m,
            seeds=list(eval_seeds),
            successes=[s for o in mine for s in o["successes"]],
            lengths=[n for o in mine for n in o["lengths"]],
            seconds=sum(o["seconds"] for o in mine),
        )
        decisions = [d for o in mine for d in o["decisions"]]
        if decisions and m != "base":
            r.score_spread = float(np.mean([d["spread"] for d in decisions]))
            r.diversity = float(np.mean([d["diversity"] for d in decisions]))
        if m == "base":
            traces = [t for o in mine for t in o["traces"]]
        results.append(r)
    return results, traces, results[0].successes


def demo_command(cfg: DemoConfig) -> str:
    """The ``deas-vla demo`` command line that reproduces ``cfg`` (task, policy and output always,
    then every setting that differs from its default)."""
    return command_line("demo", dataclasses.replace(cfg, progress=True), always=("task", "policy", "output"))


def _diagnostic_notes(results: list, heldout: dict[str, Any], heldout_h1: dict[str, Any]) -> list[str]:
    notes = []
    for name, ev in (("DEAS critic", heldout), ("H=1 critic", heldout_h1)):
        if "v_start_auroc" in ev:
            cal = ev.get("q_calibration", {})
            notes.append(
                f"{name} on held-out collection episodes: V(s_0) AUROC {ev['v_start_auroc']:.3f}, "
                f"Q-vs-return Pearson {cal.get('pearson', float('nan')):.3f}, MAE {cal.get('mae', float('nan')):.2f} "
                f"(support [{ev['support'][0]:.1f}, {ev['support'][1]:.1f}])"
            )
    for r in results:
        if r.score_spread is not None:
            notes.append(
                f"{r.name}: per decision, the N candidates' scores spread (max - min) {r.score_spread:.2f} on "
                f"average; the candidates' actions differ by a std of {r.diversity:.3f} (mean over steps and dims)"
            )
    return notes


# ---- CLI ----------------------------------------------------------------------------------------
def run(cfg: DemoConfig) -> int:
    out = run_demo(cfg)
    print()
    print(out["table"])
    print()
    for key in ("report", "success_plot", "value_plot", "results"):
        if key in out["paths"]:
            print(f"{key}: {out['paths'][key]}")
    return 0


COMMANDS = [
    Command(
        "demo",
        DemoConfig,
        run,
        help="the whole loop on a robosuite task: rollouts -> critic -> guided sampling -> report",
        description=__doc__.split("\n\n")[0],
    )
]
