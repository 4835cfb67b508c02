"""Evaluate a base chunk policy against value-guided sampling on fresh seeds, and report it.

Methods (all on the same evaluation seeds, disjoint from every collection seed):

- ``base``: the policy alone, one chunk per decision;
- ``deas-greedy`` / ``deas-softmax``: :class:`deas_vla.sampler.ValueGuidedSampler` over ``n``
  candidates with the DEAS critic (horizon ``H``);
- ``iql-h1``: the paper's single-step baseline: a critic trained with ``H = 1`` scores each
  candidate by its first action only, and the whole chosen chunk is executed.

Success rates come with 95% Wilson intervals, and each guided method with its paired difference
from ``base`` and an exact McNemar p-value (the methods share seeds, so outcomes are paired).
:func:`write_report` writes ``results.json``, ``report.md`` and two PNG plots.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deas_vla.errors import DeasError
from deas_vla.metrics import auroc
from deas_vla.recipes.robosuite_env import Episode, RobosuiteEnv, as_policy_batch, run_episode

METHOD_LABELS = {
    "base": "base policy",
    "deas-greedy": "DEAS best-of-N (greedy)",
    "deas-softmax": "DEAS softmax-of-N",
    "iql-h1": "H=1 critic (IQL-style), greedy",
}


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% by default); ``(0, 1)`` for ``n = 0``."""
    if n == 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise DeasError(f"successes must be in [0, {n}], got {successes}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_p(a: Sequence[bool], b: Sequence[bool]) -> float:
    """Two-sided exact McNemar p-value for paired binary outcomes ``a`` and ``b`` (same seeds)."""
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.shape != b.shape:
        raise DeasError(f"paired outcomes must have the same length, got {a.shape} and {b.shape}")
    n01, n10 = int((~a & b).sum()), int((a & ~b).sum())
    n = n01 + n10
    if n == 0:
        return 1.0
    k = min(n01, n10)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


# ---- policies driven per episode ---------------------------------------------------------------
class BaseRunner:
    """The base chunk policy ``f(obs, n)``: one candidate per decision, the whole chunk executed."""

    def __init__(self, policy: Callable[..., Any], execute_steps: int | None = None) -> None:
        self.policy, self.execute_steps = policy, execute_steps
        self.decisions: list[dict[str, float]] = []

    def reset(self, seed: int) -> None:
        _reseed(self.policy, seed)

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        chunk = _to_numpy(self.policy(obs, 1))[0]
        return chunk[: self.execute_steps] if self.execute_steps else chunk


class SamplerRunner:
    """Drives a :class:`~deas_vla.sampler.ValueGuidedSampler` LeRobot-style (``select_action``).

    ``policy`` is the same base policy (reseeded per episode); ``postprocess`` maps the sampler's
    actions to the env's (e.g. GR00T's gripper convention). Records, per decision, the spread of
    the candidates' scores.
    """

    def __init__(
        self,
        sampler: Any,
        policy: Callable[..., Any],
        postprocess: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        self.sampler, self.policy, self.postprocess = sampler, policy, postprocess
        self.decisions: list[dict[str, float]] = []
        self._last = None

    def reset(self, seed: int) -> None:
        import torch

        _reseed(self.policy, seed)
        self.sampler.reset()
        if self.sampler.generator is None:
            self.sampler.generator = torch.Generator()
        self.sampler.generator.manual_seed(int(seed))

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        action = self.sampler.select_action(as_policy_batch(obs))
        res = self.sampler.last_result
        if res is not None and res is not self._last:
            self._last = res
            s = res.scores[0].double()
            cand = res.candidates[0].double()  # (N, H, A)
            self.decisions.append(
                {"spread": float(s.max() - s.min()), "diversity": float(cand.std(0).mean())}
            )
        action = _to_numpy(action).reshape(1, -1)
        return self.postprocess(action) if self.postprocess is not None else action


class FirstActionRunner:
    """The IQL-style baseline: score ``n`` candidates by ``Q(s, a_t)`` of their first action with
    an ``H = 1`` critic, execute the whole best chunk.

    The embedding comes from the observation column the critic was trained on, or from
    ``encoder.encode_observation`` (an encoder from :mod:`deas_vla.embeddings`).
    """

    def __init__(
        self,
        policy: Callable[..., Any],
        critic: Any,
        n: int,
        execute_steps: int | None = None,
        encoder: Any = None,
    ) -> None:
        if critic.config.horizon != 1:
            raise DeasError(
                f"the IQL-style baseline needs a critic trained with horizon 1, got {critic.config.horizon}"
            )
        self.policy, self.critic, self.n, self.execute_steps = policy, critic.eval(), n, execute_steps
        self.encoder = encoder
        self.decisions: list[dict[str, float]] = []
        fp = critic.config.embedding_fingerprint or {}
        if critic.config.embedding_dim and encoder is None and fp.get("source") != "column":
            raise DeasError(
                f"the IQL-style baseline needs encoder= for a critic trained on the embedding {fp}"
            )
        self.embedding_key = fp.get("key")

    def reset(self, seed: int) -> None:
        _reseed(self.policy, seed)

    def _embedding(self, obs: dict[str, Any]) -> Any:
        import torch

        if not self.critic.config.embedding_dim:
            return torch.zeros(1, 0)
        if self.encoder is not None:
            return (
                torch.as_tensor(self.encoder.encode_observation(as_policy_batch(obs))).float().reshape(1, -1)
            )
        return torch.as_tensor(np.asarray(obs[self.embedding_key], dtype=np.float32)).reshape(1, -1)

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        import torch

        cands = torch.as_tensor(_to_numpy(self.policy(obs, self.n))).float()
        prop = torch.as_tensor(np.asarray(obs[self.critic.config.state_key], dtype=np.float32)).reshape(1, -1)
        scores = self.critic.score(self._embedding(obs), prop, cands[None, :, :1])[0].double()
        best = int(scores.argmax())
        self.decisions.append(
            {"spread": float(scores.max() - scores.min()), "diversity": float(cands.double().std(0).mean())}
        )
        chunk = cands[best].numpy()
        return chunk[: self.execute_steps] if self.execute_steps else chunk


def _reseed(policy: Any, seed: int) -> None:
    fn = getattr(policy, "reseed", None)
    if callable(fn):
        fn(int(seed))


def _to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float32)


# ---- running and summarising -------------------------------------------------------------------
@dataclass
class MethodResult:
    """Outcomes of one method over the evaluation seeds."""

    name: str
    seeds: list[int]
    successes: list[bool]
    lengths: list[int]
    seconds: float = 0.0
    score_spread: float | None = None
    diversity: float | None = None

    @property
    def n(self) -> int:
        return len(self.successes)

    @property
    def k(self) -> int:
        return int(sum(self.successes))

    @property
    def rate(self) -> float:
        return self.k / self.n if self.n else 0.0

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.k, self.n)

    def summary(self) -> dict[str, Any]:
        lo, hi = self.interval
        succ_len = [n for n, s in zip(self.lengths, self.successes, strict=True) if s]
        return {
            "method": self.name,
            "label": METHOD_LABELS.get(self.name, self.name),
            "episodes": self.n,
            "successes": self.k,
            "success_rate": self.rate,
            "ci95": [lo, hi],
            "mean_length": float(np.mean(self.lengths)) if self.lengths else 0.0,
            "mean_success_length": float(np.mean(succ_len)) if succ_len else None,
            "seconds": self.seconds,
            "score_spread": self.score_spread,
            "candidate_std": self.diversity,
        }


def evaluate_method(
    env: RobosuiteEnv,
    runner: Any,
    name: str,
    seeds: Sequence[int],
    progress: bool = True,
    keep_episodes: bool = False,
) -> tuple[MethodResult, list[Episode]]:
    """Run ``runner`` (``reset(seed)`` + ``__call__(obs) -> (K, A)``) once per seed."""
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    result = MethodResult(name=name, seeds=[int(s) for s in seeds], successes=[], lengths=[])
    episodes: list[Episode] = []
    bar = tqdm(seeds, desc=f"eval {name}", disable=not progress, leave=False)
    for seed in bar:
        runner.reset(int(seed))
        ep = run_episode(env, runner, int(seed), record=keep_episodes)
        result.successes.append(ep.succeeded)
        result.lengths.append(len(ep))
        if keep_episodes:
            episodes.append(ep)
        bar.set_postfix(success=f"{result.rate:.2f}")
    bar.close()
    result.seconds = time.perf_counter() - t0
    decisions = getattr(runner, "decisions", [])
    if decisions and name != "base":
        result.score_spread = float(np.mean([d["spread"] for d in decisions]))
        result.diversity = float(np.mean([d["diversity"] for d in decisions]))
    return result, episodes


def value_traces(critic: Any, episodes: Sequence[Episode], embedding_key: str | None) -> list[np.ndarray]:
    """``V(s_t)`` along each recorded episode: a list of ``(T,)`` arrays."""
    import torch

    cfg = critic.config
    out = []
    for ep in episodes:
        prop = torch.as_tensor(np.stack([np.asarray(f[cfg.state_key], dtype=np.float32) for f in ep.frames]))
        if cfg.embedding_dim:
            emb = torch.as_tensor(
                np.stack([np.asarray(f[embedding_key], dtype=np.float32) for f in ep.frames])
            )
        else:
            emb = torch.zeros(len(ep.frames), 0)
        with torch.no_grad():
            out.append(critic.value(emb, prop).double().numpy())
    return out


def comparisons(results: Sequence[MethodResult], reference: str = "base") -> dict[str, dict[str, float]]:
    """Paired difference in success rate from ``reference`` and its exact McNemar p-value."""
    ref = next((r for r in results if r.name == reference), None)
    out: dict[str, dict[str, float]] = {}
    if ref is None:
        return out
    for r in results:
        if r.name == reference:
            continue
        if r.seeds != ref.seeds:
            raise DeasError(
                f"{r.name} and {reference} were evaluated on different seeds; outcomes are not paired"
            )
        out[r.name] = {"difference": r.rate - ref.rate, "mcnemar_p": mcnemar_p(ref.successes, r.successes)}
    return out


def format_table(results: Sequence[MethodResult], title: str = "") -> str:
    """A plain-text table of success rates with 95% Wilson intervals and paired differences."""
    comp = comparisons(results)
    header = f"{'method':<34} {'success':>7} {'k/n':>8} {'95% CI':>14} {'vs base':>8} {'p':>7} {'len':>6}"
    lines = ([title] if title else []) + [header, "-" * len(header)]
    for r in results:
        lo, hi = r.interval
        c = comp.get(r.name)
        diff = f"{100 * c['difference']:+.1f}" if c else "-"
        p = ("<0.001" if c["mcnemar_p"] < 0.001 else f"{c['mcnemar_p']:.3f}") if c else "-"
        lines.append(
            f"{METHOD_LABELS.get(r.name, r.name):<34} {100 * r.rate:>6.1f}% {f'{r.k}/{r.n}':>8} "
            f"[{100 * lo:5.1f}, {100 * hi:5.1f}] {diff:>8} {p:>7} {np.mean(r.lengths):>6.1f}"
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
    fig, ax = plt.subplots(figsize=(7, 4))
    names = [METHOD_LABELS.get(r.name, r.name) for r in results]
    rates = np.array([r.rate for r in results])
    ci = np.array([r.interval for r in results])
    err = np.stack([rates - ci[:, 0], ci[:, 1] - rates])
    colors = ["tab:gray", "tab:green", "tab:olive", "tab:blue", "tab:purple"][: len(results)]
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
    comp = comparisons(results)
    v_auroc = value_auroc_by_step(traces, trace_successes)
    record = {
        "meta": meta,
        "results": [r.summary() for r in results],
        "paired_vs_base": comp,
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
        "evaluation seeds, `p` the exact two-sided McNemar test of that difference.",
        "",
    ]
    if v_auroc:
        parts = ", ".join(f"t={t}: {a['auroc']:.3f} ({a['episodes']} episodes)" for t, a in v_auroc.items())
        md += [
            f"AUROC of V(s_t) for the eventual success of the base-policy episodes still running at step t: {parts}.",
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


def value_auroc_by_step(
    traces: Sequence[np.ndarray], successes: Sequence[bool], steps: Sequence[int] = (0, 16, 32, 48)
) -> dict[int, dict[str, float]]:
    """How well ``V(s_t)`` predicts each episode's eventual success, at a few steps ``t`` (episodes
    that already ended before ``t`` are left out): ``{t: {"auroc", "episodes"}}``."""
    out: dict[int, dict[str, float]] = {}
    for t in steps:
        keep = [i for i, tr in enumerate(traces) if len(tr) > t]
        if not keep:
            continue
        labels = np.asarray([bool(successes[i]) for i in keep])
        out[int(t)] = {"auroc": auroc(np.array([traces[i][t] for i in keep]), labels), "episodes": len(keep)}
    return out


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    if hasattr(x, "__dataclass_fields__"):
        return asdict(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
