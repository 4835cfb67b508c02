"""Camera frames of a LeRobot dataset folder: videos decoded with PyAV, image columns with Pillow.

LeRobot v3.0 packs many episodes into ``videos/<key>/chunk-XXX/file-XXX.mp4``; ``meta/episodes``
gives each episode's ``videos/<key>/{chunk_index, file_index, from_timestamp}``, and the frame of
row ``t`` sits at ``from_timestamp + timestamp[t]`` in that file. LeRobot v2.1 keeps one video per
episode (``info["video_path"]`` with ``episode_chunk``, ``video_key``, ``episode_index``) where the
row's own ``timestamp`` is the video time. Features of dtype ``image`` are PNG/JPEG bytes inside the
data parquet files (``struct<bytes, path>``). torchcodec is not used: it needs system FFmpeg
libraries; PyAV ships its own.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deas_vla.errors import DeasError, require
from deas_vla.fingerprint import array_digest, file_digest


@dataclass
class FrameRows:
    """Per-row bookkeeping of a dataset, in episode order (rows sorted by episode, then frame).

    Attributes:
        episode_index: ``(T,)`` int64 episode id of each row.
        frame_index: ``(T,)`` int64 frame index within its episode.
        timestamp: ``(T,)`` float64 seconds since the episode start.
        task: ``(T,)`` task string of each row.
        file_id: ``(T,)`` int64 position of the row's data file in :attr:`files`.
        file_row: ``(T,)`` int64 row inside that file.
        files: data parquet files.
    """

    episode_index: np.ndarray
    frame_index: np.ndarray
    timestamp: np.ndarray
    task: np.ndarray
    file_id: np.ndarray
    file_row: np.ndarray
    files: list[Path]

    @property
    def num_frames(self) -> int:
        return int(self.episode_index.shape[0])


class LeRobotFrames:
    """Reads camera frames of a LeRobot v3.0 or v2.1 folder, one episode at a time.

    ``episode_frames(e, key)`` returns ``(L, H, W, 3)`` uint8 for the ``L`` rows of episode position
    ``e`` (0..E-1, in episode order), whether ``key`` is a video or an image column.
    """

    def __init__(self, root: str | Path) -> None:
        from deas_vla.data.lerobot import read_info
        from deas_vla.data.load import detect_format

        self.root = Path(root)
        self.format = detect_format(self.root)
        if self.format not in ("lerobot-v3", "lerobot-v2.1"):
            raise DeasError(
                f"{self.root}: camera frames are read from LeRobot v3.0/v2.1 folders, this is {self.format}; "
                "use a state:<keys> encoder for it"
            )
        self.info = read_info(self.root)
        fps = self.info.get("fps")
        if not isinstance(fps, (int, float)) or isinstance(fps, bool) or not 0 < fps < float("inf"):
            raise DeasError(f"{self.root}/meta/info.json: 'fps' is {fps!r}, expected a positive number")
        self.fps = float(fps)
        feats = self.info["features"]
        self.video_keys = [k for k, f in feats.items() if f.get("dtype") == "video"]
        self.image_keys = [k for k, f in feats.items() if f.get("dtype") == "image"]
        self.rows = self._read_rows()
        ep = self.rows.episode_index
        cut = np.flatnonzero(np.diff(ep)) + 1
        self.episode_starts = np.concatenate([[0], cut]).astype(np.int64)
        self.episode_lengths = np.diff(np.concatenate([self.episode_starts, [len(ep)]])).astype(np.int64)
        self.episode_ids = ep[self.episode_starts]
        self._video_segments: dict[str, dict[int, tuple[Path, float]]] = {}
        self._image_cache: tuple[tuple[int, str], object] | None = None

    @property
    def camera_keys(self) -> list[str]:
        """Video and image keys, in the order of ``meta/info.json``."""
        return [k for k in self.info["features"] if k in self.video_keys or k in self.image_keys]

    @property
    def num_episodes(self) -> int:
        return int(self.episode_starts.shape[0])

    def check_keys(self, keys: list[str] | tuple[str, ...]) -> None:
        """DeasError naming the cameras of the dataset when one of ``keys`` is not a camera."""
        missing = [k for k in keys if k not in self.camera_keys]
        if missing:
            raise DeasError(
                f"{self.root}: camera key(s) {missing} not in the dataset; its cameras are {self.camera_keys}"
            )

    # ---- rows ------------------------------------------------------------------------------------
    def _read_rows(self) -> FrameRows:
        import pyarrow.parquet as pq

        files = sorted((self.root / "data").glob("**/*.parquet"))
        if not files:
            raise DeasError(f"{self.root}/data: no parquet files")
        tasks = self._task_names()
        cols = {"episode_index": [], "frame_index": [], "timestamp": [], "task_index": [], "file_row": []}
        file_id = []
        for i, f in enumerate(files):
            try:
                schema = pq.read_schema(f)
                wanted = [
                    c
                    for c in ("episode_index", "frame_index", "timestamp", "task_index")
                    if c in schema.names
                ]
                table = pq.read_table(f, columns=wanted)
            except Exception as exc:  # pyarrow raises several types for a truncated or foreign file
                raise DeasError(f"{f}: cannot read parquet ({exc})") from exc
            for c in ("episode_index", "frame_index", "timestamp"):
                if c not in table.column_names:
                    raise DeasError(f"{f}: no '{c}' column (not a LeRobot data file)")
            n = table.num_rows
            for c in ("episode_index", "frame_index", "timestamp"):
                cols[c].append(table.column(c).to_numpy())
            if "task_index" in table.column_names:
                cols["task_index"].append(table.column("task_index").to_numpy())
            else:
                cols["task_index"].append(np.full(n, -1, dtype=np.int64))
            cols["file_row"].append(np.arange(n, dtype=np.int64))
            file_id.append(np.full(n, i, dtype=np.int64))
        ep = np.concatenate(cols["episode_index"]).astype(np.int64)
        fr = np.concatenate(cols["frame_index"]).astype(np.int64)
        order = np.lexsort((fr, ep))
        task_idx = np.concatenate(cols["task_index"]).astype(np.int64)[order]
        unknown = sorted(set(task_idx[task_idx >= 0].tolist()) - set(tasks))
        if unknown:
            raise DeasError(f"{self.root}/meta: no task with task_index {unknown[0]} in the tasks table")
        return FrameRows(
            episode_index=ep[order],
            frame_index=fr[order],
            timestamp=np.concatenate(cols["timestamp"]).astype(np.float64)[order],
            task=np.array([tasks.get(int(t), "") for t in task_idx], dtype=object),
            file_id=np.concatenate(file_id)[order],
            file_row=np.concatenate(cols["file_row"])[order],
            files=files,
        )

    def _task_names(self) -> dict[int, str]:
        from deas_vla.data.lerobot import read_task_table

        return read_task_table(self.root, "v3.0" if self.format == "lerobot-v3" else "v2.1") or {}

    # ---- frames ----------------------------------------------------------------------------------
    def episode_frames(self, e: int, key: str) -> np.ndarray:
        """``(L, H, W, 3)`` uint8 frames of camera ``key`` for the rows of episode position ``e``."""
        self.check_keys([key])
        rows = slice(int(self.episode_starts[e]), int(self.episode_starts[e] + self.episode_lengths[e]))
        if key in self.image_keys:
            return self._image_column_frames(rows, key)
        path, offset = self._video_segment(e, key)
        ep_id = int(self.episode_ids[e])
        return decode_video_frames(
            path, self.rows.timestamp[rows] + offset, self.fps, f"episode {ep_id} camera '{key}'"
        )

    def camera_digest(self, key: str) -> str:
        """Hash of everything the frames of camera ``key`` are decoded from, 16 hex digits.

        Covers every row's episode, frame index and timestamp and, for a video camera, each
        episode's video file (path relative to the dataset root, start offset and whole content;
        see :func:`deas_vla.fingerprint.file_digest`), for an image column every cell's bytes (or
        the content of the image file it names). Swapped or re-encoded videos change it; moving the
        dataset folder does not.
        """
        self.check_keys([key])
        h = hashlib.sha256(
            array_digest(self.rows.episode_index, self.rows.frame_index, self.rows.timestamp).encode()
        )
        if key in self.image_keys:
            for cell in self._image_cell_digests(key):
                h.update(cell)
            return h.hexdigest()[:16]
        for e in range(self.num_episodes):
            path, offset = self._video_segment(e, key)
            ep_id = int(self.episode_ids[e])
            if not path.is_file():
                raise DeasError(f"episode {ep_id} camera '{key}': video file {path} is missing")
            relative = path.relative_to(self.root).as_posix()
            h.update(f"{ep_id}\0{relative}\0{offset!r}\0{file_digest(path)}\0".encode())
        return h.hexdigest()[:16]

    def _image_cell_digests(self, key: str) -> list[bytes]:
        """SHA-256 of each row's image cell of column ``key`` (rows in :attr:`rows` order)."""
        import pyarrow.parquet as pq

        per_file = []
        for path in self.rows.files:
            try:
                cells = pq.read_table(path, columns=[key]).column(key).to_pylist()
            except Exception as exc:  # pyarrow raises several types for a truncated or foreign file
                raise DeasError(f"{path}: cannot read image column '{key}' ({exc})") from exc
            digests = []
            for cell in cells:
                data = cell.get("bytes") if isinstance(cell, dict) else cell
                if data:
                    digests.append(hashlib.sha256(data).digest())
                elif isinstance(cell, dict) and cell.get("path"):
                    digests.append(bytes.fromhex(file_digest(self.root / cell["path"])))
                else:
                    raise DeasError(f"{path}: image column '{key}' has an empty cell")
            per_file.append(digests)
        return [
            per_file[f][r]
            for f, r in zip(self.rows.file_id.tolist(), self.rows.file_row.tolist(), strict=True)
        ]

    def _video_segment(self, e: int, key: str) -> tuple[Path, float]:
        if key not in self._video_segments:
            self._video_segments[key] = self._read_video_segments(key)
        ep_id = int(self.episode_ids[e])
        seg = self._video_segments[key].get(ep_id)
        if seg is None:
            raise DeasError(f"{self.root}/meta: no video entry of camera '{key}' for episode {ep_id}")
        return seg

    def _read_video_segments(self, key: str) -> dict[int, tuple[Path, float]]:
        template = self.info.get("video_path")
        if not template or not isinstance(template, str):
            raise DeasError(
                f"{self.root}/meta/info.json: camera '{key}' is a video but 'video_path' is {template!r}, "
                "not a path template"
            )
        if self.format == "lerobot-v2.1":
            from deas_vla.data.lerobot import chunks_size

            chunks = chunks_size(self.info, self.root)
            return {
                int(ep): (
                    self.root
                    / self._video_path(
                        template, episode_chunk=int(ep) // chunks, video_key=key, episode_index=int(ep)
                    ),
                    0.0,
                )
                for ep in self.episode_ids
            }
        import pyarrow.parquet as pq

        files = sorted((self.root / "meta" / "episodes").glob("**/*.parquet"))
        if not files:
            raise DeasError(f"{self.root}/meta/episodes: no parquet files")
        names = [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp")]
        out: dict[int, tuple[Path, float]] = {}
        for f in files:
            try:
                table = pq.read_table(f, columns=["episode_index", *names]).to_pydict()
            except Exception as exc:
                raise DeasError(f"{f}: cannot read the video columns of camera '{key}' ({exc})") from exc
            for ep, chunk, file, start in zip(
                table["episode_index"], *(table[n] for n in names), strict=True
            ):
                if any(v is None for v in (ep, chunk, file, start)):
                    raise DeasError(f"{f}: episode {ep} has no video entry ({', '.join(names)}) for '{key}'")
                path = self.root / self._video_path(
                    template, video_key=key, chunk_index=int(chunk), file_index=int(file)
                )
                out[int(ep)] = (path, float(start))
        return out

    def _video_path(self, template: str, **fields: object) -> str:
        try:
            return template.format(**fields)
        except (KeyError, IndexError, ValueError) as exc:
            raise DeasError(
                f"{self.root}/meta/info.json: bad video_path template {template!r} (fields: {sorted(fields)})"
            ) from exc

    def _image_column_frames(self, rows: slice, key: str) -> np.ndarray:
        import pyarrow.parquet as pq

        pil = require("PIL.Image", "vlm", "decoding image columns")
        frames = []
        for fid, frow in zip(self.rows.file_id[rows], self.rows.file_row[rows], strict=True):
            cache_key = (int(fid), key)
            if self._image_cache is None or self._image_cache[0] != cache_key:
                path = self.rows.files[int(fid)]
                try:
                    column = pq.read_table(path, columns=[key]).column(key)
                except Exception as exc:
                    raise DeasError(f"{path}: cannot read image column '{key}' ({exc})") from exc
                self._image_cache = (cache_key, column)
            cell = self._image_cache[1][int(frow)].as_py()
            frames.append(_decode_image_cell(cell, pil, self.rows.files[int(fid)], key, self.root))
        return np.stack(frames)


def _decode_image_cell(cell: object, pil, path: Path, key: str, root: Path) -> np.ndarray:
    data = cell.get("bytes") if isinstance(cell, dict) else cell
    try:
        if data:
            img = pil.open(io.BytesIO(data))
        elif isinstance(cell, dict) and cell.get("path"):
            img = pil.open(root / cell["path"])
        else:
            raise DeasError(f"{path}: image column '{key}' has an empty cell")
        return np.asarray(img.convert("RGB"))
    except OSError as exc:
        raise DeasError(f"{path}: cannot decode an image of column '{key}' ({exc})") from exc


def decode_video_frames(path: Path, times: np.ndarray, fps: float, what: str) -> np.ndarray:
    """Frames of ``path`` at ``times`` seconds, ``(L, H, W, 3)`` uint8, decoded in one pass.

    A frame matches a requested time when its presentation time is within half a frame period;
    a time without a frame (or a missing or unreadable file) is a DeasError naming ``what``.
    """
    av = require("av", "vlm", "decoding LeRobot videos")
    if not path.is_file():
        raise DeasError(f"{what}: video file {path} is missing")
    order = np.argsort(times, kind="stable")
    sorted_times = np.asarray(times, dtype=np.float64)[order]
    tol = 0.5 / fps
    found: list[np.ndarray | None] = [None] * len(times)
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            start, end = float(sorted_times[0]), float(sorted_times[-1])
            if start > tol:
                container.seek(int((start - tol) / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * stream.time_base)
                if t > end + tol:
                    break
                i = int(np.searchsorted(sorted_times, t))
                for j in (i - 1, i):
                    if 0 <= j < len(sorted_times) and abs(sorted_times[j] - t) <= tol and found[j] is None:
                        found[j] = frame.to_ndarray(format="rgb24")
                        break
    except av.FFmpegError as exc:
        raise DeasError(f"{what}: cannot decode video {path} ({exc})") from exc
    missing = [j for j, f in enumerate(found) if f is None]
    if missing:
        raise DeasError(
            f"{what}: video {path} has no frame at {sorted_times[missing[0]]:.3f}s "
            f"({len(missing)} of {len(times)} frames missing)"
        )
    out = np.empty((len(times), *found[0].shape), dtype=np.uint8)
    out[order] = np.stack(found)
    return out


def camera_keys(dataset: str | Path) -> list[str]:
    """Video and image feature keys of a LeRobot folder (``[]`` for other formats)."""
    from deas_vla.data.lerobot import read_info
    from deas_vla.data.load import detect_format

    if detect_format(dataset) not in ("lerobot-v3", "lerobot-v2.1"):
        return []
    feats = read_info(Path(dataset))["features"]
    return [k for k, f in feats.items() if f.get("dtype") in ("video", "image")]
