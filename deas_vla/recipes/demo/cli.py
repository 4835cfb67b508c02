"""``deas-vla demo``: the whole loop on a real robosuite task, on a laptop CPU.

rollouts of an imperfect base chunk policy -> LeRobot v3.0 dataset -> the critics the chosen
methods need (DEAS with H = --horizon, an H = 1 critic, a QC critic) -> the fine-tuned policies they need ->
evaluation on fresh seeds of every method of ``--methods`` (entries of
:data:`deas_vla.recipes.methods.METHODS`) -> table, ``report.md`` and plots.

Base policies: ``scripted`` (the noisy reach-grasp-lift program of
:mod:`deas_vla.recipes.scripted`) or ``diffusion``: a LeRobot ``DiffusionPolicy``
(:mod:`deas_vla.recipes.demo.diffusion`) trained from a fresh config with the library's ``finetune``
(mode ``bc``) on the BC demos, i.e. the *successful* episodes of scripted rollouts made on their
own seeds, then rolled out itself to make the critics' data, as a fine-tuned VLA would be. With
``diffusion`` the paper's VLA protocol follows: the rollouts are scored by the DEAS critic
(``deas-vla score``) and the base policy is fine-tuned (``deas-vla finetune``) into ``bc-all``
(demos + all rollouts: the RL methods' actor), ``filtered-bc`` (demos + successful rollouts),
``awr`` (demos + rollouts weighted by the critic's advantages) and the others of the method table;
``bc-demos`` (the same steps on the demos alone) is the control that says what more training of the
base gives without any rollout. ``--observation pixels``: the
diffusion policy sees one camera + proprioception, and the critics are trained on its frozen
features (``deas-vla embed --encoder policy:<checkpoint>``) or, with ``--critic-encoder efficientnet-lite0``,
on frozen ImageNet EfficientNet-Lite0 features of the camera. ``--rounds K``: each later round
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

This module runs the stages (the records of :mod:`deas_vla.recipes.demo.stages`, in order), the
evaluation and the report; the settings and presets are :mod:`deas_vla.recipes.demo.config`, and
what each evaluation process builds :mod:`deas_vla.recipes.demo.workbench`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

from deas_vla.config import Command, command_line
from deas_vla.diagnostics import fmt, fmt_interval, interval_bounds, metric
from deas_vla.recipes.demo.config import DemoConfig
from deas_vla.recipes.demo.diffusion import DOWN_DIMS
from deas_vla.recipes.demo.stages import (
    CRITICS,
    STAGES,
    DemoRun,
    check_offscreen_gl,
    critic_dir,
    renamed_folders,
    run_stages,
)
from deas_vla.recipes.demo.workbench import bench_spec, build_workbench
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
    if cfg.pixels and cfg.critic_encoder == "efficientnet-lite0":
        from deas_vla.embeddings.efficientnet import weights_file

        weights_file()  # the packaged ImageNet weights are there and intact, before any stage runs
    methods = cfg.method_entries()
    torch.set_num_threads(cfg.threads)
    run = DemoRun(cfg, RobosuiteEnv(cfg.env_config()))
    # only the stages this run needs are compared with their record: a fine-tune that another
    # --methods or --finetune-demo-share made stays, with its record, for a run that asks for it
    prepare_stages(run.dir, cfg.stage_settings(needed_only=True), renamed=renamed_folders(cfg))
    (run.dir / "demo_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
    timer = StageTimer(run.dir, say=print if cfg.progress else (lambda *a, **k: None))
    run_stages(run, timer)

    eval_seeds = seeds(cfg.eval_split, cfg.eval_episodes, cfg.task)
    t0 = time.perf_counter()
    results, traces, trace_success, reused = evaluate_cached(
        run.dir / CACHE_DIR,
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
        timer.say(f"[demo] evaluate: {', '.join(reused)} reused from {run.dir / CACHE_DIR}")
    timer.done("evaluate", t0, reused=len(reused) == len(methods))

    rounds_out: dict[str, Any] = {}
    if cfg.rounds > 1:
        from deas_vla.recipes.demo.rounds import run_rounds

        rounds_out = run_rounds(cfg, run.env, timer, results, eval_seeds)

    heldout = {name: read_heldout(critic_dir(cfg, name)) for name in cfg.critics_needed()}
    meta = report_meta(run, command, eval_seeds, timer.total(), heldout)
    notes = _diagnostic_notes(results, heldout)
    paths = write_report(run.dir, results, meta, traces, trace_success, notes)
    table = format_table(results, title=meta["title"])
    out = {"paths": paths, "table": table, "timings": timer.timings, "results": results, "run_dir": run.dir}
    if rounds_out:
        report = paths["report"]
        report.write_text(report.read_text() + "\n" + rounds_out["markdown"])
        out["rounds"] = rounds_out
        out["paths"].update(rounds_out["paths"])
        out["table"] = table + "\n\n" + rounds_out["table"]
    return out


def read_heldout(folder: Path) -> dict[str, Any]:
    """The held-out diagnostics ``eval.json`` of the critic in ``folder``."""
    from deas_vla.recipes.stage_cache import read_json

    return read_json(
        folder / "eval.json", "the critic's held-out diagnostics", f"delete {folder} to train the critic again"
    )


def critic_line(run: DemoRun, name: str, heldout: dict[str, Any]) -> str:
    """What the report says of the critic kind ``name``: the settings it was trained with, read
    from its ``train_config.json`` (the reward as its held-out diagnostics ``heldout`` name it)."""
    from deas_vla.recipes.stage_cache import read_json

    cfg, kind = run.cfg, CRITICS[name]
    folder = critic_dir(cfg, name)
    tc = read_json(
        folder / "train_config.json", "the critic's training settings", f"delete {folder} to train it again"
    )
    widths = tc["q_hidden"]
    trained = f"{tc['steps']} steps x batch {tc['batch_size']}, MLP {len(widths)}x{widths[0]}"
    if kind.target == "qc":
        config = read_json(folder / "config.json", "the critic's config", f"delete {folder} to train it again")
        chunks = (config.get("metadata") or {}).get("qc_policy_chunks")
        return (
            f"{kind.label} H={tc['horizon']}: the same network, data and steps, its target bootstrapping from "
            f"the max over {chunks} {cfg.actor_name()}-policy chunks at s_(t+H) of the target Q "
            f"(deas_vla/recipes/qc.py), {trained}"
        )
    critic_input = _critic_input(folder, tc) if cfg.pixels else "the object poses (observation.environment_state)"
    reward = str(heldout.get("reward") or tc["reward"]).split(":")[0]
    horizon = f" H={tc['horizon']}" if kind.chunk else ""
    return (
        f"{kind.label}{horizon} on {critic_input}, gamma1={tc['gamma1']}, gamma2={tc['gamma2']}, "
        f"expectile {tc['expectile']}, {reward} reward, {trained}"
    )


def _critic_input(folder: Path, tc: dict[str, Any]) -> str:
    """The features the pixel critic in ``folder`` read, as its config's embedding fingerprint records them
    (``tc``: its training settings, which name the feature cache)."""
    from deas_vla.recipes.stage_cache import read_json

    config = read_json(folder / "config.json", "the critic's config", f"delete {folder} to train it again")
    fp = config.get("embedding_fingerprint") or {}
    cache = f"cache {Path(str(tc.get('embeddings'))).name}"
    if fp.get("source") == "efficientnet":
        return (
            f"frozen ImageNet EfficientNet-Lite0 features of {', '.join(fp.get('image_keys') or [])} "
            f"(--critic-encoder efficientnet-lite0, {fp.get('dim')}-dim, {cache})"
        )
    if fp.get("source") == "policy":
        return f"the base policy's frozen features (policy:{folder.parent / 'diffusion_policy'}, global conditioning, {cache})"
    return f"embedding {fp} ({cache})"


def report_meta(
    run: DemoRun,
    command: str,
    eval_seeds: list[int],
    timings: dict[str, str],
    heldout: dict[str, dict[str, Any]],
) -> dict[str, str]:
    """The report's header lines, from the settings, what the stages made and each critic's
    held-out diagnostics (``heldout``, by critic kind)."""
    cfg, env = run.cfg, run.env
    col = run.made["rollouts"]
    observed = (
        f"camera {cfg.camera} {cfg.camera_size}x{cfg.camera_size} px + proprioception"
        if cfg.pixels
        else "proprioception + object poses"
    )
    methods = cfg.method_entries()
    meta = {
        "title": f"deas-vla demo: {cfg.task}, {cfg.policy} base policy"
        + (", pixels" if cfg.pixels else "")
        + (" (quick)" if cfg.quick else ""),
        "command": f"`{command}`",
        "environment": f"robosuite {cfg.task} (Panda, OSC pose, 20 Hz), time limit {env.time_limit} steps; "
        f"the policy sees {observed}",
        "data": f"{cfg.episodes} rollouts of the base policy on collection seeds, success rate "
        f"{col.success_rate:.1%}",
        "critic": "; ".join(critic_line(run, c, heldout[c]) for c in cfg.critics_needed()) or "none",
        "methods": "; ".join(f"{m.name} ({m.cost(cfg.n)}x): {m.description}" for m in methods),
        "selection": f"N={cfg.n} candidates per decision; softmax temperature {cfg.temperature}; whole chunk "
        f"executed; the RL methods' actor: {cfg.actor_name()}",
        "evaluation": f"{cfg.eval_episodes} episodes per method on {cfg.eval_split} seeds {eval_seeds[0]}..{eval_seeds[-1]} "
        "(disjoint from collection, BC and dev seeds; the same seeds for every method)",
        "wall time": ", ".join(f"{k} {v}" for k, v in timings.items()),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch threads {cfg.threads}, "
        f"{cfg.workers} collection and evaluation processes",
    }
    if "diffusion_policy" in run.made:
        base, demos = run.made["diffusion_policy"], run.made["bc_rollouts"]
        meta["diffusion base policy"] = (
            "LeRobot DiffusionPolicy (DDIM 10 steps, U-Net "
            + "/".join(map(str, DOWN_DIMS))
            + (", ResNet-18 from random weights, group norm" if cfg.pixels else "")
            + f") trained from a fresh config by `finetune` (mode bc) for {base['steps']} steps on the BC demos: "
            f"the {demos['demos']} successful episodes ({base['frames']} frames) of {demos['bc_rollouts']} scripted "
            f"rollouts on BC seeds"
        )
    tuned = [(s.policy, run.made[s.folder_in(cfg)]) for s in STAGES if s.policy and s.folder_in(cfg) in run.made]
    if tuned:
        meta["fine-tuned policies"] = "; ".join(
            f"{name}: `finetune` from the base checkpoint, {i['steps']} steps at lr {cfg.finetune_lr}, mode {i['mode']}, "
            f"{i['frames']} frames ({' + '.join(_DATA_LABELS.get(Path(d).name, Path(d).name) for d in i['datasets'])}), "
            f"weights ESS {100 * (i['ess_fraction'] or 0):.0f}%"
            for name, i in tuned
        )
    return meta


#: how the report names the datasets a fine-tune trained on (by folder)
_DATA_LABELS = {"bc_demos": "BC demos", "rollouts": "rollouts", "rollouts_success": "successful rollouts"}


def demo_command(cfg: DemoConfig) -> str:
    """The ``deas-vla demo`` command line that reproduces ``cfg`` (task, policy and output always,
    then every setting that differs from its default)."""
    return command_line("demo", dataclasses.replace(cfg, progress=True), always=("task", "policy", "output"))


def _verdict(interval: Any) -> str:
    """What an AUROC's 95% interval supports: above or below chance, or neither."""
    bounds = interval_bounds(interval)
    if bounds is None:
        return "undefined (one outcome only)"
    lo, hi = bounds
    if hi < 0.5:
        return "below chance"
    if lo > 0.5:
        return "above chance"
    return "not distinguishable from chance"


def _diagnostic_notes(results: list, heldout: dict[str, dict[str, Any]]) -> list[str]:
    """The report's notes: each critic's ranking of its held-out collection episodes (V at the start
    and at later frames, each AUROC with its 95% interval and only the verdict that interval
    supports; Q against the realised returns), and each best-of-N method's candidate spread. A
    metric ``eval.json`` holds as ``null`` reads as n/a."""
    notes = []
    for name, ev in heldout.items():
        if "v_start_auroc" not in ev:
            continue
        cal = ev.get("q_calibration") or {}
        n = int(metric(ev.get("episodes")) or 0)
        rate = metric(ev.get("success_rate"))
        wins = round(rate * n) if n and rate is not None else 0
        interval = ev.get("v_start_auroc_interval")
        support = ev.get("support") or [None, None]
        note = (
            f"{CRITICS[name].label} on {n} held-out collection episodes ({wins} successful): V(s_0) AUROC "
            f"{fmt(ev['v_start_auroc'])}{fmt_interval(interval)}"
        )
        later = ev.get("v_auroc_by_step") or {}
        if later:
            note += ", " + ", ".join(
                f"V(s_{t}) {fmt(r.get('auroc'))}{fmt_interval(r.get('interval'))} ({r.get('episodes')} running)"
                for t, r in later.items()
            )
        note += (
            f"; Q against the recorded chunks' returns: Pearson {fmt(cal.get('pearson'))}, Spearman "
            f"{fmt(ev.get('q_return_spearman'))}, MAE {fmt(cal.get('mae'), 2)} (support "
            f"[{fmt(support[0], 1)}, {fmt(support[1], 1)}])"
        )
        verdict = _verdict(interval) if "v_start_auroc_interval" in ev else None
        if verdict == "below chance":
            note += (
                ". **Below chance**: V(s_0) ranks these episodes' outcomes worse than a coin would, beyond "
                "its 95% interval; collect more rollouts (--episodes)"
            )
        elif verdict == "not distinguishable from chance":
            note += (
                f". With {n} held-out episodes the interval holds 0.5: they cannot tell how well V ranks "
                "outcomes; the evaluation table is the measure of this critic"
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
