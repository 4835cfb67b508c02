"""The in-memory form of a rollout dataset: every episode's frames in contiguous arrays.

All readers (LeRobot v3.0, LeRobot v2.1, robomimic/RoboCasa HDF5) return a :class:`Rollouts`.
Frames of all episodes are concatenated in episode order; ``episode_starts[i]`` is the first row
of episode ``i`` and ``episode_lengths[i]`` its number of frames. Row ``j`` holds the observation
``s_j``, the action ``a_j`` taken there, and what the dataset recorded *after* that action
(``next.reward``, ``next.success``, ``next.done``), the LeRobot convention.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Rollouts:
    """Rollout frames of a dataset, concatenated over episodes.

    Attributes:
        source: path of the dataset (for error messages).
        format: ``"lerobot-v3"``, ``"lerobot-v2.1"`` or ``"hdf5"``.
        action: ``(T, A)`` float32 actions.
        state: ``(T, P)`` float32 proprioception (``P`` may be 0).
        episode_index: ``(E,)`` int64 episode ids as stored in the dataset.
        episode_starts: ``(E,)`` int64 first row of each episode.
        episode_lengths: ``(E,)`` int64 number of frames of each episode.
        reward: ``(T,)`` float32 ``next.reward`` or ``None`` when the dataset has none.
        success: ``(T,)`` bool ``next.success`` or ``None``.
        done: ``(T,)`` bool ``next.done`` or ``None``.
        episode_success: ``(E,)`` bool per-episode success flag or ``None``.
        embedding: ``(T, D)`` float32 precomputed embedding column or ``None``.
        frame_index: ``(T,)`` int64 frame index within its episode.
        tasks: ``(E,)`` task string of each episode (``""`` when unknown).
        fps: frames per second, when known.
        keys: which dataset keys were read, e.g. ``{"action": "action", "state": "observation.state"}``.
        extra: other per-frame columns that were asked for, ``{key: (T, ...) array}``.
    """

    source: str
    format: str
    action: np.ndarray
    state: np.ndarray
    episode_index: np.ndarray
    episode_starts: np.ndarray
    episode_lengths: np.ndarray
    reward: np.ndarray | None = None
    success: np.ndarray | None = None
    done: np.ndarray | None = None
    episode_success: np.ndarray | None = None
    embedding: np.ndarray | None = None
    frame_index: np.ndarray | None = None
    tasks: list[str] = field(default_factory=list)
    fps: float | None = None
    keys: dict[str, str] = field(default_factory=dict)
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.action.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(self.episode_starts.shape[0])

    @property
    def action_dim(self) -> int:
        return int(self.action.shape[1])

    @property
    def state_dim(self) -> int:
        return int(self.state.shape[1])

    def episode_ids(self) -> np.ndarray:
        """``(T,)`` int64 position (0..E-1) of the episode each row belongs to."""
        return np.repeat(np.arange(self.num_episodes, dtype=np.int64), self.episode_lengths)

    def episode_any(self, mask: np.ndarray) -> np.ndarray:
        """``(E,)`` bool: whether any frame of each episode has ``mask (T,)`` set (empty episodes: False)."""
        return np.bincount(self.episode_ids()[mask.astype(bool)], minlength=self.num_episodes) > 0

    def episode_last(self, mask: np.ndarray) -> np.ndarray:
        """``(E,)`` bool: ``mask (T,)`` at each episode's last frame (empty episodes: False)."""
        out = np.zeros(self.num_episodes, dtype=bool)
        full = self.episode_lengths > 0
        out[full] = mask.astype(bool)[(self.episode_starts + self.episode_lengths - 1)[full]]
        return out
