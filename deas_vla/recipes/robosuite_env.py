"""Headless robosuite tasks for the demo, with the observation mapping every recipe shares.

The env is created once (``robosuite.make`` with no renderer, no offscreen renderer and no camera
observations unless cameras are asked for, ``hard_reset=False``) and reset per episode with an
explicit seed: robosuite 1.5 draws object placements and the robot's initial joint noise from
NumPy's global generator, so ``reset(seed)`` seeds it right before ``env.reset()``; the model
itself (e.g. the cubes' sizes, also random) is built under a fixed seed. The same seed gives the
same episode in every process.

Observations come back in two vocabularies:

- LeRobot keys (:meth:`RobosuiteEnv.lerobot_obs`): ``observation.state`` is the robot's
  proprioception (end-effector position, end-effector quaternion, gripper joint positions),
  ``observation.environment_state`` is robosuite's ``object-state`` vector, and
  ``observation.images.<camera>`` are ``(H, W, 3)`` uint8 frames when cameras are on.
- a GR00T-style dict (:func:`groot_obs`): ``state.<name>`` arrays of shape ``(1, D)``,
  ``video.<camera>`` of shape ``(1, H, W, 3)`` and ``annotation.human.action.task_description``.

The episode loop lives in :func:`run_episode`: a chunk policy is asked for a chunk at a decision
step and its actions are executed in order; an episode ends at success (terminal) or at the time
limit (not terminal). When the frames are not recorded (evaluation), cameras render only on the
steps whose observation the policy reads next: ``step(action, observe=False)`` skips the render,
which on a CPU machine's software EGL is almost all of a pixel episode's time.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from deas_vla.errors import DeasError, require

STATE_KEY = "observation.state"
ENV_STATE_KEY = "observation.environment_state"
IMAGE_PREFIX = "observation.images."
TASK_KEY = "task"
MAKE_SEED = 0

#: robot proprioception that makes up ``observation.state``, in order
PROPRIO_PARTS = (
    ("eef_pos", "robot0_eef_pos", 3),
    ("eef_quat", "robot0_eef_quat", 4),
    ("gripper_qpos", "robot0_gripper_qpos", 2),
)


@dataclass(frozen=True)
class TaskSpec:
    """One robosuite task: its env name, the instruction, the time limit and ``make`` keywords."""

    name: str
    env_name: str
    description: str
    max_steps: int
    make_kwargs: dict[str, Any] = field(default_factory=dict)


TASKS: dict[str, TaskSpec] = {
    "Lift": TaskSpec("Lift", "Lift", "lift the red cube", max_steps=100),
    "Stack": TaskSpec("Stack", "Stack", "stack the red cube on the green cube", max_steps=200),
    "PickPlaceCan": TaskSpec("PickPlaceCan", "PickPlaceCan", "put the can into its bin", max_steps=300),
}


def task_spec(name: str) -> TaskSpec:
    """The :class:`TaskSpec` of ``name``; unknown names list the valid ones."""
    if name not in TASKS:
        raise DeasError(f"unknown robosuite task {name!r}; valid tasks: {', '.join(TASKS)}")
    return TASKS[name]


@dataclass
class EnvConfig:
    """How to build a :class:`RobosuiteEnv`.

    ``cameras`` lists robosuite camera names (e.g. ``("agentview",)``); any camera needs an
    offscreen OpenGL context, so set ``MUJOCO_GL=egl`` (or ``osmesa``) on a headless machine.
    """

    task: str = "Lift"
    robot: str = "Panda"
    max_steps: int | None = None
    cameras: tuple[str, ...] = ()
    camera_size: int = 128
    control_freq: int = 20

    @property
    def spec(self) -> TaskSpec:
        return task_spec(self.task)

    @property
    def time_limit(self) -> int:
        return int(self.max_steps or self.spec.max_steps)


class RobosuiteEnv:
    """A robosuite task behind a small, seedable, headless interface.

    ``reset(seed)`` and ``step(action)`` return LeRobot-keyed observations (see the module
    docstring); ``raw`` holds robosuite's own observation dict of the current step.
    """

    def __init__(self, config: EnvConfig | None = None) -> None:
        self.config = config or EnvConfig()
        spec = self.config.spec
        cams = tuple(self.config.cameras)
        if cams:
            os.environ.setdefault("MUJOCO_GL", "egl")
        suite = require("robosuite", "sim", "the robosuite recipes")
        kwargs: dict[str, Any] = dict(
            robots=self.config.robot,
            has_renderer=False,
            has_offscreen_renderer=bool(cams),
            use_camera_obs=bool(cams),
            use_object_obs=True,
            reward_shaping=False,
            control_freq=self.config.control_freq,
            horizon=self.config.time_limit + 1,
            ignore_done=True,
            hard_reset=False,
            **spec.make_kwargs,
        )
        if cams:
            kwargs.update(
                camera_names=list(cams),
                camera_heights=self.config.camera_size,
                camera_widths=self.config.camera_size,
            )
        # robosuite draws some model properties (the cubes' sizes) from NumPy's global generator
        # when it builds the model, once per process with hard_reset=False: fix them, so that a
        # seed gives the same episode in every process
        outer = np.random.get_state()
        np.random.seed(MAKE_SEED)
        try:
            self.env = suite.make(spec.env_name, **kwargs)
        except Exception as exc:  # robosuite raises bare exceptions for GL failures
            if cams:
                raise DeasError(
                    f"robosuite could not create an offscreen renderer for cameras {list(cams)} ({exc}); "
                    f"set MUJOCO_GL=egl (GPU or software EGL) or MUJOCO_GL=osmesa, currently "
                    f"MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}"
                ) from exc
            raise
        finally:
            np.random.set_state(outer)
        low, high = self.env.action_spec
        self.action_low = np.asarray(low, dtype=np.float32)
        self.action_high = np.asarray(high, dtype=np.float32)
        self.raw: dict[str, np.ndarray] = {}
        self.steps = 0
        self._observe = True  # cameras render on this step (and ``raw`` holds their images)
        if cams:
            self._defer_renders()

    def _defer_renders(self) -> None:
        """Wrap each camera's robosuite sensor so that it renders only while ``self._observe`` is
        set; otherwise it returns a black frame, which :meth:`lerobot_obs` never hands out.

        The sensor keeps its place in robosuite's observable (sampling times, caches), so an
        observed step's image is the one robosuite would have rendered anyway."""
        from robosuite.utils.observables import sensor

        size = self.config.camera_size
        for cam in self.config.cameras:
            name = f"{cam}_image"
            render = self.env._observables[name]._sensor  # robosuite has no public getter for it
            blank = np.zeros((size, size, 3), dtype=np.uint8)

            @sensor(modality=render.__modality__)
            def deferred(obs_cache: dict, render: Callable = render, blank: np.ndarray = blank) -> np.ndarray:
                return render(obs_cache) if self._observe else blank

            self.env.modify_observable(name, "sensor", deferred)

    @property
    def task(self) -> str:
        return self.config.spec.description

    @property
    def action_dim(self) -> int:
        return int(self.action_low.shape[0])

    @property
    def time_limit(self) -> int:
        return self.config.time_limit

    def reset(self, seed: int) -> dict[str, Any]:
        """Start an episode whose scene is fixed by ``seed``; returns the LeRobot observation."""
        np.random.seed(int(seed) % (2**32))
        self._observe = True
        self.raw = self.env.reset()
        self.steps = 0
        return self.lerobot_obs()

    def step(self, action: np.ndarray, observe: bool = True) -> tuple[dict[str, Any], float, bool, bool]:
        """Apply one ``(A,)`` action. Returns ``(obs, reward, success, done)``.

        ``reward`` is 1.0 on success and 0.0 otherwise; ``done`` is true at success or when
        the time limit is reached. ``observe=False``: nobody reads this step's camera images, so
        they are not rendered and ``obs`` has no ``observation.images.*`` keys (state keys stay).
        """
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), self.action_low, self.action_high)
        if a.shape[0] != self.action_dim:
            raise DeasError(f"action has {a.shape[0]} dims, {self.config.task} expects {self.action_dim}")
        self._observe = bool(observe)
        self.raw, _, _, _ = self.env.step(a)
        if not observe:  # the sensors returned black frames: keep them out of ``raw``
            for cam in self.config.cameras:
                self.raw.pop(f"{cam}_image", None)
        self.steps += 1
        success = self.success()
        done = success or self.steps >= self.time_limit
        return self.lerobot_obs(), float(success), success, done

    def success(self) -> bool:
        return bool(self.env._check_success())

    @property
    def _cameras(self) -> tuple[str, ...]:
        """The cameras whose images the current ``raw`` holds (none after an unobserved step)."""
        return tuple(self.config.cameras) if self._observe else ()

    def lerobot_obs(self) -> dict[str, Any]:
        """The current observation under LeRobot keys (unbatched numpy arrays) plus ``task``."""
        return lerobot_obs(self.raw, self._cameras, self.task)

    def groot_obs(self) -> dict[str, Any]:
        return groot_obs(self.raw, self._cameras, self.task)

    def features(self) -> dict[str, dict]:
        """LeRobot dataset features of what :func:`run_episode` records for this task."""
        obs = self.lerobot_obs() if self.raw else self.reset(0)
        feats: dict[str, dict] = {
            STATE_KEY: {"dtype": "float32", "shape": (obs[STATE_KEY].shape[0],), "names": state_names()},
            ENV_STATE_KEY: {"dtype": "float32", "shape": (obs[ENV_STATE_KEY].shape[0],), "names": None},
            "action": {"dtype": "float32", "shape": (self.action_dim,), "names": None},
            "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
            "next.success": {"dtype": "bool", "shape": (1,), "names": None},
            "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        }
        for cam in self.config.cameras:
            s = self.config.camera_size
            feats[IMAGE_PREFIX + cam] = {
                "dtype": "video",
                "shape": (s, s, 3),
                "names": ["height", "width", "channels"],
            }
        return feats

    def get_state(self) -> np.ndarray:
        """The flattened MuJoCo state, to come back to with :meth:`set_state`."""
        return np.asarray(self.env.sim.get_state().flatten(), dtype=np.float64)

    def set_state(self, state: np.ndarray, steps: int) -> dict[str, Any]:
        self.env.sim.set_state_from_flattened(state)
        self.env.sim.forward()
        self._observe = True
        self.raw = self.env._get_observations(force_update=True)
        self.steps = steps
        return self.lerobot_obs()

    def close(self) -> None:
        self.env.close()


def state_names() -> list[str]:
    names: list[str] = []
    for part, _, dim in PROPRIO_PARTS:
        names += [f"{part}_{i}" for i in range(dim)]
    return names


def _state(raw: dict[str, np.ndarray]) -> np.ndarray:
    return np.concatenate([np.asarray(raw[key], dtype=np.float32).reshape(-1) for _, key, _ in PROPRIO_PARTS])


def _image(raw: dict[str, np.ndarray], cam: str) -> np.ndarray:
    # robosuite renders with OpenGL's bottom-left origin: flip rows to get an upright image
    return np.ascontiguousarray(np.asarray(raw[f"{cam}_image"], dtype=np.uint8)[::-1])


def lerobot_obs(raw: dict[str, np.ndarray], cameras: tuple[str, ...] = (), task: str = "") -> dict[str, Any]:
    """Map a robosuite observation dict to LeRobot keys (see the module docstring)."""
    if "object-state" not in raw:
        raise DeasError(
            "robosuite observation has no 'object-state': create the env with use_object_obs=True"
        )
    obs: dict[str, Any] = {
        STATE_KEY: _state(raw),
        ENV_STATE_KEY: np.asarray(raw["object-state"], dtype=np.float32).reshape(-1),
        TASK_KEY: task,
    }
    for cam in cameras:
        obs[IMAGE_PREFIX + cam] = _image(raw, cam)
    return obs


def groot_obs(raw: dict[str, np.ndarray], cameras: tuple[str, ...] = (), task: str = "") -> dict[str, Any]:
    """Map a robosuite observation dict to a GR00T-style dict with a leading time axis of 1."""
    out: dict[str, Any] = {
        f"state.{part}": np.asarray(raw[key], dtype=np.float32).reshape(1, -1)
        for part, key, _ in PROPRIO_PARTS
    }
    out["state.object"] = np.asarray(raw["object-state"], dtype=np.float32).reshape(1, -1)
    for cam in cameras:
        out[f"video.{cam}"] = _image(raw, cam)[None]
    out["annotation.human.action.task_description"] = [task]
    return out


def as_policy_batch(obs: dict[str, Any], channels_first: bool = False) -> dict[str, Any]:
    """A LeRobot observation as a batch of one: arrays become ``(1, ...)`` torch tensors and the
    task a one-item list, the form LeRobot policies' preprocessors and the sampler take. Lists
    (GR00T's ``annotation.*``, already one item per batch row) are kept as they are.
    ``channels_first``: camera frames ``observation.images.*`` ``(H, W, 3)`` uint8 become
    ``(1, 3, H, W)`` float32 in ``[0, 1]``, what a LeRobot policy takes (as ``lerobot-eval`` feeds it)."""
    import torch

    out: dict[str, Any] = {}
    for key, value in obs.items():
        if isinstance(value, str):
            out[key] = [value]
        elif isinstance(value, (list, tuple)):
            out[key] = value
        elif channels_first and key.startswith(IMAGE_PREFIX):
            img = torch.as_tensor(np.ascontiguousarray(value))
            out[key] = (img.permute(2, 0, 1).float() / 255.0)[None]
        else:
            out[key] = torch.as_tensor(np.asarray(value))[None]
    return out


def lerobot_policy_batch(obs: dict[str, Any]) -> dict[str, Any]:
    """:func:`as_policy_batch` with camera frames channels first in ``[0, 1]`` (LeRobot policies)."""
    return as_policy_batch(obs, channels_first=True)


ChunkFn = Callable[[dict[str, Any]], np.ndarray]


@dataclass
class Episode:
    """What one episode recorded. Row ``t`` holds ``s_t``, ``a_t`` and what followed ``a_t``."""

    seed: int
    frames: list[dict[str, Any]]
    actions: np.ndarray  # (T, A)
    reward: np.ndarray  # (T,)
    success: np.ndarray  # (T,) bool, true from the success step (the last one) only
    done: np.ndarray  # (T,) bool
    info: list[dict[str, Any]] = field(default_factory=list)

    @property
    def succeeded(self) -> bool:
        return bool(self.success.any())

    def __len__(self) -> int:
        return int(self.actions.shape[0])


def run_episode(env: RobosuiteEnv, chunk_fn: ChunkFn, seed: int, record: bool = True) -> Episode:
    """Roll out one episode: ``chunk_fn(obs) -> (K, A)`` actions are executed in order, and the
    policy is asked again when they run out. Stops at success or at the time limit.

    ``chunk_fn`` may carry per-episode state; it may return ``(K, A)`` with any ``K >= 1`` (the
    sampler's ``execute_steps``). When ``record`` is false only actions and outcomes are kept, and
    the cameras render only on the last step of each chunk, the one whose observation
    ``chunk_fn`` reads next (``env.step(action, observe=False)`` on the others).
    """
    obs = env.reset(seed)
    frames: list[dict[str, Any]] = []
    actions: list[np.ndarray] = []
    rewards: list[float] = []
    successes: list[bool] = []
    dones: list[bool] = []
    info: list[dict[str, Any]] = []
    done = False
    while not done:
        chunk = np.asarray(chunk_fn(obs), dtype=np.float32)
        if chunk.ndim == 1:
            chunk = chunk[None]
        if chunk.ndim != 2 or chunk.shape[0] < 1 or chunk.shape[1] != env.action_dim:
            raise DeasError(
                f"policy returned actions of shape {tuple(chunk.shape)}, expected (K, {env.action_dim})"
            )
        info.append({"step": env.steps, "len": int(chunk.shape[0])})
        for i, a in enumerate(chunk):
            if record:
                frames.append(obs)
            obs, r, success, done = env.step(a, observe=record or i == len(chunk) - 1)
            actions.append(a)
            rewards.append(r)
            successes.append(success)
            dones.append(done)
            if done:
                break
    return Episode(
        seed=int(seed),
        frames=frames,
        actions=np.stack(actions).astype(np.float32),
        reward=np.asarray(rewards, dtype=np.float32),
        success=np.asarray(successes, dtype=bool),
        done=np.asarray(dones, dtype=bool),
        info=info,
    )


def seeds(split: str, count: int, task: str = "Lift") -> list[int]:
    """Fixed, disjoint seed ranges: ``collect`` (rollouts for training), ``bc`` (demos for the
    diffusion base policy), ``dev`` (for choosing settings) and ``eval`` (evaluation only).
    Ranges never overlap for any count up to one million, so nothing is tuned on an evaluation
    scene."""
    base = {"collect": 0, "bc": 1_000_000, "eval": 2_000_000, "dev": 3_000_000}
    if split not in base:
        raise DeasError(f"unknown seed split {split!r}; valid: {', '.join(base)}")
    if count > 1_000_000:
        raise DeasError(f"at most 1000000 episodes per split, asked for {count}")
    offset = 10_000_000 * list(TASKS).index(task_spec(task).name)
    return [offset + base[split] + i for i in range(count)]
