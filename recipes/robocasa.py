"""The RoboCasa Kitchen evaluation recipe (the DEAS paper's VLA benchmark): ``deas-vla robocasa``.

What it knows (read from robocasa/robocasa, branches ``v0.2`` and ``main`` = 1.0):

- the 24 atomic tasks under their RoboCasa 0.2 names and the 1.0 names (1.0 renamed ``PnP*`` to
  ``PickPlace*`` and folded the door tasks into ``OpenCabinet`` / ``CloseCabinet``, without
  aliases), with each version's horizon (``dataset_registry.py``), and the paper's four tasks;
- ``robocasa.utils.env_utils.create_env(env_name, robots="PandaOmron", camera_names=[left, right,
  wrist], camera_widths/heights=128, seed, obj_instance_split, layout_and_style_ids)``, control at
  20 Hz, success from ``env._check_success()`` (rewards are always 0);
- the object split: 0.2 ``"A"`` (seen) / ``"B"`` (unseen), 1.0 ``"pretrain"`` / ``"target"``;
  rollouts are collected on seen objects, evaluation uses only unseen objects;
- the evaluation plan: 50 episodes over 5 scenes (0.2's ``create_eval_env`` layouts/styles
  (1,1) (2,2) (4,4) (6,9) (7,10)), for each of 3 seeds: 150 episodes.

Observations are mapped to a GR00T-style dict (``video.left_view`` / ``video.right_view`` /
``video.wrist_view``, ``state.end_effector_position_relative``, ``state.end_effector_rotation_relative``,
``state.gripper_qpos``, ``state.base_position``, ``state.base_rotation``,
``annotation.human.action.task_description``), as RoboCasa's own GR00T wrapper does, and to LeRobot
keys (``observation.state`` = those states concatenated, ``observation.images.<view>``, ``task``),
so either adapter can drive the env. Rollouts go to a LeRobot v3.0 dataset for ``train-critic``
(after ``deas-vla embed`` for image features); evaluation writes the same table and plots as the demo.

RoboCasa is not on PyPI and its kitchen assets (~10 GB) come from its own script; without them
every subcommand except ``tasks`` prints the installation steps and exits with status 2.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deas_vla.config import Command, option
from deas_vla.errors import DeasError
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
#: GR00T action parts, in the order of the 12-dim PandaOmron env action
ACTION_PARTS = (
    ("end_effector_position", 3),
    ("end_effector_rotation", 3),
    ("gripper_close", 1),
    ("base_motion", 4),
    ("control_mode", 1),
)
ACTION_DIM = 12
EVAL_SCENES = ((1, 1), (2, 2), (4, 4), (6, 9), (7, 10))
PAPER_TASKS = ("CoffeeSetupMug", "PnPCounterToMicrowave", "PnPMicrowaveToCounter", "TurnOffStove")
CONTROL_FREQ = 20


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


def env_name(name: str, version: str) -> str:
    """The env class name of task ``name`` in RoboCasa ``version`` (``"0.2"`` or ``"1.0"``)."""
    t = find_task(name)
    if version.startswith("0."):
        if name == t.v10 and name != t.v02 and sum(x.v10 == name for x in TASKS) > 1:
            raise DeasError(
                f"{name!r} is a RoboCasa 1.0 task with several 0.2 counterparts; name the 0.2 task"
            )
        return t.v02
    return t.v10


def horizon(name: str, version: str) -> int:
    t = find_task(name)
    return t.horizon_v02 if version.startswith("0.") else t.horizon_v10


def object_split(version: str, unseen: bool) -> str:
    """RoboCasa's ``obj_instance_split`` for seen (collection) or unseen (evaluation) objects."""
    if version.startswith("0."):
        return "B" if unseen else "A"
    return "target" if unseen else "pretrain"


@dataclass(frozen=True)
class Trial:
    """One evaluation episode: its scene ``(layout, style)``, its seed and which seed group it is in."""

    scene: tuple[int, int]
    seed: int
    group: int


def eval_plan(
    episodes: int = 50, num_seeds: int = 3, scenes=EVAL_SCENES, base_seed: int = 2_000_000
) -> list[Trial]:
    """``episodes`` trials per seed group spread evenly over ``scenes``, for ``num_seeds`` groups
    (the paper: 50 x 3 = 150). Seeds are disjoint from collection seeds (which start at 0)."""
    if episodes < 1 or num_seeds < 1 or not scenes:
        raise DeasError(
            f"evaluation plan needs episodes >= 1, seeds >= 1 and scenes, got {episodes}, {num_seeds}"
        )
    return [
        Trial(scene=tuple(scenes[i % len(scenes)]), seed=base_seed + 100_000 * g + i, group=g)
        for g in range(num_seeds)
        for i in range(episodes)
    ]


def collection_plan(episodes: int, base_seed: int = 0) -> list[int]:
    return [base_seed + i for i in range(episodes)]


# ---- observation mapping (pure, tested on robosuite) ------------------------------------------------
def _image(raw: dict[str, np.ndarray], cam: str) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(raw[f"{cam}_image"], dtype=np.uint8)[::-1])


def state_vector(raw: dict[str, np.ndarray], parts=STATE_PARTS) -> np.ndarray:
    missing = [key for _, key, _ in parts if key not in raw]
    if missing:
        raise DeasError(
            f"RoboCasa observation lacks {missing} (robot {ROBOT} expected); it has {sorted(raw)}"
        )
    return np.concatenate([np.asarray(raw[key], dtype=np.float32).reshape(-1) for _, key, _ in parts])


def to_groot(
    raw: dict[str, np.ndarray], task: str, cameras=CAMERAS, parts=STATE_PARTS, views=VIEWS
) -> dict[str, Any]:
    """A RoboCasa observation as GR00T takes it: ``(1, D)`` states, ``(1, H, W, 3)`` videos, the instruction."""
    out: dict[str, Any] = {
        f"state.{name}": np.asarray(raw[key], dtype=np.float32).reshape(1, -1) for name, key, _ in parts
    }
    for cam in cameras:
        out[f"video.{views.get(cam, cam)}"] = _image(raw, cam)[None]
    out["annotation.human.action.task_description"] = [task]
    return out


def to_lerobot(
    raw: dict[str, np.ndarray], task: str, cameras=CAMERAS, parts=STATE_PARTS, views=VIEWS
) -> dict[str, Any]:
    """A RoboCasa observation under LeRobot keys: ``observation.state``, ``observation.images.<view>``, ``task``."""
    out: dict[str, Any] = {STATE_KEY: state_vector(raw, parts), TASK_KEY: task}
    for cam in cameras:
        out[IMAGE_PREFIX + views.get(cam, cam)] = _image(raw, cam)
    return out


def groot_action_to_env(chunk: np.ndarray) -> np.ndarray:
    """``(..., 12)`` actions in GR00T's RoboCasa convention (gripper_close and control_mode in
    ``{0, 1}``) to the env's (``-1`` / ``+1``), as RoboCasa's ``unmap_action`` does."""
    a = np.array(chunk, dtype=np.float32, copy=True)
    if a.shape[-1] != ACTION_DIM:
        raise DeasError(f"RoboCasa {ROBOT} actions have {ACTION_DIM} dims, got shape {a.shape}")
    for i in (6, 11):
        a[..., i] = np.where(a[..., i] < 0.5, -1.0, 1.0)
    return a


def state_names(parts=STATE_PARTS) -> list[str]:
    return [f"{name}_{i}" for name, _, dim in parts for i in range(dim)]


# ---- the environment ---------------------------------------------------------------------------------
@dataclass
class RoboCasaConfig:
    """A RoboCasa env for collection (seen objects) or evaluation (unseen objects, one scene).

    ``groot_keys`` adds the GR00T-style view (``video.*``, ``state.*``, the instruction) to every
    observation, for GR00T-style policies; datasets keep only the LeRobot keys.
    """

    task: str
    unseen_objects: bool = False
    scene: tuple[int, int] | None = None
    camera_size: int = 128
    max_steps: int | None = None
    control_freq: int = CONTROL_FREQ
    cameras: tuple[str, ...] = CAMERAS
    groot_keys: bool = False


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


class RoboCasaEnv:
    """A RoboCasa kitchen task behind the same interface as :class:`~deas_vla.recipes.robosuite_env.RobosuiteEnv`
    (``reset(seed)``, ``step(a) -> (obs, reward, success, done)``, ``features()``), so the demo's
    episode loop, rollout writer and evaluation run on it unchanged."""

    def __init__(self, config: RoboCasaConfig, env: Any = None, version: str = "1.0") -> None:
        """Create the task's kitchen with RoboCasa's ``create_env``, or wrap ``env``, an already made
        robosuite env with RoboCasa's observation keys (a ``PandaOmron`` robot), for ``version``."""
        self.config = config
        if env is not None:
            self.version, self.env = version, env
            self.name = env_name(config.task, version)
            self._time_limit = int(config.max_steps or horizon(config.task, version))
            self.raw, self.steps, self.task = {}, 0, ""
            return
        os.environ.setdefault("MUJOCO_GL", "egl")  # RoboCasa always renders its cameras
        robocasa, instructions = robocasa_status(config.task)
        if robocasa is None:
            raise DeasError(instructions.splitlines()[0])
        from robocasa.utils.env_utils import create_env

        self.version = str(getattr(robocasa, "__version__", "1.0"))
        self.name = env_name(config.task, self.version)
        kwargs: dict[str, Any] = dict(
            robots=ROBOT,
            camera_names=list(config.cameras),
            camera_widths=config.camera_size,
            camera_heights=config.camera_size,
            obj_instance_split=object_split(self.version, config.unseen_objects),
        )
        if config.scene is not None:
            kwargs["layout_and_style_ids"] = [tuple(config.scene)]
        try:
            self.env = create_env(self.name, **kwargs)
        except Exception as exc:  # mujoco raises plain errors when it has no GL context
            if "gl" in str(exc).lower() or "render" in str(exc).lower():
                raise DeasError(
                    f"RoboCasa could not render its cameras ({exc}); set MUJOCO_GL=egl (or osmesa) on a headless machine"
                ) from exc
            raise
        self._time_limit = int(config.max_steps or horizon(config.task, self.version))
        self.raw: dict[str, np.ndarray] = {}
        self.steps = 0
        self.task = ""

    @property
    def time_limit(self) -> int:
        return self._time_limit

    @property
    def action_dim(self) -> int:
        return ACTION_DIM

    def reset(self, seed: int) -> dict[str, Any]:
        np.random.seed(int(seed) % (2**32))
        if hasattr(self.env, "rng"):
            self.env.rng = np.random.default_rng(int(seed))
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
        success = bool(self.env._check_success())
        return self.lerobot_obs(), float(success), success, success or self.steps >= self.time_limit

    def lerobot_obs(self) -> dict[str, Any]:
        obs = to_lerobot(self.raw, self.task, self.config.cameras)
        if self.config.groot_keys:
            obs.update(to_groot(self.raw, self.task, self.config.cameras))
        return obs

    def groot_obs(self) -> dict[str, Any]:
        return to_groot(self.raw, self.task, self.config.cameras)

    def features(self) -> dict[str, dict]:
        return lerobot_features(self.config.cameras, self.config.camera_size)

    def close(self) -> None:
        self.env.close()


def lerobot_features(cameras=CAMERAS, size: int = 128, parts=STATE_PARTS, views=VIEWS) -> dict[str, dict]:
    """LeRobot features of the rollouts the recipe writes."""
    feats: dict[str, dict] = {
        STATE_KEY: {"dtype": "float32", "shape": (sum(d for _, _, d in parts),), "names": state_names(parts)},
        "action": {
            "dtype": "float32",
            "shape": (ACTION_DIM,),
            "names": [f"{n}_{i}" for n, d in ACTION_PARTS for i in range(d)],
        },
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
    """A policy for the sampler plus the adapter options it needs, and a base runner for it."""

    policy: Any
    adapter_kwargs: dict[str, Any] = field(default_factory=dict)
    groot_actions: bool = False


def load_policy(spec: str) -> LoadedPolicy:
    """``lerobot:<checkpoint folder>`` (any LeRobot policy, with the processors saved beside it) or
    ``<module>:<function>`` (a factory returning a policy the sampler takes, e.g. a GR00T policy)."""
    if spec.startswith("lerobot:"):
        from deas_vla.errors import require

        path = spec[len("lerobot:") :]
        cfg_path = Path(path) / "config.json"
        if not cfg_path.is_file():
            raise DeasError(
                f"--policy {spec}: {cfg_path} not found (a LeRobot checkpoint folder is expected)"
            )
        factory = require("lerobot.policies.factory", "lerobot", "loading a LeRobot policy")
        kind = json.loads(cfg_path.read_text()).get("type")
        if not kind:
            raise DeasError(f"{cfg_path} has no 'type' (which LeRobot policy it is)")
        policy = factory.get_policy_class(kind).from_pretrained(path).eval()
        pre, post = factory.make_pre_post_processors(policy.config, pretrained_path=path)
        return LoadedPolicy(policy, {"preprocessor": pre, "postprocessor": post})
    if ":" not in spec:
        raise DeasError(f"--policy {spec!r}: expected lerobot:<checkpoint> or <module>:<function>")
    module, attr = spec.rsplit(":", 1)
    try:
        fn = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise DeasError(f"--policy {spec!r}: cannot import {attr} from {module} ({exc})") from exc
    policy = fn()
    return LoadedPolicy(policy, {}, groot_actions=callable(getattr(policy, "get_action", None)))


class AdapterChunkPolicy:
    """Any sampler-compatible policy as ``f(obs, n) -> (n, H, A)`` through its adapter, reseeded per episode."""

    def __init__(self, loaded: LoadedPolicy) -> None:
        import torch

        from deas_vla.adapters.factory import as_adapter

        self.adapter = as_adapter(loaded.policy, **loaded.adapter_kwargs)
        self.groot = loaded.groot_actions
        self.generator = torch.Generator().manual_seed(0)

    def reseed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))
        self.adapter.reset()

    def __call__(self, obs: dict[str, Any], n: int = 1, generator: Any = None) -> np.ndarray:
        from deas_vla.recipes.robosuite_env import as_policy_batch

        chunks = self.adapter.sample_chunks(as_policy_batch(obs), n, generator or self.generator)[0].numpy()
        return groot_action_to_env(chunks) if self.groot else chunks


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
class RobocasaEnvOptions:
    """Settings shared by ``collect`` and ``evaluate``."""

    task: str = option(
        "", help="atomic task, RoboCasa 0.2 or 1.0 name (see `deas-vla robocasa tasks`)", required=True
    )
    policy: str = option("", help="lerobot:<checkpoint> or <module>:<factory>", required=True)
    output: str = option("", help="output folder", required=True)
    camera_size: int = option(128, help="camera height and width")
    max_steps: int | None = option(None, help="episode time limit (default: the task's horizon)")
    execute_steps: int | None = option(None, help="actions executed per chunk (default: all / H)")
    progress: bool = option(True, help="progress bars")


@dataclass
class CollectConfig(RobocasaEnvOptions):
    """``deas-vla robocasa collect``: roll a policy out on seen objects into a LeRobot dataset (resumed if it exists)."""

    episodes: int = option(300, help="rollouts (300, as in the paper)")


@dataclass
class EvaluateConfig(RobocasaEnvOptions):
    """``deas-vla robocasa evaluate``: base vs DEAS best-of-N on unseen objects, 5 scenes x 3 seeds."""

    critic: str = option("", help="critic folder from train-critic", required=True)
    critic_h1: str | None = option(None, help="optional H=1 critic for the IQL-style baseline")
    episodes: int = option(50, help="episodes per seed group")
    seeds: int = option(3, help="seed groups")
    n: int = option(10, help="candidates per decision")
    temperature: float = option(1.0, help="softmax temperature")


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
    import robocasa

    version = str(getattr(robocasa, "__version__", "?"))
    print(
        f"robocasa {version}: task {cfg.task} -> env {env_name(cfg.task, version)}, horizon "
        f"{horizon(cfg.task, version)}, collection objects '{object_split(version, False)}', "
        f"evaluation objects '{object_split(version, True)}'"
    )
    return 0


def _cmd_collect(cfg: CollectConfig) -> int:
    find_task(cfg.task)
    if rc := _status_or_exit(cfg.task):
        return rc
    from deas_vla.recipes.rollouts import ChunkPolicyRunner, collect

    env = RoboCasaEnv(
        RoboCasaConfig(
            task=cfg.task, unseen_objects=False, camera_size=cfg.camera_size, max_steps=cfg.max_steps
        )
    )
    policy = AdapterChunkPolicy(load_policy(cfg.policy))
    res = collect(
        env,
        ChunkPolicyRunner(policy, execute_steps=cfg.execute_steps),
        cfg.output,
        cfg.episodes,
        split="collect",
        policy_name=cfg.policy,
        repo_id=f"deas-vla/robocasa-{cfg.task}",
        progress=cfg.progress,
        episode_seeds=collection_plan(cfg.episodes),
    )
    print(f"{res.num_episodes} episodes in {res.root} (success rate {res.success_rate:.1%})")
    return 0


def _cmd_evaluate(cfg: EvaluateConfig) -> int:
    find_task(cfg.task)
    if rc := _status_or_exit(cfg.task):
        return rc
    return evaluate_robocasa(cfg)


def evaluate_robocasa(cfg: EvaluateConfig) -> int:
    """Base vs DEAS (greedy, softmax) [vs an H=1 critic] on unseen objects over the evaluation plan;
    the methods are entries of :data:`deas_vla.recipes.evaluate.METHODS`."""
    from deas_vla import Critic
    from deas_vla.recipes.evaluate import (
        MethodInputs,
        PolicyHandle,
        build_runners,
        decision_stats,
        evaluate_method,
        new_result,
        select_methods,
    )
    from deas_vla.recipes.report import format_table, write_report

    loaded = load_policy(cfg.policy)
    policy = PolicyHandle(
        chunk=AdapterChunkPolicy(loaded),
        sampler_policy=loaded.policy,
        adapter_kwargs=loaded.adapter_kwargs,
        postprocess=groot_action_to_env if loaded.groot_actions else None,
    )
    critics = {"deas": Critic.from_pretrained(cfg.critic)}
    names = ["base", "deas-greedy", "deas-softmax"]
    if cfg.critic_h1:
        critics["h1"] = Critic.from_pretrained(cfg.critic_h1)
        names.append("iql-h1")
    methods = select_methods(names)
    inputs = MethodInputs(
        policies={"base": policy},
        critics=critics,
        n=cfg.n,
        temperature=cfg.temperature,
        execute_steps=cfg.execute_steps,
        encoder_for=_encoder_for,
    )
    runners = build_runners(methods, inputs)
    plan = eval_plan(cfg.episodes, cfg.seeds)
    results = {m.name: new_result(m, cfg.n) for m in methods}
    for scene in sorted({t.scene for t in plan}):
        env = RoboCasaEnv(
            RoboCasaConfig(
                task=cfg.task,
                unseen_objects=True,
                scene=scene,
                camera_size=cfg.camera_size,
                max_steps=cfg.max_steps,
            )
        )
        trial_seeds = [t.seed for t in plan if t.scene == scene]
        for name, runner in runners.items():
            r, _ = evaluate_method(env, runner, f"{name} scene {scene}", trial_seeds, progress=cfg.progress)
            results[name].seeds += r.seeds
            results[name].successes += r.successes
            results[name].lengths += r.lengths
            results[name].seconds += r.seconds
        env.close()
    for name, runner in runners.items():
        decision_stats(results[name], getattr(runner, "decisions", []))
    ordered = list(results.values())
    meta = {
        "title": f"RoboCasa {cfg.task}: base vs value-guided sampling",
        "policy": cfg.policy,
        "critic": cfg.critic,
        "methods": "; ".join(f"{m.name} ({m.cost(cfg.n)}x): {m.description}" for m in methods),
        "evaluation": f"{len(plan)} episodes: {cfg.episodes} per seed group x {cfg.seeds} groups over scenes "
        f"{list(EVAL_SCENES)}, unseen objects",
        "selection": f"N={cfg.n}, softmax temperature {cfg.temperature}",
    }
    paths = write_report(cfg.output, ordered, meta)
    print(format_table(ordered, title=meta["title"]))
    print(f"report: {paths['report']}")
    return 0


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
        help="roll a policy out on seen objects into a LeRobot dataset",
    ),
    Command(
        "robocasa evaluate",
        EvaluateConfig,
        _cmd_evaluate,
        help="base vs DEAS best-of-N on unseen objects, 5 scenes x 3 seeds",
    ),
]
