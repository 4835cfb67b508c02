"""Reward labelling: turn what a dataset recorded into per-step rewards and terminal flags.

Episode ends. A success that ends an episode is *terminal*: the chunk that reaches it gets no
bootstrap, and steps after the end count as zero reward. An episode cut by a time limit is not
terminal: only chunks whose next state ``s_{t+H}`` is a recorded frame are trained on, so no
target ever bootstraps from a state that does not exist. (The official DEAS code zero-pads
chunks across episode ends and uses ``prod(done)``, which bootstraps through ends.)

Sparse success and dual discounts. With ``gamma1 < gamma2`` a sparse ``+1`` reached ``k`` steps
into a chunk is worth ``gamma1^k`` (``0.9^10 = 0.35``), while a chunk that stops just short and
bootstraps is worth ``gamma2^H V`` (``0.99^16 = 0.85``): the DEAS fixed point then prefers not
finishing. A per-step cost, ``r = success - 1`` (``-1`` every step until the success step, ``0``
there and after), orders "finish now" above "finish later" for any discounts, so it is the
default (``success-cost``) whenever the data only tells success. ``success`` keeps the sparse
``+1`` (use it with ``gamma1 == gamma2``); ``reward`` uses ``next.reward`` unchanged; ``stage``
is the paper's real-robot reward, minus the number of unfinished stages.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deas_vla.data.episodes import Rollouts
from deas_vla.errors import DeasError

REWARD_MODES = ("auto", "reward", "success-cost", "success", "stage")
TERMINAL_RULES = ("success", "done", "none")


@dataclass
class Labels:
    """Per-step rewards and per-episode flags.

    Attributes:
        reward: ``(T,)`` float32 reward of each frame's transition.
        terminal: ``(E,)`` bool, the episode ends in an absorbing state (no bootstrap past it).
        success: ``(E,)`` bool, the episode succeeded (for metrics), or all False if unknown.
        mode: the reward rule applied (``auto`` resolved).
        note: one sentence saying what was used, for logs.
    """

    reward: np.ndarray
    terminal: np.ndarray
    success: np.ndarray
    mode: str
    note: str


def _is_binary(x: np.ndarray) -> bool:
    return bool(np.isin(x, (0.0, 1.0)).all())


def frame_success(r: Rollouts) -> np.ndarray | None:
    """``(T,)`` bool per-frame success: ``next.success``, else a binary ``next.reward``, else the
    per-episode flag placed on each successful episode's last frame; ``None`` when unknown."""
    if r.success is not None:
        return r.success.astype(bool)
    if r.reward is not None and _is_binary(r.reward) and r.reward.any():
        return r.reward > 0.5
    if r.episode_success is not None:
        s = np.zeros(r.num_frames, dtype=bool)
        chosen = r.episode_success.astype(bool) & (r.episode_lengths > 0)
        s[(r.episode_starts + r.episode_lengths - 1)[chosen]] = True
        return s
    return None


def label_rewards(
    r: Rollouts,
    mode: str = "auto",
    terminal: str = "success",
    stage_key: str | None = None,
    num_stages: int | None = None,
) -> Labels:
    """Label ``r`` with rewards and terminal flags (see the module docstring for the rules).

    ``auto`` uses ``next.reward`` when it is not a plain 0/1 success signal, and ``success-cost``
    otherwise (from ``next.reward``, ``next.success`` or a per-episode success flag).
    """
    if mode not in REWARD_MODES:
        raise DeasError(f"--reward must be one of {list(REWARD_MODES)}, got {mode!r}")
    if terminal not in TERMINAL_RULES:
        raise DeasError(f"--terminal must be one of {list(TERMINAL_RULES)}, got {terminal!r}")
    succ = frame_success(r)
    ep_success = r.episode_any(succ) if succ is not None else None
    if mode == "auto":
        if r.reward is not None and not _is_binary(r.reward):
            mode = "reward"
        elif succ is not None:
            mode = "success-cost"
        elif r.reward is not None:  # an all-zero 0/1 column, e.g. RoboCasa's rewards (always 0)
            raise DeasError(
                f"{r.source}: every reward in '{r.keys.get('reward', 'next.reward')}' is 0 and there is no success "
                "information, so nothing can be learned; add a success column (--success-key) or pass "
                "--reward reward to train on the zeros anyway"
            )
        else:
            raise DeasError(
                f"{r.source}: no reward or success information: looked for '{r.keys.get('reward', 'next.reward')}', "
                f"'{r.keys.get('success', 'next.success')}' and a per-episode success flag "
                "(pass --reward-key / --success-key)"
            )
    if mode == "reward":
        if r.reward is None:
            raise DeasError(
                f"{r.source}: --reward reward needs a reward column '{r.keys.get('reward', 'next.reward')}'"
            )
        reward = r.reward.astype(np.float32)
        note = f"rewards from '{r.keys.get('reward', 'next.reward')}' as recorded"
    elif mode in ("success-cost", "success"):
        if succ is None:
            raise DeasError(
                f"{r.source}: --reward {mode} needs success information: a '{r.keys.get('success', 'next.success')}' "
                "column, a 0/1 reward column or a per-episode success flag"
            )
        # success holds from the first success frame of an episode onwards
        ids = r.episode_ids()
        first = np.full(r.num_episodes, np.iinfo(np.int64).max)
        np.minimum.at(first, ids[succ], np.flatnonzero(succ))
        reached = np.arange(r.num_frames) >= first[ids]
        if mode == "success-cost":
            reward = reached.astype(np.float32) - 1.0
            note = "per-step cost: -1 until success, 0 from the success step on (sparse success data)"
        else:
            reward = (np.arange(r.num_frames) == first[ids]).astype(np.float32)
            note = "sparse +1 at the first success step (prefer gamma1 == gamma2 with this reward)"
    else:  # stage
        if stage_key is None or stage_key not in r.extra:
            raise DeasError(
                f"{r.source}: --reward stage needs --stage-key naming a per-frame completed-stage count"
            )
        if not num_stages or num_stages < 1:
            raise DeasError(f"--num-stages must be >= 1 with --reward stage, got {num_stages}")
        done_stages = r.extra[stage_key].reshape(r.num_frames).astype(np.float32)
        reward = done_stages - float(num_stages)
        note = f"stage reward: completed stages in '{stage_key}' minus {num_stages}"
        if succ is None:
            succ = done_stages >= num_stages
            ep_success = r.episode_any(succ)

    if terminal == "success":
        term = r.episode_last(succ) if succ is not None else np.zeros(r.num_episodes, dtype=bool)
    elif terminal == "done":
        if r.done is None:
            raise DeasError(f"{r.source}: --terminal done needs a '{r.keys.get('done', 'next.done')}' column")
        term = r.episode_last(r.done)
    else:
        term = np.zeros(r.num_episodes, dtype=bool)
    if ep_success is None:
        ep_success = np.zeros(r.num_episodes, dtype=bool)
    return Labels(
        reward=reward, terminal=term.astype(bool), success=ep_success.astype(bool), mode=mode, note=note
    )
