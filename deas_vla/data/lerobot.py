"""LeRobot v3.0 and v2.1 folders, read with pyarrow and json only (lerobot is never imported).

The semantics are lerobot 0.6.1's:

* ``meta/info.json`` gives ``codebase_version``, ``fps``, the ``features`` (dtype, shape) and the
  ``data_path`` template.
* v3.0: every ``data/chunk-*/file-*.parquet`` file in (chunk, file) order, many episodes per file;
  per-episode metadata in ``meta/episodes/chunk-*/file-*.parquet``; tasks in
  ``meta/tasks.parquet``.
* v2.1: one data file per episode, ``data_path.format(episode_chunk=i // chunks_size,
  episode_index=i)``, in episode order from ``meta/episodes.jsonl``; tasks in
  ``meta/tasks.jsonl``. GR00T / RoboCasa 1.0 folders add ``meta/modality.json`` whose
  ``state.<part>`` / ``action.<part>`` entries name slices ``{start, end}`` of a column.
* Episode boundaries come from the ``episode_index`` column: an episode's rows must be contiguous,
  ``frame_index`` must run ``0 .. length-1`` and the lengths must agree with the episodes metadata.
* A feature of shape ``(1,)`` is a scalar column; vector features are (fixed-size) list columns,
  turned into contiguous arrays by one flatten + reshape per file, never per row.
* An episode's task is ``tasks[task_index of its first frame]``; its success flag is a boolean
  episodes-metadata column whose name contains ``success`` (optional).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from deas_vla.data.episodes import Rollouts
from deas_vla.data.keys import FLAGS, as_flags, check_finite, split_keys
from deas_vla.errors import DeasError, read_json_object

if TYPE_CHECKING:
    from deas_vla.data.keys import KeySpec

_VIDEO_BACKEND: list[str] = []


def video_backend() -> str:
    """The video decoder to give ``LeRobotDataset(video_backend=...)``: ``"torchcodec"`` when it loads
    on this machine, else ``"pyav"``, decided once per process.

    torchcodec's wheel needs FFmpeg's shared libraries; without them LeRobot's own default
    (``video_backend=None``) logs about 90 lines with tracebacks for every dataset it opens, which
    reads as a crash, before falling back to pyav itself.
    """
    if not _VIDEO_BACKEND:
        import importlib.util

        backend = "pyav"
        if importlib.util.find_spec("torchcodec") is not None:
            try:
                import torchcodec  # noqa: F401

                backend = "torchcodec"
            except (ImportError, OSError, RuntimeError):  # "Could not load libtorchcodec": no FFmpeg libraries
                pass
        _VIDEO_BACKEND.append(backend)
    return _VIDEO_BACKEND[0]


_MATRIX_ROLES = ("action", "state", "embedding")
_SCALAR_ROLES = ("reward", "success", "done")
_MODALITY_DEFAULT_COLUMN = {"state": "observation.state", "action": "action"}
_BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")


@dataclass(frozen=True)
class _Slice:
    """One comma-separated item of a key flag: a whole column or a modality.json slice of one."""

    name: str
    column: str
    start: int | None = None
    stop: int | None = None


@dataclass
class _EpisodesMeta:
    """Per-episode metadata (``meta/episodes/`` or ``meta/episodes.jsonl``)."""

    source: Path
    ids: np.ndarray
    lengths: np.ndarray | None
    tasks: list[list[str]] | None
    success: np.ndarray | None
    success_key: str | None


class _RowProblem(Exception):
    """A column cannot become a numeric array; ``row`` is the first offending row."""

    def __init__(self, row: int, message: str):
        super().__init__(message)
        self.row = row
        self.message = message


class _Folder:
    """A LeRobot folder: info.json, modality.json and the file layout of its version."""

    def __init__(self, root: Path):
        self.root = root
        self.info = read_info(root)
        self.version = str(self.info.get("codebase_version"))
        self.features: dict[str, dict] = self.info["features"]
        fps = self.info.get("fps")
        self.fps = float(fps) if isinstance(fps, (int, float)) and fps > 0 else None
        self.modality_path = root / "meta" / "modality.json"
        self.modality = read_json_object(self.modality_path) if self.modality_path.is_file() else None
        for group in _MODALITY_DEFAULT_COLUMN:
            parts = (self.modality or {}).get(group)
            if parts is not None and not (
                isinstance(parts, dict) and all(isinstance(e, dict) for e in parts.values())
            ):
                raise DeasError(
                    f'{self.modality_path}: \'{group}\' must map each part to {{"start": i, "end": j}}, '
                    f"found {json.dumps(parts)[:80]}"
                )

    def modality_part(self, name: str) -> tuple[str, int, int] | None:
        """``"state.eef_pos"`` -> ``(column, start, end)`` from modality.json, or ``None``."""
        group, _, part = name.partition(".")
        if self.modality is None or group not in _MODALITY_DEFAULT_COLUMN or not part:
            return None
        entry = (self.modality.get(group) or {}).get(part)
        if entry is None:
            return None
        try:
            start, stop = int(entry["start"]), int(entry["end"])
        except (KeyError, TypeError, ValueError) as exc:
            raise DeasError(f"{self.modality_path}: {name} needs integer 'start' and 'end'") from exc
        if not 0 <= start < stop:
            raise DeasError(f"{self.modality_path}: {name} has an empty slice [{start}:{stop}]")
        return str(entry.get("original_key") or _MODALITY_DEFAULT_COLUMN[group]), start, stop

    def modality_parts(self) -> list[str]:
        if self.modality is None:
            return []
        return [
            f"{group}.{part}" for group in _MODALITY_DEFAULT_COLUMN for part in self.modality.get(group) or {}
        ]


def read_lerobot(root: Path, spec: KeySpec) -> Rollouts:
    """Read a LeRobot v3.0 / v2.1 folder into a :class:`Rollouts` (see the module docstring)."""
    folder = _Folder(root)
    meta = _read_episodes_meta(folder)
    files = _data_files(folder, meta)
    if not files:
        raise DeasError(f"{root}: empty dataset (no data parquet files under {root / 'data'})")
    first_columns = set(_open_parquet(files[0]).schema_arrow.names)
    if "episode_index" not in first_columns:
        raise DeasError(f"{files[0]}: no 'episode_index' column; not a LeRobot data file")
    plan = _plan(spec, folder, first_columns)
    wanted = {s.column for slices in plan.values() for s in slices} | {"episode_index"}
    wanted |= {c for c in ("frame_index", "task_index") if c in first_columns}

    parts: dict[str, list[np.ndarray]] = {role: [] for role in plan}
    episode_parts, frame_parts, task_parts, rows_per_file, read_files = [], [], [], [], []
    first_shapes: dict[str, tuple[tuple[int, ...], Path]] = {}
    for path in files:
        table = _read_columns(path, sorted(wanted), files[0])
        if table.num_rows == 0:
            continue
        episode = _index_column(table, "episode_index", path)
        frame = (
            _index_column(table, "frame_index", path)
            if "frame_index" in wanted
            else np.zeros(len(episode), dtype=np.int64)
        )
        columns = {name: _column(table, name, path, episode, frame) for name in sorted(wanted)}
        for role, slices in plan.items():
            values = _assemble(role, slices, columns, folder, path, check_info=not read_files)
            shape = values.shape[1:]
            seen = first_shapes.setdefault(role, (shape, path))
            if seen[0] != shape:
                raise DeasError(
                    f"inconsistent {role} dims for key '{_key_of(slices)}': {path} has {list(shape)}, "
                    f"{seen[1]} has {list(seen[0])}"
                )
            if role in ("success", "done"):
                values = as_flags(values, _key_of(slices), path, episode, frame)
            else:
                check_finite(values, _key_of(slices), path, episode, frame)
            parts[role].append(values)
        episode_parts.append(episode)
        frame_parts.append(frame)
        if "task_index" in wanted:
            task_parts.append(columns["task_index"].astype(np.int64, copy=False))
        rows_per_file.append(len(episode))
        read_files.append(path)

    if not episode_parts:
        raise DeasError(f"{root}: empty dataset (0 frames in {len(files)} data files)")
    episode = np.concatenate(episode_parts)
    file_ends = np.cumsum(rows_per_file)

    def file_of(row: int) -> Path:
        return read_files[int(np.searchsorted(file_ends, row, side="right"))]

    starts, lengths, ids = _episode_bounds(episode, file_of)
    frame_index = np.concatenate(frame_parts) if "frame_index" in wanted else None
    if frame_index is not None:
        _check_frame_index(frame_index, episode, starts, lengths, file_of)
    else:
        frame_index = np.arange(len(episode), dtype=np.int64) - np.repeat(starts, lengths)
    episode_success = None
    if meta is not None:
        order = _check_against_meta(meta, ids, lengths, root)
        episode_success = None if meta.success is None else meta.success[order]
    tasks = _episode_tasks(folder, meta, ids, np.concatenate(task_parts)[starts] if task_parts else None)

    data = {role: np.concatenate(arrays) if len(arrays) > 1 else arrays[0] for role, arrays in parts.items()}
    state = data.get("state")
    if state is None:
        state = np.zeros((len(episode), 0), dtype=np.float32)
    keys = {role: _key_of(slices) for role, slices in plan.items() if not role.startswith("extra:")}
    if meta is not None and meta.success_key is not None:
        keys["episode_success"] = meta.success_key
    return Rollouts(
        source=str(root),
        format="lerobot-v3" if folder.version == "v3.0" else "lerobot-v2.1",
        action=data["action"],
        state=state,
        episode_index=ids,
        episode_starts=starts,
        episode_lengths=lengths,
        reward=data.get("reward"),
        success=data.get("success"),
        done=data.get("done"),
        episode_success=episode_success,
        embedding=data.get("embedding"),
        frame_index=frame_index,
        tasks=tasks,
        fps=folder.fps,
        keys=keys,
        extra={role[len("extra:") :]: values for role, values in data.items() if role.startswith("extra:")},
    )


def list_lerobot_keys(root: Path) -> dict[str, dict]:
    """Every feature of a LeRobot folder, ``{key: {"shape": [...], "dtype": str}}`` per frame."""
    folder = _Folder(root)
    keys = {
        name: {"shape": list(ft.get("shape") or []), "dtype": str(ft.get("dtype", "?"))}
        for name, ft in folder.features.items()
    }
    for name in folder.modality_parts():
        column, start, stop = folder.modality_part(name) or ("", 0, 0)
        keys[name] = {"shape": [stop - start], "dtype": keys.get(column, {}).get("dtype", "?"), "of": column}
    return keys


# ----------------------------------------------------------------------------------- metadata


def read_info(root: Path) -> dict:
    """``meta/info.json`` of a LeRobot folder as a dict."""
    info_path = root / "meta" / "info.json"
    try:
        info = json.loads(info_path.read_text())
    except FileNotFoundError as exc:
        raise DeasError(f"{info_path}: file not found") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DeasError(f"{info_path}: cannot read JSON ({exc})") from exc
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise DeasError(f"{info_path}: not a LeRobot info.json (no 'features' mapping)")
    for name, feature in info["features"].items():
        if not isinstance(feature, dict):
            raise DeasError(
                f"{info_path}: feature '{name}' is {json.dumps(feature)}, expected a mapping with "
                "'dtype' and 'shape'"
            )
        shape = feature.get("shape")
        if shape is not None and not (
            isinstance(shape, list)
            and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
        ):
            raise DeasError(
                f"{info_path}: feature '{name}' has shape {json.dumps(shape)}, expected a list of sizes like [3]"
            )
        if not isinstance(feature.get("dtype", ""), str):
            raise DeasError(
                f"{info_path}: feature '{name}' has dtype {json.dumps(feature['dtype'])}, expected a string"
            )
    return info


def chunks_size(info: dict, root: Path) -> int:
    """Episodes per chunk folder of a v2.1 layout (``chunks_size`` of ``meta/info.json``, default 1000)."""
    value = info.get("chunks_size", 1000)
    if value is None:
        return 1000
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise DeasError(
            f"{root / 'meta' / 'info.json'}: 'chunks_size' is {json.dumps(value)}, expected a positive integer"
        )
    return value


def _read_json_lines(path: Path) -> list[dict]:
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DeasError(f"{path}: cannot read ({exc})") from exc
    records = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DeasError(f"{path}: line {number} is not JSON ({exc})") from exc
        if not isinstance(record, dict):
            raise DeasError(f"{path}: line {number} is not a JSON object")
        records.append(record)
    return records


def _open_parquet(path: Path) -> pq.ParquetFile:
    try:
        return pq.ParquetFile(path)
    except FileNotFoundError as exc:
        raise DeasError(f"{path}: file not found") from exc
    except (pa.ArrowException, OSError) as exc:
        raise DeasError(
            f"{path}: cannot read parquet file, truncated or corrupt ({_first_line(exc)})"
        ) from exc


def _read_columns(path: Path, columns: list[str], reference: Path) -> pa.Table:
    handle = _open_parquet(path)
    present = set(handle.schema_arrow.names)
    for name in columns:
        if name not in present:
            raise DeasError(f"{path}: no column '{name}' (which {reference} has)")
    try:
        return handle.read(columns=columns)
    except (pa.ArrowException, OSError) as exc:
        raise DeasError(
            f"{path}: cannot read parquet file, truncated or corrupt ({_first_line(exc)})"
        ) from exc


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _read_episodes_meta(folder: _Folder) -> _EpisodesMeta | None:
    if folder.version == "v3.0":
        files = sorted((folder.root / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            return None
        ids, lengths, tasks, flags = [], [], [], {}
        for path in files:
            handle = _open_parquet(path)
            schema = handle.schema_arrow
            if "episode_index" not in schema.names:
                raise DeasError(f"{path}: no 'episode_index' column in the episodes metadata")
            names = [n for n in schema.names if not n.startswith("stats/")]
            table = _read_columns(path, names, path)
            ids.append(_index_column(table, "episode_index", path))
            if "length" in names:
                lengths.append(_index_column(table, "length", path))
            if "tasks" in names:
                tasks.extend([list(t or []) for t in table.column("tasks").to_pylist()])
            for name in names:
                if "success" in name.lower() and pa.types.is_boolean(schema.field(name).type):
                    flags.setdefault(name, []).append(_bool_column(table, name, path))
        success_key = next((n for n in flags if len(flags[n]) == len(files)), None)
        return _EpisodesMeta(
            source=folder.root / "meta" / "episodes",
            ids=np.concatenate(ids),
            lengths=np.concatenate(lengths) if len(lengths) == len(files) else None,
            tasks=tasks if len(tasks) == sum(len(i) for i in ids) else None,
            success=np.concatenate(flags[success_key]) if success_key else None,
            success_key=success_key,
        )
    path = folder.root / "meta" / "episodes.jsonl"
    if not path.is_file():
        return None
    records = _read_json_lines(path)
    try:
        ids = np.array([int(r["episode_index"]) for r in records], dtype=np.int64)
        lengths = (
            np.array([int(r["length"]) for r in records], dtype=np.int64)
            if all("length" in r for r in records)
            else None
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise DeasError(f"{path}: every line needs an integer 'episode_index' ({exc})") from exc
    success_key = next(
        (
            k
            for k in (records[0] if records else {})
            if "success" in k.lower() and all(isinstance(r.get(k), bool) for r in records)
        ),
        None,
    )
    tasks = [r.get("tasks") for r in records]
    return _EpisodesMeta(
        source=path,
        ids=ids,
        lengths=lengths,
        tasks=[list(t) for t in tasks] if all(isinstance(t, list) for t in tasks) else None,
        success=np.array([r[success_key] for r in records], dtype=bool) if success_key else None,
        success_key=success_key,
    )


def _data_files(folder: _Folder, meta: _EpisodesMeta | None) -> list[Path]:
    if folder.version == "v3.0" or meta is None:
        return sorted((folder.root / "data").glob("*/*.parquet"))
    template = (
        folder.info.get("data_path") or "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    )
    if not isinstance(template, str):
        raise DeasError(
            f"{folder.root / 'meta' / 'info.json'}: 'data_path' is {json.dumps(template)}, expected a string"
        )
    chunk = chunks_size(folder.info, folder.root)
    files = []
    for episode in np.sort(meta.ids):
        try:
            relative = template.format(episode_chunk=int(episode) // chunk, episode_index=int(episode))
        except (KeyError, IndexError, ValueError) as exc:
            raise DeasError(
                f"{folder.root / 'meta' / 'info.json'}: bad data_path template {template!r}"
            ) from exc
        path = folder.root / relative
        if not path.is_file():
            raise DeasError(f"{path}: file not found (episode {int(episode)} of {meta.source})")
        files.append(path)
    return files


def _episode_tasks(
    folder: _Folder, meta: _EpisodesMeta | None, ids: np.ndarray, first_task_index: np.ndarray | None
) -> list[str]:
    if first_task_index is not None:
        table = read_task_table(folder.root, folder.version)
        if table is not None:
            missing = sorted(set(first_task_index.tolist()) - set(table))
            if missing:
                raise DeasError(
                    f"{folder.root / 'meta'}: no task with task_index {missing[0]} in the tasks table"
                )
            return [table[int(i)] for i in first_task_index]
    if meta is not None and meta.tasks is not None:
        by_id = {int(i): (t[0] if t else "") for i, t in zip(meta.ids, meta.tasks, strict=True)}
        return [str(by_id.get(int(i), "")) for i in ids]
    return [""] * len(ids)


def read_task_table(root: Path, version: str) -> dict[int, str] | None:
    """``{task_index: task}`` of a LeRobot folder of ``version`` (``None`` when it has no tasks table)."""
    if version == "v3.0":
        path = root / "meta" / "tasks.parquet"
        if not path.is_file():
            return None
        handle = _open_parquet(path)
        names = handle.schema_arrow.names
        text = "task" if "task" in names else "__index_level_0__"
        if "task_index" not in names or text not in names:
            raise DeasError(f"{path}: expected columns 'task_index' and 'task', found {names}")
        table = _read_columns(path, ["task_index", text], path)
        return dict(
            zip(
                table.column("task_index").to_pylist(),
                (str(t) for t in table.column(text).to_pylist()),
                strict=True,
            )
        )
    path = root / "meta" / "tasks.jsonl"
    if not path.is_file():
        return None
    try:
        return {int(r["task_index"]): str(r["task"]) for r in _read_json_lines(path)}
    except (KeyError, TypeError, ValueError) as exc:
        raise DeasError(f"{path}: every line needs 'task_index' and 'task' ({exc})") from exc


# --------------------------------------------------------------------------- keys and columns


def _plan(spec: KeySpec, folder: _Folder, columns: set[str]) -> dict[str, list[_Slice]]:
    """Resolve each role's key flag into column slices; optional roles that are absent drop out."""
    requests = [(role, getattr(spec, role)) for role in (*_MATRIX_ROLES, *_SCALAR_ROLES)]
    requests += [(f"extra:{key}", key) for key in spec.extra]
    plan = {}
    for role, key in requests:
        if key is None:
            continue
        names = split_keys(key)
        if role in _SCALAR_ROLES and len(names) > 1:
            raise DeasError(f"{FLAGS[role]} takes one key, got {key!r}")
        if spec.is_optional(role) and not all(n in columns or folder.modality_part(n) for n in names):
            continue
        plan[role] = [_resolve(name, role, folder, columns) for name in names]
    return plan


def _resolve(name: str, role: str, folder: _Folder, columns: set[str]) -> _Slice:
    if name in columns:
        return _Slice(name, name)
    part = folder.modality_part(name)
    if part is not None:
        column, start, stop = part
        if column not in columns:
            raise DeasError(
                f"{folder.modality_path}: {name} refers to column '{column}', which the data lacks"
            )
        return _Slice(name, column, start, stop)
    flag = FLAGS[role.partition(":")[0]]
    feature = folder.features.get(name)
    if feature is not None and feature.get("dtype") == "video":
        raise DeasError(
            f"{folder.root}: key '{name}' ({flag}) is a video feature; only parquet columns can be read"
        )
    available = sorted(c for c in columns if c not in _BOOKKEEPING) + folder.modality_parts()
    raise DeasError(f"{folder.root}: no key '{name}' ({flag}); available keys: {', '.join(available)}")


def _key_of(slices: list[_Slice]) -> str:
    return ",".join(s.name for s in slices)


def _index_column(table: pa.Table, name: str, path: Path) -> np.ndarray:
    array = table.column(name)
    if not pa.types.is_integer(array.type):
        raise DeasError(f"{path}: column '{name}' has type {array.type}, expected integers")
    if array.null_count:
        raise DeasError(f"{path}: column '{name}' has {array.null_count} null values")
    return array.to_numpy().astype(np.int64, copy=False)


def _bool_column(table: pa.Table, name: str, path: Path) -> np.ndarray:
    array = table.column(name)
    if array.null_count:
        raise DeasError(f"{path}: column '{name}' has {array.null_count} null values")
    return array.to_numpy().astype(bool, copy=False)


def _column(table: pa.Table, name: str, path: Path, episode: np.ndarray, frame: np.ndarray) -> np.ndarray:
    try:
        return _to_numpy(table.column(name))
    except _RowProblem as exc:
        row = min(exc.row, len(episode) - 1)
        raise DeasError(
            f"{path}: key '{name}' {exc.message} at episode {int(episode[row])} frame {int(frame[row])}"
        ) from exc


def _to_numpy(array: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """``(N, ...)`` numpy view of a numeric, boolean or (nested, equal-length) list column.

    Float nulls become NaN (reported by the NaN check); other nulls raise :class:`_RowProblem`.
    """
    if isinstance(array, pa.ChunkedArray):
        array = array.combine_chunks()
    if isinstance(array, pa.ExtensionArray):
        array = array.storage
    kind = array.type
    is_list = pa.types.is_list(kind) or pa.types.is_large_list(kind) or pa.types.is_fixed_size_list(kind)
    if is_list:
        if array.null_count:
            raise _RowProblem(_first_null(array), "has a null value")
        rows = len(array)
        if pa.types.is_fixed_size_list(kind):
            width = kind.list_size
        else:
            lengths = pc.list_value_length(array).to_numpy()
            width = int(lengths[0]) if rows else 0
            ragged = np.flatnonzero(lengths != width)
            if ragged.size:
                raise _RowProblem(
                    int(ragged[0]), f"has rows of different lengths ({width} and {int(lengths[ragged[0]])})"
                )
        try:
            values = _to_numpy(array.flatten())
        except _RowProblem as exc:
            raise _RowProblem(exc.row // max(width, 1), exc.message) from exc
        return values.reshape(rows, width, *values.shape[1:])
    if pa.types.is_floating(kind):
        if array.null_count:
            array = pc.fill_null(array, pa.scalar(float("nan"), kind))
        return array.to_numpy(zero_copy_only=False)
    if pa.types.is_integer(kind) or pa.types.is_boolean(kind):
        if array.null_count:
            raise _RowProblem(_first_null(array), "has a null value")
        return array.to_numpy(zero_copy_only=False)
    raise _RowProblem(0, f"has type {kind}, which is not numeric")


def _first_null(array: pa.Array) -> int:
    return int(np.argmax(pc.is_null(array).to_numpy(zero_copy_only=False)))


def _assemble(
    role: str,
    slices: list[_Slice],
    columns: dict[str, np.ndarray],
    folder: _Folder,
    path: Path,
    *,
    check_info: bool,
) -> np.ndarray:
    """One role's values of one file: ``(N, D)`` float32 for action/state/embedding, ``(N,)`` for
    reward (float32) and success / done (as stored: the caller checks and converts them to bool),
    native dtype for extra keys.

    With ``check_info`` the per-frame shape must match ``meta/info.json`` (done for the first
    file; later files are compared with the first one)."""
    pieces = []
    for item in slices:
        values = columns[item.column]
        feature = folder.features.get(item.column) or {}
        shape = feature.get("shape")
        if (
            check_info
            and item.start is None
            and shape
            and int(np.prod(shape)) != int(np.prod(values.shape[1:]))
        ):
            raise DeasError(
                f"{path}: key '{item.column}' has shape {list(values.shape[1:]) or [1]} per frame, "
                f"but meta/info.json says {list(shape)}"
            )
        if item.start is not None:
            flat = _rows(values)
            if item.stop > flat.shape[1]:
                raise DeasError(
                    f"{folder.modality_path}: {item.name} is [{item.start}:{item.stop}] but '{item.column}' "
                    f"in {path} has {flat.shape[1]} dims"
                )
            values = flat[:, item.start : item.stop]
        pieces.append(values)
    if role in _SCALAR_ROLES:
        values = pieces[0]
        if values.ndim > 1 and int(np.prod(values.shape[1:])) != 1:
            raise DeasError(
                f"{path}: key '{slices[0].name}' ({FLAGS[role]}) has shape {list(values.shape[1:])} per frame, "
                "expected a scalar"
            )
        values = values.reshape(len(values))
        return values.astype(np.float32, copy=False) if role == "reward" else values
    if role in _MATRIX_ROLES:
        pieces = [_rows(p).astype(np.float32, copy=False) for p in pieces]
        return pieces[0] if len(pieces) == 1 else np.concatenate(pieces, axis=1)
    if len(pieces) == 1:
        return pieces[0]
    return np.concatenate([_rows(p) for p in pieces], axis=1)


# ----------------------------------------------------------------------------------- episodes


def _episode_bounds(episode: np.ndarray, file_of) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(starts, lengths, ids)`` of the runs of equal ``episode_index``; each id must run once."""
    if len(episode) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty
    starts = np.concatenate([[0], np.flatnonzero(episode[1:] != episode[:-1]) + 1]).astype(np.int64)
    lengths = np.diff(np.append(starts, len(episode))).astype(np.int64)
    ids = episode[starts]
    unique, first, counts = np.unique(ids, return_index=True, return_counts=True)
    if (counts > 1).any():
        repeated = int(unique[np.argmax(counts > 1)])
        second = int(np.flatnonzero(ids == repeated)[1])
        raise DeasError(
            f"{file_of(int(starts[second]))}: the frames of episode {repeated} are not contiguous "
            f"(episode_index {repeated} appears again at row {int(starts[second])})"
        )
    return starts, lengths, ids


def _check_frame_index(frame: np.ndarray, episode: np.ndarray, starts, lengths, file_of) -> None:
    expected = np.arange(len(frame), dtype=np.int64) - np.repeat(starts, lengths)
    bad = np.flatnonzero(frame != expected)
    if bad.size:
        row = int(bad[0])
        raise DeasError(
            f"{file_of(row)}: frame_index of episode {int(episode[row])} does not run 0..length-1 "
            f"(found {int(frame[row])} where {int(expected[row])} was expected)"
        )


def _check_against_meta(meta: _EpisodesMeta, ids: np.ndarray, lengths: np.ndarray, root: Path) -> np.ndarray:
    """Check the data's episodes against the metadata; returns, per data episode, its meta row."""
    order = np.argsort(meta.ids, kind="stable")
    sorted_ids = meta.ids[order]
    position = np.searchsorted(sorted_ids, ids)
    position = np.minimum(position, max(len(sorted_ids) - 1, 0))
    known = (sorted_ids[position] == ids) if len(sorted_ids) else np.zeros(len(ids), dtype=bool)
    if not known.all():
        stray = int(ids[np.argmax(~known)])
        raise DeasError(f"{meta.source}: data has episode {stray}, which the episodes metadata does not list")
    if len(ids) != len(meta.ids):
        missing = sorted(set(meta.ids.tolist()) - set(ids.tolist()))
        raise DeasError(
            f"{meta.source}: episode {missing[0]} is listed but no data file under {root / 'data'} has it"
        )
    rows = order[position]
    if meta.lengths is not None:
        mismatch = np.flatnonzero(meta.lengths[rows] != lengths)
        if mismatch.size:
            e = int(mismatch[0])
            raise DeasError(
                f"{meta.source}: episode {int(ids[e])} has length {int(meta.lengths[rows[e]])} "
                f"but its data has {int(lengths[e])} frames"
            )
    return rows


def _rows(values: np.ndarray) -> np.ndarray:
    """``(N, ...)`` -> ``(N, prod(...))``, also for ``N = 0``."""
    return values.reshape(len(values), int(np.prod(values.shape[1:], dtype=np.int64)))
