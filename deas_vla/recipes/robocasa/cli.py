"""The RoboCasa Kitchen evaluation recipe (the DEAS paper's VLA benchmark): ``deas-vla robocasa``.

What it knows (read from robocasa/robocasa, tag ``v0.2`` and ``main`` = 1.0.1, and from the public
DEAS evaluation, csmile-1006/DEAS-Isaac-GR00T ``scripts/eval_policy_robocasa.py``):

- the 24 atomic tasks under their RoboCasa 0.2 names and the 1.0 names (1.0 renamed ``PnP*`` to
  ``PickPlace*`` and folded the door tasks into ``OpenCabinet`` / ``CloseCabinet``, without
  aliases), with each version's horizon (``dataset_registry.py`` of 0.2, of 1.0.0 = tag ``v1.0``
  and of 1.0.1, which raised every 1.0.0 horizon 1.5x; the installed ``robocasa.__version__``
  picks the table, another version is refused without ``--max-steps``), and the paper's four tasks;
- ``robocasa.utils.env_utils.create_env(env_name, robots="PandaOmron", camera_names=[left, right,
  wrist], camera_widths/heights, seed, obj_instance_split, layout_and_style_ids | layout_ids +
  style_ids)`` (1.0 adds ``split``), control at 20 Hz, success from ``env._check_success()``
  (0.2's ``Kitchen.reward`` is always 0, 1.0's is ``float(success)``; the recipe records
  ``float(success)`` in both);
- cameras at 256 px, the size of the public DEAS data and checkpoints and of RoboCasa 1.0's gym
  wrapper (``create_env``'s own default is 128; ``--camera-size`` changes it);
- the scene protocol (:func:`scene_protocol`). RoboCasa 0.2: evaluation on unseen objects
  (``obj_instance_split="B"``) in the 5 scenes of 0.2's ``create_eval_env``, layouts/styles (1,1)
  (2,2) (4,4) (6,9) (7,10); collection on seen objects (``"A"``) in every layout with the styles
  the evaluation does not use. RoboCasa 1.0: collection with ``split="pretrain"`` (objects
  ``"pretrain"``, kitchens 11..60), evaluation with ``split="target"`` (objects ``"target"``, the
  10 target kitchens (1,1)..(10,10), drawn per episode from the seeded ``env.rng``); 0.2's scene
  ids name other kitchens in 1.0. The public DEAS code collects in its evaluation env instead;
- the evaluation plan: 50 episodes per seed group (0.2: 10 per scene), 3 seed groups, 150 episodes;
- success counting (``--success-check``): ``step`` checks after every step and ends the episode at
  the first success; ``chunk`` is the public DEAS evaluation's: checked only at chunk boundaries
  (every ``H`` steps, and at the horizon), OR-ed over the episode, which always runs to the
  horizon. A success that holds for a few steps between two boundaries counts under ``step`` only.

Policies and the one conversion point (:class:`RoboCasaPolicyAdapter`): the recipe's own
vocabulary is the env's. Observations carry LeRobot keys (``observation.state`` = the
:data:`STATE_PARTS` concatenated, ``observation.images.{left,right,wrist}_view``, ``task``): what
rollouts store and critics read. Actions are the env's 12-dim PandaOmron action in
:data:`ACTION_PARTS` order with the gripper and the base mode in ``-1 / +1``: what rollouts store,
what every method's critic scores and what ``env.step`` gets. What the policy itself reads goes under
``policy.*`` keys and what it emits is converted to the env's action inside the adapter, before any
critic sees a candidate:

- a GR00T-style policy reads ``video.*`` / ``state.*`` / the instruction key its modality config
  names (GR00T N1.5's RoboCasa data config and the DEAS data: ``video.left_view`` ...,
  ``annotation.human.action.task_description``; RoboCasa 1.0's gym wrapper:
  ``video.robot0_agentview_left`` ..., ``annotation.human.task_description``; without a modality
  config the former). An N1.6+ ``Gr00tPolicy`` (or a ``PolicyClient`` of a server started without
  ``--use-sim-policy-wrapper``) gets the same parts regrouped as its nested
  ``{"video", "state", "language"}`` form, the sim wrapper the flat keys. Its action parts are
  requested in :data:`ACTION_PARTS` order by name (``action_keys=``, checked), and
  ``gripper_close`` / ``control_mode`` (``{0, 1}``) become ``-1 / +1`` as RoboCasa's
  ``unmap_action`` does (``< 0.5`` is ``-1``);
- a ``lerobot:`` policy reads and emits its training data's layout, taken from that dataset's
  ``meta/modality.json`` (``--modality``, else found beside the checkpoint or through its
  ``train_config.json``; refused without one): ``observation.state`` in its column order, its image
  keys, and actions in its column order (RoboCasa 1.0 / DEAS data: base_motion, control_mode,
  end_effector_position, end_effector_rotation, gripper_close) mapped back to the env's, each
  switch ``-1`` below the midpoint of its ``range`` or, without one (RoboCasa 1.0's converted
  data keeps the env's ``-1 / +1`` and names no range), of the values the data holds (the
  policy's saved postprocessor statistics, else the ``stats.json`` beside ``modality.json``;
  refused when neither says); ``robocasa collect`` writes such a file for its own rollouts;
- a ``<module>:<function>`` callable reads the recipe's LeRobot keys and emits env actions.

Where episodes run: the configs inherit :class:`~deas_vla.recipes.parallel.ExecutorOptions`
(``--executor local|ray``, ``--ray-address``, ``--gpus-per-worker``) plus ``--workers``; each
scene's evaluation goes through :func:`~deas_vla.recipes.parallel.evaluate_all` (policy, critics
and env built where the episodes run, once per process) and collection episodes through
:func:`~deas_vla.recipes.parallel.episode_source` (one writer, resume unchanged).

RoboCasa is not on PyPI and its kitchen assets (~10 GB) come from its own script; without them
every subcommand except ``tasks`` prints the installation steps and exits with status 2.

This module is the subcommands (``tasks``, ``check``, ``collect``, ``evaluate``) and what each
evaluation process builds (:func:`robocasa_workbench`); the tasks, scenes and evaluation plan are
:mod:`deas_vla.recipes.robocasa.protocol`, the observation mapping, policy views and adapter
:mod:`deas_vla.recipes.robocasa.views`, the env :mod:`deas_vla.recipes.robocasa.env`, and loading the
policy (and the critics, once per process) :mod:`deas_vla.recipes.robocasa.policies`.
"""

from __future__ import annotations

import functools
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deas_vla.config import Command, option
from deas_vla.errors import DeasError
from deas_vla.recipes.parallel import ExecutorOptions
from deas_vla.recipes.robocasa.env import (
    CAMERA_SIZE,
    SUCCESS_CHECKS,
    RoboCasaConfig,
    RoboCasaEnv,
    robocasa_status,
    robocasa_version,
)
from deas_vla.recipes.robocasa.policies import AdapterChunkPolicy, SpecRunner, _critic, cached_adapter
from deas_vla.recipes.robocasa.protocol import (
    PAPER_TASKS,
    TASKS,
    collection_plan,
    env_name,
    eval_plan,
    find_task,
    horizon,
    horizon_table,
    protocol_text,
    scene_protocol,
)
from deas_vla.recipes.robocasa.views import rollout_modality


# ---- subcommands ---------------------------------------------------------------------------------------
def _status_or_exit(task: str) -> int:
    """0 when ``task`` is a known task and RoboCasa is installed; else the installation steps on stderr
    and 2 (an unknown task is a :class:`DeasError`)."""
    find_task(task)
    robocasa, instructions = robocasa_status(task)
    if robocasa is None:
        print(instructions, file=sys.stderr)
        return 2
    return 0


@dataclass
class TasksConfig:
    """``deas-vla robocasa tasks``: no settings."""


@dataclass
class CheckConfig:
    """``deas-vla robocasa check``."""

    task: str = option("PnPCounterToMicrowave", help="atomic task to check, RoboCasa 0.2 or 1.0 name")


@dataclass
class RobocasaEnvOptions(ExecutorOptions):
    """Settings shared by ``collect`` and ``evaluate`` (and where their episodes run:
    :class:`~deas_vla.recipes.parallel.ExecutorOptions`)."""

    task: str = option(
        "", help="atomic task, RoboCasa 0.2 or 1.0 name (see `deas-vla robocasa tasks`)", required=True
    )
    policy: str = option("", help="lerobot:<checkpoint> or <module>:<factory>", required=True)
    output: str = option("", help="output folder", required=True)
    modality: str | None = option(
        None,
        help="meta/modality.json (or its dataset folder) of the data a lerobot: policy was trained on; "
        "when not given, looked for beside the checkpoint and under its train_config.json dataset root",
    )
    camera_size: int = option(
        CAMERA_SIZE, help="camera height and width (256: the DEAS data and checkpoints)"
    )
    max_steps: int | None = option(None, help="episode time limit (default: the task's horizon)")
    execute_steps: int | None = option(None, help="actions executed per chunk (default: all / H)")
    workers: int = option(
        1, help="episode workers: processes (--executor local; 1: in this one) or Ray actors"
    )
    progress: bool = option(True, help="progress bars")


@dataclass
class CollectConfig(RobocasaEnvOptions):
    """``deas-vla robocasa collect``: roll a policy out on the collection scenes and objects (never
    the evaluation ones) into a LeRobot dataset (resumed if it exists)."""

    episodes: int = option(300, help="rollouts (300, as in the paper)")


@dataclass
class EvaluateConfig(RobocasaEnvOptions):
    """``deas-vla robocasa evaluate``: base vs DEAS best-of-N on the evaluation scenes and unseen objects."""

    critic: str = option("", help="critic folder from train-critic", required=True)
    critic_h1: str | None = option(None, help="optional H=1 critic for the IQL-style baseline")
    episodes: int = option(50, help="episodes per seed group")
    seeds: int = option(3, help="seed groups")
    n: int = option(10, help="candidates per decision")
    temperature: float = option(1.0, help="softmax temperature")
    success_check: str = option(
        "step",
        help="step: success checked every step, the episode ends at it; chunk: the DEAS evaluation's, checked "
        "at chunk boundaries (every --execute-steps or H steps) and OR-ed, episodes run to the horizon",
        choices=SUCCESS_CHECKS,
    )


def _cmd_tasks(cfg: TasksConfig) -> int:
    print(
        f"{'RoboCasa 0.2':<24} {'RoboCasa 1.0':<30} {'horizon 0.2':>11} {'horizon 1.0.0':>13} "
        f"{'horizon 1.0.1':>13}  note"
    )
    for t in TASKS:
        note = ("paper" if t.v02 in PAPER_TASKS else "") + ("" if t.exact else " closest 1.0 task")
        print(
            f"{t.v02:<24} {t.v10:<30} {t.horizon_v02:>11} {t.horizon_v100:>13} {t.horizon_v101:>13}  "
            f"{note.strip()}"
        )
    return 0


def _cmd_check(cfg: CheckConfig) -> int:
    if rc := _status_or_exit(cfg.task):
        return rc
    version = robocasa_version()
    try:
        steps = f"horizon {horizon(cfg.task, version)} (RoboCasa {horizon_table(version)}'s table)"
    except DeasError as exc:
        steps = f"horizon unknown ({exc})"
    print(
        f"robocasa {version}: task {cfg.task} -> env {env_name(cfg.task, version)}, {steps}\n"
        f"  collection: {protocol_text(version, False)}\n  evaluation: {protocol_text(version, True)}"
    )
    return 0


def _cmd_collect(cfg: CollectConfig) -> int:
    if rc := _status_or_exit(cfg.task):
        return rc
    return collect_robocasa(cfg)


def collect_robocasa(cfg: CollectConfig) -> int:
    """Roll the policy out on the collection protocol's scenes and objects (:func:`scene_protocol`),
    success checked every step (terminal at the first), and write the rollouts' ``meta/modality.json``."""
    from deas_vla.recipes.parallel import episode_source
    from deas_vla.recipes.rollouts import collect

    version = robocasa_version()
    env_name(cfg.task, version)
    adapter = cached_adapter(cfg.policy, cfg.modality)
    env = RoboCasaEnv(
        RoboCasaConfig(
            task=cfg.task,
            unseen_objects=False,
            camera_size=cfg.camera_size,
            max_steps=cfg.max_steps,
            view=adapter.view,
        )
    )
    print(f"collection scenes: {protocol_text(version, False)}")
    runner = SpecRunner(cfg.policy, cfg.modality, cfg.execute_steps, adapter=adapter)
    # the runner pickles as its spec: each worker process or Ray actor loads its own copy of the policy
    source = episode_source(cfg, functools.partial(RoboCasaEnv, env.config), runner, workers=cfg.workers)
    try:
        res = collect(
            env,
            runner,
            cfg.output,
            cfg.episodes,
            split="collect",
            policy_name=cfg.policy,
            repo_id=f"deas-vla/robocasa-{cfg.task}",
            progress=cfg.progress,
            episode_seeds=collection_plan(cfg.episodes),
            episode_source=source,
        )
    finally:
        env.close()
    (Path(res.root) / "meta" / "modality.json").write_text(
        json.dumps(rollout_modality(env.config.cameras), indent=2)
    )
    print(f"{res.num_episodes} episodes in {res.root} (success rate {res.success_rate:.1%})")
    return 0


def _cmd_evaluate(cfg: EvaluateConfig) -> int:
    if rc := _status_or_exit(cfg.task):
        return rc
    return evaluate_robocasa(cfg)


def success_text(mode: str, every: int) -> str:
    if mode == "step":
        return "checked after every step, the episode ends at the first success"
    return (
        f"checked at chunk boundaries (every {every} steps and at the horizon) and OR-ed over the episode, "
        "which runs to the horizon (the public DEAS evaluation's counting)"
    )


def evaluate_robocasa(cfg: EvaluateConfig) -> int:
    """Base vs DEAS (greedy, softmax) [vs an H=1 critic] on the evaluation protocol's scenes and
    objects; the methods are entries of :data:`deas_vla.recipes.methods.METHODS`, and all of them
    score and execute the env's actions (:class:`RoboCasaPolicyAdapter`). Each scene's episodes run
    through :func:`deas_vla.recipes.parallel.evaluate_all` (``--executor``, ``--workers``)."""
    import torch

    from deas_vla.recipes.methods import new_result
    from deas_vla.recipes.parallel import evaluate_all
    from deas_vla.recipes.report import format_table, write_report

    version = robocasa_version()
    name = env_name(cfg.task, version)
    methods = _methods(cfg)
    every = _check_every(cfg)
    protocol = scene_protocol(version, evaluation=True)
    plan = eval_plan(cfg.episodes, cfg.seeds, scenes=[s for s, _ in protocol])
    results = {m.name: new_result(m, cfg.n) for m in methods}
    threads = torch.get_num_threads() if cfg.workers == 1 and cfg.executor == "local" else 1
    for scene, _ in protocol:
        trial_seeds = [t.seed for t in plan if t.scene == scene]
        if not trial_seeds:  # fewer episodes than scenes
            continue
        scene_results, _, _ = evaluate_all(
            robocasa_workbench,
            (cfg, scene),
            methods,
            trial_seeds,
            cfg.n,
            workers=cfg.workers,
            threads=threads,
            progress=cfg.progress,
            executor=cfg,
        )
        for r in scene_results:
            results[r.name].seeds += r.seeds
            results[r.name].successes += r.successes
            results[r.name].lengths += r.lengths
            results[r.name].seconds += r.seconds
            for key in ("score_spread", "diversity"):  # per-scene means, weighted by episodes
                if getattr(r, key, None) is not None:
                    prev = getattr(results[r.name], key, None) or 0.0
                    done = len(results[r.name].seeds) - len(r.seeds)
                    setattr(
                        results[r.name],
                        key,
                        (prev * done + getattr(r, key) * len(r.seeds)) / len(results[r.name].seeds),
                    )
    ordered = list(results.values())
    title = f"RoboCasa {cfg.task} (robocasa {version}, env {name}): base vs value-guided sampling"
    meta = {
        "title": title,
        "success counting": f"{cfg.success_check}: {success_text(cfg.success_check, every)}",
        "scenes": f"{protocol_text(version, True)}; collection: {protocol_text(version, False)}",
        "policy": cfg.policy,
        "critic": cfg.critic,
        "methods": "; ".join(f"{m.name} ({m.cost(cfg.n)}x): {m.description}" for m in methods),
        "evaluation": f"{len(plan)} episodes: {cfg.episodes} per seed group x {cfg.seeds} groups, "
        f"horizon {max_steps_text(cfg, version)}, cameras {cfg.camera_size} px",
        "selection": f"N={cfg.n}, softmax temperature {cfg.temperature}",
    }
    paths = write_report(cfg.output, ordered, meta)
    header = "\n".join([title, f"success counting: {meta['success counting']}", f"scenes: {meta['scenes']}"])
    print(format_table(ordered, title=header))
    print(f"report: {paths['report']}")
    return 0


# ---- what each evaluation process builds ---------------------------------------------------------
def _methods(cfg: EvaluateConfig) -> list[Any]:
    from deas_vla.recipes.methods import select_methods

    return select_methods(["base", "deas-greedy", "deas-softmax"] + (["iql-h1"] if cfg.critic_h1 else []))


def _check_every(cfg: EvaluateConfig) -> int:
    return int(cfg.execute_steps or _critic(cfg.critic).config.horizon)


def robocasa_workbench(arg: tuple[EvaluateConfig, tuple[int, int] | None]) -> Any:
    """What one evaluation worker runs with: the scene's env and a runner per method (top level, so
    a spawned process or a Ray actor can build it from the command line's config)."""
    from deas_vla.recipes.methods import MethodInputs, PolicyHandle, build_runners
    from deas_vla.recipes.parallel import Workbench

    cfg, scene = arg
    adapter = cached_adapter(cfg.policy, cfg.modality)
    critics = {"deas": _critic(cfg.critic)}
    if cfg.critic_h1:
        critics["h1"] = _critic(cfg.critic_h1)
    inputs = MethodInputs(
        policies={"base": PolicyHandle(chunk=AdapterChunkPolicy(adapter), sampler_policy=adapter)},
        critics=critics,
        n=cfg.n,
        temperature=cfg.temperature,
        execute_steps=cfg.execute_steps,
        encoder_for=_encoder_for,
    )
    env = RoboCasaEnv(
        RoboCasaConfig(
            task=cfg.task,
            unseen_objects=True,
            scene=scene,
            camera_size=cfg.camera_size,
            max_steps=cfg.max_steps,
            view=adapter.view,
            success_check=cfg.success_check,
            check_every=_check_every(cfg),
        )
    )
    return Workbench(env=env, runners=build_runners(_methods(cfg), inputs))


def max_steps_text(cfg: RobocasaEnvOptions, version: str) -> str:
    return f"{cfg.max_steps} steps (--max-steps)" if cfg.max_steps else f"{horizon(cfg.task, version)} steps"


def _encoder_for(critic: Any) -> Any:
    fp = critic.config.embedding_fingerprint
    if not fp or fp.get("source") in ("column", "policy"):
        return None
    from deas_vla.embeddings import encoder_from_fingerprint

    return encoder_from_fingerprint(fp)


COMMANDS = [
    Command(
        "robocasa tasks", TasksConfig, _cmd_tasks, help="list the atomic tasks with both names and horizons"
    ),
    Command(
        "robocasa check", CheckConfig, _cmd_check, help="check that RoboCasa and its assets are installed"
    ),
    Command(
        "robocasa collect",
        CollectConfig,
        _cmd_collect,
        help="roll a policy out on the collection scenes and seen objects into a LeRobot dataset",
    ),
    Command(
        "robocasa evaluate",
        EvaluateConfig,
        _cmd_evaluate,
        help="base vs DEAS best-of-N on the evaluation scenes and unseen objects, 3 seed groups",
    ),
]
