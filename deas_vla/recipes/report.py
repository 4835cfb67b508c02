"""The evaluation report: a plain-text table, ``results.json``, ``report.md`` and two PNG plots.

One row per method: success rate with its 95% Wilson interval, the paired difference from ``base``
with its exact McNemar p-value (:mod:`deas_vla.recipes.stats`), mean episode length and inference
cost (policy samples per decision).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from deas_vla.diagnostics import V_STEPS, fmt, fmt_interval, ranking
from deas_vla.recipes.stats import MethodResult, comparisons, detectable_difference, format_p, paired_against


def _label(r: MethodResult) -> str:
    return r.label or r.name


def format_table(results: Sequence[MethodResult], title: str = "") -> str:
    """A plain-text table: success with 95% Wilson interval, paired difference from ``base`` with
    its exact McNemar p-value, mean episode length and inference cost (policy samples per decision)."""
    comp = comparisons(results)
    width = max([34] + [len(_label(r)) for r in results])
    header = (
        f"{'method':<{width}} {'success':>7} {'k/n':>8} {'95% CI':>14} {'vs base':>8} {'p':>7} "
        f"{'len':>6} {'cost':>5}"
    )
    lines = ([title] if title else []) + [header, "-" * len(header)]
    for r in results:
        lo, hi = r.interval
        c = comp.get(r.name)
        diff = f"{100 * c['difference']:+.1f}" if c else "-"
        p = format_p(c["mcnemar_p"]) if c else "-"
        lines.append(
            f"{_label(r):<{width}} {100 * r.rate:>6.1f}% {f'{r.k}/{r.n}':>8} "
            f"[{100 * lo:5.1f}, {100 * hi:5.1f}] {diff:>8} {p:>7} {r.mean_length:>6.1f} {f'{r.cost}x':>5}"
        )
    return "\n".join(lines)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_success(results: Sequence[MethodResult], path: Path, title: str) -> Path:
    """Bar chart of success rate per method with 95% Wilson intervals."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(7, 1.3 * len(results)), 4))
    names = [_label(r) for r in results]
    rates = np.array([r.rate for r in results])
    ci = np.array([r.interval for r in results])
    err = np.stack([rates - ci[:, 0], ci[:, 1] - rates])
    palette = ["tab:gray", "tab:green", "tab:olive", "tab:blue", "tab:purple", "tab:orange", "tab:cyan"]
    colors = [palette[i % len(palette)] for i in range(len(results))]
    ax.bar(range(len(results)), 100 * rates, yerr=100 * err, capsize=6, color=colors)
    for i, r in enumerate(results):
        ax.text(
            i,
            100 * ci[i, 1] + 1.5,
            f"{100 * r.rate:.1f}%\n({r.k}/{r.n})",
            ha="center",
            va="bottom",
            fontsize=8,
        )
    ax.set_xticks(range(len(results)), names, rotation=15, ha="right", fontsize=8)
    ax.set_ylabel("success rate (%) with 95% Wilson CI")
    ax.set_ylim(0, 110)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _group_mean(ts: Sequence[np.ndarray], from_end: bool) -> np.ndarray:
    longest = max(len(t) for t in ts)
    stack = np.full((len(ts), longest), np.nan)
    for i, t in enumerate(ts):
        if from_end:
            stack[i, longest - len(t) :] = t
        else:
            stack[i, : len(t)] = t
    return np.nanmean(stack, 0)


def plot_values(traces: Sequence[np.ndarray], successes: Sequence[bool], path: Path, title: str) -> Path:
    """``V(s_t)`` along successful and failed episodes with each group's mean: from the episode
    start (left) and aligned at the episode end (right: successes end at the success step, failures
    at the time limit)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for group, color, label in ((True, "tab:green", "successful"), (False, "tab:red", "failed")):
        ts = [t for t, s in zip(traces, successes, strict=True) if bool(s) == group]
        if not ts:
            continue
        for ax, from_end in zip(axes, (False, True), strict=True):
            for t in ts:
                x = np.arange(len(t)) - (len(t) if from_end else 0)
                ax.plot(x, t, color=color, alpha=0.12, lw=0.7)
            mean = _group_mean(ts, from_end)
            x = np.arange(len(mean)) - (len(mean) if from_end else 0)
            ax.plot(x, mean, color=color, lw=2.2, label=f"{label} (n={len(ts)}), mean")
    axes[0].set(xlabel="step t", ylabel="V(s_t)", title="from the episode start")
    axes[1].set(xlabel="steps before the episode ends", title="aligned at the episode end")
    for ax in axes:
        if traces:
            ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_report(
    out_dir: str | Path,
    results: Sequence[MethodResult],
    meta: dict[str, Any],
    traces: Sequence[np.ndarray] = (),
    trace_successes: Sequence[bool] = (),
    notes: Sequence[str] = (),
) -> dict[str, Path]:
    """Write ``results.json``, ``report.md``, ``success_rates.png`` and ``value_traces.png``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    title = meta.get("title", "value-guided sampling")
    paths = {"success_plot": plot_success(results, out / "success_rates.png", title)}
    if len(traces):
        paths["value_plot"] = plot_values(
            traces,
            trace_successes,
            out / "value_traces.png",
            f"{title}: V(s_t), base-policy evaluation episodes",
        )
    elif (out / "value_traces.png").is_file():  # an earlier run's plot would not match this report
        (out / "value_traces.png").unlink()
    comp = comparisons(results)
    detectable = detectable_vs_reference(results, comp)
    v_auroc = value_auroc_by_step(traces, trace_successes)
    vs_deas = paired_against(results, "deas")
    record = {
        "meta": meta,
        "results": [r.summary() for r in results],
        "paired_vs_base": comp,
        "detectable_vs_base": detectable,
        "paired_vs_deas": vs_deas,
        "value_auroc_by_step": v_auroc,
        "notes": list(notes),
        "per_episode": {
            r.name: {"seeds": r.seeds, "successes": r.successes, "lengths": r.lengths} for r in results
        },
    }
    (out / "results.json").write_text(json.dumps(record, indent=2, default=_json_default))
    table = format_table(results)
    md = [f"# {title}", ""]
    md += [f"- **{k}**: {v}" for k, v in meta.items() if k != "title"]
    md += ["", "```", table, "```", ""]
    md += [
        "Success rates with 95% Wilson intervals. `vs base` is the paired difference in points on the same "
        "evaluation seeds, `p` the exact two-sided McNemar test of that difference (binomial test of the "
        "seeds where exactly one of the two succeeded), `len` the mean episode length in steps, `cost` the "
        "policy samples per decision.",
        "",
    ]
    if detectable:
        n = len(results[0].seeds)
        parts = ", ".join(
            f"{name} {100 * d:.1f}" if d is not None else f"{name} none" for name, d in detectable.items()
        )
        md += [
            f"How large a difference {n} episodes can show: the smallest true difference from base (points) that "
            f"the McNemar test finds at p < 0.05 in 80% of such evaluations, at each method's observed share of "
            f"discordant episodes: {parts}. A smaller true difference usually reads as a tie.",
            "",
        ]
    if vs_deas:
        parts = "; ".join(
            f"{name} {100 * c['difference']:+.1f} ({c['only_method']} against {c['only_other']}, "
            f"p {format_p(c['mcnemar_p'])})"
            for name, c in vs_deas.items()
        )
        md += [
            f"`deas` against each other method, paired on the same seeds (points; episodes only `deas` "
            f"solved against episodes only the other solved; exact McNemar p): {parts}.",
            "",
        ]
    if v_auroc:
        parts = ", ".join(
            f"t={t}: {fmt(a['auroc'])}{fmt_interval(a['interval'])} ({a['episodes']} episodes)"
            for t, a in v_auroc.items()
        )
        md += [
            f"AUROC of V(s_t) for the eventual success of the base-policy episodes still running at step t, "
            f"with its 95% interval: {parts}.",
            "",
        ]
    if notes:
        md += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    md += [f"![success rates]({paths['success_plot'].name})", ""]
    if "value_plot" in paths:
        md += [f"![V along episodes]({paths['value_plot'].name})", ""]
    (out / "report.md").write_text("\n".join(md))
    paths["report"] = out / "report.md"
    paths["results"] = out / "results.json"
    return paths


def detectable_vs_reference(
    results: Sequence[MethodResult], comp: dict[str, dict[str, float]]
) -> dict[str, float | None]:
    """Per compared method, :func:`~deas_vla.recipes.stats.detectable_difference` (80% power,
    p < 0.05) over its episodes at its observed share of discordant episodes with the reference."""
    n = {r.name: len(r.seeds) for r in results}
    return {
        name: detectable_difference(n[name], (c["only_reference"] + c["only_method"]) / n[name])
        for name, c in comp.items()
        if n[name]
    }


def value_auroc_by_step(
    traces: Sequence[np.ndarray], successes: Sequence[bool], steps: Sequence[int] = V_STEPS
) -> dict[int, dict[str, Any]]:
    """How well ``V(s_t)`` predicts each episode's eventual success, at the steps ``t`` of ``steps``
    (``traces``: one ``(T_e,)`` V trace per episode; episodes that already ended before ``t`` are
    left out): ``{t: {"auroc", "interval", "episodes",
    "successes"}}`` (:func:`deas_vla.diagnostics.ranking`)."""
    out: dict[int, dict[str, Any]] = {}
    for t in steps:
        keep = [i for i, tr in enumerate(traces) if len(tr) > t]
        if not keep:
            continue
        labels = np.asarray([bool(successes[i]) for i in keep])
        out[int(t)] = ranking(np.array([traces[i][t] for i in keep]), labels)
    return out


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    if hasattr(x, "__dataclass_fields__"):
        return asdict(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
