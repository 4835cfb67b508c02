"""A deliberately imperfect scripted chunk policy for the robosuite tasks.

It plays the part of a fine-tuned VLA: from the observation at a decision step it emits ``n``
candidate chunks of ``H`` actions (``f(obs, n) -> (n, H, A)``, usable as is by the sampler's
callable adapter). Each chunk is planned open loop: a reach–grasp–carry–release program is run on
a simple model of the end effector (``0.0128`` m of travel per unit of OSC action per step), and
noise is drawn the way OGBench's and RoboCasa's noisy data are made, temporally correlated:

- a grasp/place offset drawn once per chunk (imprecise perception),
- Ornstein–Uhlenbeck noise on the translation actions (drift within a chunk),
- a jittered grasp-closing tolerance (closing too early or too high misses),
- with a small probability, a gripper glitch: the gripper command flips for a stretch of steps
  (dropping the object or closing in the air).

Every candidate at the same state gets its own noise, so candidates differ and only some lead to
success within the time limit; the program re-plans from the true state at every chunk, so most
mistakes cost time rather than end the episode.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from deas_vla.errors import DeasError
from deas_vla.recipes.robosuite_env import ENV_STATE_KEY, STATE_KEY, TASKS

#: metres of end-effector travel per step per unit of OSC position action (measured on Panda)
STEP_GAIN = 0.0128
OPEN, CLOSE = -1.0, 1.0


@dataclass
class ScriptedConfig:
    """Noise and timing of :class:`ScriptedPolicy`. ``noise_scale`` multiplies every noise term."""

    horizon: int = 16
    noise_scale: float = 1.0
    ou_sigma: float = 0.35
    ou_rho: float = 0.85
    offset_xy: float = 0.012
    offset_z: float = 0.008
    close_tol: tuple[float, float] = (0.006, 0.03)
    glitch_prob: float = 0.15
    glitch_len: tuple[int, int] = (3, 10)
    close_steps: int = 8
    approach_height: float = 0.06
    gain: float = 0.35


def _unbatch(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    a = np.asarray(x, dtype=np.float64)
    while a.ndim > 1 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 1:
        raise DeasError(
            f"the scripted policy takes one observation at a time, got an array of shape {a.shape}"
        )
    return a


@dataclass
class _Scene:
    """What the program needs from an observation, in world coordinates."""

    eef: np.ndarray
    opening: float
    obj: np.ndarray
    obj_rest_z: float
    place: np.ndarray | None  # where to release the object (None: Lift, just lift it)
    safe_z: float


def _scene(task: str, obs: dict[str, Any]) -> _Scene:
    state = _unbatch(obs[STATE_KEY])
    env = _unbatch(obs[ENV_STATE_KEY])
    eef, opening = state[0:3], float(state[7] - state[8])
    if task == "Lift":
        return _Scene(eef, opening, env[0:3], 0.83, None, 0.0)
    if task == "Stack":
        cube_b = env[7:10]
        return _Scene(eef, opening, env[0:3], 0.83, cube_b + np.array([0.0, 0.0, 0.05]), cube_b[2] + 0.09)
    if task == "PickPlaceCan":
        # Can_to_eef (7) comes first in robosuite's object-state, then Can_pos, Can_quat
        target_bin = np.array([0.1975, 0.4025, 0.95])
        return _Scene(eef, opening, env[7:10] + np.array([0.0, 0.0, -0.01]), 0.86, target_bin, 1.05)
    raise DeasError(f"no scripted program for task {task!r}; valid tasks: {', '.join(TASKS)}")


class ScriptedPolicy:
    """``policy(obs, n) -> (n, H, 7)`` float32 chunks for ``task`` (Lift, Stack or PickPlaceCan).

    ``obs`` uses LeRobot keys (``observation.state``, ``observation.environment_state``), batched
    with a leading 1 or not, numpy or torch. ``seed`` fixes the noise stream; ``reseed`` restarts it.
    """

    def __init__(self, task: str = "Lift", config: ScriptedConfig | None = None, seed: int = 0) -> None:
        if task not in TASKS:
            raise DeasError(f"unknown robosuite task {task!r}; valid tasks: {', '.join(TASKS)}")
        self.task = task
        self.config = config or ScriptedConfig()
        self.rng = np.random.default_rng(seed)

    @property
    def horizon(self) -> int:
        return self.config.horizon

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: dict[str, Any], n: int = 1, generator: Any = None) -> np.ndarray:
        """``(n, H, 7)`` candidates; a ``torch.Generator`` (the sampler's) reseeds the noise for this call."""
        if n < 1:
            raise DeasError(f"number of candidates must be >= 1, got {n}")
        if generator is not None:
            import torch

            self.rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,), generator=generator)))
        scene = _scene(self.task, obs)
        return np.stack([self._chunk(scene, self.config.noise_scale) for _ in range(n)]).astype(np.float32)

    def nominal(self, obs: dict[str, Any]) -> np.ndarray:
        """``(H, 7)`` the noiseless chunk (for tests and diagnostics)."""
        return self._chunk(_scene(self.task, obs), 0.0).astype(np.float32)

    # -- the program -------------------------------------------------------------------------
    def _chunk(self, s: _Scene, scale: float) -> np.ndarray:
        cfg, rng, horizon = self.config, self.rng, self.config.horizon
        off = np.array([cfg.offset_xy, cfg.offset_xy, cfg.offset_z]) * scale * rng.standard_normal(3)
        lo, hi = cfg.close_tol
        tol = lo + (hi - lo) * rng.random() * min(scale, 1.0) if scale > 0 else lo
        glitch = np.zeros(horizon, dtype=bool)
        if scale > 0 and rng.random() < cfg.glitch_prob * min(scale, 1.0):
            length = int(rng.integers(cfg.glitch_len[0], cfg.glitch_len[1] + 1))
            start = int(rng.integers(0, horizon))
            glitch[start : start + length] = True
        ou = np.zeros(3)
        noise = np.zeros((horizon, 3))
        for k in range(horizon):
            ou = cfg.ou_rho * ou + np.sqrt(1 - cfg.ou_rho**2) * cfg.ou_sigma * scale * rng.standard_normal(3)
            noise[k] = ou

        p = s.eef.copy()
        grasp = s.obj + off
        near = np.linalg.norm(s.eef - s.obj) < 0.035
        lifted = s.obj[2] > s.obj_rest_z + 0.012
        holding = near and 0.01 < s.opening < 0.07
        if holding and (lifted or s.opening < 0.05):
            stage, count = "carry", cfg.close_steps
        elif holding:
            stage, count = "grasp", cfg.close_steps // 2
        else:
            stage, count = "reach", 0
        out = np.zeros((horizon, 7))
        for k in range(horizon):
            grip = OPEN
            if stage == "reach":
                above = grasp + np.array([0.0, 0.0, cfg.approach_height])
                if np.linalg.norm((p - grasp)[:2]) > 0.012 and p[2] < above[2] - 0.02:
                    target = np.array([p[0], p[1], above[2]])  # rise before moving sideways
                elif np.linalg.norm((p - grasp)[:2]) > 0.012:
                    target = above
                else:
                    target = grasp
                if np.linalg.norm(p - grasp) < tol:
                    stage, count = "grasp", 0
            if stage == "grasp":
                target, grip = grasp, CLOSE
                count += 1
                if count >= cfg.close_steps:
                    stage = "carry"
            elif stage == "carry":
                grip = CLOSE
                if s.place is None:
                    target = np.array([p[0], p[1], s.obj_rest_z + 0.15])
                else:
                    place = s.place + off * np.array([1.0, 1.0, 0.0])
                    if np.linalg.norm((p - place)[:2]) > 0.015:
                        target = np.array([place[0], place[1], max(s.safe_z, p[2])])
                        if p[2] < s.safe_z - 0.02:
                            target = np.array([p[0], p[1], s.safe_z])
                    else:
                        target = place
                        if abs(p[2] - place[2]) < 0.012:
                            stage = "release"
            if stage == "release":
                grip, target = OPEN, p + np.array([0.0, 0.0, 0.004])
            a = np.clip((target - p) * cfg.gain / STEP_GAIN, -1.0, 1.0)
            p = p + STEP_GAIN * a
            out[k, :3] = np.clip(a + noise[k], -1.0, 1.0)
            out[k, 6] = -grip if glitch[k] else grip
        return out
