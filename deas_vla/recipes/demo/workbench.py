"""What every worker process of the demo builds: for evaluation, the env, the policies and critics
by name and one runner per method (:func:`build_workbench`, from a picklable :class:`BenchSpec`);
for collection, the policy's episode runner (:class:`SourceRunner`, pickled as its folders).

Shared by the demo and its rounds (:mod:`deas_vla.recipes.demo.rounds`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from deas_vla.recipes.demo.config import DemoConfig
from deas_vla.recipes.demo.stages import critic_dir, finetuned_policies
from deas_vla.recipes.methods import ACTOR, select_methods
from deas_vla.recipes.robosuite_env import ENV_STATE_KEY, EnvConfig, RobosuiteEnv


@dataclass
class BenchSpec:
    """What an evaluation process builds: the env, the policies (name -> ``scripted`` or a LeRobot
    checkpoint folder), the critics (name -> folder), the methods, and whether V is traced."""

    env: EnvConfig
    task: str
    seed: int
    policies: dict[str, str]
    critics: dict[str, str]
    methods: tuple[str, ...]
    n: int
    temperature: float
    trace: bool = True


def policy_handle(source: str, task: str, seed: int) -> Any:
    """A :class:`~deas_vla.recipes.methods.PolicyHandle` of ``scripted`` or a diffusion checkpoint folder."""
    from deas_vla.recipes.methods import PolicyHandle

    if source == "scripted":
        from deas_vla.recipes.scripted import ScriptedPolicy

        return PolicyHandle(chunk=ScriptedPolicy(task, seed=seed))
    from deas_vla.recipes.demo.diffusion import DiffusionChunkPolicy
    from deas_vla.recipes.robosuite_env import lerobot_policy_batch

    policy = DiffusionChunkPolicy(source)
    return PolicyHandle(
        chunk=policy,
        sampler_policy=policy.policy,
        adapter_kwargs={"preprocessor": policy.preprocessor, "postprocessor": policy.postprocessor},
        batch=lerobot_policy_batch,
    )


def policy_sources(cfg: DemoConfig) -> dict[str, str]:
    """Name -> source of every policy the chosen methods run; the actor (``bc-all`` where
    fine-tuned, else the base) also under :data:`ACTOR` when it is one of them
    (``--policy diffusion --methods base,awr,deas-base`` runs no ``bc-all``)."""
    run = cfg.run_dir
    out = {"base": "scripted" if cfg.policy == "scripted" else str(run / "diffusion_policy")}
    folders = finetuned_policies()
    for name in cfg.policies_needed():
        if name in folders:
            out[name] = str(run / folders[name])
    actor = cfg.actor_name()
    if actor in out:
        out[ACTOR] = out[actor]
    return out


class SourceRunner:
    """The episode runner (``reset(seed)``, ``runner(obs) -> (K, A)``) of the policy ``source``
    (``scripted`` or a LeRobot checkpoint folder) executing its chunks, or, with ``critic`` (a
    critic folder), its best-of-``n`` chunk by that critic (greedy). Built on first use and
    pickled as its arguments, so each worker process or Ray actor loads its own copy (a pickled
    torch model would travel through shared memory instead).
    """

    def __init__(self, source: str, task: str, seed: int, critic: str | None = None, n: int = 10) -> None:
        self.source, self.task, self.seed, self.critic, self.n = source, task, seed, critic, n
        self._runner: Any = None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_runner": None}

    def _get(self) -> Any:
        if self._runner is None:
            from deas_vla.recipes.rollouts import ChunkPolicyRunner

            handle = policy_handle(self.source, self.task, self.seed)
            if self.critic is None:
                self._runner = ChunkPolicyRunner(handle.chunk)
            else:
                from deas_vla import Critic
                from deas_vla.recipes.runners import SamplerRunner
                from deas_vla.sampler import ValueGuidedSampler

                sampler = ValueGuidedSampler(
                    handle.sampler_policy,
                    Critic.from_pretrained(self.critic),
                    n=self.n,
                    selection="greedy",
                    **handle.adapter_kwargs,
                )
                self._runner = SamplerRunner(sampler, handle.chunk, batch=handle.batch)
        return self._runner

    def reset(self, seed: int) -> None:
        self._get().reset(seed)

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        return self._get()(obs)


def build_workbench(spec: BenchSpec) -> Any:
    """The env and one runner per method of ``spec`` (run in each evaluation process); V is traced
    with the DEAS critic when ``spec.trace``."""
    from deas_vla import Critic
    from deas_vla.recipes.methods import MethodInputs, build_runners
    from deas_vla.recipes.parallel import Workbench

    env = RobosuiteEnv(spec.env)
    critics = {name: Critic.from_pretrained(path) for name, path in spec.critics.items()}
    handles: dict[str, Any] = {}
    loaded: dict[str, Any] = {}
    for name, source in spec.policies.items():
        if source not in loaded:
            loaded[source] = policy_handle(source, spec.task, spec.seed)
        handles[name] = loaded[source]
    base = handles["base"]

    def encoder_for(critic: Any) -> Any:
        fp = critic.config.embedding_fingerprint or {}
        # --critic-encoder efficientnet-lite0: rebuilt from the critic's record, on the CPU as the cache was embedded
        if fp.get("source") == "efficientnet":
            from deas_vla.embeddings.factory import encoder_from_fingerprint

            return encoder_from_fingerprint(fp, device="cpu")
        if fp.get("source") != "policy":
            return None
        from deas_vla.embeddings.policy import PolicyEncoder

        return PolicyEncoder(base.sampler_policy, **base.adapter_kwargs)

    inputs = MethodInputs(
        policies=handles, critics=critics, n=spec.n, temperature=spec.temperature, encoder_for=encoder_for
    )
    runners = build_runners(select_methods(spec.methods, reference=spec.methods[0]), inputs)
    trace = critics.get("deas") if spec.trace else None
    return Workbench(env, runners, trace_critic=trace, embedding_key=ENV_STATE_KEY)


def bench_spec(cfg: DemoConfig, methods: tuple[str, ...] | None = None, **over: Any) -> BenchSpec:
    """The :class:`BenchSpec` of the chosen methods of ``cfg`` (``over`` replaces fields)."""
    spec = BenchSpec(
        env=cfg.env_config(),
        task=cfg.task,
        seed=cfg.seed,
        policies=policy_sources(cfg),
        critics={name: str(critic_dir(cfg, name)) for name in cfg.critics_needed()},
        methods=tuple(methods or cfg.methods),
        n=cfg.n,
        temperature=cfg.temperature,
        trace=not cfg.pixels,
    )
    return dataclasses.replace(spec, **over)
