"""Collect rollouts of a chunk policy into a LeRobot v3.0 dataset, resumably.

Written with lerobot's own writer (``LeRobotDataset.create`` / ``resume``, ``add_frame``,
``save_episode``, ``finalize``). Each row holds ``s_t`` (``observation.*``), ``a_t`` (``action``)
and what followed ``a_t``: ``next.reward`` (1.0 at success, else 0.0), ``next.success`` and
``next.done``. Episodes end at success (terminal) or at the time limit.

Resume: episode ``i`` always uses seed ``seeds(split)[i]`` and a policy reseeded from it, so a
collection that is interrupted and restarted writes exactly the episodes it would have written
uninterrupted. Episodes are committed in segments (``finalize`` then ``resume``, which starts new
data files): each commit records the files that hold the finished episodes and snapshots the
metadata lerobot rewrites in place, so after a hard kill the next run rolls back to the last
commit (losing at most one segment). Ctrl-C and SIGTERM lose only the episode in progress.
"""

from __future__ import annotations

import json
import shutil
import signal
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from deas_vla.errors import DeasError, require
from deas_vla.recipes.robosuite_env import Episode, RobosuiteEnv, run_episode, seeds

COLLECTION_FILE = "deas_collection.json"
COMMIT_DIR = ".deas_commit"
MIN_VIDEO_SIZE = 32
#: metadata files lerobot rewrites in place when episodes are added (snapshotted at each commit)
MUTABLE_META = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")


class EpisodePolicy(Protocol):
    """A policy that can be reseeded per episode and returns the actions to execute next."""

    def reset(self, seed: int) -> None: ...

    def __call__(self, obs: dict[str, Any]) -> np.ndarray: ...


class ChunkPolicyRunner:
    """Runs ``chunk_policy(obs, 1) -> (1, H, A)`` as an :class:`EpisodePolicy` (executes whole chunks).

    ``reseed(seed)`` of the wrapped object, when it has one, is called at every episode start.
    """

    def __init__(
        self, chunk_policy: Callable[[dict[str, Any], int], np.ndarray], execute_steps: int | None = None
    ):
        self.chunk_policy = chunk_policy
        self.execute_steps = execute_steps

    def reset(self, seed: int) -> None:
        for name in ("reseed", "reset_episode"):
            fn = getattr(self.chunk_policy, name, None)
            if callable(fn):
                fn(seed)
                return

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        chunk = np.asarray(self.chunk_policy(obs, 1))[0]
        return chunk[: self.execute_steps] if self.execute_steps else chunk


@dataclass
class CollectResult:
    """What a collection wrote: the dataset folder and per-episode outcomes (this run and earlier)."""

    root: Path
    num_episodes: int
    successes: list[bool] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    resumed_from: int = 0

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.successes)) if self.successes else 0.0


def episode_frames(ep: Episode, keys: Iterable[str] | None = None) -> Iterator[dict[str, Any]]:
    """The ``add_frame`` dicts of an episode (LeRobot keys, ``(1,)`` arrays for scalars).

    ``keys`` limits the observation entries to the dataset's features (an observation may also
    carry a GR00T-style view of itself); ``task`` is always kept.
    """
    wanted = None if keys is None else {*keys, "task"}
    for t, obs in enumerate(ep.frames):
        frame = {k: v for k, v in obs.items() if wanted is None or k in wanted}
        frame["action"] = ep.actions[t].astype(np.float32)
        frame["next.reward"] = np.array([ep.reward[t]], dtype=np.float32)
        frame["next.success"] = np.array([ep.success[t]], dtype=bool)
        frame["next.done"] = np.array([ep.done[t]], dtype=bool)
        yield frame


def _read_collection(root: Path) -> dict[str, Any] | None:
    from deas_vla.recipes.stage_cache import read_json

    path = root / "meta" / COLLECTION_FILE
    if not path.exists():
        return None
    return read_json(path, "the record of the collected episodes", f"delete {root} to collect it again")


def _files(root: Path) -> list[str]:
    skip = {f"meta/{COLLECTION_FILE}"}
    return sorted(
        p.relative_to(root).as_posix()
        for p in root.rglob("*")
        if p.is_file()
        and not p.relative_to(root).as_posix().startswith(COMMIT_DIR)
        and p.relative_to(root).as_posix() not in skip
    )


def _commit(root: Path, record: dict[str, Any]) -> None:
    """Record the finished episodes and the files that hold them, and snapshot the metadata files
    lerobot rewrites in place, so :func:`_rollback` can undo a segment a hard kill cut short."""
    snap = root / COMMIT_DIR
    if snap.exists():
        shutil.rmtree(snap)
    snap.mkdir()
    for name in MUTABLE_META:
        if (root / name).is_file():
            (snap / Path(name).name).write_bytes((root / name).read_bytes())
    record["files"] = _files(root)
    path = root / "meta" / COLLECTION_FILE
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=2))
    tmp.replace(path)


def _rollback(root: Path, record: dict[str, Any]) -> None:
    """Back to the last commit: delete files written since, restore the snapshotted metadata."""
    keep = set(record.get("files", []))
    for rel in _files(root):
        if rel not in keep:
            (root / rel).unlink()
    for name in MUTABLE_META:
        saved = root / COMMIT_DIR / Path(name).name
        if saved.is_file():
            (root / name).write_bytes(saved.read_bytes())
        elif (root / name).is_file():
            (root / name).unlink()


@contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM into KeyboardInterrupt so a terminated collection still finalises."""

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def collected_episodes(root: str | Path) -> int:
    """How many episodes the collection at ``root`` has committed (0 where there is none)."""
    record = _read_collection(Path(root)) if Path(root).is_dir() else None
    return len(record["seeds"]) if record else 0


def _total_episodes(root: Path) -> int | None:
    try:
        return int(json.loads((root / "meta" / "info.json").read_text())["total_episodes"])
    except (OSError, KeyError, ValueError):
        return None


def collect(
    env: RobosuiteEnv,
    policy: EpisodePolicy,
    root: str | Path,
    num_episodes: int,
    split: str = "collect",
    repo_id: str = "deas-vla/rollouts",
    policy_name: str = "policy",
    segment: int = 25,
    overwrite: bool = False,
    progress: bool = True,
    desc: str | None = None,
    episode_seeds: Sequence[int] | None = None,
    episode_source: Callable[[Sequence[int]], Iterable[Episode]] | None = None,
) -> CollectResult:
    """Roll ``policy`` out for ``num_episodes`` episodes on ``env`` and write them at ``root``.

    An existing collection at ``root`` by the same task, split, policy name and time limit is
    resumed: its committed episodes are kept and skipped, and a segment that a hard kill cut short
    is rolled back first. Anything else at ``root`` is refused unless ``overwrite``. Returns the
    outcomes of every episode in the dataset. Episode ``i`` uses ``episode_seeds[i]``, by default
    ``seeds(split, num_episodes, task)`` of :mod:`~deas_vla.recipes.robosuite_env`.
    ``episode_source(seeds)``, when given, yields the episodes of ``seeds`` in order instead of
    running ``policy`` here (e.g. on Ray workers: :func:`deas_vla.recipes.parallel.episode_source`);
    they are still written here, by this one process.
    """
    lerobot_ds = require(
        "lerobot.datasets.lerobot_dataset", "lerobot", "writing rollouts as a LeRobot dataset"
    )
    datasets = require("datasets", "lerobot", "writing rollouts as a LeRobot dataset")
    from tqdm.auto import tqdm

    root = Path(root)
    ep_seeds = (
        list(episode_seeds) if episode_seeds is not None else seeds(split, num_episodes, env.config.task)
    )
    if len(ep_seeds) < num_episodes:
        raise DeasError(f"{num_episodes} episodes asked for but only {len(ep_seeds)} seeds given")
    record: dict[str, Any] = {
        "task": env.config.task,
        "split": split,
        "policy": policy_name,
        "time_limit": env.time_limit,
        "seeds": [],
        "successes": [],
        "lengths": [],
    }
    if overwrite and root.exists():
        shutil.rmtree(root)
    if root.exists():
        prev = _read_collection(root)
        if prev is None:
            raise DeasError(
                f"{root} exists but is not a collection made by deas-vla (no meta/{COLLECTION_FILE}); "
                "use another --output or delete it"
            )
        ident = ("task", "split", "policy", "time_limit")
        if any(prev.get(k) != record[k] for k in ident):
            raise DeasError(
                f"{root} already holds another collection ({ {k: prev.get(k) for k in ident} }, asked for "
                f"{ {k: record[k] for k in ident} }); use another --output or delete it"
            )
        record = prev
        if _total_episodes(root) != len(record["seeds"]):
            _rollback(root, record)
    start = len(record["seeds"])
    result = CollectResult(root=root, num_episodes=start, resumed_from=start)
    result.successes, result.lengths = list(record["successes"]), list(record["lengths"])
    if start >= num_episodes:
        return result

    features = env.features()
    tiny = [k for k, f in features.items() if f["dtype"] == "video" and min(f["shape"][:2]) < MIN_VIDEO_SIZE]
    if tiny:
        raise DeasError(
            f"camera images {tiny} are {features[tiny[0]]['shape'][:2]} px; lerobot's AV1 video encoder needs at "
            f"least {MIN_VIDEO_SIZE} px (smaller frames crash it with SIGFPE): raise the camera size"
        )
    bar = tqdm(
        total=num_episodes,
        initial=start,
        desc=desc or f"collect {policy_name}",
        disable=not progress,
        leave=False,
    )
    bars_were_on = datasets.is_progress_bar_enabled()
    ds = None

    def run_here(todo: Sequence[int]) -> Iterator[Episode]:
        for seed in todo:
            policy.reset(seed)
            yield run_episode(env, policy, seed)

    episodes = (episode_source or run_here)(ep_seeds[start:num_episodes])
    try:
        with _sigterm_as_interrupt():
            for i, ep in zip(range(start, num_episodes), episodes, strict=False):
                if ds is None:
                    if not root.exists():
                        ds = lerobot_ds.LeRobotDataset.create(
                            repo_id,
                            fps=env.config.control_freq,
                            features=features,
                            root=root,
                            use_videos=True,
                            video_backend="pyav",
                        )
                        _commit(root, record)
                    else:
                        ds = lerobot_ds.LeRobotDataset.resume(repo_id, root=root, video_backend="pyav")
                if ep.seed != ep_seeds[i]:
                    raise DeasError(f"episode {i}: got seed {ep.seed}, expected {ep_seeds[i]}")
                for frame in episode_frames(ep, features):
                    ds.add_frame(frame)
                datasets.disable_progress_bars()  # one "Map" bar per episode otherwise (lerobot re-enables them)
                ds.save_episode()
                record["seeds"].append(ep_seeds[i])
                record["successes"].append(ep.succeeded)
                record["lengths"].append(len(ep))
                result.successes.append(ep.succeeded)
                result.lengths.append(len(ep))
                result.num_episodes = i + 1
                bar.update(1)
                bar.set_postfix(success=f"{result.success_rate:.2f}")
                if (i + 1 - start) % segment == 0 or i + 1 == num_episodes:
                    ds.finalize()
                    _commit(root, record)
                    ds = None
    except KeyboardInterrupt:
        if ds is not None:
            ds.clear_episode_buffer()
            ds.finalize()
            _commit(root, record)
        raise
    finally:
        getattr(episodes, "close", lambda: None)()
        bar.close()
        if bars_were_on:
            datasets.enable_progress_bars()
    return result


DERIVED_FILE = "deas_derived.json"


def _derived_done(dst: Path, record: dict[str, Any]) -> bool:
    """Whether ``dst`` was derived as ``record`` says (an unreadable record: it is derived again)."""
    path = dst / "meta" / DERIVED_FILE
    try:
        return path.is_file() and json.loads(path.read_text()) == record
    except (OSError, UnicodeDecodeError, ValueError):
        return False


def _finish_derived(tmp: Path, dst: Path, record: dict[str, Any]) -> Path:
    (tmp / "meta" / DERIVED_FILE).write_text(json.dumps(record, indent=2))
    if dst.exists():
        shutil.rmtree(dst)
    tmp.replace(dst)
    return dst


def any_success(root: str | Path) -> bool:
    """Whether the collection at ``root`` holds a successful episode."""
    return any((_read_collection(Path(root)) or {}).get("successes", []))


def successful_episodes(src: str | Path, dst: str | Path) -> tuple[Path, int]:
    """The successful episodes of the collection at ``src`` as a new LeRobot dataset at ``dst``
    (LeRobot's own ``delete_episodes``: data, videos, episode metadata and stats re-indexed);
    returns ``(dst, episodes kept)``. Reused when ``dst`` was made from the same collection."""
    tools = require("lerobot.datasets.dataset_tools", "lerobot", "filtering a LeRobot dataset")
    lerobot_ds = require("lerobot.datasets.lerobot_dataset", "lerobot", "filtering a LeRobot dataset")
    src, dst = Path(src), Path(dst)
    col = _read_collection(src)
    if col is None:
        raise DeasError(f"{src}: not a collection made by deas-vla (no meta/{COLLECTION_FILE})")
    ok = [bool(s) for s in col["successes"]]
    record = {"source": str(src.resolve()), "seeds": col["seeds"], "kept": ok}
    if not any(ok):
        raise DeasError(f"{src}: no successful episode among its {len(ok)} (next.success never true)")
    if _derived_done(dst, record):
        return dst, sum(ok)
    tmp = dst.with_name(dst.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    failed = [i for i, s in enumerate(ok) if not s]
    if failed:
        ds = lerobot_ds.LeRobotDataset(f"local/{src.name}", root=src, video_backend="pyav")
        tools.delete_episodes(ds, failed, output_dir=tmp, repo_id=f"local/{dst.name}")
    else:
        shutil.copytree(src, tmp, ignore=shutil.ignore_patterns(COMMIT_DIR))
    return _finish_derived(tmp, dst, record), sum(ok)


def merged_dataset(sources: Sequence[str | Path], dst: str | Path) -> Path:
    """The collections ``sources`` concatenated into one LeRobot dataset at ``dst`` (LeRobot's own
    ``merge_datasets``); reused when ``dst`` was made from the same collections."""
    tools = require("lerobot.datasets.dataset_tools", "lerobot", "merging LeRobot datasets")
    lerobot_ds = require("lerobot.datasets.lerobot_dataset", "lerobot", "merging LeRobot datasets")
    dst = Path(dst)
    record = {
        "sources": [str(Path(s).resolve()) for s in sources],
        "seeds": [(_read_collection(Path(s)) or {}).get("seeds") for s in sources],
    }
    if _derived_done(dst, record):
        return dst
    tmp = dst.with_name(dst.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    datasets = [
        lerobot_ds.LeRobotDataset(f"local/{Path(s).name}-{i}", root=Path(s), video_backend="pyav")
        for i, s in enumerate(sources)
    ]
    tools.merge_datasets(datasets, output_repo_id=f"local/{dst.name}", output_dir=tmp)
    return _finish_derived(tmp, dst, record)
