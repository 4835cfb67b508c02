"""Which dataset key feeds each role, the flags that set them, and the checks every reader applies.

Shared by the readers (:mod:`deas_vla.data.lerobot`, :mod:`deas_vla.data.hdf5`) and the dispatcher
:mod:`deas_vla.data.load`, which imports the readers; this module imports neither.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deas_vla.errors import DeasError

DEFAULT_ACTION_KEY = "action"
DEFAULT_STATE_KEY = "observation.state"
DEFAULT_REWARD_KEY = "next.reward"
DEFAULT_SUCCESS_KEY = "next.success"
DEFAULT_DONE_KEY = "next.done"

# The CLI flag that sets each role's key, for error messages.
FLAGS = {
    "action": "--action-key",
    "state": "--state-key",
    "embedding": "--embedding-key",
    "reward": "--reward-key",
    "success": "--success-key",
    "done": "--done-key",
    "extra": "--extra-key",
}


@dataclass(frozen=True)
class KeySpec:
    """Which dataset key feeds each role of :class:`~deas_vla.data.episodes.Rollouts`; ``None`` skips the role.

    ``optional`` holds the roles whose key may be absent from the dataset (the LeRobot defaults);
    a missing key of any other role is an error that lists the available keys.
    """

    action: str
    state: str | None
    embedding: str | None = None
    reward: str | None = None
    success: str | None = None
    done: str | None = None
    extra: tuple[str, ...] = ()
    optional: frozenset[str] = field(default_factory=frozenset)

    def is_optional(self, role: str) -> bool:
        return role in self.optional


def make_key_spec(
    *,
    action_key: str = DEFAULT_ACTION_KEY,
    state_key: str | None = DEFAULT_STATE_KEY,
    embedding_key: str | None = None,
    reward_key: str | None = DEFAULT_REWARD_KEY,
    success_key: str | None = DEFAULT_SUCCESS_KEY,
    done_key: str | None = DEFAULT_DONE_KEY,
    extra_keys: tuple[str, ...] | list[str] = (),
) -> KeySpec:
    """Build a :class:`KeySpec`; keys left at their LeRobot default become optional."""
    if not action_key:
        raise DeasError("--action-key must name a dataset key")
    optional = {
        role
        for role, key, default in (
            ("reward", reward_key, DEFAULT_REWARD_KEY),
            ("success", success_key, DEFAULT_SUCCESS_KEY),
            ("done", done_key, DEFAULT_DONE_KEY),
        )
        if key == default
    }
    return KeySpec(
        action=action_key,
        state=state_key or None,
        embedding=embedding_key or None,
        reward=reward_key or None,
        success=success_key or None,
        done=done_key or None,
        extra=tuple(extra_keys),
        optional=frozenset(optional),
    )


def split_keys(key: str) -> list[str]:
    """``"a, b"`` -> ``["a", "b"]``; a key flag may list several keys separated by commas."""
    parts = [part.strip() for part in key.split(",")]
    if not all(parts):
        raise DeasError(f"empty name in key list {key!r}")
    return parts


def check_finite(
    values: np.ndarray,
    key: str,
    where: str | Path,
    episode_index: np.ndarray,
    frame_index: np.ndarray,
) -> None:
    """Raise a DeasError naming the first non-finite entry of ``values`` ``(N, ...)``.

    ``episode_index`` and ``frame_index`` are ``(N,)`` and say where each row comes from.
    """
    if values.dtype.kind != "f" or values.size == 0:
        return
    finite = np.isfinite(values)
    if finite.all():
        return
    bad_rows = ~finite.reshape(finite.shape[0], -1).all(axis=1)
    row = int(np.argmax(bad_rows))
    value = values[row].ravel()[~finite[row].ravel()][0]
    raise DeasError(
        f"{where}: key '{key}' has {value} at episode {int(episode_index[row])} frame "
        f"{int(frame_index[row])} ({int(bad_rows.sum())} of {len(bad_rows)} frames there have NaN/inf)"
    )


def as_flags(
    values: np.ndarray,
    key: str,
    where: str | Path,
    episode_index: np.ndarray,
    frame_index: np.ndarray,
) -> np.ndarray:
    """A success / done column ``(N,)`` (bool, integer or float) as ``(N,)`` bool.

    NaN/inf and any number other than 0 and 1 is a DeasError naming ``where``, ``key`` and the
    first such row's episode and frame (``(N,)`` ``episode_index`` / ``frame_index``): a NaN flag
    must not read as True.
    """
    if values.dtype == bool:
        return values
    if values.dtype.kind not in "iuf":
        raise DeasError(f"{where}: key '{key}' has dtype {values.dtype}, expected booleans or 0/1 numbers")
    check_finite(values, key, where, episode_index, frame_index)
    bad = np.flatnonzero((values != 0) & (values != 1))
    if bad.size:
        row = int(bad[0])
        raise DeasError(
            f"{where}: key '{key}' has {values[row]} at episode {int(episode_index[row])} frame "
            f"{int(frame_index[row])}, expected 0 or 1 ({bad.size} of {len(values)} frames there are neither)"
        )
    return values != 0
