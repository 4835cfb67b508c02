"""Small synthetic rollout problems whose chunk values are known in closed form."""

from __future__ import annotations

import numpy as np

from deas_vla.data.episodes import Rollouts


def dual_discounted(rewards: np.ndarray, horizon: int, gamma1: float, gamma2: float) -> float:
    """``sum_i (gamma2^H)^(i // H) gamma1^(i % H) r_i``: the DEAS return of a reward sequence."""
    i = np.arange(len(rewards))
    return float(((gamma2**horizon) ** (i // horizon) * gamma1 ** (i % horizon) * rewards).sum())


def countdown_rollouts(
    num_episodes: int = 60, min_len: int = 4, max_len: int = 48, action_dim: int = 2, seed: int = 0
) -> Rollouts:
    """Episodes that succeed after a random number of steps, whatever the actions.

    The state is the number of steps left before success, so with the ``success-cost`` reward
    (-1 per step until success, terminal there) the true value of any chunk from a state with
    ``n`` cost steps left is ``dual_discounted(-ones(n))``.
    """
    rng = np.random.default_rng(seed)
    lengths = rng.integers(min_len, max_len + 1, size=num_episodes)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    state, success = [], []
    for n in lengths:
        left = np.arange(n - 1, -1, -1, dtype=np.float32)  # cost steps left at each frame
        state.append(left[:, None])
        s = np.zeros(n, dtype=bool)
        s[-1] = True
        success.append(s)
    t = int(lengths.sum())
    return Rollouts(
        source="<countdown>",
        format="memory",
        action=rng.normal(size=(t, action_dim)).astype(np.float32),
        state=np.concatenate(state),
        episode_index=np.arange(num_episodes),
        episode_starts=starts,
        episode_lengths=lengths,
        success=np.concatenate(success),
        frame_index=np.concatenate([np.arange(n) for n in lengths]),
        tasks=[""] * num_episodes,
    )
