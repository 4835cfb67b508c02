"""The RoboCasa Kitchen evaluation recipe (the DEAS paper's VLA benchmark): ``deas-vla robocasa``.

What it knows (read from robocasa/robocasa, tag ``v0.2`` and ``main`` = 1.0.1, and from the public
DEAS evaluation, csmile-1006/DEAS-Isaac-GR00T ``scripts/eval_policy_robocasa.py``):

- the 24 atomic tasks under their RoboCasa 0.2 names and the 1.0 names (1.0 renamed ``PnP*`` to
  ``PickPlace*`` and folded the door tasks into ``OpenCabinet`` / ``CloseCabinet``, without
  aliases), with each version's horizon (``dataset_registry.py``), and the paper's four tasks;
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
  config the former). Its action parts are requested in :data:`ACTION_PARTS` order by name
  (``action_keys=``, checked), and ``gripper_close`` / ``control_mode`` (``{0, 1}``) become
  ``-1 / +1`` as RoboCasa's ``unmap_action`` does (``< 0.5`` is ``-1``);
- a ``lerobot:`` policy reads and emits its training data's layout, taken from that dataset's
  ``meta/modality.json`` (``--modality``, else found beside the checkpoint or through its
  ``train_config.json``; refused without one): ``observation.state`` in its column order, its image
  keys, and actions in its column order (RoboCasa 1.0 / DEAS data: base_motion, control_mode,
  end_effector_position, end_effector_rotation, gripper_close) mapped back to the env's;
  ``robocasa collect`` writes such a file for its own rollouts;
- a ``<module>:<function>`` callable reads the recipe's LeRobot keys and emits env actions.

Where episodes run: the configs inherit :class:`~deas_vla.recipes.parallel.ExecutorOptions`
(``--executor local|ray``, ``--ray-address``, ``--gpus-per-worker``) plus ``--workers``; each
scene's evaluation goes through :func:`~deas_vla.recipes.parallel.evaluate_all` (policy, critics
and env built where the episodes run, once per process) and collection episodes through
:func:`~deas_vla.recipes.parallel.episode_source` (one writer, resume unchanged).

RoboCasa is not on PyPI and its kitchen assets (~10 GB) come from its own script; without them
every subcommand except ``tasks`` prints the installation steps and exits with status 2.
"""

from __future__ import annotations

import functools
import importlib
import json
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deas_vla.config import Command, option
from deas_vla.errors import DeasError
from deas_vla.recipes.parallel import ExecutorOptions
from deas_vla.recipes.robosuite_env import IMAGE_PREFIX, STATE_KEY, TASK_KEY

ROBOT = "PandaOmron"
CAMERAS = ("robot0_agentview_left", "robot0_agentview_right", "robot0_eye_in_hand")
VIEWS = {
    "robot0_agentview_left": "left_view",
    "robot0_agentview_right": "right_view",
    "robot0_eye_in_hand": "wrist_view",
}
#: GR00T state names and the robosuite observation each comes from (RoboCasa's PandaOmronKeyConverter)
STATE_PARTS = (
    ("end_effector_position_relative", "robot0_base_to_eef_pos", 3),
    ("end_effector_rotation_relative", "robot0_base_to_eef_quat", 4),
    ("gripper_qpos", "robot0_gripper_qpos", 2),
    ("base_position", "robot0_base_pos", 3),
    ("base_rotation", "robot0_base_quat", 4),
)
#: every state part a RoboCasa / DEAS ``modality.json`` may name, and its robosuite observation
RAW_STATE = {
    **{name: (key, dim) for name, key, dim in STATE_PARTS},
    "end_effector_position_absolute": ("robot0_eef_pos", 3),
    "end_effector_rotation_absolute": ("robot0_eef_quat", 4),
    "gripper_qvel": ("robot0_gripper_qvel", 2),
    "joint_position": ("robot0_joint_pos", 7),
    "joint_position_cos": ("robot0_joint_pos_cos", 7),
    "joint_position_sin": ("robot0_joint_pos_sin", 7),
    "joint_velocity": ("robot0_joint_vel", 7),
}
#: GR00T action parts, in the order of the 12-dim PandaOmron env action
ACTION_PARTS = (
    ("end_effector_position", 3),
    ("end_effector_rotation", 3),
    ("gripper_close", 1),
    ("base_motion", 4),
    ("control_mode", 1),
)
ACTION_DIM = 12
#: env-action dims that are -1 / +1 switches: the gripper and the base mode
BINARY_DIMS = {"gripper_close": 6, "control_mode": 11}
EVAL_SCENES = ((1, 1), (2, 2), (4, 4), (6, 9), (7, 10))
#: 0.2 styles the evaluation scenes do not use (0.2 has styles 0..11): collection kitchens
COLLECT_STYLES_V02 = tuple(s for s in range(12) if s not in {st for _, st in EVAL_SCENES})
PAPER_TASKS = ("CoffeeSetupMug", "PnPCounterToMicrowave", "PnPMicrowaveToCounter", "TurnOffStove")
CONTROL_FREQ = 20
CAMERA_SIZE = 256
#: what a policy reads sits under this prefix in the recipe's observations (never in datasets)
POLICY_PREFIX = "policy."
GROOT_LANGUAGE = "annotation.human.action.task_description"


@dataclass(frozen=True)
class RoboCasaTask:
    """An atomic task: its 0.2 name and horizon, its 1.0 name and horizon, and whether the 1.0
    task is the same task or only the closest one."""

    v02: str
    v10: str
    horizon_v02: int
    horizon_v10: int
    exact: bool = True


_T = RoboCasaTask
TASKS: tuple[RoboCasaTask, ...] = (
    _T("PnPCounterToCab", "PickPlaceCounterToCabinet", 500, 750),
    _T("PnPCabToCounter", "PickPlaceCabinetToCounter", 500, 450),
    _T("PnPCounterToSink", "PickPlaceCounterToSink", 700, 600),
    _T("PnPSinkToCounter", "PickPlaceSinkToCounter", 500, 900),
    _T("PnPCounterToMicrowave", "PickPlaceCounterToMicrowave", 600, 1050),
    _T("PnPMicrowaveToCounter", "PickPlaceMicrowaveToCounter", 500, 750),
    _T("PnPCounterToStove", "PickPlaceCounterToStove", 500, 600),
    _T("PnPStoveToCounter", "PickPlaceStoveToCounter", 500, 450),
    _T("OpenSingleDoor", "OpenCabinet", 500, 1050, exact=False),
    _T("CloseSingleDoor", "CloseCabinet", 500, 750, exact=False),
    _T("OpenDoubleDoor", "OpenCabinet", 1000, 1050, exact=False),
    _T("CloseDoubleDoor", "CloseCabinet", 700, 750, exact=False),
    _T("OpenDrawer", "OpenDrawer", 500, 750),
    _T("CloseDrawer", "CloseDrawer", 500, 450),
    _T("TurnOnSinkFaucet", "TurnOnSinkFaucet", 500, 600),
    _T("TurnOffSinkFaucet", "TurnOffSinkFaucet", 500, 300),
    _T("TurnSinkSpout", "TurnSinkSpout", 500, 300),
    _T("TurnOnStove", "TurnOnStove", 500, 450),
    _T("TurnOffStove", "TurnOffStove", 500, 750),
    _T("CoffeeSetupMug", "CoffeeSetupMug", 600, 600),
    _T("CoffeeServeMug", "CoffeeServeMug", 600, 450),
    _T("CoffeePressButton", "StartCoffeeMachine", 300, 300, exact=False),
    _T("TurnOnMicrowave", "TurnOnMicrowave", 500, 450),
    _T("TurnOffMicrowave", "TurnOffMicrowave", 500, 300),
)

INSTALL = """\
RoboCasa is not installed here ({why}).

It is not on PyPI and its kitchen assets (~10 GB) are downloaded by its own script. RoboCasa 1.0
asserts mujoco==3.3.1 and numpy==2.2.5 at import and pins lerobot==0.3.3, so install it without
its dependency pins into the environment that has deas-vla (Python 3.12, lerobot 0.6.1):

    pip install 'deas-vla[lerobot,sim]'
    git clone https://github.com/ARISE-Initiative/robosuite && pip install --no-deps -e robosuite   # >= 1.5.2
    git clone https://github.com/robocasa/robocasa && pip install --no-deps -e robocasa
    pip install mujoco==3.3.1 numpy==2.2.5 numba scipy pyyaml lxml termcolor imageio opencv-python gymnasium
    python -m robocasa.scripts.setup_macros
    python -m robocasa.scripts.download_kitchen_assets      # ~10 GB

Check with: deas-vla robocasa check --task {task}
RoboCasa 0.2 (git checkout v0.2) pins mujoco==3.2.6 and numpy 1.23, which lerobot 0.6.1 cannot
share; run it in its own environment and give its robomimic HDF5 rollouts to train-critic."""


def all_task_names() -> list[str]:
    names: list[str] = []
    for t in TASKS:
        names += [n for n in (t.v02, t.v10) if n not in names]
    return names


def find_task(name: str) -> RoboCasaTask:
    """The task called ``name`` under either version's naming; unknown names list the valid ones."""
    for t in TASKS:
        if name == t.v02:
            return t
    for t in TASKS:
        if name == t.v10:
            return t
    raise DeasError(f"unknown RoboCasa task {name!r}; valid tasks: {', '.join(all_task_names())}")


def is_v02(version: str) -> bool:
    return str(version).startswith("0.")


def env_name(name: str, version: str) -> str:
    """The env class name of task ``name`` in RoboCasa ``version`` (``"0.2"`` or ``"1.0"``)."""
    t = find_task(name)
    if is_v02(version):
        if name == t.v10 and name != t.v02 and sum(x.v10 == name for x in TASKS) > 1:
            raise DeasError(
                f"{name!r} is a RoboCasa 1.0 task with several 0.2 counterparts; name the 0.2 task"
            )
        return t.v02
    return t.v10


def horizon(name: str, version: str) -> int:
    t = find_task(name)
    return t.horizon_v02 if is_v02(version) else t.horizon_v10


def object_split(version: str, unseen: bool) -> str:
    """RoboCasa's ``obj_instance_split`` for seen (collection) or unseen (evaluation) objects."""
    if is_v02(version):
        return "B" if unseen else "A"
    return "target" if unseen else "pretrain"


def scene_protocol(version: str, evaluation: bool) -> list[tuple[tuple[int, int] | None, dict[str, Any]]]:
    """The ``create_env`` scene / object arguments of a collection or an evaluation, one entry per
    env to create: ``(scene or None, kwargs)`` (module docstring)."""
    if is_v02(version):
        if evaluation:
            return [(s, {"obj_instance_split": "B", "layout_and_style_ids": [s]}) for s in EVAL_SCENES]
        return [(None, {"obj_instance_split": "A", "style_ids": list(COLLECT_STYLES_V02)})]
    return [(None, {"split": "target" if evaluation else "pretrain"})]


def protocol_text(version: str, evaluation: bool) -> str:
    """One line saying which scenes and objects a collection or evaluation uses."""
    if is_v02(version):
        if evaluation:
            return (
                f"RoboCasa {version}: unseen objects (obj_instance_split 'B'), the 5 evaluation scenes "
                f"(layout, style) {list(EVAL_SCENES)}"
            )
        return (
            f"RoboCasa {version}: seen objects (obj_instance_split 'A'), all layouts, styles "
            f"{list(COLLECT_STYLES_V02)} (none of the evaluation styles)"
        )
    if evaluation:
        return (
            f"RoboCasa {version}: split 'target' (target objects, target kitchens (1,1)..(10,10), drawn per "
            "episode from the seeded env.rng)"
        )
    return f"RoboCasa {version}: split 'pretrain' (pretrain objects, kitchens 11..60)"


@dataclass(frozen=True)
class Trial:
    """One evaluation episode: its scene ``(layout, style)`` (``None``: drawn by the env), its
    seed and which seed group it is in."""

    scene: tuple[int, int] | None
    seed: int
    group: int


def eval_plan(
    episodes: int = 50, num_seeds: int = 3, scenes: Sequence[Any] = EVAL_SCENES, base_seed: int = 2_000_000
) -> list[Trial]:
    """``episodes`` trials per seed group spread evenly over ``scenes`` (``(None,)``: one env that
    draws its scene), for ``num_seeds`` groups (the paper: 50 x 3 = 150). Seeds are disjoint from
    collection seeds (which start at 0)."""
    if episodes < 1 or num_seeds < 1 or not scenes:
        raise DeasError(
            f"evaluation plan needs episodes >= 1, seeds >= 1 and scenes, got {episodes}, {num_seeds}"
        )

    def scene(i: int) -> tuple[int, int] | None:
        s = scenes[i % len(scenes)]
        return None if s is None else (int(s[0]), int(s[1]))

    return [
        Trial(scene=scene(i), seed=base_seed + 100_000 * g + i, group=g)
        for g in range(num_seeds)
        for i in range(episodes)
    ]


def collection_plan(episodes: int, base_seed: int = 0) -> list[int]:
    return [base_seed + i for i in range(episodes)]


# ---- observation mapping ------------------------------------------------------------------------------
def _image(raw: Mapping[str, np.ndarray], cam: str) -> np.ndarray:
    """An upright image: robosuite / MuJoCo store rows bottom first."""
    key = f"{cam}_image"
    if key not in raw:
        raise DeasError(f"RoboCasa observation has no {key!r} (camera {cam}); it has {sorted(raw)}")
    return np.ascontiguousarray(np.asarray(raw[key], dtype=np.uint8)[::-1])


def _raw(raw: Mapping[str, np.ndarray], key: str, dim: int | None = None) -> np.ndarray:
    if key not in raw:
        raise DeasError(f"RoboCasa observation lacks {key!r} (robot {ROBOT} expected); it has {sorted(raw)}")
    a = np.asarray(raw[key], dtype=np.float32).reshape(-1)
    if dim is not None and a.shape[0] != dim:
        raise DeasError(f"RoboCasa observation {key!r} has {a.shape[0]} values, expected {dim}")
    return a


def state_vector(raw: Mapping[str, np.ndarray], parts=STATE_PARTS) -> np.ndarray:
    missing = [key for _, key, _ in parts if key not in raw]
    if missing:
        raise DeasError(
            f"RoboCasa observation lacks {missing} (robot {ROBOT} expected); it has {sorted(raw)}"
        )
    return np.concatenate([_raw(raw, key) for _, key, _ in parts])


def to_groot(
    raw: Mapping[str, np.ndarray], task: str, cameras=CAMERAS, parts=STATE_PARTS, views=VIEWS
) -> dict[str, Any]:
    """A RoboCasa observation as GR00T N1.5's RoboCasa data config names it: ``(1, D)`` states,
    ``(1, H, W, 3)`` videos, the instruction."""
    out: dict[str, Any] = {f"state.{name}": _raw(raw, key)[None] for name, key, _ in parts}
    for cam in cameras:
        out[f"video.{views.get(cam, cam)}"] = _image(raw, cam)[None]
    out[GROOT_LANGUAGE] = [task]
    return out


def to_lerobot(
    raw: Mapping[str, np.ndarray], task: str, cameras=CAMERAS, parts=STATE_PARTS, views=VIEWS
) -> dict[str, Any]:
    """A RoboCasa observation under the recipe's LeRobot keys: ``observation.state``,
    ``observation.images.<view>``, ``task`` (what rollouts store and critics read)."""
    out: dict[str, Any] = {STATE_KEY: state_vector(raw, parts), TASK_KEY: task}
    for cam in cameras:
        out[IMAGE_PREFIX + views.get(cam, cam)] = _image(raw, cam)
    return out


def state_names(parts=STATE_PARTS) -> list[str]:
    return [f"{name}_{i}" for name, _, dim in parts for i in range(dim)]


def action_names() -> list[str]:
    return [f"{n}_{i}" for n, d in ACTION_PARTS for i in range(d)]


# ---- what a policy reads and emits ------------------------------------------------------------------
@dataclass(frozen=True)
class PolicyView:
    """How one policy sees the env: the observation it reads (:meth:`observation`, put under
    ``policy.*`` keys) and how its actions become the env's (:meth:`to_env`).

    ``kind``: ``gr00t`` (``state.<name>`` ``(1, d)`` arrays, ``video.<key>`` ``(1, H, W, 3)``),
    ``lerobot`` (``observation.state`` concatenated, images under their keys, ``task``) or ``env``
    (the recipe's own observation, env actions). ``action_slices``: for each env part in
    :data:`ACTION_PARTS` order, its ``(start, end)`` in the policy's action vector.
    ``thresholds``: env dim -> the policy value below which that switch is ``-1``.
    """

    kind: str
    states: tuple[tuple[str, str, int], ...] = ()
    videos: tuple[tuple[str, str], ...] = ()
    language_key: str = TASK_KEY
    action_dim: int = ACTION_DIM
    action_slices: tuple[tuple[int, int], ...] = ()
    thresholds: tuple[tuple[int, float], ...] = ()
    source: str = ""

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(cam for cam, _ in self.videos)

    def observation(
        self, raw: Mapping[str, np.ndarray], task: str, images: Mapping[str, np.ndarray] | None = None
    ) -> dict[str, Any]:
        """What the policy reads, under ``policy.*`` keys (empty for ``env``). ``images``: upright
        frames by camera already made (shared, not copied: episodes keep every observation)."""
        if self.kind == "env":
            return {}

        def image(cam: str) -> np.ndarray:
            return images[cam] if images is not None and cam in images else _image(raw, cam)

        out: dict[str, Any] = {}
        if self.kind == "gr00t":
            for name, key, dim in self.states:
                out[f"state.{name}"] = _raw(raw, key, dim)[None]
            for cam, key in self.videos:
                out[key] = image(cam)[None]
            out[self.language_key] = [task]
        else:
            out[STATE_KEY] = np.concatenate([_raw(raw, key, dim) for _, key, dim in self.states])
            for cam, key in self.videos:
                out[key] = image(cam)
            out[self.language_key] = task
        return {POLICY_PREFIX + k: v for k, v in out.items()}

    def to_env(self, chunks: Any) -> Any:
        """``(..., A_policy)`` actions (torch) -> ``(..., 12)`` env actions: parts reordered into
        :data:`ACTION_PARTS` order, the switches set to ``-1 / +1``. The one conversion point."""
        import torch

        if chunks.shape[-1] != self.action_dim:
            raise DeasError(
                f"the policy gave {chunks.shape[-1]}-dim actions, but its layout ({self.source}) has "
                f"{self.action_dim} dims"
            )
        if self.action_slices:
            chunks = torch.cat([chunks[..., s:e] for s, e in self.action_slices], dim=-1)
        out = chunks.clone()
        for dim, threshold in self.thresholds:
            out[..., dim] = torch.where(chunks[..., dim] < threshold, -1.0, 1.0).to(out.dtype)
        return out


ENV_VIEW = PolicyView(kind="env", source="the env's own action")


def _camera_for(name: str, where: str) -> str:
    by_view = {v: c for c, v in VIEWS.items()}
    if name in by_view:
        return by_view[name]
    if name in CAMERAS:
        return name
    raise DeasError(
        f"{where} names a camera view {name!r}; RoboCasa's are {list(CAMERAS)} (or {list(by_view)})"
    )


def _state_part(name: str, where: str, width: int | None = None) -> tuple[str, str, int]:
    if name not in RAW_STATE:
        raise DeasError(
            f"{where} names a state part {name!r} the recipe cannot read; known: {list(RAW_STATE)}"
        )
    key, dim = RAW_STATE[name]
    if width is not None and width != dim:
        raise DeasError(f"{where}: state part {name!r} has width {width}, but {key} has {dim} values")
    return name, key, dim


def _modality_keys(modality: Any, group: str) -> list[str]:
    if not modality or group not in modality:
        return []
    entry = modality[group]
    keys = getattr(entry, "modality_keys", None)
    if keys is None and isinstance(entry, Mapping):
        keys = entry.get("modality_keys")
    return list(keys or [])


def groot_view(policy: Any) -> PolicyView:
    """The view of a GR00T-style policy, from its modality config (GR00T N1.5's RoboCasa names
    without one). Its action parts are asked for in :data:`ACTION_PARTS` order (``action_keys=``)."""
    get = getattr(policy, "get_modality_config", None)
    modality = get() if callable(get) else None
    where = f"{type(policy).__name__}'s modality config"
    strip = lambda k, g: k[len(g) + 1 :] if k.startswith(g + ".") else k  # noqa: E731
    state_names_ = [strip(k, "state") for k in _modality_keys(modality, "state")]
    video_names = [strip(k, "video") for k in _modality_keys(modality, "video")]
    language = _modality_keys(modality, "language")
    states = tuple(_state_part(n, where) for n in state_names_) if state_names_ else tuple(STATE_PARTS)
    if video_names:
        videos = tuple((_camera_for(n, where), f"video.{n}") for n in video_names)
    else:
        videos = tuple((cam, f"video.{VIEWS[cam]}") for cam in CAMERAS)
    lang = language[0] if language else GROOT_LANGUAGE
    if not lang.startswith("annotation."):
        lang = f"annotation.{lang}"
    actions = [strip(k, "action") for k in _modality_keys(modality, "action")]
    if actions and sorted(actions) != sorted(n for n, _ in ACTION_PARTS):
        raise DeasError(
            f"{where} has action parts {actions}; RoboCasa's {ROBOT} GR00T parts are {[n for n, _ in ACTION_PARTS]}"
        )
    return PolicyView(
        kind="gr00t",
        states=states,
        videos=videos,
        language_key=lang,
        thresholds=tuple((d, 0.5) for d in BINARY_DIMS.values()),
        source=f"GR00T parts {[n for n, _ in ACTION_PARTS]}, switches in {{0, 1}}",
    )


def lerobot_view(modality: Mapping[str, Any], where: str) -> PolicyView:
    """The view of a LeRobot policy trained on a dataset whose ``meta/modality.json`` is ``modality``:
    ``observation.state`` and the actions in its column order, its image keys."""
    try:
        state = sorted(
            ((n, int(p["start"]), int(p["end"])) for n, p in modality["state"].items()), key=lambda x: x[1]
        )
        action = {n: (int(p["start"]), int(p["end"]), p.get("range")) for n, p in modality["action"].items()}
        video = {
            n: (p or {}).get("original_key") or f"{IMAGE_PREFIX}{n}" for n, p in modality["video"].items()
        }
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise DeasError(
            f"{where}: expected 'state' and 'action' parts with 'start' / 'end' and a 'video' group ({exc})"
        ) from exc
    pos = 0
    states = []
    for name, start, end in state:
        if start != pos:
            raise DeasError(
                f"{where}: state parts leave a gap or overlap at column {pos} ({name} starts at {start})"
            )
        states.append(_state_part(name, where, end - start))
        pos = end
    want = dict(ACTION_PARTS)
    if sorted(action) != sorted(want):
        raise DeasError(
            f"{where}: action parts are {sorted(action)}; RoboCasa's {ROBOT} parts are {list(want)}"
        )
    slices, thresholds = [], []
    for name, width in ACTION_PARTS:
        start, end, rng = action[name]
        if end - start != width:
            raise DeasError(f"{where}: action part {name!r} has width {end - start}, expected {width}")
        slices.append((start, end))
        if name in BINARY_DIMS:
            lo, hi = (float(rng[0]), float(rng[1])) if rng else (0.0, 1.0)
            thresholds.append((BINARY_DIMS[name], (lo + hi) / 2))
    order = [n for n, _ in sorted(action.items(), key=lambda kv: kv[1][0])]
    return PolicyView(
        kind="lerobot",
        states=tuple(states),
        videos=tuple((_camera_for(n, where), key) for n, key in video.items()),
        language_key=TASK_KEY,
        action_dim=max(e for _, e, _ in action.values()),
        action_slices=tuple(slices),
        thresholds=tuple(thresholds),
        source=f"{where}: actions {order}",
    )


def rollout_modality(cameras=CAMERAS) -> dict[str, Any]:
    """The ``meta/modality.json`` of the rollouts ``robocasa collect`` writes (env actions, switches in -1 / +1)."""
    state, pos = {}, 0
    for name, _, dim in STATE_PARTS:
        state[name] = {"original_key": STATE_KEY, "start": pos, "end": pos + dim}
        pos += dim
    action, pos = {}, 0
    for name, dim in ACTION_PARTS:
        action[name] = {"original_key": "action", "start": pos, "end": pos + dim}
        if name in BINARY_DIMS:
            action[name]["range"] = [-1, 1]
        pos += dim
    video = {VIEWS.get(c, c): {"original_key": IMAGE_PREFIX + VIEWS.get(c, c)} for c in cameras}
    return {
        "state": state,
        "action": action,
        "video": video,
        "annotation": {"human.task_description": {"original_key": TASK_KEY}},
    }


def _policy_obs(obs: Any, channels_first: bool = False) -> Any:
    """The ``policy.*`` entries of a recipe observation without their prefix (the whole
    observation when it has none: an ``env``-view policy reads the recipe's keys).
    ``channels_first``: ``observation.images.*`` ``(B, H, W, 3)`` uint8 become ``(B, 3, H, W)``
    float32 in ``[0, 1]``, what a LeRobot policy takes (as ``lerobot-eval`` feeds it)."""
    if not isinstance(obs, Mapping):
        return obs
    mine = {k[len(POLICY_PREFIX) :]: v for k, v in obs.items() if str(k).startswith(POLICY_PREFIX)}
    if not mine:
        return obs
    if channels_first:
        import torch

        for k, v in mine.items():
            if (
                k.startswith(IMAGE_PREFIX)
                and torch.is_tensor(v)
                and v.dtype == torch.uint8
                and v.shape[-1] == 3
            ):
                mine[k] = v.permute(*range(v.ndim - 3), v.ndim - 1, v.ndim - 3, v.ndim - 2).float() / 255.0
    return mine


def _plain(name: str) -> str:
    return name.split(".", 1)[1] if name.startswith("action.") else name


class _RoboCasaAdapter:
    """A policy's adapter seen in the recipe's vocabulary: it reads its ``policy.*`` observation,
    and every candidate it returns is already the env's action (:meth:`PolicyView.to_env`), so the
    base policy, DEAS, the H = 1 baseline and the rollouts all see one representation.

    The critic's state is the recipe's ``observation.state`` (what rollouts store), never the
    policy's own. A critic that records another action layout (``metadata["action_parts"]``) is
    refused: it was not trained on the env actions this recipe scores. (Built on
    :class:`~deas_vla.adapters.base.PolicyAdapter` as :data:`RoboCasaPolicyAdapter` when first
    used, so that importing this module does not import torch.)
    """

    def __init__(self, inner: Any, view: PolicyView) -> None:
        self.inner, self.view = inner, view
        self.action_dim = ACTION_DIM
        self.chunk_size = getattr(inner, "chunk_size", None)
        self.default_execute_steps = getattr(inner, "default_execute_steps", None)
        if view.kind == "gr00t":
            self.check_part_order()

    @property
    def name(self) -> str:
        return f"{self.inner.name} (RoboCasa, {self.view.kind} actions -> env)"

    def check_part_order(self) -> None:
        """The GR00T adapter concatenates parts in :data:`ACTION_PARTS` order (what ``to_env`` assumes)."""
        keys = [_plain(k) for k in (getattr(self.inner, "action_keys", None) or [])]
        want = [n for n, _ in ACTION_PARTS]
        if keys != want:
            raise DeasError(
                f"{self.inner.name} concatenates action parts as {keys}, but the RoboCasa env action is {want}"
            )

    def _convert(self, chunks: Any) -> Any:
        if self.view.kind == "gr00t":
            self.check_part_order()
        return self.view.to_env(chunks)

    def _obs(self, obs: Any) -> Any:
        return _policy_obs(obs, channels_first=self.view.kind == "lerobot")

    def sample_chunks(self, obs: Any, n: int, generator: Any = None) -> Any:
        return self._convert(self.inner.sample_chunks(self._obs(obs), n, generator))

    def sample_and_embed(self, obs: Any, n: int, generator: Any = None) -> Any:
        chunks, emb = self.inner.sample_and_embed(self._obs(obs), n, generator)
        return self._convert(chunks), emb

    def embed(self, obs: Any) -> Any:
        return self.inner.embed(self._obs(obs))

    def embedding_fingerprint(self) -> dict[str, Any] | None:
        return self.inner.embedding_fingerprint()

    def bind_critic(self, config: Any) -> None:
        record = (getattr(config, "metadata", None) or {}).get("action_parts")
        if record is not None:
            names = [_plain(str(p[0])) for p in record]
            if names != [n for n, _ in ACTION_PARTS]:
                raise DeasError(
                    f"the critic was trained on actions in the order {names} (critic config metadata action_parts), "
                    f"but the RoboCasa recipe scores env actions {[n for n, _ in ACTION_PARTS]}: train it on "
                    "`deas-vla robocasa collect` rollouts"
                )

    def state(self, obs: Any, key: str) -> Any:
        return super().state(obs, key)  # type: ignore[misc]

    def observe(self, obs: Any) -> None:
        self.inner.observe(self._obs(obs))

    def reset(self) -> None:
        self.inner.reset()


_ADAPTER_CLASS: list[type] = []


def _adapter_class() -> type:
    if not _ADAPTER_CLASS:
        from deas_vla.adapters.base import PolicyAdapter

        _ADAPTER_CLASS.append(
            type(PolicyAdapter)(
                "RoboCasaPolicyAdapter", (_RoboCasaAdapter, PolicyAdapter), {"__module__": __name__}
            )
        )
    return _ADAPTER_CLASS[0]


def __getattr__(name: str) -> Any:
    if name == "RoboCasaPolicyAdapter":
        return _adapter_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ---- the environment ---------------------------------------------------------------------------------
SUCCESS_CHECKS = ("step", "chunk")


@dataclass
class RoboCasaConfig:
    """A RoboCasa env for collection (seen objects / pretrain) or evaluation (unseen / target).

    ``scene``: a 0.2 evaluation scene ``(layout, style)`` (``None``: the protocol's scenes, see
    :func:`scene_protocol`). ``view``: what the policy reads, added under ``policy.*`` keys.
    ``success_check``: ``step`` (every step, the episode ends at success) or ``chunk`` (every
    ``check_every`` steps and at the horizon, OR-ed, the episode runs to the horizon).
    """

    task: str
    unseen_objects: bool = False
    scene: tuple[int, int] | None = None
    camera_size: int = CAMERA_SIZE
    max_steps: int | None = None
    control_freq: int = CONTROL_FREQ
    cameras: tuple[str, ...] = CAMERAS
    view: PolicyView = ENV_VIEW
    success_check: str = "step"
    check_every: int = 16

    def __post_init__(self) -> None:
        if self.success_check not in SUCCESS_CHECKS:
            raise DeasError(f"--success-check must be one of {SUCCESS_CHECKS}, got {self.success_check!r}")
        if self.check_every < 1:
            raise DeasError(f"success check interval must be >= 1, got {self.check_every}")
        missing = [c for c in self.view.cameras if c not in self.cameras]
        if missing:
            raise DeasError(
                f"the policy reads cameras {missing}, which the env does not render ({list(self.cameras)})"
            )


def robocasa_status(task: str = "PnPCounterToMicrowave") -> tuple[Any | None, str | None]:
    """``(robocasa module, None)`` when RoboCasa and its assets load, else ``(None, instructions)``."""
    try:
        robocasa = importlib.import_module("robocasa")
    except (ImportError, AssertionError) as exc:  # robocasa asserts its mujoco/numpy versions at import
        why = f"import robocasa failed: {type(exc).__name__}: {exc}".replace("\n", " ")
        return None, INSTALL.format(why=why, task=task)
    root = Path(robocasa.__path__[0]) / "models" / "assets"
    missing = [
        str(root / sub)
        for sub in ("textures", "fixtures", "objects/objaverse")
        if not (root / sub).is_dir() or not any((root / sub).iterdir())
    ]
    if missing:
        why = f"robocasa {getattr(robocasa, '__version__', '?')} is installed but its kitchen assets are missing: {missing}"
        return None, INSTALL.format(why=why, task=task)
    return robocasa, None


def robocasa_version() -> str:
    import robocasa

    return str(getattr(robocasa, "__version__", "1.0"))


class RoboCasaEnv:
    """A RoboCasa kitchen task behind the same interface as :class:`~deas_vla.recipes.robosuite_env.RobosuiteEnv`
    (``reset(seed)``, ``step(a) -> (obs, reward, success, done)``, ``features()``), so the demo's
    episode loop, rollout writer and evaluation run on it unchanged."""

    def __init__(self, config: RoboCasaConfig, env: Any = None, version: str = "1.0") -> None:
        """Create the task's kitchen with RoboCasa's ``create_env`` (scenes and objects from
        :func:`scene_protocol`), or wrap ``env``, an already made robosuite env with RoboCasa's
        observation keys (a ``PandaOmron`` robot), for ``version``."""
        self.config = config
        self.raw: dict[str, np.ndarray] = {}
        self.steps = 0
        self.task = ""
        if env is not None:
            self.version, self.env = version, env
            self.name = env_name(config.task, version)
            self._time_limit = int(config.max_steps or horizon(config.task, version))
            self.create_kwargs: dict[str, Any] = {}
            return
        os.environ.setdefault("MUJOCO_GL", "egl")  # RoboCasa always renders its cameras
        robocasa, instructions = robocasa_status(config.task)
        if robocasa is None:
            raise DeasError(instructions.splitlines()[0])
        from robocasa.utils.env_utils import create_env

        self.version = str(getattr(robocasa, "__version__", "1.0"))
        self.name = env_name(config.task, self.version)
        scenes = scene_protocol(self.version, config.unseen_objects)
        if config.scene is not None:
            chosen = [kw for s, kw in scenes if s == tuple(config.scene)]
            if not chosen:
                raise DeasError(
                    f"scene {tuple(config.scene)} is not one of this protocol's scenes "
                    f"{[s for s, _ in scenes]} (RoboCasa {self.version})"
                )
            scene_kwargs = chosen[0]
        elif len(scenes) == 1:
            scene_kwargs = scenes[0][1]
        else:
            raise DeasError(f"name one of the evaluation scenes {[s for s, _ in scenes]}")
        kwargs: dict[str, Any] = dict(
            robots=ROBOT,
            camera_names=list(config.cameras),
            camera_widths=config.camera_size,
            camera_heights=config.camera_size,
            **scene_kwargs,
        )
        self.create_kwargs = kwargs
        try:
            self.env = create_env(self.name, **kwargs)
        except Exception as exc:  # mujoco raises plain errors when it has no GL context
            if "gl" in str(exc).lower() or "render" in str(exc).lower():
                raise DeasError(
                    f"RoboCasa could not render its cameras ({exc}); set MUJOCO_GL=egl (or osmesa) on a headless machine"
                ) from exc
            raise
        self._time_limit = int(config.max_steps or horizon(config.task, self.version))

    @property
    def time_limit(self) -> int:
        return self._time_limit

    @property
    def action_dim(self) -> int:
        return ACTION_DIM

    def reset(self, seed: int) -> dict[str, Any]:
        np.random.seed(int(seed) % (2**32))
        if hasattr(self.env, "rng"):
            self.env.rng = np.random.default_rng(int(seed))  # RoboCasa draws scene and objects from it
        self.raw = self.env.reset()
        self.steps = 0
        ep_meta = getattr(self.env, "get_ep_meta", None)
        self.task = str(ep_meta().get("lang", "")) if callable(ep_meta) else ""
        return self.lerobot_obs()

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != ACTION_DIM:
            raise DeasError(f"RoboCasa {ROBOT} takes {ACTION_DIM}-dim actions, got {a.shape[0]}")
        self.raw, _, _, _ = self.env.step(a)
        self.steps += 1
        at_limit = self.steps >= self.time_limit
        now = bool(self.env._check_success())
        if self.config.success_check == "step":
            success, done = now, now or at_limit
        else:  # the DEAS evaluation's: at chunk boundaries only, run to the horizon
            success, done = now and (self.steps % self.config.check_every == 0 or at_limit), at_limit
        return self.lerobot_obs(), float(success), success, done

    def lerobot_obs(self) -> dict[str, Any]:
        obs = to_lerobot(self.raw, self.task, self.config.cameras)
        images = {cam: obs[IMAGE_PREFIX + VIEWS.get(cam, cam)] for cam in self.config.cameras}
        obs.update(self.config.view.observation(self.raw, self.task, images))
        return obs

    def groot_obs(self) -> dict[str, Any]:
        return to_groot(self.raw, self.task, self.config.cameras)

    def features(self) -> dict[str, dict]:
        return lerobot_features(self.config.cameras, self.config.camera_size)

    def close(self) -> None:
        self.env.close()


def lerobot_features(
    cameras=CAMERAS, size: int = CAMERA_SIZE, parts=STATE_PARTS, views=VIEWS
) -> dict[str, dict]:
    """LeRobot features of the rollouts the recipe writes."""
    feats: dict[str, dict] = {
        STATE_KEY: {"dtype": "float32", "shape": (sum(d for _, _, d in parts),), "names": state_names(parts)},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": action_names()},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    for cam in cameras:
        feats[IMAGE_PREFIX + views.get(cam, cam)] = {
            "dtype": "video",
            "shape": (size, size, 3),
            "names": ["height", "width", "channels"],
        }
    return feats


# ---- policies from the command line ---------------------------------------------------------------------
@dataclass
class LoadedPolicy:
    """A policy for the sampler plus the adapter options it needs.

    ``kind``: ``lerobot`` (a ``lerobot:`` checkpoint, ``path`` its folder), ``gr00t`` (a factory's
    GR00T-style policy) or ``callable`` (a factory's ``f(obs, n)``).
    """

    policy: Any
    adapter_kwargs: dict[str, Any] = field(default_factory=dict)
    groot_actions: bool = False
    kind: str = "callable"
    path: str | None = None


def _load_lerobot(path: str) -> tuple[Any, dict[str, Any]]:
    """A LeRobot checkpoint folder's policy and its saved pre/post processors."""
    from deas_vla.errors import require

    cfg_path = Path(path) / "config.json"
    if not cfg_path.is_file():
        raise DeasError(
            f"--policy lerobot:{path}: {cfg_path} not found (a LeRobot checkpoint folder is expected)"
        )
    factory = require("lerobot.policies.factory", "lerobot", "loading a LeRobot policy")
    kind = json.loads(cfg_path.read_text()).get("type")
    if not kind:
        raise DeasError(f"{cfg_path} has no 'type' (which LeRobot policy it is)")
    policy = factory.get_policy_class(kind).from_pretrained(path).eval()
    pre, post = factory.make_pre_post_processors(policy.config, pretrained_path=path)
    return policy, {"preprocessor": pre, "postprocessor": post}


def load_policy(spec: str) -> LoadedPolicy:
    """``lerobot:<checkpoint folder>`` (any LeRobot policy, with the processors saved beside it) or
    ``<module>:<function>`` (a factory returning a policy the sampler takes, e.g. a GR00T policy)."""
    if spec.startswith("lerobot:"):
        path = spec[len("lerobot:") :]
        policy, kwargs = _load_lerobot(path)
        return LoadedPolicy(policy, kwargs, kind="lerobot", path=path)
    if ":" not in spec:
        raise DeasError(f"--policy {spec!r}: expected lerobot:<checkpoint> or <module>:<function>")
    module, attr = spec.rsplit(":", 1)
    try:
        fn = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise DeasError(f"--policy {spec!r}: cannot import {attr} from {module} ({exc})") from exc
    policy = fn()
    from deas_vla.adapters.gr00t import is_gr00t_policy

    groot = is_gr00t_policy(policy)
    return LoadedPolicy(policy, {}, groot_actions=groot, kind="gr00t" if groot else "callable")


def find_modality(loaded: LoadedPolicy, given: str | None) -> tuple[dict[str, Any], str]:
    """The ``meta/modality.json`` of a ``lerobot:`` policy's training data: ``given`` (a file or a
    dataset folder), else beside the checkpoint, else under the dataset root its
    ``train_config.json`` names; refused when there is none."""
    candidates: list[Path] = []
    if given:
        p = Path(given)
        candidates = [p] if p.suffix == ".json" else [p / "meta" / "modality.json", p / "modality.json"]
    else:
        ckpt = Path(loaded.path or ".")
        candidates = [ckpt / "modality.json", ckpt / "meta" / "modality.json"]
        train = ckpt / "train_config.json"
        if train.is_file():
            try:
                root = (json.loads(train.read_text()).get("dataset") or {}).get("root")
            except (ValueError, AttributeError):
                root = None
            if root:
                candidates.append(Path(root) / "meta" / "modality.json")
    for c in candidates:
        if c.is_file():
            try:
                return json.loads(c.read_text()), str(c)
            except ValueError as exc:
                raise DeasError(f"--modality {c}: not JSON ({exc})") from exc
    if given:
        raise DeasError(
            f"--modality {given}: no modality.json there (looked at {[str(c) for c in candidates]})"
        )
    raise DeasError(
        f"--policy lerobot:{loaded.path}: no modality.json says the layout of the data it was trained on "
        "(observation.state columns, image keys, action column order); pass --modality "
        "<dataset>/meta/modality.json"
    )


def robocasa_adapter(loaded: LoadedPolicy, modality: str | None = None) -> Any:
    """``loaded`` in the recipe's vocabulary (module docstring): its view and its adapter, with
    GR00T's action parts requested in :data:`ACTION_PARTS` order."""
    from deas_vla.adapters.factory import as_adapter

    if loaded.kind == "lerobot":
        mod, where = find_modality(loaded, modality)
        view = lerobot_view(mod, where)
        inner = as_adapter(loaded.policy, **loaded.adapter_kwargs)
    elif loaded.kind == "gr00t":
        if modality:
            raise DeasError(
                "--modality is for lerobot: policies; a GR00T policy's layout is its modality config"
            )
        view = groot_view(loaded.policy)
        kwargs = {"action_keys": [f"action.{n}" for n, _ in ACTION_PARTS], **loaded.adapter_kwargs}
        inner = as_adapter(loaded.policy, **kwargs)
    else:
        if modality:
            raise DeasError(
                "--modality is for lerobot: policies; a <module>:<function> callable emits env actions"
            )
        view = ENV_VIEW
        inner = as_adapter(loaded.policy, **loaded.adapter_kwargs)
    return _adapter_class()(inner, view)


class AdapterChunkPolicy:
    """A policy as ``f(obs, n) -> (n, H, A)`` through its adapter, reseeded per episode: a
    :class:`LoadedPolicy` (its own actions) or an adapter (a :class:`RoboCasaPolicyAdapter`: env actions)."""

    def __init__(self, loaded: Any) -> None:
        import torch

        from deas_vla.adapters.base import PolicyAdapter
        from deas_vla.adapters.factory import as_adapter

        if isinstance(loaded, PolicyAdapter):
            self.adapter = loaded
        else:
            self.adapter = as_adapter(loaded.policy, **loaded.adapter_kwargs)
        self.generator = torch.Generator().manual_seed(0)

    def reseed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))
        self.adapter.reset()

    def __call__(self, obs: dict[str, Any], n: int = 1, generator: Any = None) -> np.ndarray:
        from deas_vla.recipes.robosuite_env import as_policy_batch

        return self.adapter.sample_chunks(as_policy_batch(obs), n, generator or self.generator)[0].numpy()


# ---- subcommands ---------------------------------------------------------------------------------------
def _status_or_exit(task: str) -> int:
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
        1, help="episode workers: processes (--executor local; collect runs in this one) or Ray actors"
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
    print(f"{'RoboCasa 0.2':<24} {'RoboCasa 1.0':<30} {'horizon 0.2':>11} {'horizon 1.0':>11}  note")
    for t in TASKS:
        note = ("paper" if t.v02 in PAPER_TASKS else "") + ("" if t.exact else " closest 1.0 task")
        print(f"{t.v02:<24} {t.v10:<30} {t.horizon_v02:>11} {t.horizon_v10:>11}  {note.strip()}")
    return 0


def _cmd_check(cfg: CheckConfig) -> int:
    find_task(cfg.task)
    if rc := _status_or_exit(cfg.task):
        return rc
    version = robocasa_version()
    print(
        f"robocasa {version}: task {cfg.task} -> env {env_name(cfg.task, version)}, horizon "
        f"{horizon(cfg.task, version)}\n  collection: {protocol_text(version, False)}\n"
        f"  evaluation: {protocol_text(version, True)}"
    )
    return 0


def _cmd_collect(cfg: CollectConfig) -> int:
    find_task(cfg.task)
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
    # --executor local collects in this process (one copy of the policy); Ray workers load their own
    workers = cfg.workers if cfg.executor == "ray" else 1
    source = episode_source(cfg, functools.partial(RoboCasaEnv, env.config), runner, workers=workers)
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
    find_task(cfg.task)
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
    objects; the methods are entries of :data:`deas_vla.recipes.evaluate.METHODS`, and all of them
    score and execute the env's actions (:class:`RoboCasaPolicyAdapter`). Each scene's episodes run
    through :func:`deas_vla.recipes.parallel.evaluate_all` (``--executor``, ``--workers``)."""
    import torch

    from deas_vla.recipes.evaluate import new_result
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


# ---- building the policy, critics and runners where the episodes run --------------------------------
_CACHE: dict[tuple, Any] = {}


def cached_adapter(spec: str, modality: str | None) -> Any:
    """:func:`robocasa_adapter` of ``spec``, loaded once per process (a GR00T checkpoint is big)."""
    key = ("policy", spec, modality)
    if key not in _CACHE:
        _CACHE[key] = robocasa_adapter(load_policy(spec), modality)
    return _CACHE[key]


def _critic(path: str) -> Any:
    from deas_vla import Critic

    key = ("critic", str(Path(path).resolve()))
    if key not in _CACHE:
        _CACHE[key] = Critic.from_pretrained(path)
    return _CACHE[key]


def _methods(cfg: EvaluateConfig) -> list[Any]:
    from deas_vla.recipes.evaluate import select_methods

    return select_methods(["base", "deas-greedy", "deas-softmax"] + (["iql-h1"] if cfg.critic_h1 else []))


def _check_every(cfg: EvaluateConfig) -> int:
    return int(cfg.execute_steps or _critic(cfg.critic).config.horizon)


def robocasa_workbench(arg: tuple[EvaluateConfig, tuple[int, int] | None]) -> Any:
    """What one evaluation worker runs with: the scene's env and a runner per method (top level, so
    a spawned process or a Ray actor can build it from the command line's config)."""
    from deas_vla.recipes.evaluate import MethodInputs, PolicyHandle, build_runners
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


class SpecRunner:
    """The collection policy as an episode runner (``reset(seed)``, ``runner(obs) -> (K, A)``) that
    pickles as its command-line spec and loads the policy where it runs (a Ray worker)."""

    def __init__(
        self, spec: str, modality: str | None, execute_steps: int | None, adapter: Any = None
    ) -> None:
        self.spec, self.modality, self.execute_steps = spec, modality, execute_steps
        self._runner = self._make(adapter) if adapter is not None else None

    def _make(self, adapter: Any) -> Any:
        from deas_vla.recipes.rollouts import ChunkPolicyRunner

        return ChunkPolicyRunner(AdapterChunkPolicy(adapter), execute_steps=self.execute_steps)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_runner": None}

    def _get(self) -> Any:
        if self._runner is None:
            self._runner = self._make(cached_adapter(self.spec, self.modality))
        return self._runner

    def reset(self, seed: int) -> None:
        self._get().reset(seed)

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        return self._get()(obs)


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
