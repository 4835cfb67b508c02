"""robomimic / RoboCasa HDF5 rollouts, read with h5py.

Layout: ``data/demo_<i>/{actions (T, A), obs/<key> (T, ...), rewards (T,), dones (T,)}``; the
demos are taken in numeric order (``demo_2`` before ``demo_10``) and ``<i>`` becomes the
episode index. Keys name datasets of a demo group: ``actions``, ``obs/robot0_eef_pos`` or just
``robot0_eef_pos`` (looked up under ``obs/``). The LeRobot default keys map to robomimic names:

* action ``action`` -> ``actions``;
* state ``observation.state`` -> the concatenation of those of ``obs/robot0_eef_pos``,
  ``obs/robot0_eef_quat``, ``obs/robot0_gripper_qpos`` that exist (``state_key`` may list other
  obs keys, comma-separated);
* reward ``next.reward`` -> ``rewards``; done ``next.done`` -> ``dones``;
* success ``next.success`` -> ``rewards > 0`` (a frame whose reward is positive succeeded); an
  episode succeeded when any of its frames did.

The task string is ``lang`` of the demo's ``ep_meta`` JSON attribute (RoboCasa) when present and
the frame rate is ``env_kwargs.control_freq`` of the ``env_args`` attribute of ``data``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from deas_vla.data.episodes import Rollouts
from deas_vla.data.keys import (
    DEFAULT_ACTION_KEY,
    DEFAULT_DONE_KEY,
    DEFAULT_REWARD_KEY,
    DEFAULT_STATE_KEY,
    DEFAULT_SUCCESS_KEY,
    FLAGS,
    as_flags,
    check_finite,
    split_keys,
)
from deas_vla.errors import DeasError

if TYPE_CHECKING:
    import h5py

    from deas_vla.data.keys import KeySpec

DEFAULT_STATE_OBS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
_LAYOUT = "data/demo_<i>/{actions, obs/*, rewards, dones}"


def read_hdf5(path: Path, spec: KeySpec) -> Rollouts:
    """Read a robomimic / RoboCasa HDF5 file into a :class:`Rollouts` (see the module docstring)."""
    with _open(path) as handle:
        try:
            return _read(handle, path, spec)
        except (OSError, RuntimeError, KeyError) as exc:
            raise DeasError(
                f"{path}: cannot read HDF5 data, truncated or corrupt ({_first_line(exc)})"
            ) from exc


def list_hdf5_keys(path: Path) -> dict[str, dict]:
    """Every per-frame dataset of the first demo, ``{key: {"shape": [...], "dtype": str}}``."""
    with _open(path) as handle:
        data, demos = _demos(handle, path)
        if not demos:
            return {}
        return {
            name: {"shape": list(shape), "dtype": dtype}
            for name, (shape, dtype) in _datasets(data[demos[0][1]]).items()
        }


def _open(path: Path) -> h5py.File:
    import h5py

    try:
        return h5py.File(path, "r")
    except FileNotFoundError as exc:
        raise DeasError(f"{path}: file not found") from exc
    except OSError as exc:
        raise DeasError(f"{path}: cannot read HDF5 file, truncated or corrupt ({_first_line(exc)})") from exc


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _demos(handle: h5py.File, path: Path) -> tuple[h5py.Group, list[tuple[int, str]]]:
    import h5py

    data = handle.get("data")
    if not isinstance(data, h5py.Group):
        raise DeasError(
            f"{path}: no 'data' group (found {sorted(handle.keys())}); expected the layout {_LAYOUT}"
        )
    demos = sorted(
        (int(m.group(1)), name) for name in data.keys() if (m := re.fullmatch(r"demo_(\d+)", name))
    )
    for _, name in demos:
        if not isinstance(data.get(name), h5py.Group):
            raise DeasError(
                f"{path}: data/{name} is a {type(data.get(name)).__name__}, expected a demo group; "
                f"expected the layout {_LAYOUT}"
            )
    return data, demos


def _datasets(demo: h5py.Group) -> dict[str, tuple[tuple[int, ...], str]]:
    """``{relative name: (per-frame shape, dtype)}`` of every dataset under a demo group."""
    import h5py

    found: dict[str, tuple[tuple[int, ...], str]] = {}

    def visit(name: str, node: object) -> None:
        if isinstance(node, h5py.Dataset) and node.ndim >= 1:
            found[name] = (tuple(node.shape[1:]), str(node.dtype))

    demo.visititems(visit)
    return found


def _resolve(name: str, role: str, available: dict, path: Path, demo: str) -> str:
    for candidate in (name, f"obs/{name}"):
        if candidate in available:
            return candidate
    raise DeasError(
        f"{path}: no key '{name}' ({FLAGS[role]}) in data/{demo}; "
        f"available keys: {', '.join(sorted(available))}"
    )


def _plan(spec: KeySpec, available: dict, path: Path, demo: str) -> dict[str, list[str]]:
    """Role -> dataset names (relative to a demo group); derived success is ``["rewards>0"]``."""
    plan: dict[str, list[str]] = {}
    action = "actions" if spec.action == DEFAULT_ACTION_KEY else spec.action
    plan["action"] = [_resolve(n, "action", available, path, demo) for n in split_keys(action)]
    if spec.state == DEFAULT_STATE_KEY:
        plan["state"] = [f"obs/{k}" for k in DEFAULT_STATE_OBS if f"obs/{k}" in available]
        if not plan["state"]:
            obs = sorted(k[len("obs/") :] for k in available if k.startswith("obs/"))
            raise DeasError(
                f"{path}: data/{demo}/obs has none of the default state keys {', '.join(DEFAULT_STATE_OBS)}; "
                f"choose --state-key from: {', '.join(obs) or '(no obs keys)'}"
            )
    elif spec.state is not None:
        plan["state"] = [_resolve(n, "state", available, path, demo) for n in split_keys(spec.state)]
    if spec.embedding is not None:
        plan["embedding"] = [
            _resolve(n, "embedding", available, path, demo) for n in split_keys(spec.embedding)
        ]
    robomimic = {"reward": (DEFAULT_REWARD_KEY, "rewards"), "done": (DEFAULT_DONE_KEY, "dones")}
    for role, (default, name) in robomimic.items():
        key = getattr(spec, role)
        if key is None:
            continue
        if key == default:
            if name in available:
                plan[role] = [name]
            elif not spec.is_optional(role):
                plan[role] = [_resolve(name, role, available, path, demo)]
        else:
            plan[role] = [_resolve(key, role, available, path, demo)]
    if spec.success is not None:
        if spec.success == DEFAULT_SUCCESS_KEY:
            if "rewards" in available:
                plan["success"] = ["rewards>0"]
        else:
            plan["success"] = [_resolve(spec.success, "success", available, path, demo)]
    for key in spec.extra:
        plan[f"extra:{key}"] = [_resolve(n, "extra", available, path, demo) for n in split_keys(key)]
    return plan


def _read(handle: h5py.File, path: Path, spec: KeySpec) -> Rollouts:
    data, demos = _demos(handle, path)
    if not demos:
        raise DeasError(f"{path}: empty dataset (no data/demo_<i> groups; expected the layout {_LAYOUT})")
    first_name = demos[0][1]
    plan = _plan(spec, _datasets(data[first_name]), path, first_name)
    parts: dict[str, list[np.ndarray]] = {role: [] for role in plan}
    first_shapes: dict[str, tuple[int, ...]] = {}
    lengths, tasks = [], []
    for number, name in demos:
        group = data[name]
        frames = None
        cache: dict[str, np.ndarray] = {}
        for role, names in plan.items():
            pieces = []
            for item in names:
                dataset = "rewards" if item == "rewards>0" else item
                if dataset not in cache:
                    cache[dataset] = _read_dataset(group, dataset, path, name, first_name)
                values = cache[dataset]
                if values.ndim == 0:
                    raise DeasError(
                        f"{path}: data/{name}/{dataset} is a scalar, expected one value per frame"
                    )
                if frames is None:
                    frames = len(values)
                elif len(values) != frames:
                    raise DeasError(
                        f"{path}: data/{name}/{dataset} has {len(values)} frames but data/{name}/"
                        f"{plan['action'][0]} has {frames}"
                    )
                if item == "rewards>0":
                    _check_numeric(values, path, name, dataset)
                    check_finite(values, dataset, path, np.full(len(values), number), np.arange(len(values)))
                    values = values > 0
                pieces.append(values)
            values = _combine(role, names, pieces, path, name)
            if role in ("success", "done"):
                values = as_flags(
                    values, names[0], path, np.full(len(values), number), np.arange(len(values))
                )
            shape = values.shape[1:]
            if first_shapes.setdefault(role, shape) != shape:
                raise DeasError(
                    f"inconsistent {role.partition(':')[2] or role} dims in {path}: data/{name}/{','.join(names)} "
                    f"has {list(shape)}, data/{first_name} has {list(first_shapes[role])}"
                )
            parts[role].append(values)
        lengths.append(frames or 0)
        tasks.append(_task(group))

    data_arrays = {role: np.concatenate(arrays) for role, arrays in parts.items()}
    lengths_arr = np.asarray(lengths, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths_arr)[:-1]]).astype(np.int64)
    total = int(lengths_arr.sum())
    episode_index = np.asarray([number for number, _ in demos], dtype=np.int64)
    frame_index = np.arange(total, dtype=np.int64) - np.repeat(starts, lengths_arr)
    row_episode = np.repeat(episode_index, lengths_arr)
    for role, values in data_arrays.items():
        check_finite(values, ",".join(plan[role]), path, row_episode, frame_index)
    success = data_arrays.get("success")
    episode_success = None
    if success is not None and total:
        nonempty = lengths_arr > 0
        episode_success = np.zeros(len(demos), dtype=bool)
        episode_success[nonempty] = np.logical_or.reduceat(success, starts[nonempty])
    keys = {role: ",".join(names) for role, names in plan.items() if not role.startswith("extra:")}
    if "success" in keys:
        keys["episode_success"] = "any(" + keys["success"] + ")"
    return Rollouts(
        source=str(path),
        format="hdf5",
        action=data_arrays["action"],
        state=data_arrays.get("state", np.zeros((total, 0), dtype=np.float32)),
        episode_index=episode_index,
        episode_starts=starts,
        episode_lengths=lengths_arr,
        reward=data_arrays.get("reward"),
        success=success,
        done=data_arrays.get("done"),
        episode_success=episode_success,
        embedding=data_arrays.get("embedding"),
        frame_index=frame_index,
        tasks=tasks,
        fps=_fps(data),
        keys=keys,
        extra={role[len("extra:") :]: v for role, v in data_arrays.items() if role.startswith("extra:")},
    )


def _read_dataset(group: h5py.Group, name: str, path: Path, demo: str, first_demo: str) -> np.ndarray:
    """``data/<demo>/<name>`` as an array; DeasError when it is missing or not a dataset."""
    import h5py

    node = group.get(name)
    if node is None:
        raise DeasError(f"{path}: data/{demo} has no '{name}' (data/{first_demo} has it)")
    if not isinstance(node, h5py.Dataset):
        raise DeasError(f"{path}: data/{demo}/{name} is a {type(node).__name__}, expected a dataset")
    return np.asarray(node[()])


def _check_numeric(values: np.ndarray, path: Path, demo: str, name: str) -> None:
    if values.dtype.kind not in "fiub":
        raise DeasError(
            f"{path}: data/{demo}/{name} has dtype {values.dtype}, which is not numeric (store numbers, not strings)"
        )


def _combine(role: str, names: list[str], pieces: list[np.ndarray], path: Path, demo: str) -> np.ndarray:
    """One role's values of one demo: ``(N, D)`` float32 for action/state/embedding, ``(N,)``
    float32 for reward, ``(N,)`` as stored for success / done (the caller makes them bool), the
    pieces side by side for extra keys. Every piece must be numeric."""
    for item, piece in zip(names, pieces, strict=True):
        _check_numeric(piece, path, demo, "rewards" if item == "rewards>0" else item)
    if role in ("reward", "success", "done"):
        values = pieces[0]
        if values.ndim > 1 and int(np.prod(values.shape[1:])) != 1:
            raise DeasError(
                f"{path}: data/{demo}/{names[0]} has shape {list(values.shape[1:])} per frame, expected a scalar"
            )
        values = values.reshape(len(values))
        return values.astype(np.float32, copy=False) if role == "reward" else values
    if role in ("action", "state", "embedding"):
        flat = [_rows(p).astype(np.float32, copy=False) for p in pieces]
        return flat[0] if len(flat) == 1 else np.concatenate(flat, axis=1)
    if len(pieces) == 1:
        return pieces[0]
    return np.concatenate([_rows(p) for p in pieces], axis=1)


def _task(group: h5py.Group) -> str:
    raw = group.attrs.get("ep_meta")
    if raw is None:
        return ""
    try:
        meta = json.loads(raw.decode() if isinstance(raw, bytes) else str(raw))
    except (json.JSONDecodeError, UnicodeDecodeError):
        return ""
    return str(meta.get("lang", "")) if isinstance(meta, dict) else ""


def _fps(data: h5py.Group) -> float | None:
    raw = data.attrs.get("env_args")
    if raw is None:
        return None
    try:
        env_args = json.loads(raw.decode() if isinstance(raw, bytes) else str(raw))
        freq = env_args.get("env_kwargs", {}).get("control_freq")
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return None
    return float(freq) if isinstance(freq, (int, float)) and freq > 0 else None


def _rows(values: np.ndarray) -> np.ndarray:
    """``(N, ...)`` -> ``(N, prod(...))``, also for ``N = 0``."""
    return values.reshape(len(values), int(np.prod(values.shape[1:], dtype=np.int64)))
