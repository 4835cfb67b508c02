"""``deas-vla demo``: the whole loop on a real robosuite task, on a laptop CPU.

rollouts of an imperfect base chunk policy -> LeRobot v3.0 dataset -> the critics the chosen
methods need (DEAS H = 16, an H = 1 critic, a QC critic) -> evaluation on fresh seeds of every
method of ``--methods`` (entries of :data:`deas_vla.recipes.evaluate.METHODS`) -> table,
``report.md`` and plots.

Base policies: ``scripted`` (the noisy reach-grasp-lift program of
:mod:`deas_vla.recipes.scripted`) or ``diffusion``: a LeRobot ``DiffusionPolicy``
(:mod:`deas_vla.recipes.diffusion`) trained here by behaviour cloning on the successful episodes
of scripted rollouts made on their own seeds (``bc``), then rolled out itself to make the critics'
data, as a fine-tuned VLA would be.

Every stage writes into ``<output>/<task>-<policy>[-quick]/`` and is skipped (or resumed) when a
rerun finds it done (:mod:`deas_vla.recipes.stages`), so an interrupted demo picks up where it
stopped. Seeds: collection, BC demos and evaluation use disjoint fixed ranges
(:func:`deas_vla.recipes.robosuite_env.seeds`). Evaluation runs in worker processes
(:mod:`deas_vla.recipes.parallel`).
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

from deas_vla.config import Command, command_line, option
from deas_vla.errors import DeasError
from deas_vla.recipes.evaluate import METHODS, Method, select_methods
from deas_vla.recipes.parallel import ExecutorOptions
from deas_vla.recipes.robosuite_env import ENV_STATE_KEY, TASKS, EnvConfig, RobosuiteEnv, seeds

POLICIES = ("scripted", "diffusion")
OBSERVATIONS = ("state", "pixels")
DEFAULT_METHODS = ("base", "deas-greedy", "deas-softmax", "iql-h1", "qc")
#: critic name (a method's ``critic``) -> its stage folder in the run
CRITIC_STAGES = {"deas": "critic_h16", "h1": "critic_h1", "qc": "critic_qc"}
CRITIC_LABELS = {"deas": "DEAS critic", "h1": "H=1 critic", "qc": "QC critic"}


@dataclass
class DemoConfig(ExecutorOptions):
    """Settings of one demo run; ``None`` fields take the ``--quick`` or full preset."""

    task: str = option("Lift", help="robosuite task", choices=TASKS)
    policy: str = option("scripted", help="base chunk policy", choices=POLICIES)
    quick: bool = option(False, help="small settings: minutes on 2 CPU cores")
    output: str = option("runs/demo", help="output folder")
    methods: tuple[str, ...] = option(
        DEFAULT_METHODS,
        help=f"methods to evaluate, comma-separated, from: {', '.join(METHODS)} (base is always evaluated)",
    )
    observation: str = option(
        "state", help="what the policy and critics see: state (object poses); pixels: not in this version"
    )
    rounds: int = option(1, help="rounds of collect -> critic -> evaluate (only 1 in this version)")
    episodes: int | None = option(None, help="rollouts for the critic (quick 100, full 300)")
    eval_episodes: int | None = option(None, help="evaluation episodes per method (quick 40, full 150)")
    bc_episodes: int | None = option(None, help="scripted rollouts for diffusion BC (quick 40, full 150)")
    bc_steps: int | None = option(None, help="diffusion BC gradient steps (quick 1000, full 4000)")
    critic_steps: int | None = option(None, help="critic gradient steps (quick 1000, full 3000)")
    critic_width: int | None = option(None, help="critic MLP width (quick and full 256)")
    critic_depth: int | None = option(None, help="critic MLP depth (quick and full 3)")
    batch_size: int = option(256, help="critic batch size")
    horizon: int = option(16, help="action chunk length H of the DEAS and QC critics")
    n: int = option(10, help="candidates per decision")
    qc_samples: int = option(8, help="policy chunks per next state for the QC critic's target")
    temperature: float = option(1.0, help="softmax temperature")
    max_steps: int | None = option(None, help="episode time limit (default: per task)")
    threads: int = option(1, help="torch CPU threads per process")
    workers: int = option(2, help="evaluation processes")
    seed: int = option(0, help="training seed")
    eval_split: str = option(
        "eval",
        help="seeds to evaluate on: eval (the reported ones) or dev (for choosing settings)",
        choices=("eval", "dev"),
    )
    progress: bool = option(True, help="progress bars")

    def resolved(self) -> DemoConfig:
        """A copy with every ``None`` filled from the preset (``--quick``: minutes on 2 cores) and
        ``methods`` in table order; every bad setting is refused with one message."""
        if self.task not in TASKS:
            raise DeasError(f"unknown task {self.task!r}; valid tasks: {', '.join(TASKS)}")
        if self.policy not in POLICIES:
            raise DeasError(f"unknown base policy {self.policy!r}; valid: {', '.join(POLICIES)}")
        if self.observation not in OBSERVATIONS:
            raise DeasError(f"unknown --observation {self.observation!r}; valid: {', '.join(OBSERVATIONS)}")
        if self.observation == "pixels":
            raise DeasError(
                "--observation pixels is not implemented in this version (camera images through a frozen "
                "policy backbone); use --observation state"
            )
        if self.rounds < 1:
            raise DeasError(f"--rounds must be >= 1, got {self.rounds}")
        if self.rounds > 1:
            raise DeasError(
                f"--rounds {self.rounds} is not implemented in this version (a round fine-tunes the policy on "
                "guided rollouts); use --rounds 1"
            )
        methods = tuple(m.name for m in select_methods(self.methods))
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
        out = dataclasses.replace(
            self, methods=methods, **{k: v for k, v in preset.items() if getattr(self, k) is None}
        )
        if out.eval_split not in ("eval", "dev"):
            raise DeasError(f"--eval-split must be 'eval' or 'dev', got {out.eval_split!r}")
        for name in (
            "episodes",
            "eval_episodes",
            "bc_episodes",
            "bc_steps",
            "critic_steps",
            "n",
            "qc_samples",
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

    def method_entries(self) -> list[Method]:
        return select_methods(self.methods)

    def critics_needed(self) -> list[str]:
        """The critics the chosen methods use, in :data:`CRITIC_STAGES` order."""
        used = {m.critic for m in self.method_entries()}
        return [c for c in CRITIC_STAGES if c in used]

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
            "critic_qc": critic | {"horizon": self.horizon, "qc_samples": self.qc_samples},
        }


# ---- the base policy and the critics ------------------------------------------------------------
def base_policy(cfg: DemoConfig) -> Any:
    """The base policy as a :class:`~deas_vla.recipes.evaluate.PolicyHandle`, from ``cfg.run_dir``."""
    from deas_vla.recipes.evaluate import PolicyHandle

    if cfg.policy == "scripted":
        from deas_vla.recipes.scripted import ScriptedPolicy

        return PolicyHandle(chunk=ScriptedPolicy(cfg.task, seed=cfg.seed))
    from deas_vla.recipes.diffusion import DiffusionChunkPolicy

    policy = DiffusionChunkPolicy(cfg.run_dir / "diffusion_policy")
    return PolicyHandle(
        chunk=policy,
        sampler_policy=policy.policy,
        adapter_kwargs={"preprocessor": policy.preprocessor, "postprocessor": policy.postprocessor},
    )


def _critic_done(path: Path) -> bool:
    return (path / "model.safetensors").is_file() and (path / "eval.json").is_file()


def critic_train_config(cfg: DemoConfig, dataset: Path, out: Path, horizon: int) -> Any:
    """The ``train-critic`` settings every demo critic shares."""
    from deas_vla.train import TrainConfig

    widths = (cfg.critic_width,) * cfg.critic_depth
    return TrainConfig(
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


def train_stage_critic(cfg: DemoConfig, dataset: Path, name: str, policy: Any = None) -> Path:
    """Train (or resume, or reuse) the critic ``name`` (``deas``, ``h1`` or ``qc``) on ``dataset``;
    QC samples its bootstrap chunks from ``policy`` (the base policy's chunk form)."""
    from deas_vla.train import train_critic

    out = cfg.run_dir / CRITIC_STAGES[name]
    if _critic_done(out):
        return out
    if name == "qc":
        from deas_vla.recipes.qc import sampler_for, train_qc_critic

        tc = dataclasses.replace(critic_train_config(cfg, dataset, out, cfg.horizon), resume=False)
        return train_qc_critic(tc, sampler_for(policy, seed=cfg.seed), cfg.qc_samples, policy_name=cfg.policy)
    return train_critic(critic_train_config(cfg, dataset, out, cfg.horizon if name == "deas" else 1))


# ---- orchestration --------------------------------------------------------------------------------
def run_demo(cfg: DemoConfig) -> dict[str, Any]:
    """Run every stage of the demo; returns the report paths, the table and the timings."""
    from functools import partial

    import torch

    from deas_vla.recipes.diffusion import train_diffusion_bc
    from deas_vla.recipes.parallel import episode_source, evaluate_all
    from deas_vla.recipes.report import format_table, write_report
    from deas_vla.recipes.rollouts import ChunkPolicyRunner, collect
    from deas_vla.recipes.scripted import ScriptedPolicy
    from deas_vla.recipes.stages import StageTimer, prepare_stages

    command = demo_command(cfg)
    cfg = cfg.resolved()
    methods = cfg.method_entries()
    torch.set_num_threads(cfg.threads)
    run = cfg.run_dir
    prepare_stages(run, cfg.stage_settings())
    (run / "demo_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
    timer = StageTimer(run, say=print if cfg.progress else (lambda *a, **k: None))
    env = RobosuiteEnv(EnvConfig(task=cfg.task, max_steps=cfg.max_steps))

    bc_info: dict[str, Any] = {}
    if cfg.policy == "diffusion":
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
        timer.done("collect BC demos", t0, reused=res.resumed_from >= cfg.bc_episodes)
        t0 = time.perf_counter()
        bc_dir = run / "diffusion_policy"
        bc_reused = (bc_dir / "bc_info.json").is_file()
        if not bc_reused:
            train_diffusion_bc(
                bc_data, bc_dir, cfg.bc_steps, cfg.horizon, seed=cfg.seed, progress=cfg.progress
            )
        bc_info.update(json.loads((bc_dir / "bc_info.json").read_text()))
        timer.done("train diffusion policy (BC)", t0, reused=bc_reused)
    policy = base_policy(cfg).chunk

    t0 = time.perf_counter()
    data = run / "rollouts"
    runner = ChunkPolicyRunner(policy)
    col = collect(
        env,
        runner,
        data,
        cfg.episodes,
        split="collect",
        policy_name=cfg.policy,
        progress=cfg.progress,
        desc=f"collect rollouts ({cfg.policy})",
        episode_source=episode_source(
            cfg, partial(RobosuiteEnv, env.config), runner, cfg.workers, cfg.threads
        ),
    )
    timer.done("collect rollouts", t0, reused=col.resumed_from >= cfg.episodes)

    stage_names = {
        "deas": f"train DEAS critic (H={cfg.horizon})",
        "h1": "train H=1 critic",
        "qc": "train QC critic",
    }
    for name in cfg.critics_needed():
        t0 = time.perf_counter()
        reused = _critic_done(run / CRITIC_STAGES[name])
        train_stage_critic(cfg, data, name, policy)
        timer.done(stage_names[name], t0, reused)

    eval_seeds = seeds(cfg.eval_split, cfg.eval_episodes, cfg.task)
    t0 = time.perf_counter()
    results, traces, trace_success = evaluate_all(
        build_workbench,
        cfg,
        methods,
        eval_seeds,
        cfg.n,
        workers=cfg.workers,
        threads=cfg.threads,
        progress=cfg.progress,
        executor=cfg,
    )
    timer.done("evaluate", t0)

    heldout = {
        name: json.loads((run / CRITIC_STAGES[name] / "eval.json").read_text())
        for name in cfg.critics_needed()
    }
    timings = timer.total()
    critic_lines = {
        "deas": f"DEAS H={cfg.horizon}, gamma1=0.9, gamma2=0.99, expectile 0.7, per-step cost reward, "
        f"{cfg.critic_steps} steps x batch {cfg.batch_size}, MLP {cfg.critic_depth}x{cfg.critic_width}",
        "h1": "H=1 critic: the same trainer with H=1",
        "qc": f"QC critic: the same network, data and steps, its target bootstrapping from the max over "
        f"{cfg.qc_samples} base-policy chunks at s_(t+H) of the target Q (recipes/qc.py)",
    }
    meta = {
        "title": f"deas-vla demo: {cfg.task}, {cfg.policy} base policy" + (" (quick)" if cfg.quick else ""),
        "command": f"`{command}`",
        "environment": f"robosuite {cfg.task} (Panda, OSC pose, 20 Hz), time limit {env.time_limit} steps",
        "data": f"{cfg.episodes} rollouts of the base policy on collection seeds, success rate "
        f"{col.success_rate:.1%}",
        "critic": "; ".join(critic_lines[c] for c in cfg.critics_needed()) or "none",
        "methods": "; ".join(f"{m.name} ({m.cost(cfg.n)}x): {m.description}" for m in methods),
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
    notes = _diagnostic_notes(results, heldout)
    paths = write_report(run, results, meta, traces, trace_success, notes)
    table = format_table(results, title=meta["title"])
    return {"paths": paths, "table": table, "timings": timings, "results": results, "run_dir": run}


def build_workbench(cfg: DemoConfig) -> Any:
    """The env and one runner per chosen method, from what the earlier stages saved in
    ``cfg.run_dir`` (run in each evaluation process); V is traced with the DEAS critic."""
    from deas_vla import Critic
    from deas_vla.recipes.evaluate import MethodInputs, build_runners
    from deas_vla.recipes.parallel import Workbench

    env = RobosuiteEnv(EnvConfig(task=cfg.task, max_steps=cfg.max_steps))
    critics = {
        name: Critic.from_pretrained(cfg.run_dir / CRITIC_STAGES[name]) for name in cfg.critics_needed()
    }
    inputs = MethodInputs(
        policies={"base": base_policy(cfg)}, critics=critics, n=cfg.n, temperature=cfg.temperature
    )
    runners = build_runners(cfg.method_entries(), inputs)
    return Workbench(env, runners, trace_critic=critics.get("deas"), embedding_key=ENV_STATE_KEY)


def demo_command(cfg: DemoConfig) -> str:
    """The ``deas-vla demo`` command line that reproduces ``cfg`` (task, policy and output always,
    then every setting that differs from its default)."""
    return command_line("demo", dataclasses.replace(cfg, progress=True), always=("task", "policy", "output"))


def _diagnostic_notes(results: list, heldout: dict[str, dict[str, Any]]) -> list[str]:
    notes = []
    for name, ev in heldout.items():
        if "v_start_auroc" in ev:
            cal = ev.get("q_calibration", {})
            notes.append(
                f"{CRITIC_LABELS[name]} on held-out collection episodes: V(s_0) AUROC {ev['v_start_auroc']:.3f}, "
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
    cfg.resolved()  # refuse bad settings before any work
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
        help="the whole loop on a robosuite task: rollouts -> critics -> guided sampling -> report",
        description=__doc__.split("\n\n")[0],
    )
]
