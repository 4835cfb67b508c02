"""The chunk index: every trainable ``(s_t, a_{t:t+H}, R, s_{t+H})`` as integer offsets into flat tensors.

Built once per dataset; a batch is index arithmetic and one gather per tensor, no per-item
Python. Which starts are valid follows the episode-end rule of :mod:`deas_vla.data.rewards`:

* terminal episode (success ends it): every frame starts a chunk; a chunk that reaches the
  end (``t + H >= T``) gets no bootstrap, its rewards past the end are 0 and its actions past
  the end repeat the last action (LeRobot's edge padding);
* time-limited episode: only ``t + H <= T - 1``, so ``s_{t+H}`` is a recorded frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from deas_vla.errors import DeasError


@dataclass
class ChunkBatch:
    """One training batch; shapes ``(B, De)``, ``(B, Dp)``, ``(B, H, A)``, ``(B,)``..."""

    embedding: torch.Tensor
    state: torch.Tensor
    chunks: torch.Tensor
    chunk_return: torch.Tensor
    discount: torch.Tensor
    next_embedding: torch.Tensor
    next_state: torch.Tensor

    def to(self, device: torch.device | str) -> ChunkBatch:
        return ChunkBatch(**{k: v.to(device, non_blocking=True) for k, v in self.__dict__.items()})


class ChunkIndex:
    """Valid chunk starts of the episodes in ``episodes`` with their returns and discounts.

    Args:
        embedding: ``(T, De)`` float32 (``De`` may be 0), shared by all indices of a dataset.
        state: ``(T, Dp)`` float32.
        action: ``(T, A)`` float32.
        reward: ``(T,)`` float32 labelled rewards.
        episode_starts, episode_lengths: ``(E,)`` int64.
        terminal: ``(E,)`` bool.
        episodes: which episodes (positions ``0..E-1``) to index.
        horizon, gamma1, gamma2: chunk length and the dual discounts.
    """

    def __init__(
        self,
        embedding: torch.Tensor,
        state: torch.Tensor,
        action: torch.Tensor,
        reward: np.ndarray,
        episode_starts: np.ndarray,
        episode_lengths: np.ndarray,
        terminal: np.ndarray,
        episodes: np.ndarray,
        horizon: int,
        gamma1: float,
        gamma2: float,
    ) -> None:
        self.embedding, self.state, self.action = embedding, state, action
        self.horizon = h = int(horizon)
        starts, lengths, term = episode_starts[episodes], episode_lengths[episodes], terminal[episodes]
        # per episode: terminal -> T starts, truncated -> max(T - H, 0) starts
        counts = np.where(term, lengths, np.maximum(lengths - h, 0)).astype(np.int64)
        if counts.sum() == 0:
            raise DeasError(
                f"no trainable chunk: every selected episode is shorter than H + 1 = {h + 1} frames and none ends in "
                "success (lower --horizon or collect longer episodes)"
            )
        ep_of = np.repeat(np.arange(len(episodes)), counts)
        offset = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        row = starts[ep_of] + offset
        last = starts[ep_of] + lengths[ep_of] - 1
        is_terminal_chunk = term[ep_of] & (row + h > last)
        # R = sum_k gamma1^k r_{t+k}, rewards past the episode end are 0
        ret = np.zeros(len(row), dtype=np.float64)
        for k in range(h):
            idx = row + k
            ret += np.where(idx <= last, gamma1**k * reward[np.minimum(idx, last)], 0.0)
        self.rows = torch.from_numpy(row.astype(np.int64))
        self.last_rows = torch.from_numpy(last.astype(np.int64))
        self.next_rows = torch.from_numpy(np.where(is_terminal_chunk, row, row + h).astype(np.int64))
        self.chunk_return = torch.from_numpy(ret.astype(np.float32))
        self.discount = torch.from_numpy(np.where(is_terminal_chunk, 0.0, gamma2**h).astype(np.float32))
        self.episode_of = torch.from_numpy(episodes[ep_of].astype(np.int64))
        self._steps = torch.arange(h)

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    def gather(self, idx: torch.Tensor) -> ChunkBatch:
        """Batch of the chunks at positions ``idx`` ``(B,)`` of this index."""
        rows, nxt = self.rows[idx], self.next_rows[idx]
        act_rows = torch.minimum(rows[:, None] + self._steps, self.last_rows[idx][:, None])
        return ChunkBatch(
            embedding=self.embedding[rows],
            state=self.state[rows],
            chunks=self.action[act_rows],
            chunk_return=self.chunk_return[idx],
            discount=self.discount[idx],
            next_embedding=self.embedding[nxt],
            next_state=self.state[nxt],
        )

    def sample(self, batch_size: int, generator: torch.Generator) -> ChunkBatch:
        """Uniform batch with replacement, reproducible from ``generator``."""
        return self.gather(torch.randint(len(self), (batch_size,), generator=generator))

    def monte_carlo_returns(self, bootstrap_value: torch.Tensor) -> torch.Tensor:
        """``(N,)`` dual-discounted return of every indexed chunk along the recorded rollout.

        ``G_t = R_t + discount_t * G_{t+H}``; where ``t + H`` starts no indexed chunk (the tail of a
        time-limited episode) ``G_{t+H}`` is ``bootstrap_value[t + H]``, a ``(T,)`` tensor of V.
        """
        pos = torch.full((self.embedding.shape[0],), -1, dtype=torch.int64)
        pos[self.rows] = torch.arange(len(self))
        nxt_pos = pos[self.next_rows]
        has_next = (nxt_pos >= 0) & (self.discount > 0)
        tail = torch.where(self.discount > 0, bootstrap_value[self.next_rows].float(), torch.zeros(()))
        g = self.chunk_return.clone()
        max_len = int((self.last_rows - self.rows).max()) + 1
        for _ in range(max_len // self.horizon + 2):
            g = self.chunk_return + self.discount * torch.where(has_next, g[nxt_pos.clamp_min(0)], tail)
        return g
