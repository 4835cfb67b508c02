"""The on-disk embedding cache: ``deas-vla embed`` writes it once, every critic run reads it.

Layout of ``cache/``::

    meta.json                 format, encoder fingerprint, dataset fingerprint, shard plan, status
    index.safetensors         episode_index (T,) int64, frame_index (T,) int64: row r <-> (episode, frame)
    shards/shard-00000.safetensors   while writing: embedding (n_i, D) float32 per group of episodes
    embeddings.safetensors    when complete: embedding (T, D) float32, rows in dataset order

Rows follow the dataset order of :func:`deas_vla.data.load.load_rollouts`. Shards are written to a
temporary file and renamed, so an interrupted run leaves only whole shards; ``--resume`` computes
only the missing ones (batches never cross shards, so a resumed cache equals one written in one
go). When every shard exists they are joined into ``embeddings.safetensors`` (streamed, also
atomic) and removed. A cache is bound to one encoder fingerprint (which includes the model's
precision) and one dataset fingerprint: frame count, the (episode, frame) index, a hash of the
actions, and hashes of every input the encoder read (its state keys' values, the task
instructions when it reads them, and each camera's video files, whole, or image cells). Writing
with another encoder into it, or reading it for another dataset or for changed observations, is
refused. No NaN/inf is ever written, and the values are checked again, shard by shard, on load.

Several processes (``accelerate launch`` / ``torchrun``, or ``--num-shards K --shard-index i`` for
SLURM array tasks): process ``i`` of ``K`` writes the shards ``j`` with ``j % K == i``, with no
communication between processes; ``meta.json`` and the index are created once under a ``flock``
on ``.embed.lock``, and the last process to finish joins the shards, so the cache is byte-identical
to a one-process cache. ``--resume`` continues an unfinished cache with any process count.

:func:`load_embedding_cache` memory-maps ``embeddings.safetensors`` (copy-on-write), so a critic
run reads the features without loading them all and calls no encoder.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import torch

from deas_vla.checkpoint import atomic_write_json
from deas_vla.config import Command, option
from deas_vla.data.episodes import Rollouts
from deas_vla.data.keys import check_finite
from deas_vla.embeddings.base import Encoder
from deas_vla.errors import DeasError
from deas_vla.fingerprint import (
    array_digest,
    check_fingerprint,
    dataset_fingerprint,
    describe_encoder,
    row_index,
    text_digest,
)

CACHE_FORMAT = "deas-vla-embedding-cache"
CACHE_VERSION = 2
META_FILE = "meta.json"
INDEX_FILE = "index.safetensors"
EMBEDDINGS_FILE = "embeddings.safetensors"
SHARD_DIR = "shards"
LOCK_FILE = ".embed.lock"
TENSOR_NAME = "embedding"

# meta.json fields and their JSON types; every one is checked before it is used.
_META_FIELDS = {
    "complete": bool,
    "encoder": dict,
    "dataset": dict,
    "dim": int,
    "num_frames": int,
    "shards": list,
}
_DATASET_FIELDS = {
    "source": str,
    "format": str,
    "num_episodes": int,
    "num_frames": int,
    "index_hash": str,
    "action_key": str,
    "action_hash": str,
    "inputs": dict,
}
_INPUT_NAMES = {
    "state_hash": "values of the state keys {state_keys}",
    "task_hash": "task instructions",
    "image_hashes": "camera frames (video files or image cells)",
}


# ---- fingerprints ---------------------------------------------------------------------------------
def inputs_fingerprint(source: _Source, state_keys: Sequence[str], reads_task: bool) -> dict[str, Any]:
    """Hashes of everything an encoder reads from the dataset, in (episode, frame) order.

    ``state_hash``: the ``(T, P)`` values of ``state_keys``; ``task_hash`` (when ``reads_task``):
    every row's instruction; ``image_hashes``: per camera, the frames' video files (whole content,
    relative paths, offsets, row timestamps) or image cells. Row order does not matter.
    """
    r = source.rollouts
    episodes, frames = row_index(r)
    order = np.lexsort((frames, episodes))
    out: dict[str, Any] = {"state_keys": list(state_keys), "image_keys": list(source.image_keys)}
    if state_keys:
        out["state_hash"] = array_digest(r.state[order])
    if reads_task:
        out["task_hash"] = text_digest(source.tasks[order])
    if source.frames is not None:
        out["image_hashes"] = {k: source.frames.camera_digest(k) for k in source.image_keys}
    return out


# ---- safetensors helpers ------------------------------------------------------------------------
def _write_streamed(
    path: Path, shape: tuple[int, int], chunks: Iterator[np.ndarray], metadata: dict[str, str]
) -> None:
    """Write one float32 tensor ``TENSOR_NAME`` of ``shape`` as safetensors from row chunks, atomically."""
    nbytes = int(shape[0]) * int(shape[1]) * 4
    header = {
        TENSOR_NAME: {"dtype": "F32", "shape": list(shape), "data_offsets": [0, nbytes]},
        "__metadata__": metadata,
    }
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    written = 0
    try:
        with open(tmp, "wb") as fh:
            fh.write(len(raw).to_bytes(8, "little"))
            fh.write(raw)
            for chunk in chunks:
                data = np.ascontiguousarray(chunk, dtype="<f4")
                fh.write(data.tobytes())
                written += data.nbytes
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise DeasError(
            f"{path}: cannot write ({exc.strerror or exc}); the shards are kept: free space (or raise the "
            "file-size limit) and rerun with --resume"
        ) from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if written != nbytes:
        tmp.unlink()
        raise DeasError(f"{path}: wrote {written} bytes of embeddings, expected {nbytes}")
    os.replace(tmp, path)


def _memmap(path: Path) -> np.ndarray:
    """``(T, D)`` float32 copy-on-write memory map of the tensor in a safetensors file."""
    try:
        with open(path, "rb") as fh:
            n = int.from_bytes(fh.read(8), "little")
            header = json.loads(fh.read(n))
        entry = header[TENSOR_NAME]
        dtype, shape, (start, end) = entry["dtype"], entry["shape"], entry["data_offsets"]
        shape = tuple(int(s) for s in shape)
        start, end = int(start), int(end)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DeasError(f"{path}: not a readable embedding file ({type(exc).__name__}: {exc})") from exc
    if dtype != "F32" or len(shape) != 2:
        raise DeasError(f"{path}: expected a 2-d F32 '{TENSOR_NAME}', found {dtype} {list(shape)}")
    if end - start != shape[0] * shape[1] * 4 or path.stat().st_size < 8 + n + end:
        raise DeasError(f"{path}: truncated ({path.stat().st_size} bytes for a {shape} tensor)")
    return np.memmap(path, dtype="<f4", mode="c", offset=8 + n + start, shape=shape)


def _read_meta(cache_dir: Path) -> dict:
    """``meta.json`` of a cache, every field checked; DeasError naming the file and field."""
    path = cache_dir / META_FILE
    if not path.is_file():
        raise DeasError(
            f"{cache_dir}: not an embedding cache (no {META_FILE}); build one with `deas-vla embed`"
        )
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DeasError(f"{path}: cannot read ({exc})") from exc
    if not isinstance(meta, dict):
        raise DeasError(f"{path}: expected a JSON object, found {type(meta).__name__}")
    if meta.get("format") != CACHE_FORMAT or meta.get("version") != CACHE_VERSION:
        raise DeasError(
            f"{path}: not a deas-vla embedding cache of version {CACHE_VERSION} "
            f"(format {meta.get('format')!r}, version {meta.get('version')!r}); "
            "build it again with `deas-vla embed`"
        )
    _check_fields(meta, _META_FIELDS, path, "")
    _check_fields(meta["dataset"], _DATASET_FIELDS, path, "dataset.")
    inputs = meta["dataset"]["inputs"]
    for key in ("state_keys", "image_keys"):
        if not isinstance(inputs.get(key), list) or not all(isinstance(k, str) for k in inputs[key]):
            raise DeasError(
                f"{path}: 'dataset.inputs.{key}' is {_show(inputs.get(key))}, expected a list of keys"
            )
    for i, shard in enumerate(meta["shards"]):
        where = f"shards[{i}]"
        if not isinstance(shard, dict):
            raise DeasError(f"{path}: '{where}' is {_show(shard)}, expected an object")
        file = shard.get("file")
        parts = PurePosixPath(file).parts if isinstance(file, str) else ()
        if len(parts) != 2 or parts[0] != SHARD_DIR or parts[1] in ("..", "."):
            raise DeasError(f"{path}: '{where}.file' is {_show(file)}, expected '{SHARD_DIR}/<name>'")
        for key in ("episodes", "rows"):
            pair = shard.get(key)
            if not (
                isinstance(pair, list)
                and len(pair) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) for v in pair)
                and 0 <= pair[0] <= pair[1]
            ):
                raise DeasError(f"{path}: '{where}.{key}' is {_show(pair)}, expected [first, end]")
    processes = meta.get("processes", 1)
    if not isinstance(processes, int) or isinstance(processes, bool) or processes < 1:
        raise DeasError(f"{path}: 'processes' is {_show(processes)}, expected a count >= 1")
    ends = [(0, 0)] + [(s["episodes"][1], s["rows"][1]) for s in meta["shards"]]
    starts = [(s["episodes"][0], s["rows"][0]) for s in meta["shards"]]
    total = (meta["dataset"]["num_episodes"], meta["num_frames"])
    if not meta["shards"] or starts != ends[:-1] or ends[-1] != total:
        raise DeasError(
            f"{path}: 'shards' do not cover episodes 0..{total[0]} and rows 0..{total[1]} one after another"
        )
    return meta


def _check_fields(record: dict, fields: dict[str, type], path: Path, prefix: str) -> None:
    for key, kind in fields.items():
        value = record.get(key)
        if not isinstance(value, kind) or (kind is int and (isinstance(value, bool) or value < 0)):
            expected = {
                bool: "true or false",
                dict: "an object",
                list: "a list",
                int: "a count",
                str: "a string",
            }
            raise DeasError(f"{path}: '{prefix}{key}' is {_show(value)}, expected {expected[kind]}")


def _show(value: Any) -> str:
    text = json.dumps(value, default=str)
    return text if len(text) <= 60 else text[:57] + "..."


def _dataset_mismatch(expected: dict, actual: dict) -> str | None:
    keys = ("format", "num_episodes", "num_frames", "index_hash", "action_key", "action_hash")
    diffs = [
        f"{k}: {expected.get(k)!r} vs {actual.get(k)!r}" for k in keys if expected.get(k) != actual.get(k)
    ]
    inputs = _inputs_mismatch(expected["inputs"], actual["inputs"])
    return "; ".join(diffs + ([inputs] if inputs else [])) or None


def _inputs_mismatch(expected: dict, actual: dict) -> str | None:
    """Which encoder inputs differ between two :func:`inputs_fingerprint` records, in words."""
    if expected.get("state_keys") != actual.get("state_keys") or expected.get("image_keys") != actual.get(
        "image_keys"
    ):
        return (
            f"encoder inputs: state keys {expected.get('state_keys')} and cameras {expected.get('image_keys')} "
            f"vs {actual.get('state_keys')} and {actual.get('image_keys')}"
        )
    diffs = []
    for key, words in _INPUT_NAMES.items():
        if expected.get(key) != actual.get(key):
            if key == "image_hashes" and isinstance(expected.get(key), dict):
                cams = [k for k in expected[key] if expected[key].get(k) != (actual.get(key) or {}).get(k)]
                words = f"frames of camera(s) {cams} (video files or image cells)"
            diffs.append(words.format(state_keys=expected.get("state_keys")))
    return f"different {', '.join(diffs)}" if diffs else None


# ---- writing --------------------------------------------------------------------------------------
def _plan_shards(lengths: np.ndarray, shard_frames: int) -> list[dict[str, Any]]:
    """Consecutive groups of whole episodes with at least ``shard_frames`` rows (the last may be smaller)."""
    shards, first, row, size = [], 0, 0, 0
    for e, n in enumerate(lengths.tolist()):
        size += n
        if size >= shard_frames or e == len(lengths) - 1:
            name = f"{SHARD_DIR}/shard-{len(shards):05d}.safetensors"
            shards.append({"file": name, "episodes": [first, e + 1], "rows": [row, row + size]})
            first, row, size = e + 1, row + size, 0
    return shards


def _shard_is_valid(path: Path, rows: int, dim: int) -> bool:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="numpy") as f:
            return tuple(f.get_slice(TENSOR_NAME).get_shape()) == (rows, dim)
    except Exception:  # a foreign or damaged file: recompute the shard
        return False


class _Source:
    """Per-episode inputs of an encoder: camera frames, tasks and state, in ``rollouts`` order.

    Args:
        dataset: the dataset folder or file (camera frames are read from it).
        rollouts: its rows, with ``state`` holding the encoder's state keys (``P = 0``: none).
        image_keys: cameras to read.
        history: frames of context per row (see :attr:`Encoder.history`).

    Attributes:
        tasks: ``(T,)`` every row's instruction (the data's ``task_index`` when there are cameras,
            else its episode's task).
    """

    def __init__(
        self, dataset: Path, rollouts: Rollouts, image_keys: Sequence[str], history: int = 1
    ) -> None:
        self.rollouts = rollouts
        self.image_keys = tuple(image_keys)
        self.history = int(history)
        self.frames = None
        self.frame_episodes: list[int] = []
        self.tasks = np.repeat(np.asarray(rollouts.tasks, dtype=object), rollouts.episode_lengths)
        if self.image_keys:
            from deas_vla.embeddings.video import LeRobotFrames

            self.frames = f = LeRobotFrames(dataset)
            f.check_keys(list(self.image_keys))
            position = {int(ep): i for i, ep in enumerate(f.episode_ids)}
            frame_index = row_index(rollouts)[1]
            for e, ep_id in enumerate(rollouts.episode_index.tolist()):
                fe = position.get(int(ep_id))
                start, n = int(rollouts.episode_starts[e]), int(rollouts.episode_lengths[e])
                if fe is None or not np.array_equal(
                    f.rows.frame_index[f.episode_starts[fe] : f.episode_starts[fe] + f.episode_lengths[fe]],
                    frame_index[start : start + n],
                ):
                    raise DeasError(
                        f"{f.root}: the frames of episode {ep_id} in data/ disagree with the dataset index"
                    )
                self.frame_episodes.append(fe)
                self.tasks[start : start + n] = f.rows.task[int(f.episode_starts[fe]) :][:n]

    def episode(self, e: int) -> tuple[dict[str, np.ndarray], list[str], np.ndarray | None]:
        r = self.rollouts
        rows = slice(int(r.episode_starts[e]), int(r.episode_starts[e] + r.episode_lengths[e]))
        state = r.state[rows] if r.state_dim else None
        tasks = [str(t) for t in self.tasks[rows]]
        images: dict[str, np.ndarray] = {}
        if self.frames is not None:
            images = {k: self.frames.episode_frames(self.frame_episodes[e], k) for k in self.image_keys}
        if (
            self.history > 1
        ):  # row t gets frames t-history+1 .. t of its episode, the first repeated at the start
            n = int(r.episode_lengths[e])
            idx = np.maximum(np.arange(n)[:, None] + np.arange(1 - self.history, 1)[None, :], 0)
            images = {k: v[idx] for k, v in images.items()}
            state = None if state is None else state[idx]
        return images, tasks, state

    def batches(
        self, first: int, last: int, batch_size: int
    ) -> Iterator[tuple[dict, list[str], torch.Tensor | None]]:
        """Batches of at most ``batch_size`` rows over episodes ``first..last-1`` (episodes may share a batch)."""
        buf: list[tuple[dict[str, np.ndarray], list[str], np.ndarray | None]] = []
        held = 0
        for e in range(first, last):
            item = self.episode(e)
            buf.append(item)
            held += len(item[1])
            while held >= batch_size:
                batch, buf, held = _take(buf, batch_size)
                yield batch
        if held:
            batch, _, _ = _take(buf, held)
            yield batch


def _take(buf: list, n: int) -> tuple[tuple[dict, list[str], torch.Tensor | None], list, int]:
    """Split the first ``n`` rows off the buffered episodes; return (batch, rest, rows left)."""
    images: dict[str, list[np.ndarray]] = {}
    tasks: list[str] = []
    states: list[np.ndarray] = []
    rest = []
    need = n
    for imgs, tks, st in buf:
        if need <= 0:
            rest.append((imgs, tks, st))
            continue
        k = min(need, len(tks))
        for key, arr in imgs.items():
            images.setdefault(key, []).append(arr[:k])
        tasks.extend(tks[:k])
        if st is not None:
            states.append(st[:k])
        if k < len(tks):
            rest.append(
                ({key: arr[k:] for key, arr in imgs.items()}, tks[k:], None if st is None else st[k:])
            )
        need -= k
    batch_images = {  # (..., H, W, C) -> (..., C, H, W)
        key: torch.from_numpy(np.concatenate(parts)).movedim(-1, -3).contiguous()
        for key, parts in images.items()
    }
    state = torch.from_numpy(np.concatenate(states).astype(np.float32)) if states else None
    return (batch_images, tasks, state), rest, sum(len(t) for _, t, _ in rest)


def launched_split() -> tuple[int, int] | None:
    """``(processes, index)`` of a process started by ``accelerate launch`` / ``torchrun`` (their
    ``WORLD_SIZE`` and ``RANK``), ``None`` outside such a launch (or for a launch of one process)."""
    try:
        world, rank = int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0"))
    except ValueError:
        return None
    return (world, rank) if world > 1 else None


def resolve_split(num_shards: int | None, shard_index: int | None) -> tuple[int, int]:
    """``(K, i)``: this process embeds part ``i`` of ``K``, from ``--num-shards/--shard-index``, else
    from the launcher (``accelerate launch``, ``torchrun``), else ``(1, 0)``. DeasError for a
    half-given, out-of-range or launcher-contradicting pair."""
    launched = launched_split()
    if num_shards is None and shard_index is None:
        return launched or (1, 0)
    if num_shards is None or shard_index is None:
        raise DeasError("--num-shards and --shard-index go together (e.g. --num-shards 4 --shard-index 0)")
    if num_shards < 1:
        raise DeasError(f"--num-shards must be >= 1, got {num_shards}")
    if not 0 <= shard_index < num_shards:
        raise DeasError(
            f"--shard-index must be in 0..{num_shards - 1} for --num-shards {num_shards}, got {shard_index}"
        )
    if launched is not None and launched != (num_shards, shard_index):
        raise DeasError(
            f"this is process {launched[1]} of {launched[0]} of a launcher (WORLD_SIZE/RANK), but "
            f"--num-shards {num_shards} --shard-index {shard_index} says otherwise; give one or the other"
        )
    return num_shards, shard_index


def _ours(name: str) -> bool:
    """A name ``embed`` itself puts in a cache folder (so a sibling process may find it there)."""
    return name in (META_FILE, INDEX_FILE, SHARD_DIR, LOCK_FILE) or (
        name.startswith(".") and (name.endswith(".tmp") or ".tmp-" in name)
    )


@contextmanager
def _locked(out: Path) -> Iterator[None]:
    """An exclusive ``flock`` on ``<out>/.embed.lock`` between the processes writing one cache
    (released by the kernel when a holder dies, so a kill never leaves it held)."""
    import fcntl

    fd = os.open(out / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def write_embedding_cache(
    dataset: str | Path,
    encoder: Encoder,
    output: str | Path,
    *,
    batch_size: int = 32,
    shard_frames: int = 2048,
    resume: bool = False,
    progress: bool = True,
    num_shards: int = 1,
    shard_index: int = 0,
) -> Path:
    """Embed every frame of ``dataset`` with ``encoder`` into the cache folder ``output``.

    ``resume=True`` continues an unfinished cache of the same encoder and dataset, computing only
    the shards that are missing. A complete cache of the same encoder and dataset is left as is.
    Returns ``output``. Raises DeasError for a cache of another encoder or dataset (or of other
    observations), a folder that is not a cache, camera or state keys the dataset lacks,
    unreadable videos, and an encoder that returns NaN/inf (nothing of it is written).

    Several processes: process ``shard_index`` of ``num_shards`` (K) writes the shards ``j`` with
    ``j % K == shard_index`` and nothing else; they need no communication (``accelerate launch``,
    SLURM array tasks). The first to arrive creates ``meta.json`` and the index (under a ``flock``
    on ``.embed.lock``); the last to finish joins every shard into ``embeddings.safetensors``,
    so the cache is byte-identical to a one-process cache. A process that finds an unfinished cache
    of the same encoder, dataset and process count, none of whose own shards are written yet, joins
    it (its siblings started it); otherwise an unfinished cache needs ``resume``, which works with
    any process count. More processes than shards is refused.
    """
    from tqdm.auto import tqdm

    from deas_vla.data.load import load_rollouts

    if batch_size < 1 or shard_frames < 1:
        raise DeasError(f"--batch-size ({batch_size}) and --shard-frames ({shard_frames}) must be >= 1")
    k, me = int(num_shards), int(shard_index)
    if k < 1 or not 0 <= me < k:
        raise DeasError(f"shard_index {me} of num_shards {k}: need num_shards >= 1 and 0 <= shard_index < it")
    say = print if k == 1 else (lambda msg: print(f"embed [process {me} of {k}]: {msg}", flush=True))
    dataset, out = Path(dataset), Path(output)
    rollouts = load_rollouts(
        dataset,
        state_key=",".join(encoder.state_keys) or None,
        reward_key=None,
        success_key=None,
        done_key=None,
    )
    # checks camera keys and hashes the inputs before anything is written
    source = _Source(dataset, rollouts, encoder.image_keys, encoder.history)
    enc_fp = encoder.fingerprint
    ds_fp = dataset_fingerprint(
        rollouts, inputs=inputs_fingerprint(source, encoder.state_keys, encoder.reads_task)
    )
    plan = _plan_shards(rollouts.episode_lengths, shard_frames)
    if not (out / META_FILE).is_file():
        if k > len(plan):
            raise DeasError(
                f"{k} processes but {dataset} makes only {len(plan)} shard(s) of whole episodes at "
                f"--shard-frames {shard_frames}: run at most {len(plan)} processes (--num_processes or "
                "--num-shards), or lower --shard-frames"
            )
        if out.exists() and (not out.is_dir() or not all(_ours(p.name) for p in out.iterdir())):
            raise DeasError(f"{out}: exists and is not an embedding cache; refusing to write into it")
    out.mkdir(parents=True, exist_ok=True)
    with _locked(out):
        created = not (out / META_FILE).is_file()
        if created:  # first here: sweep what a killed creation left, then index and meta.json
            for stale in out.glob(".*.tmp"):
                stale.unlink(missing_ok=True)
            episodes, frames = row_index(rollouts)
            meta = {
                "format": CACHE_FORMAT,
                "version": CACHE_VERSION,
                "complete": False,
                "encoder": enc_fp,
                "dataset": ds_fp,
                "dim": encoder.dim,
                "num_frames": rollouts.num_frames,
                "dtype": "float32",
                "shard_frames": int(shard_frames),
                "shards": plan,
                "processes": k,
            }
            (out / SHARD_DIR).mkdir(exist_ok=True)
            _save_tensors(
                {"episode_index": episodes, "frame_index": frames},
                out / INDEX_FILE,
                out / f".{INDEX_FILE}.{os.getpid()}.tmp",
                "nothing else was written",
            )
            atomic_write_json(meta, out / META_FILE)
        else:
            meta = _open_for_writing(out, enc_fp, ds_fp)
    if meta["complete"]:
        say(f"{out}: embedding cache already complete ({meta['num_frames']} frames x {meta['dim']})")
        _finish(out, meta, rollouts, say)
        return out
    shards = meta["shards"]
    if k > len(shards):
        raise DeasError(
            f"{out}: {k} processes but the cache has only {len(shards)} shard(s) (its plan is kept on "
            f"resume): run at most {len(shards)} processes (--num_processes or --num-shards)"
        )
    dim = int(meta["dim"])
    valid = [_shard_is_valid(out / s["file"], s["rows"][1] - s["rows"][0], dim) for s in shards]
    mine = [j for j in range(len(shards)) if j % k == me]
    if not created:
        before = meta.get("processes")
        joining = not resume and k > 1 and before == k and not any(valid[j] for j in mine)
        if not resume and not joining:
            started = (
                f" (started by {before} processes; it may be resumed with any count)" if before != k else ""
            )
            raise DeasError(
                f"{out}: holds an unfinished embedding cache of this encoder{started}; pass --resume to "
                "continue it"
            )
        done = sum(valid)
        if joining:
            say(
                f"joining the unfinished cache its sibling processes started ({done} of {len(shards)} shards written)"
            )
        elif before not in (None, k):
            say(
                f"resuming a cache started by {before} process(es) with {k}: {done} of {len(shards)} shards are "
                f"kept, the rest are redistributed (shard j to process j mod {k})"
            )
    (out / SHARD_DIR).mkdir(exist_ok=True)
    for j in mine:  # only this process writes these shards, so their leftovers are stale
        for stale in (out / SHARD_DIR).glob(f".{PurePosixPath(shards[j]['file']).name}.tmp-*"):
            stale.unlink(missing_ok=True)

    row_episode, row_frame = row_index(rollouts)
    todo = [shards[j] for j in mine if not valid[j]]
    total = sum(shards[j]["rows"][1] - shards[j]["rows"][0] for j in mine)
    left = sum(s["rows"][1] - s["rows"][0] for s in todo)
    if k > 1:  # every process says what it writes, whichever of them created the cache
        say(f"writing {len(todo)} of its {len(mine)} shards ({left} frames)")
    bar = tqdm(
        total=total,
        initial=total - left,
        unit="frame",
        desc="embed" if k == 1 else f"embed {me}/{k}",
        disable=not progress,
    )
    try:
        for shard in todo:
            parts, row = [], shard["rows"][0]
            for images, tasks, state in source.batches(*shard["episodes"], batch_size):
                emb = encoder.encode(images, tasks, state)
                if emb.ndim != 2 or emb.shape != (len(tasks), dim):
                    raise DeasError(
                        f"encoder returned {tuple(emb.shape)} for {len(tasks)} frames, expected (B, {dim})"
                    )
                values = emb.detach().to("cpu", torch.float32).numpy()
                rows = slice(row, row + len(tasks))
                check_finite(
                    values,
                    TENSOR_NAME,
                    f"encoder {describe_encoder(enc_fp)} on {dataset}",
                    row_episode[rows],
                    row_frame[rows],
                )
                parts.append(values)
                row += len(tasks)
                bar.update(len(tasks))
            path = out / shard["file"]
            tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
            _save_tensors({TENSOR_NAME: np.concatenate(parts)}, path, tmp, "the shards written so far are kept")
    finally:
        bar.close()  # before any error line, so it starts a line of its own
    _finish(out, meta, rollouts, say)
    return out


def _save_tensors(tensors: dict[str, np.ndarray], path: Path, tmp: Path, kept: str) -> None:
    """Write ``tensors`` to ``tmp`` and rename it to ``path``; a write that fails (a full disk, a
    file-size limit) leaves no file and is one DeasError naming ``path`` and saying what is ``kept``."""
    from safetensors.numpy import save_file

    try:
        save_file(tensors, str(tmp))
        os.replace(tmp, path)
    except Exception as exc:  # safetensors reports a failed write as its own SafetensorError
        tmp.unlink(missing_ok=True)
        raise DeasError(
            f"{path}: cannot write ({str(exc).strip() or type(exc).__name__}); {kept}: free space (or raise "
            "the file-size limit) and rerun with --resume"
        ) from exc


def _finish(out: Path, meta: dict, rollouts: Rollouts, say: Callable[[str], None]) -> bool:
    """Join the shards into ``embeddings.safetensors`` once every shard is written (by whichever
    process gets here last, under the lock); ``True`` when the cache is complete."""
    from safetensors import safe_open

    with _locked(out):
        if (out / META_FILE).is_file():
            meta = _read_meta(out)
        if meta["complete"]:
            (out / LOCK_FILE).unlink(missing_ok=True)
            return True
        dim = int(meta["dim"])
        missing = [
            s
            for s in meta["shards"]
            if not _shard_is_valid(out / s["file"], s["rows"][1] - s["rows"][0], dim)
        ]
        if missing:
            say(
                f"this process's shards are written; {len(missing)} of {len(meta['shards'])} shards are still "
                "being written by the other processes (the last one to finish joins them)"
            )
            return False
        row_episode, row_frame = row_index(rollouts)

        def chunks() -> Iterator[np.ndarray]:
            for s in meta["shards"]:
                path = out / s["file"]
                with safe_open(str(path), framework="numpy") as f:
                    values = f.get_tensor(TENSOR_NAME)
                rows = slice(*s["rows"])
                _check_cached(values, path, row_episode[rows], row_frame[rows])
                yield values

        for stale in out.glob(f".{EMBEDDINGS_FILE}.tmp-*"):
            stale.unlink(missing_ok=True)
        _write_streamed(out / EMBEDDINGS_FILE, (meta["num_frames"], dim), chunks(), {"format": CACHE_FORMAT})
        meta.pop("processes", None)  # how it was written is not part of what it is
        meta["complete"] = True
        atomic_write_json(meta, out / META_FILE)
        for s in meta["shards"]:
            (out / s["file"]).unlink()
        shutil.rmtree(out / SHARD_DIR)
        (out / LOCK_FILE).unlink(missing_ok=True)
    return True


def _check_cached(values: np.ndarray, path: Path, episodes: np.ndarray, frames: np.ndarray) -> None:
    """DeasError naming ``path`` and the (episode, frame) of the first cached row ``(n, D)`` with NaN/inf."""
    try:
        check_finite(values, TENSOR_NAME, path, episodes, frames)
    except DeasError as exc:
        raise DeasError(
            f"{exc}; the cache is damaged: delete {path.parent} and run `deas-vla embed` again"
        ) from None


def _open_for_writing(out: Path, enc_fp: dict, ds_fp: dict) -> dict:
    """The existing cache's meta when this encoder and dataset may continue it (DeasError otherwise)."""
    meta = _read_meta(out)
    hint = f"choose another --output or delete {out}"
    if meta["encoder"].get("dtype") not in (None, enc_fp.get("dtype")):
        hint = f"pass --dtype {meta['encoder']['dtype']} to continue it, or {hint}"
    check_fingerprint(
        meta["encoder"],
        enc_fp,
        f"{out}: refusing to mix embeddings: the cache holds encoder {describe_encoder(meta['encoder'])}, this run "
        f"uses {describe_encoder(enc_fp)}",
        hint=hint,
    )
    diff = _dataset_mismatch(meta["dataset"], ds_fp)
    if diff:
        raise DeasError(
            f"{out}: the cache belongs to another dataset ({meta['dataset'].get('source')}), not "
            f"{ds_fp['source']} ({diff}); choose another --output or delete {out}"
        )
    return meta


# ---- reading --------------------------------------------------------------------------------------
def load_embedding_cache(cache_dir: str | Path, rollouts: Rollouts) -> tuple[np.ndarray, dict[str, Any]]:
    """The cached embeddings of ``rollouts``' rows and the encoder fingerprint they were made with.

    Returns ``(embedding (T, D) float32, fingerprint)``; row ``t`` belongs to row ``t`` of
    ``rollouts``. The array is a copy-on-write memory map of ``embeddings.safetensors`` when the
    rows are in the cached order (always the case for a cache of the same dataset read by
    ``load_rollouts``), else a gathered copy. Raises DeasError when the folder is not a (complete)
    cache, when the frame count differs, when the cache was made from another dataset or from
    observations that have changed since (state values, instructions, camera videos, read again
    from ``rollouts.source``), or when it holds NaN/inf (checked per shard's rows).
    """
    cache_dir = Path(cache_dir)
    meta = _read_meta(cache_dir)
    ds = meta["dataset"]
    if not meta["complete"]:
        n_done = sum((cache_dir / s["file"]).is_file() for s in meta["shards"])
        raise DeasError(
            f"{cache_dir}: unfinished embedding cache ({n_done} of {len(meta['shards'])} shards); "
            "rerun `deas-vla embed` with the same arguments and --resume"
        )
    if rollouts.num_frames != ds["num_frames"] or rollouts.num_episodes != ds["num_episodes"]:
        raise DeasError(
            f"{cache_dir}: frame count mismatch: the cache holds {ds['num_frames']} frames of "
            f"{ds['num_episodes']} episodes (from {ds['source']}), the dataset {rollouts.source} has "
            f"{rollouts.num_frames} frames of {rollouts.num_episodes} episodes"
        )
    index = _read_index(cache_dir / INDEX_FILE, ds["num_frames"])
    episodes, frames = row_index(rollouts)
    emb = _memmap(cache_dir / EMBEDDINGS_FILE)
    if emb.shape != (ds["num_frames"], meta["dim"]):
        raise DeasError(
            f"{cache_dir / EMBEDDINGS_FILE}: shape {emb.shape}, meta.json says ({ds['num_frames']}, {meta['dim']})"
        )
    same_order = np.array_equal(index["episode_index"], episodes) and np.array_equal(
        index["frame_index"], frames
    )
    rows = None
    if not same_order:
        rows = _lookup(index["episode_index"], index["frame_index"], episodes, frames)
        if rows is None:
            raise DeasError(
                f"{cache_dir}: the cache belongs to another dataset ({ds['source']}): its (episode, frame) "
                f"index differs from that of {rollouts.source}"
            )
    if ds["action_key"] == rollouts.keys.get("action", "action"):
        action = rollouts.action.astype(np.float32)
        if rows is not None:
            action = action[np.argsort(rows)]
        if array_digest(action) != ds["action_hash"]:
            raise DeasError(
                f"{cache_dir}: the cache belongs to another dataset ({ds['source']}): same episodes and "
                f"frames as {rollouts.source} but different '{ds['action_key']}' values"
            )
    diff = inputs_mismatch(ds["inputs"], rollouts)
    if diff:
        raise DeasError(
            f"{cache_dir}: the cache was computed from other observations than {rollouts.source} holds now "
            f"(same episodes, frames and actions; {diff}); build it again with `deas-vla embed`"
        )
    for s in meta["shards"]:
        r = slice(*s["rows"])
        _check_cached(emb[r], cache_dir / EMBEDDINGS_FILE, index["episode_index"][r], index["frame_index"][r])
    return (emb if rows is None else np.asarray(emb[rows])), dict(meta["encoder"])


def cache_dataset(cache_dir: str | Path) -> dict[str, Any]:
    """The dataset fingerprint a cache recorded (``meta.json``'s ``dataset``, every field checked)."""
    return dict(_read_meta(Path(cache_dir))["dataset"])


def inputs_mismatch(recorded: dict[str, Any], rollouts: Rollouts) -> str | None:
    """Which of the encoder inputs a cache recorded (its dataset fingerprint's ``inputs``)
    ``rollouts.source`` holds differently now, in words; ``None`` when they all agree."""
    return _inputs_mismatch(recorded, _current_inputs(recorded, rollouts))


def _read_index(path: Path, num_frames: int) -> dict[str, np.ndarray]:
    from safetensors.numpy import load_file

    try:
        index = load_file(str(path))
    except Exception as exc:  # safetensors raises its own error types for missing or damaged files
        raise DeasError(f"{path}: cannot read the cache index ({exc})") from exc
    for key in ("episode_index", "frame_index"):
        if key not in index or index[key].shape != (num_frames,) or index[key].dtype.kind not in "iu":
            found = f"{index[key].dtype} {list(index[key].shape)}" if key in index else "nothing"
            raise DeasError(f"{path}: '{key}' should be ({num_frames},) integers, found {found}")
    return index


def _current_inputs(recorded: dict, rollouts: Rollouts) -> dict[str, Any]:
    """:func:`inputs_fingerprint` of the inputs a cache recorded, as ``rollouts.source`` holds them now."""
    state_keys, image_keys = recorded["state_keys"], recorded["image_keys"]
    needs_source = bool(image_keys) or (state_keys and rollouts.keys.get("state") != ",".join(state_keys))
    if needs_source and not Path(rollouts.source).exists():
        raise DeasError(
            f"cannot check the embedding cache's inputs: {rollouts.source} (where the rows come from) is not "
            "a dataset on disk"
        )
    if state_keys and rollouts.keys.get("state") != ",".join(state_keys):
        from deas_vla.data.load import load_rollouts

        rollouts = load_rollouts(
            rollouts.source,
            action_key=rollouts.keys.get("action", "action"),
            state_key=",".join(state_keys),
            reward_key=None,
            success_key=None,
            done_key=None,
        )
    source = _Source(Path(rollouts.source), rollouts, image_keys)
    return inputs_fingerprint(source, state_keys, "task_hash" in recorded)


def _lookup(cache_ep: np.ndarray, cache_fr: np.ndarray, ep: np.ndarray, fr: np.ndarray) -> np.ndarray | None:
    """Cache row of each (episode, frame), or ``None`` when one is not in the cache."""
    keys = cache_ep.astype(np.int64) << 32 | cache_fr.astype(np.int64)
    order = np.argsort(keys, kind="stable")
    want = ep.astype(np.int64) << 32 | fr.astype(np.int64)
    pos = np.searchsorted(keys[order], want)
    pos = np.clip(pos, 0, len(keys) - 1)
    rows = order[pos]
    return rows if np.array_equal(keys[rows], want) else None


# ---- CLI ------------------------------------------------------------------------------------------
@dataclass
class EmbedConfig:
    """``deas-vla embed``: every frame of a dataset through a frozen encoder, once, into a cache."""

    dataset: str = option("", help="LeRobot v3.0/v2.1 folder (HDF5 files for state: encoders)", required=True)
    encoder: str = option(
        "",
        help="hub id or local model folder (SmolVLM/Idefics3, PaliGemma, SigLIP, CLIP), policy:<checkpoint>, "
        "or state:key1,key2",
        required=True,
    )
    output: str = option("", help="cache folder to create (or to continue with --resume)", required=True)
    batch_size: int = option(32, help="frames per encoder call")
    device: str | None = option(None, help="torch device (default: cuda if available, else cpu)")
    dtype: str | None = option(
        None, help="model precision (default: bf16 on GPU)", choices=("float32", "bfloat16", "float16")
    )
    image_keys: str | None = option(None, help="comma-separated cameras in prompt order (default: all)")
    layer: int = option(-1, help="hidden layer to mean-pool (-1: the last)")
    shard_frames: int = option(
        2048, help="frames per shard, the unit of resuming and of splitting across processes"
    )
    num_shards: int | None = option(
        None,
        help="split the work into K parts, one per process (SLURM array tasks); under accelerate launch / "
        "torchrun it is WORLD_SIZE",
    )
    shard_index: int | None = option(None, help="which part (0..K-1) this process writes; default: RANK")
    resume: bool = option(False, help="continue an unfinished cache in --output")
    offline: bool = option(False, help="never contact the Hugging Face hub")
    processor_arg: list[str] = option(
        [],
        help="extra processor argument KEY=VALUE (JSON value), e.g. do_image_splitting=false; repeatable",
        metavar="KEY=VALUE",
    )

    def __post_init__(self) -> None:
        for flag, value in (("--batch-size", self.batch_size), ("--shard-frames", self.shard_frames)):
            if value < 1:
                raise DeasError(f"{flag} must be >= 1, got {value}")
        resolve_split(self.num_shards, self.shard_index)


def run(cfg: EmbedConfig) -> int:
    from deas_vla.embeddings.factory import encoder_from_spec

    processor_kwargs = {}
    for item in cfg.processor_arg:
        key, sep, value = item.partition("=")
        if not sep:
            raise DeasError(f"--processor-arg {item!r}: write KEY=VALUE")
        try:
            processor_kwargs[key] = json.loads(value)
        except ValueError:
            processor_kwargs[key] = value
    num_shards, shard_index = resolve_split(cfg.num_shards, cfg.shard_index)
    device = cfg.device
    local = os.environ.get("LOCAL_RANK")
    if device is None and launched_split() and local is not None and torch.cuda.is_available():
        device = f"cuda:{int(local) % torch.cuda.device_count()}"  # one GPU per launched process
    encoder = encoder_from_spec(
        cfg.encoder,
        dataset=cfg.dataset,
        image_keys=[k.strip() for k in cfg.image_keys.split(",") if k.strip()] if cfg.image_keys else None,
        layer=cfg.layer,
        device=device,
        dtype=cfg.dtype,
        local_files_only=cfg.offline,
        processor_kwargs=processor_kwargs,
    )
    out = write_embedding_cache(
        cfg.dataset,
        encoder,
        cfg.output,
        batch_size=cfg.batch_size,
        shard_frames=cfg.shard_frames,
        resume=cfg.resume,
        num_shards=num_shards,
        shard_index=shard_index,
    )
    meta = _read_meta(out)
    if meta["complete"]:
        print(f"embeddings: {out} ({meta['num_frames']} frames x {meta['dim']}, {describe_encoder(meta['encoder'])})")
    return 0


COMMANDS = [
    Command(
        "embed",
        EmbedConfig,
        run,
        help="precompute frozen embeddings of a dataset into a cache (for train-critic --embeddings)",
        description="Embed every frame of a rollout dataset once with a frozen encoder and store the features "
        "as safetensors shards plus an (episode, frame) index. `deas-vla train-critic --embeddings CACHE` "
        "then reads them without running the encoder.",
    )
]
