"""The evaluated methods, one entry each in :data:`METHODS`, and running them on fresh seeds.

A :class:`Method` says which policy it runs (``policy``: a name the caller provides, e.g.
``base``), which critic scores its candidates (``critic``: ``deas``, ``h1``, ``qc`` or none), how
a chunk is selected (``selection``) and so its inference cost in policy samples per decision (1
for a policy alone, N for best-of-N). :func:`build_runner` turns an entry into an episode runner
(:mod:`deas_vla.recipes.runners`) from the policies and critics a recipe has built, so the demo
and the RoboCasa recipe share one table and a new baseline is one entry here.

All methods run on the same evaluation seeds, disjoint from every collection seed, so outcomes
are paired (:mod:`deas_vla.recipes.stats`); :mod:`deas_vla.recipes.report` writes the table.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from deas_vla.errors import DeasError
from deas_vla.recipes.robosuite_env import Episode, RobosuiteEnv, run_episode
from deas_vla.recipes.stats import MethodResult

SELECTIONS = ("none", "greedy", "softmax", "first-action")


@dataclass(frozen=True)
class Method:
    """One evaluated method: its policy, its critic and how a chunk is selected.

    ``selection``: ``none`` (the policy alone, one chunk per decision), ``greedy`` / ``softmax``
    (:class:`~deas_vla.sampler.ValueGuidedSampler` over N candidates scored by the chunk critic),
    ``first-action`` (N candidates scored by an ``H = 1`` critic on their first action).
    """

    name: str
    label: str
    policy: str = "base"
    critic: str | None = None
    selection: str = "none"
    description: str = ""

    def __post_init__(self) -> None:
        if self.selection not in SELECTIONS:
            raise ValueError(f"method {self.name}: selection must be one of {SELECTIONS}")
        if (self.selection == "none") != (self.critic is None):
            raise ValueError(f"method {self.name}: a critic goes with a selection rule, and only then")

    def cost(self, n: int) -> int:
        """Policy samples per decision: 1 alone, ``n`` for best-of-N (one batched policy call)."""
        return 1 if self.selection == "none" else int(n)


#: The policy name of the RL methods' actor: the base policy fine-tuned by BC on the demos and
#: all rollouts (``bc-all``) where the recipe fine-tunes one, as the paper does; the base policy
#: itself where it does not (a scripted base, the RoboCasa recipe, ``--observation pixels``).
ACTOR = "actor"

#: Every method a recipe can evaluate, in table order.
METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("base", "base policy", description="the base policy alone"),
        Method(
            "filtered-bc",
            "Filtered BC (fine-tuned)",
            policy="filtered-bc",
            description="the base policy fine-tuned by BC on the BC demos + the successful rollouts "
            "(the paper's Filtered BC)",
        ),
        Method(
            "filtered-bc-lerobot",
            "Filtered BC (lerobot-train)",
            policy="filtered-bc-lerobot",
            description="filtered-bc's data, fine-tuned by LeRobot's own lerobot-train --policy.path=<base> "
            "(same steps, batch size, lr; its statistics and sampler): the anchor for the library's loop",
        ),
        Method(
            "bc-demos",
            "BC on the demos alone (fine-tuned)",
            policy="bc-demos",
            description="the base policy fine-tuned by BC on its own BC demos alone, the same steps as every "
            "fine-tune: the control that says what more training gives without any rollout",
        ),
        Method(
            "bc-all",
            "BC on demos + all rollouts",
            policy="bc-all",
            description="the base policy fine-tuned by BC on the BC demos + all rollouts (the RL methods' actor)",
        ),
        Method(
            "awr",
            "AWR, DEAS advantages (fine-tuned)",
            policy="awr",
            description="the base policy fine-tuned on the BC demos (weight 1) + the rollouts weighted by "
            "min(exp(A / beta), 20) of the DEAS critic (normalised to mean 1)",
        ),
        Method(
            "advantage-filtered",
            "Advantage-filtered BC, DEAS advantages (fine-tuned)",
            policy="advantage-filtered",
            description="the base policy fine-tuned on the BC demos (weight 1) + the rollout frames whose DEAS "
            "advantage is in the top 30% (1[A >= the 70% quantile]), failed episodes' frames included",
        ),
        Method(
            "advantage-conditioned",
            "Advantage-conditioned (RECAP, fine-tuned)",
            policy="advantage-conditioned",
            description="the base policy fine-tuned on the BC demos + all rollouts, each frame labelled "
            "1[A >= the 70% quantile of the DEAS advantages] (demos positive) as one extra state entry "
            "(zero-initialised columns), run conditioned on positive",
        ),
        Method(
            "distill",
            "Distilled best-of-N (fine-tuned)",
            policy="distill",
            description="the base policy fine-tuned by BC on the BC demos + the successful episodes of one "
            "collection by the base guided by the DEAS critic (best-of-N paid once, at collection)",
        ),
        Method(
            "iql-h1",
            "H=1 critic (IQL-style), greedy",
            policy=ACTOR,
            critic="h1",
            selection="first-action",
            description="best of N actor chunks by an H=1 critic (same trainer) on each chunk's first action",
        ),
        Method(
            "qc",
            "QC critic, best-of-N (greedy)",
            policy=ACTOR,
            critic="qc",
            selection="greedy",
            description="best of N actor chunks by a chunk critic whose target bootstraps from the actor's own "
            "chunks at s_{t+H} (deas_vla/recipes/qc.py)",
        ),
        Method(
            "deas",
            "DEAS best-of-N (greedy)",
            policy=ACTOR,
            critic="deas",
            selection="greedy",
            description="best of N actor chunks by the DEAS critic's min-over-heads Q",
        ),
        Method(
            "deas-softmax",
            "DEAS softmax-of-N",
            policy=ACTOR,
            critic="deas",
            selection="softmax",
            description="one of N actor chunks drawn by softmax(Q / temperature) of the DEAS critic",
        ),
        Method(
            "deas-base",
            "DEAS best-of-N over base",
            critic="deas",
            selection="greedy",
            description="best of N base-policy chunks by the DEAS critic's min-over-heads Q",
        ),
        Method(
            "finetuned",
            "fine-tuned alone",
            policy="finetuned",
            description="the round's fine-tuned policy alone (--rounds)",
        ),
        Method(
            "finetuned-deas",
            "fine-tuned + DEAS best-of-N",
            policy="finetuned",
            critic="deas",
            selection="greedy",
            description="best of N chunks of the round's fine-tuned policy by the round's DEAS critic (--rounds)",
        ),
    )
}

#: older names still accepted by :func:`select_methods`
ALIASES = {"deas-greedy": "deas"}


def method_names() -> list[str]:
    return list(METHODS)


def select_methods(names: Sequence[str], reference: str = "base") -> list[Method]:
    """The table entries called ``names`` (in table order, each once), ``reference`` always first;
    an unknown name is refused with the valid ones."""
    wanted = [ALIASES.get(n.strip(), n.strip()) for n in names if n.strip()]
    unknown = [n for n in wanted if n not in METHODS]
    if unknown:
        raise DeasError(
            f"unknown method{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} in --methods; "
            f"valid: {', '.join(METHODS)}"
        )
    chosen = {reference, *wanted}
    return [m for m in METHODS.values() if m.name in chosen]


@dataclass
class PolicyHandle:
    """One policy, in the two forms the runners take.

    ``chunk``: ``f(obs, n) -> (n, H, A)`` in the env's action space, with ``reseed(seed)`` when it
    is stochastic; ``sampler_policy`` (+ ``adapter_kwargs``): what
    :class:`~deas_vla.sampler.ValueGuidedSampler` wraps (a LeRobot policy with its processors, a
    GR00T policy, a callable); ``postprocess`` maps the sampler's actions to the env's; ``batch``
    makes the sampler's batch of one from an env observation (default
    :func:`~deas_vla.recipes.robosuite_env.as_policy_batch`).
    """

    chunk: Callable[..., Any]
    sampler_policy: Any = None
    adapter_kwargs: dict[str, Any] = field(default_factory=dict)
    postprocess: Callable[[np.ndarray], np.ndarray] | None = None
    batch: Callable[[dict[str, Any]], dict[str, Any]] | None = None


@dataclass
class MethodInputs:
    """What the runners are built from: policies and (loaded) critics by name, and the selection settings."""

    policies: Mapping[str, PolicyHandle]
    critics: Mapping[str, Any]
    n: int = 10
    temperature: float = 1.0
    execute_steps: int | None = None
    encoder_for: Callable[[Any], Any] = lambda critic: None


def policy_name(method: Method, available: Collection[str]) -> str:
    """The name, among ``available``, of the policy ``method`` runs: its own, or ``base`` for the
    :data:`ACTOR` where a recipe fine-tunes no actor; a policy that is not there is named."""
    name = method.policy
    if name == ACTOR and ACTOR not in available:
        name = "base"  # no fine-tuned actor in this recipe: the RL methods run over the base policy
    if name not in available:
        raise DeasError(f"method {method.name} needs the policy {method.policy!r}, which was not built")
    return name


def build_runner(method: Method, inputs: MethodInputs) -> Any:
    """The episode runner of ``method``; a policy or critic it needs but ``inputs`` lacks is named."""
    from deas_vla.recipes.runners import BaseRunner, FirstActionRunner, SamplerRunner

    policy = inputs.policies[policy_name(method, inputs.policies)]
    if method.selection == "none":
        return BaseRunner(policy.chunk, execute_steps=inputs.execute_steps)
    if method.critic not in inputs.critics:
        raise DeasError(
            f"method {method.name} needs the {method.critic!r} critic"
            + (f" (have: {', '.join(inputs.critics)})" if inputs.critics else "")
        )
    critic = inputs.critics[method.critic]
    encoder = inputs.encoder_for(critic)
    if method.selection == "first-action":
        return FirstActionRunner(
            policy.chunk, critic, inputs.n, inputs.execute_steps, encoder=encoder, batch=policy.batch
        )
    from deas_vla.sampler import ValueGuidedSampler

    sampler = ValueGuidedSampler(
        policy.sampler_policy if policy.sampler_policy is not None else policy.chunk,
        critic,
        n=inputs.n,
        selection=method.selection,
        temperature=inputs.temperature,
        execute_steps=inputs.execute_steps,
        encoder=encoder,
        **policy.adapter_kwargs,
    )
    return SamplerRunner(sampler, policy.chunk, postprocess=policy.postprocess, batch=policy.batch)


def build_runners(methods: Sequence[Method], inputs: MethodInputs) -> dict[str, Any]:
    return {m.name: build_runner(m, inputs) for m in methods}


def new_result(method: Method, n: int) -> MethodResult:
    """An empty result for ``method`` carrying its label and inference cost."""
    return MethodResult(
        name=method.name, seeds=[], successes=[], lengths=[], cost=method.cost(n), label=method.label
    )


@dataclass
class EpisodeRecord:
    """One evaluation episode of one method: what a table needs of it, and what the evaluation
    cache (:mod:`deas_vla.recipes.demo.eval_cache`) keeps per seed."""

    seed: int
    success: bool
    length: int
    seconds: float
    #: ``(score spread, candidate diversity)`` of each best-of-N decision (empty for a policy alone)
    decisions: list[tuple[float, float]] = field(default_factory=list)
    #: ``V(s_t)`` along the episode by the trace critic, ``(T,)``; ``None`` when not traced
    trace: np.ndarray | None = None


def records_result(method: Method, n: int, records: Sequence[EpisodeRecord]) -> MethodResult:
    """``method``'s result over ``records`` (in their order): outcomes, lengths, the summed episode
    seconds, and the mean candidate-score spread and diversity over all its decisions."""
    r = new_result(method, n)
    r.seeds = [e.seed for e in records]
    r.successes = [e.success for e in records]
    r.lengths = [e.length for e in records]
    r.seconds = sum(e.seconds for e in records)
    decisions = [d for e in records for d in e.decisions]
    if decisions and r.cost > 1:
        r.score_spread = float(np.mean([d[0] for d in decisions]))
        r.diversity = float(np.mean([d[1] for d in decisions]))
    return r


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
