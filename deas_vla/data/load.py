"""Open any supported rollout dataset as a :class:`~deas_vla.data.episodes.Rollouts`.

Accepted inputs (detected from the path, never from a flag):

* a LeRobot **v3.0** folder (what lerobot 0.6 writes: ``meta/info.json``, ``meta/episodes/``,
  ``data/chunk-*/file-*.parquet``),
* a LeRobot **v2.1** folder (one parquet per episode, ``meta/episodes.jsonl``; GR00T and
  RoboCasa 1.0 add ``meta/modality.json``),
* a robomimic / RoboCasa **HDF5** file (``data/demo_<i>/{actions, obs/*, rewards, dones}``).

Key selection. Every key flag names a dataset column (LeRobot) or dataset (HDF5). ``action_key``
and ``state_key`` may list several keys separated by commas; their features are concatenated
along the last axis in that order. In a folder with ``meta/modality.json`` a key may also name a
GR00T modality part, ``state.<part>`` or ``action.<part>``, which resolves to the column slice
``[start:end]`` that ``modality.json`` gives for it (``original_key`` defaults to
``observation.state`` / ``action``): ``state_key="state.eef_pos,state.gripper_qpos"``.
``state_key=""`` (or ``None``) reads no proprioception (``P = 0``).

The reward, success and done keys are optional while they keep their LeRobot defaults: a dataset
without ``next.reward`` simply has ``reward = None``. A key that you set explicitly must exist.
``None`` skips a role. For HDF5 files the LeRobot defaults map to the robomimic names: ``action``
-> ``actions``, ``observation.state`` -> the ``obs/`` keys ``robot0_eef_pos``,
``robot0_eef_quat``, ``robot0_gripper_qpos`` that exist, ``next.reward`` -> ``rewards``,
``next.done`` -> ``dones``, ``next.success`` -> ``rewards > 0``.

Every reader rejects bad input with a one-line :class:`~deas_vla.errors.DeasError` naming the
file and key: NaN/inf in a column that is read, inconsistent feature dims across episodes or files,
unreadable (e.g. truncated) files, and empty datasets.
"""

from __future__ import annotations

from pathlib import Path

from deas_vla.data.episodes import Rollouts
from deas_vla.data.keys import (
    DEFAULT_ACTION_KEY,
    DEFAULT_DONE_KEY,
    DEFAULT_REWARD_KEY,
    DEFAULT_STATE_KEY,
    DEFAULT_SUCCESS_KEY,
    make_key_spec,
)
from deas_vla.errors import DeasError

ACCEPTED_FORMATS = (
    "a LeRobot v3.0 or v2.1 folder (with meta/info.json) or a robomimic/RoboCasa HDF5 file (.hdf5, .h5)"
)
HDF5_SUFFIXES = (".hdf5", ".h5", ".he5")


def detect_format(path: str | Path) -> str:
    """``"lerobot-v3"``, ``"lerobot-v2.1"`` or ``"hdf5"`` for ``path``, else a DeasError."""
    path = Path(path)
    if not path.exists():
        raise DeasError(f"dataset not found: {path} (expected {ACCEPTED_FORMATS})")
    if path.is_file():
        if path.suffix.lower() in HDF5_SUFFIXES or _has_hdf5_signature(path):
            return "hdf5"
        raise DeasError(f"{path}: unknown dataset format; expected {ACCEPTED_FORMATS}")
    info_path = path / "meta" / "info.json"
    if not info_path.is_file():
        hdf5_files = sorted(p.name for p in path.iterdir() if p.suffix.lower() in HDF5_SUFFIXES)
        hint = f" (it holds {', '.join(hdf5_files)}: pass the file itself)" if hdf5_files else ""
        raise DeasError(
            f"{path}: unknown dataset format, no meta/info.json{hint}; expected {ACCEPTED_FORMATS}"
        )
    from deas_vla.data.lerobot import read_info

    version = read_info(path).get("codebase_version")
    if version == "v3.0":
        return "lerobot-v3"
    if version in ("v2.1", "v2.0"):
        return "lerobot-v2.1"
    raise DeasError(
        f"{info_path}: unsupported codebase_version {version!r}; deas-vla reads LeRobot v3.0 and v2.1 "
        "(convert older datasets with lerobot's conversion scripts)"
    )


def _has_hdf5_signature(path: Path) -> bool:
    try:
        with open(path, "rb") as handle:
            return handle.read(8) == b"\x89HDF\r\n\x1a\n"
    except OSError as exc:
        raise DeasError(f"{path}: cannot read ({exc.strerror or exc})") from exc


def load_rollouts(
    path: str | Path,
    *,
    action_key: str = DEFAULT_ACTION_KEY,
    state_key: str | None = DEFAULT_STATE_KEY,
    embedding_key: str | None = None,
    reward_key: str | None = DEFAULT_REWARD_KEY,
    success_key: str | None = DEFAULT_SUCCESS_KEY,
    done_key: str | None = DEFAULT_DONE_KEY,
    extra_keys: tuple[str, ...] | list[str] = (),
) -> Rollouts:
    """Read a rollout dataset (format detected from ``path``) into contiguous arrays.

    Returns a :class:`Rollouts` with ``action (T, A)``, ``state (T, P)`` and, when present,
    ``reward / success / done (T,)``, ``embedding (T, D)``, per-episode success ``(E,)`` and tasks.
    See the module docstring for key selection. Raises :class:`DeasError` on bad input.
    """
    spec = make_key_spec(
        action_key=action_key,
        state_key=state_key,
        embedding_key=embedding_key,
        reward_key=reward_key,
        success_key=success_key,
        done_key=done_key,
        extra_keys=extra_keys,
    )
    fmt = detect_format(path)
    if fmt == "hdf5":
        from deas_vla.data.hdf5 import read_hdf5

        rollouts = read_hdf5(Path(path), spec)
    else:
        from deas_vla.data.lerobot import read_lerobot

        rollouts = read_lerobot(Path(path), spec)
    _validate(rollouts)
    return rollouts


def list_keys(path: str | Path) -> dict[str, dict]:
    """Every per-frame key of a dataset: ``{key: {"shape": [...], "dtype": str}}`` (per frame)."""
    fmt = detect_format(path)
    if fmt == "hdf5":
        from deas_vla.data.hdf5 import list_hdf5_keys

        return list_hdf5_keys(Path(path))
    from deas_vla.data.lerobot import list_lerobot_keys

    return list_lerobot_keys(Path(path))


def _validate(rollouts: Rollouts) -> None:
    """Checks shared by all formats, on the assembled arrays."""
    src = rollouts.source
    if rollouts.num_episodes == 0 or rollouts.num_frames == 0:
        raise DeasError(
            f"{src}: empty dataset ({rollouts.num_episodes} episodes, {rollouts.num_frames} frames)"
        )
    if rollouts.action.ndim != 2 or rollouts.action_dim == 0:
        raise DeasError(
            f"{src}: action key '{rollouts.keys.get('action')}' has shape {rollouts.action.shape}, expected (T, A)"
        )
    total = int(rollouts.episode_lengths.sum())
    for name in ("action", "state", "reward", "success", "done", "embedding", "frame_index"):
        values = getattr(rollouts, name)
        if values is not None and values.shape[0] != total:
            raise DeasError(
                f"{src}: key '{rollouts.keys.get(name, name)}' has {values.shape[0]} frames, "
                f"the episodes have {total}"
            )
    if len(rollouts.tasks) != rollouts.num_episodes:
        raise DeasError(f"{src}: {len(rollouts.tasks)} task strings for {rollouts.num_episodes} episodes")
