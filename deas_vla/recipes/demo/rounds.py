"""``deas-vla demo --rounds K``: rounds of collect -> critic -> fine-tune -> evaluate.

Round 1 is the demo itself. Its best 1x-cost policy (among the evaluated ``base`` and fine-tunes:
``filtered-bc``, ``bc-all``, ``awr``, ...) is chosen by success on **dev** seeds (never on the
evaluation seeds), and evaluated alone and guided by the round's DEAS critic. Round ``k >= 2``, in
``<run>/round_<k>/``:

1. collect ``--episodes`` rollouts on fresh collection seeds with round ``k-1``'s policy guided by
   round ``k-1``'s DEAS critic (best-of-N, greedy);
2. retrain the DEAS critic on all rollouts so far (round 1's and every guided collection, merged
   with LeRobot's ``merge_datasets``);
3. fine-tune round ``k-1``'s policy with ``finetune`` on the BC demos + this round's guided
   rollouts: ``--round-mode awr`` (weights from the new critic's advantages) or ``filtered``
   (the successful guided rollouts, plain BC): the guided behaviour distilled into the weights;
4. evaluate the fine-tuned policy alone (1x) and guided by the new critic (Nx) on the same
   evaluation seeds as round 1 (paired with round 1's ``base``).

Every step is a stage of the round's folder (:mod:`deas_vla.recipes.stage_cache`): a rerun reuses what
is finished, so an interrupted round resumes from its last finished stage. Evaluations go through
the run's evaluation cache (:mod:`deas_vla.recipes.demo.eval_cache`): round 1's policy alone is its own
row of round 1's table, and guided it is ``deas-base`` when that policy is ``base``; neither is run
again. Writes ``rounds_success.png`` (success per round, both curves, 95% Wilson intervals) and
``rounds.json``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from deas_vla.recipes.stats import MethodResult

if TYPE_CHECKING:
    from deas_vla.recipes.demo.config import DemoConfig
    from deas_vla.recipes.demo.workbench import BenchSpec
    from deas_vla.recipes.robosuite_env import RobosuiteEnv
    from deas_vla.recipes.stage_cache import StageTimer

#: the methods of rounds >= 2 and how the rounds' table and plot name them
ROUND_LABELS = {"finetuned": "fine-tuned alone (1x)", "finetuned-deas": "fine-tuned + DEAS best-of-N (Nx)"}
ROUND_METHODS = tuple(ROUND_LABELS)


def one_x_methods() -> list[str]:
    """The methods that run a policy alone (1x cost: ``base`` and every fine-tune), in table order,
    the candidates for round 1's policy."""
    from deas_vla.recipes.methods import METHODS

    return [m.name for m in METHODS.values() if m.selection == "none" and m.name not in ROUND_METHODS]


def _evaluate(cfg: DemoConfig, spec: BenchSpec, eval_seeds: Sequence[int]) -> tuple[list[MethodResult], bool]:
    """``spec.methods`` on ``eval_seeds`` through the run's evaluation cache; whether all were reused."""
    from deas_vla.recipes.demo.eval_cache import CACHE_DIR, evaluate_cached
    from deas_vla.recipes.demo.workbench import build_workbench

    results, _, _, reused = evaluate_cached(
        cfg.run_dir / CACHE_DIR,
        build_workbench,
        spec,
        eval_seeds,
        reference=spec.methods[0],
        workers=cfg.workers,
        threads=cfg.threads,
        progress=cfg.progress,
        executor=cfg,
    )
    return results, len(reused) == len(results)


def choose_first_policy(cfg: DemoConfig, timer: StageTimer) -> tuple[str, list[MethodResult]]:
    """Round 1's best 1x-cost policy by success on ``eval_episodes`` dev seeds (ties: table order)."""
    from deas_vla.recipes.demo.workbench import bench_spec
    from deas_vla.recipes.robosuite_env import seeds

    names = [n for n in one_x_methods() if n in cfg.methods]
    t0 = time.perf_counter()
    dev = seeds("dev", cfg.eval_episodes, cfg.task)
    results, reused = _evaluate(cfg, bench_spec(cfg, tuple(names), trace=False), dev)
    timer.done("round 1: choose the best 1x policy on dev seeds", t0, reused=reused)
    best = max(results, key=lambda r: (r.k, -names.index(r.name)))
    return best.name, results


def run_rounds(
    cfg: DemoConfig,
    env: RobosuiteEnv,
    timer: StageTimer,
    round1: Sequence[MethodResult],
    eval_seeds: Sequence[int],
) -> dict[str, Any]:
    """Rounds 1..K after round 1's stages and evaluation (``round1``); see the module docstring."""
    from deas_vla.recipes.demo.diffusion import TRAIN_INFO, train_policy
    from deas_vla.recipes.demo.stages import (
        CRITICS,
        collect_stage,
        critic_dir,
        critic_done,
        score_stage,
        train_stage_critic,
    )
    from deas_vla.recipes.demo.workbench import SourceRunner, bench_spec, policy_sources
    from deas_vla.recipes.report import format_table
    from deas_vla.recipes.robosuite_env import seeds
    from deas_vla.recipes.rollouts import any_success, collected_episodes, merged_dataset, successful_episodes
    from deas_vla.recipes.stage_cache import prepare_stages

    run = cfg.run_dir
    base = next(r for r in round1 if r.name == "base")
    sources = policy_sources(cfg)
    chain = {
        "demo": cfg.stage_settings(),
        "methods": list(cfg.methods),
        "n": cfg.n,
        "round_mode": cfg.round_mode,
        "eval_episodes": cfg.eval_episodes,
        "eval_split": cfg.eval_split,
    }
    critic_folder = CRITICS["deas"].folder_in(cfg)
    stage_names = ["rollouts", "rollouts_success", "all_rollouts", critic_folder, "scores", "policy"]
    prepare_stages(run / "round_1", {name: {**chain, "round": 1} for name in stage_names})
    first, selection = choose_first_policy(cfg, timer)
    chain["first"] = first
    policy_dir, critic = Path(sources[first]), critic_dir(cfg, "deas")
    rounds: list[dict[str, Any]] = []
    all_rollouts = [run / "rollouts"]
    for k in range(1, cfg.rounds + 1):
        rdir = run / f"round_{k}"
        if k > 1:
            prepare_stages(rdir, {name: {**chain, "round": k} for name in stage_names})
        info: dict[str, Any] = {"round": k}
        if k == 1:
            info.update(policy=first, collected_with=cfg.policy, policy_dir=str(policy_dir))
        else:
            # 1. collect with round k-1's policy guided by round k-1's critic
            runner = SourceRunner(str(policy_dir), cfg.task, cfg.seed, critic=str(critic), n=cfg.n)
            ep_seeds = seeds("collect", cfg.episodes * k, cfg.task)[cfg.episodes * (k - 1) :]
            done = collected_episodes(rdir / "rollouts") >= cfg.episodes
            with timer.stage(f"round {k}: collect guided rollouts", reused=done):
                col = collect_stage(
                    cfg,
                    env,
                    runner,
                    rdir / "rollouts",
                    cfg.episodes,
                    policy_name=f"round-{k}-guided",
                    desc=f"round {k}: collect (guided)",
                    episode_seeds=ep_seeds,
                )
            all_rollouts.append(rdir / "rollouts")
            # 2. the critic on all rollouts so far
            new_critic = rdir / critic_folder
            label = f"round {k}: train DEAS critic on all {len(all_rollouts)} collections"
            with timer.stage(label, reused=critic_done(new_critic)):
                merged = merged_dataset(all_rollouts, rdir / "all_rollouts")
                train_stage_critic(cfg, merged, "deas", out=new_critic)
            # 3. fine-tune round k-1's policy on the guided rollouts
            out = rdir / "policy"
            common = dict(policy=policy_dir, lr=cfg.finetune_lr, seed=cfg.seed, progress=cfg.progress)
            demos = run / "bc_demos"
            with timer.stage(f"round {k}: fine-tune ({cfg.round_mode})", reused=(out / TRAIN_INFO).is_file()):
                if cfg.round_mode == "awr":
                    scores = score_stage(cfg, rdir / "rollouts", new_critic, rdir / "scores")
                    train_policy(
                        out, [demos, rdir / "rollouts"], cfg.finetune_steps, scores=[scores], mode="awr", **common
                    )
                else:
                    sets = [demos]
                    if any_success(rdir / "rollouts"):
                        sets.append(successful_episodes(rdir / "rollouts", rdir / "rollouts_success")[0])
                    train_policy(out, sets, cfg.finetune_steps, mode="bc", **common)
            info.update(
                policy=f"round {k - 1}'s policy fine-tuned ({cfg.round_mode}) on the guided rollouts",
                collected_with=f"round {k - 1}'s policy + DEAS best-of-{cfg.n}",
                guided_collection_success=col.success_rate,
                policy_dir=str(out),
            )
            policy_dir, critic = out, new_critic
        # 4. evaluate alone and guided (paired with round 1's base on the same seeds)
        t0 = time.perf_counter()
        spec = bench_spec(
            cfg,
            ROUND_METHODS,
            policies={"base": sources["base"], "finetuned": str(policy_dir)},
            critics={"deas": str(critic)},
            trace=False,
        )
        results, reused = _evaluate(cfg, spec, eval_seeds)
        timer.done(f"round {k}: evaluate", t0, reused=reused)
        info["results"] = [base, *results]
        rounds.append(info)

    tables = []
    for info in rounds:
        title = f"round {info['round']}: {info['policy']} (collected with {info['collected_with']})"
        tables.append(format_table(info["results"], title=title))
    table = "\n\n".join(tables)
    summary = summary_table(rounds)
    plot = plot_rounds(rounds, run / "rounds_success.png", f"{cfg.task}, {cfg.policy}: success per round")
    record = {
        "first_policy": first,
        "selection_dev": [r.summary() for r in selection],
        "rounds": [
            {
                **{k: v for k, v in info.items() if k != "results"},
                "results": [r.summary() for r in info["results"]],
                "per_episode": {r.name: r.successes for r in info["results"]},
            }
            for info in rounds
        ],
    }
    (run / "rounds.json").write_text(json.dumps(record, indent=2))
    sel = ", ".join(f"{r.name} {100 * r.rate:.1f}%" for r in selection)
    markdown = [
        "## Rounds",
        "",
        f"Round 1's best 1x policy, chosen on {cfg.eval_episodes} dev seeds ({sel}): **{first}**. "
        f"Rounds >= 2 fine-tune with `--round-mode {cfg.round_mode}`.",
        "",
        "```",
        summary,
        "",
        table,
        "```",
        "",
        f"![success per round]({plot.name})",
        "",
    ]
    return {
        "table": summary + "\n\n" + table,
        "markdown": "\n".join(markdown),
        "paths": {"rounds_plot": plot, "rounds": run / "rounds.json"},
        "first": first,
        "rounds": rounds,
    }


def summary_table(rounds: Sequence[dict[str, Any]]) -> str:
    """One line per round: the fine-tuned policy alone and guided, with intervals and McNemar p vs base."""
    from deas_vla.recipes.stats import comparisons, format_p

    alone, guided = ROUND_LABELS.values()
    header = f"{'round':>5}  {alone:>30}  {guided:>34}"
    lines = [header, "-" * len(header)]
    for info in rounds:
        res = {r.name: r for r in info["results"]}
        comp = comparisons(info["results"])
        cells = []
        for name in ROUND_METHODS:
            r = res[name]
            lo, hi = r.interval
            p = format_p(comp[name]["mcnemar_p"])
            cells.append(f"{100 * r.rate:5.1f}% [{100 * lo:4.1f}, {100 * hi:4.1f}] p={p}")
        lines.append(f"{info['round']:>5}  {cells[0]:>30}  {cells[1]:>34}")
    return "\n".join(lines)


def plot_rounds(rounds: Sequence[dict[str, Any]], path: Path, title: str) -> Path:
    """Success per round of the fine-tuned policy alone and guided, with 95% Wilson intervals."""
    from deas_vla.recipes.report import _plt

    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    x = np.array([info["round"] for info in rounds])
    for (name, label), color in zip(ROUND_LABELS.items(), ("tab:blue", "tab:green"), strict=True):
        rs = [next(r for r in info["results"] if r.name == name) for info in rounds]
        rate = np.array([r.rate for r in rs])
        ci = np.array([r.interval for r in rs])
        ax.errorbar(
            x,
            100 * rate,
            yerr=100 * np.stack([rate - ci[:, 0], ci[:, 1] - rate]),
            marker="o",
            capsize=5,
            color=color,
            label=label,
        )
    base = rounds[0]["results"][0]
    ax.axhline(100 * base.rate, color="tab:gray", ls="--", label=f"base ({100 * base.rate:.1f}%)")
    ax.set(xlabel="round", ylabel="success rate (%) with 95% Wilson CI", ylim=(0, 105), title=title)
    ax.set_xticks(x)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
