"""The RoboCasa kitchen as an env with the robosuite env's interface (:class:`RoboCasaEnv`, from a
:class:`RoboCasaConfig`), the check that RoboCasa and its assets are installed
(:func:`robocasa_status`, else the installation steps) and the LeRobot features of its rollouts."""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deas_vla.errors import DeasError
from deas_vla.recipes.robocasa.protocol import env_name, horizon, scene_protocol
from deas_vla.recipes.robocasa.views import (
    ACTION_DIM,
    CAMERAS,
    ENV_VIEW,
    ROBOT,
    STATE_PARTS,
    VIEWS,
    PolicyView,
    action_names,
    state_names,
    to_groot,
    to_lerobot,
)
from deas_vla.recipes.robosuite_env import IMAGE_PREFIX, STATE_KEY

CONTROL_FREQ = 20
CAMERA_SIZE = 256
SUCCESS_CHECKS = ("step", "chunk")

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
    """The installed ``robocasa.__version__`` (``"unknown"`` without one: no horizon table fits it)."""
    import robocasa

    return str(getattr(robocasa, "__version__", "unknown"))


class RoboCasaEnv:
    """A RoboCasa kitchen task behind the same interface as :class:`~deas_vla.recipes.robosuite_env.RobosuiteEnv`
    (``reset(seed)``, ``step(a) -> (obs, reward, success, done)``, ``features()``), so the demo's
    episode loop, rollout writer and evaluation run on it unchanged."""

    def __init__(self, config: RoboCasaConfig, env: Any = None, version: str = "1.0.1") -> None:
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

        self.version = robocasa_version()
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

    def step(self, action: np.ndarray, observe: bool = True) -> tuple[dict[str, Any], float, bool, bool]:
        """One ``(12,)`` action; ``(obs, reward, success, done)``. ``observe`` is :func:`run_episode`'s
        hint that nobody reads this step's images: unlike the robosuite demo env, this env renders its
        cameras on every step all the same (its sensors are not deferred)."""
        del observe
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
