"""``deas-vla inspect --dataset PATH``: what a rollout dataset holds and what deas-vla reads from it."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from deas_vla.config import Command, option
from deas_vla.data.episodes import Rollouts
from deas_vla.data.load import list_keys
from deas_vla.data.options import DatasetOptions

_ROLES = ("action", "state", "embedding", "reward", "success", "done", "episode_success", "frame_index")


def summarize(rollouts: Rollouts) -> dict:
    """A JSON-able summary: counts, episode lengths, success rate, reward stats, read keys.

    ``success_rate`` is the fraction of episodes that succeeded, from the per-episode flag when the
    dataset has one, else from any ``success`` frame, else from any positive reward; ``None`` when
    the dataset says nothing about success. ``keys`` maps each role to the dataset key it was read
    from with the array's shape and dtype.
    """
    lengths = rollouts.episode_lengths
    starts = rollouts.episode_starts
    nonempty = lengths > 0

    def per_episode_any(flags: np.ndarray) -> np.ndarray:
        out = np.zeros(rollouts.num_episodes, dtype=bool)
        if flags.size:
            out[nonempty] = np.logical_or.reduceat(flags, starts[nonempty])
        return out

    episode_success, success_from = None, None
    if rollouts.episode_success is not None:
        episode_success, success_from = (
            rollouts.episode_success,
            rollouts.keys.get("episode_success", "episodes"),
        )
    elif rollouts.success is not None:
        episode_success, success_from = (
            per_episode_any(rollouts.success),
            f"any({rollouts.keys.get('success')})",
        )
    elif rollouts.reward is not None:
        episode_success, success_from = (
            per_episode_any(rollouts.reward > 0),
            f"any({rollouts.keys.get('reward')} > 0)",
        )

    reward = None
    if rollouts.reward is not None and rollouts.num_frames:
        returns = np.zeros(rollouts.num_episodes, dtype=np.float64)
        returns[nonempty] = np.add.reduceat(rollouts.reward.astype(np.float64), starts[nonempty])
        reward = {
            "key": rollouts.keys.get("reward"),
            "min": float(rollouts.reward.min()),
            "max": float(rollouts.reward.max()),
            "mean": float(rollouts.reward.mean()),
            "nonzero_frames": int(np.count_nonzero(rollouts.reward)),
            "return_mean": float(returns.mean()),
            "return_min": float(returns.min()),
            "return_max": float(returns.max()),
        }
    keys = {}
    for role in _ROLES:
        values = getattr(rollouts, role)
        if values is None or (role == "state" and values.shape[1] == 0):
            continue
        keys[role] = {
            "key": rollouts.keys.get(role, role),
            "shape": list(values.shape),
            "dtype": str(values.dtype),
        }
    for name, values in rollouts.extra.items():
        keys[f"extra:{name}"] = {"key": name, "shape": list(values.shape), "dtype": str(values.dtype)}
    return {
        "source": rollouts.source,
        "format": rollouts.format,
        "fps": rollouts.fps,
        "episodes": rollouts.num_episodes,
        "frames": rollouts.num_frames,
        "episode_length": {
            "min": int(lengths.min()) if lengths.size else 0,
            "mean": float(lengths.mean()) if lengths.size else 0.0,
            "max": int(lengths.max()) if lengths.size else 0,
        },
        "tasks": sorted(set(rollouts.tasks)),
        "success_rate": None if episode_success is None else float(np.mean(episode_success)),
        "success_from": success_from,
        "episodes_ending_in_success": None
        if rollouts.success is None
        else int(rollouts.success[starts[nonempty] + lengths[nonempty] - 1].sum()),
        "reward": reward,
        "action_dim": rollouts.action_dim,
        "state_dim": rollouts.state_dim,
        "keys": keys,
    }


def print_summary(rollouts: Rollouts, dataset_keys: dict[str, dict] | None = None) -> None:
    """Print :func:`summarize` as a short report; ``dataset_keys`` as from :func:`list_keys`."""
    s = summarize(rollouts)
    length = s["episode_length"]
    fps = f", {s['fps']:g} fps" if s["fps"] else ""
    print(f"dataset   {s['source']} ({s['format']}{fps})")
    print(
        f"episodes  {s['episodes']}   frames {s['frames']}   length min/mean/max "
        f"{length['min']} / {length['mean']:.1f} / {length['max']}"
    )
    tasks = s["tasks"]
    shown = "; ".join(repr(t) for t in tasks[:3]) + (f"; ... ({len(tasks)} in all)" if len(tasks) > 3 else "")
    print(f"tasks     {shown}")
    if s["success_rate"] is None:
        print("success   unknown (no success flag, success key or reward)")
    else:
        ending = s["episodes_ending_in_success"]
        extra = f", {ending} episodes end on a success frame" if ending is not None else ""
        print(f"success   {100 * s['success_rate']:.1f}% of episodes (from {s['success_from']}{extra})")
    r = s["reward"]
    if r is None:
        print("reward    none")
    else:
        print(
            f"reward    {r['key']}: min {r['min']:g}  max {r['max']:g}  mean {r['mean']:.4g}  "
            f"nonzero frames {r['nonzero_frames']}  return/episode mean {r['return_mean']:.4g} "
            f"(min {r['return_min']:g}, max {r['return_max']:g})"
        )
    print("read")
    width = max(len(role) for role in s["keys"])
    key_width = max(len(str(k["key"])) for k in s["keys"].values())
    for role, k in s["keys"].items():
        print(f"  {role:<{width}}  {k['key']:<{key_width}}  {tuple(k['shape'])} {k['dtype']}")
    if dataset_keys:
        print("dataset keys (per frame)")
        width = max(len(name) for name in dataset_keys)
        for name, k in dataset_keys.items():
            of = f"  (slice of {k['of']})" if "of" in k else ""
            print(f"  {name:<{width}}  {tuple(k['shape'])} {k['dtype']}{of}")


@dataclass
class InspectConfig(DatasetOptions):
    """``deas-vla inspect``: read a dataset as deas-vla would and summarise it."""

    json: bool = option(False, help="print the summary as JSON")


def run(cfg: InspectConfig) -> int:
    rollouts = cfg.load()
    dataset_keys = list_keys(cfg.dataset)
    if cfg.json:
        print(json.dumps({**summarize(rollouts), "dataset_keys": dataset_keys}, indent=2))
    else:
        print_summary(rollouts, dataset_keys)
    return 0


COMMANDS = [
    Command(
        "inspect",
        InspectConfig,
        run,
        help="summarise a rollout dataset (episodes, success, rewards, keys)",
        description="Read a LeRobot v3.0/v2.1 folder or a robomimic/RoboCasa HDF5 file as deas-vla would and "
        "print episodes, frames, success rate, reward statistics and every key's shape and dtype.",
    )
]
