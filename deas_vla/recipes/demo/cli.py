"""``deas-vla demo``: the whole loop on a real robosuite task, on a laptop CPU.

rollouts of an imperfect base chunk policy -> LeRobot v3.0 dataset -> the critics the chosen
methods need (DEAS H = 16, an H = 1 critic, a QC critic) -> the fine-tuned policies they need ->
evaluation on fresh seeds of every method of ``--methods`` (entries of
:data:`deas_vla.recipes.methods.METHODS`) -> table, ``report.md`` and plots.

Base policies: ``scripted`` (the noisy reach-grasp-lift program of
:mod:`deas_vla.recipes.scripted`) or ``diffusion``: a LeRobot ``DiffusionPolicy``
(:mod:`deas_vla.recipes.demo.diffusion`) trained from a fresh config with the library's ``finetune``
(mode ``bc``) on the BC demos, i.e. the *successful* episodes of scripted rollouts made on their
own seeds, then rolled out itself to make the critics' data, as a fine-tuned VLA would be. With
``diffusion`` the paper's VLA protocol follows: the rollouts are scored by the DEAS critic
(``deas-vla score``) and the base policy is fine-tuned (``deas-vla finetune``) into ``bc-all``
(demos + all rollouts: the RL methods' actor), ``filtered-bc`` (demos + successful rollouts) and
``awr`` (demos + rollouts weighted by the critic's advantages). ``--observation pixels``: the
diffusion policy sees one camera + proprioception, and the critics are trained on its frozen
features (``deas-vla embed --encoder policy:<checkpoint>``). ``--rounds K``: each later round
collects with the previous round's best 1x-cost policy guided by its critic, retrains the critic
on all rollouts so far, fine-tunes on the guided rollouts and evaluates (:mod:`deas_vla.recipes.demo.rounds`).

Every stage writes into ``<output>/<task>-<policy>[-pixels][-quick]/`` and is skipped (or resumed)
when a rerun finds it done (:mod:`deas_vla.recipes.stage_cache`), so an interrupted demo picks up where
it stopped; each method's episodes are kept seed by seed in ``evaluations/`` keyed by the weights
it ran (:mod:`deas_vla.recipes.demo.eval_cache`), so a rerun evaluates only the methods whose policy or
critic changed or that are new, and only the seeds not run before. Seeds: collection, BC demos,
dev and evaluation use disjoint fixed ranges (:func:`deas_vla.recipes.robosuite_env.seeds`).
Collection and evaluation run in ``--workers`` processes or Ray actors
(:mod:`deas_vla.recipes.parallel`).

This module is the order of the stages and the report; the settings and presets are
:mod:`deas_vla.recipes.demo.config`, the training stages :mod:`deas_vla.recipes.demo.stages`, and
what each evaluation process builds :mod:`deas_vla.recipes.demo.workbench`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from typing import Any

from deas_vla.config import Command, command_line
from deas_vla.recipes.demo.config import CRITIC_LABELS, CRITIC_STAGES, DemoConfig
from deas_vla.recipes.demo.stages import (
    check_offscreen_gl,
    collect_base,
    collect_stage,
    critic_done,
    embed_stage,
    finetune_stages,
    train_stage_critic,
)
from deas_vla.recipes.demo.workbench import (
    SourceRunner,
    bench_spec,
    build_workbench,
    policy_handle,
    policy_sources,
)
from deas_vla.recipes.methods import ACTOR
from deas_vla.recipes.robosuite_env import RobosuiteEnv, seeds


def run_demo(cfg: DemoConfig) -> dict[str, Any]:
    """Run every stage of the demo; returns the report paths, the table and the timings."""

    import torch

    from deas_vla.recipes.demo.eval_cache import CACHE_DIR, evaluate_cached
    from deas_vla.recipes.report import format_table, write_report
    from deas_vla.recipes.stage_cache import StageTimer, prepare_stages

    command = demo_command(cfg)
    cfg = cfg.resolved()
    if cfg.pixels:
        check_offscreen_gl()
    methods = cfg.method_entries()
    torch.set_num_threads(cfg.threads)
    run = cfg.run_dir
    prepare_stages(run, cfg.stage_settings())
    (run / "demo_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
    timer = StageTimer(run, say=print if cfg.progress else (lambda *a, **k: None))
    env = RobosuiteEnv(cfg.env_config())

    bc_info: dict[str, Any] = {}
    if cfg.policy == "diffusion":
        collect_base(cfg, env, timer, bc_info)

    t0 = time.perf_counter()
    data = run / "rollouts"
    runner = SourceRunner(policy_sources(cfg)["base"], cfg.task, cfg.seed)
    col = collect_stage(
        cfg,
        env,
        runner,
        data,
        cfg.episodes,
        split="collect",
        policy_name=cfg.policy,
        desc=f"collect rollouts ({cfg.policy})",
    )
    timer.done("collect rollouts", t0, reused=col.resumed_from >= cfg.episodes)

    embeddings = None
    if cfg.pixels:
        t0 = time.perf_counter()
        reused = (run / "embeddings" / "meta.json").is_file()
        embeddings = embed_stage(cfg, data, run / "diffusion_policy", run / "embeddings")
        timer.done("embed rollouts (policy features)", t0, reused=reused)

    stage_names = {
        "deas": f"train DEAS critic (H={cfg.horizon})",
        "h1": "train H=1 critic",
        "qc": "train QC critic",
    }
    for name in [c for c in cfg.critics_needed() if c != "qc"]:
        t0 = time.perf_counter()
        reused = critic_done(run / CRITIC_STAGES[name])
        train_stage_critic(cfg, data, name, embeddings=embeddings)
        timer.done(stage_names[name], t0, reused)
    ft_info = finetune_stages(cfg, timer) if cfg.fine_tunes else {}
    if "qc" in cfg.critics_needed():
        t0 = time.perf_counter()
        reused = critic_done(run / CRITIC_STAGES["qc"])
        actor = policy_handle(
            policy_sources(cfg)[ACTOR if cfg.fine_tunes else "base"], cfg.task, cfg.seed
        ).chunk
        train_stage_critic(cfg, data, "qc", actor)
        timer.done(stage_names["qc"], t0, reused)

    eval_seeds = seeds(cfg.eval_split, cfg.eval_episodes, cfg.task)
    t0 = time.perf_counter()
    results, traces, trace_success, reused = evaluate_cached(
        run / CACHE_DIR,
        build_workbench,
        bench_spec(cfg),
        eval_seeds,
        workers=cfg.workers,
        threads=cfg.threads,
        progress=cfg.progress,
        executor=cfg,
        say=lambda msg: timer.say(f"[demo] {msg}"),
    )
    if reused and len(reused) < len(methods):
        timer.say(f"[demo] evaluate: {', '.join(reused)} reused from {run / CACHE_DIR}")
    timer.done("evaluate", t0, reused=len(reused) == len(methods))

    rounds_out: dict[str, Any] = {}
    if cfg.rounds > 1:
        from deas_vla.recipes.demo.rounds import run_rounds

        rounds_out = run_rounds(cfg, env, timer, results, eval_seeds)

    heldout = {
        name: json.loads((run / CRITIC_STAGES[name] / "eval.json").read_text())
        for name in cfg.critics_needed()
    }
    timings = timer.total()
    critic_input = (
        f"the base policy's frozen features (policy:{run / 'diffusion_policy'}, global conditioning)"
        if cfg.pixels
        else "the object poses (observation.environment_state)"
    )
    critic_lines = {
        "deas": f"DEAS H={cfg.horizon} on {critic_input}, gamma1=0.9, gamma2=0.99, expectile {cfg.expectile}, per-step cost "
        f"reward, {cfg.critic_steps} steps x batch {cfg.batch_size}, MLP {cfg.critic_depth}x{cfg.critic_width}",
        "h1": "H=1 critic: the same trainer with H=1",
        "qc": f"QC critic: the same network, data and steps, its target bootstrapping from the max over "
        f"{cfg.qc_samples} {cfg.actor_name()}-policy chunks at s_(t+H) of the target Q (deas_vla/recipes/qc.py)",
    }
    observed = (
        f"camera {cfg.camera} {cfg.camera_size}x{cfg.camera_size} px + proprioception"
        if cfg.pixels
        else "proprioception + object poses"
    )
    meta = {
        "title": f"deas-vla demo: {cfg.task}, {cfg.policy} base policy"
        + (", pixels" if cfg.pixels else "")
        + (" (quick)" if cfg.quick else ""),
        "command": f"`{command}`",
        "environment": f"robosuite {cfg.task} (Panda, OSC pose, 20 Hz), time limit {env.time_limit} steps; "
        f"the policy sees {observed}",
        "data": f"{cfg.episodes} rollouts of the base policy on collection seeds, success rate "
        f"{col.success_rate:.1%}",
        "critic": "; ".join(critic_lines[c] for c in cfg.critics_needed()) or "none",
        "methods": "; ".join(f"{m.name} ({m.cost(cfg.n)}x): {m.description}" for m in methods),
        "selection": f"N={cfg.n} candidates per decision; softmax temperature {cfg.temperature}; whole chunk "
        f"executed; the RL methods' actor: {cfg.actor_name()}",
        "evaluation": f"{cfg.eval_episodes} episodes per method on {cfg.eval_split} seeds {eval_seeds[0]}..{eval_seeds[-1]} "
        "(disjoint from collection, BC and dev seeds; the same seeds for every method)",
        "wall time": ", ".join(f"{k} {v}" for k, v in timings.items()),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch threads {cfg.threads}, "
        f"{cfg.workers} collection and evaluation processes",
    }
    if bc_info:
        meta["diffusion base policy"] = (
            "LeRobot DiffusionPolicy (DDIM 10 steps, U-Net 32/64/128"
            + (", ResNet-18 from random weights, group norm" if cfg.pixels else "")
            + f") trained from a fresh config by `finetune` (mode bc) for {bc_info['steps']} steps on the BC demos: "
            f"the {bc_info['demos']} successful episodes ({bc_info['frames']} frames) of {cfg.bc_episodes} scripted "
            f"rollouts on BC seeds"
        )
    if ft_info:
        meta["fine-tuned policies"] = "; ".join(
            f"{name}: `finetune` from the base checkpoint, {i['steps']} steps at lr {cfg.finetune_lr}, mode {i['mode']}, "
            f"{i['frames']} frames (BC demos + {'successful ' if name == 'filtered-bc' else ''}rollouts), "
            f"weights ESS {100 * (i['ess_fraction'] or 0):.0f}%"
            for name, i in ft_info.items()
        )
    notes = _diagnostic_notes(results, heldout)
    paths = write_report(run, results, meta, traces, trace_success, notes)
    table = format_table(results, title=meta["title"])
    out = {"paths": paths, "table": table, "timings": timings, "results": results, "run_dir": run}
    if rounds_out:
        report = paths["report"]
        report.write_text(report.read_text() + "\n" + rounds_out["markdown"])
        out["rounds"] = rounds_out
        out["paths"].update(rounds_out["paths"])
        out["table"] = table + "\n\n" + rounds_out["table"]
    return out


def demo_command(cfg: DemoConfig) -> str:
    """The ``deas-vla demo`` command line that reproduces ``cfg`` (task, policy and output always,
    then every setting that differs from its default)."""
    return command_line("demo", dataclasses.replace(cfg, progress=True), always=("task", "policy", "output"))


def _diagnostic_notes(results: list, heldout: dict[str, dict[str, Any]]) -> list[str]:
    notes = []
    for name, ev in heldout.items():
        if "v_start_auroc" in ev:
            cal = ev.get("q_calibration", {})
            auc, n = ev["v_start_auroc"], ev["episodes"]
            wins = round(ev["success_rate"] * n) if n else 0
            note = (
                f"{CRITIC_LABELS[name]} on {n} held-out collection episodes ({wins} successful): V(s_0) AUROC "
                f"{auc:.3f}, Q-vs-return Pearson {cal.get('pearson', float('nan')):.3f}, MAE "
                f"{cal.get('mae', float('nan')):.2f} (support [{ev['support'][0]:.1f}, {ev['support'][1]:.1f}])"
            )
            if auc < 0.5:  # (NaN, one outcome only, compares False)
                note += (
                    ". **Below chance**: V ranks these episodes' outcomes worse than a coin would, so this "
                    "critic's picks say little; collect more rollouts (--episodes)"
                )
            notes.append(note)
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
