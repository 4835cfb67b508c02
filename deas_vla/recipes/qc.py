"""The QC baseline's critic (Q-chunking, Li et al. 2025, as the DEAS paper's VLA comparison uses it).

The same critic network as DEAS (:class:`deas_vla.critic.Critic`: an ensemble Q over
``(s_t, a_{t:t+H})`` and a V over ``s_t``, HL-Gauss distributional heads, the same data, chunk
returns, dual discounts, terminal rule, normalisation and Polyak target), trained with one
difference: **the Bellman target bootstraps from the policy's own chunks at s_{t+H} instead of
from V**. How it is built:

1. *Once, before training*, the policy being improved samples ``K`` chunks at every frame of the
   training episodes (:func:`policy_chunk_table`; batched where the policy can, e.g. a LeRobot
   diffusion policy; frame by frame otherwise). The table ``(frames, K, H, A)`` is saved beside
   the critic (``policy_chunks.npy``) and reused by a rerun. These chunks stand in for QC's actor
   samples; the actor itself is frozen (the paper's QC on a VLA: "relies on predicted action
   sequences from VLA for the critic update").
2. Every step, for a batch of recorded chunks ``(s_t, o_t, R_t, s_{t+H})``:
   ``y = R_t + gamma2^H (1 - terminal) max_k min_e Qbar_e(s_{t+H}, o^k_{t+H})``: the target Q
   ensemble scores the ``K`` precomputed policy chunks at ``s_{t+H}``, the lower head per chunk
   (clipped double Q), the best chunk (QC's best-of-N actor). Every Q head learns by cross-entropy
   towards HL-Gauss(y), as in DEAS's Eq. 5.
3. V is not used by the target; it is trained only so the checkpoint is complete and its held-out
   diagnostics mean something: cross-entropy towards the target-Q distribution of the best of the
   ``K`` policy chunks at ``s_t`` (so ``V(s) ~ max_k Q(s, o^k)``, the value of best-of-K).

DEAS differs in step 2 only: it bootstraps from V, which learns an expectile of Q over the
*recorded* chunks (in-sample), never querying the policy. Sharing everything else makes the
comparison one of the target alone. The DEAS update itself is :class:`deas_vla.objective.Learner`.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from deas_vla.critic import Critic, EnsembleMLP
from deas_vla.data.chunks import ChunkBatch
from deas_vla.errors import DeasError
from deas_vla.losses import bellman_target, q_loss, soft_cross_entropy

CHUNKS_FILE = "policy_chunks.npy"
CHUNKS_INFO = "policy_chunks.json"

#: ``sample(obs, k) -> (B, k, H, A)`` for observations ``{key: (B, D)}``
ChunkSampler = Callable[[dict[str, np.ndarray], int], np.ndarray]


class QCLearner(nn.Module):
    """Critic + target Q; ``forward(batch, chunks_now, chunks_next)`` gives the QC losses."""

    def __init__(self, critic: Critic) -> None:
        super().__init__()
        self.critic = critic
        self.target_q: EnsembleMLP = copy.deepcopy(critic.q).requires_grad_(False)

    @torch.no_grad()
    def targets(
        self, b: ChunkBatch, chunks_now: torch.Tensor, chunks_next: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(y, bootstrap, v_target_probs)``: the Bellman target ``(B,)``, the max over the policy
        chunks at ``s_{t+H}`` of the lower target head ``(B,)``, and V's target distribution ``(B, m)``."""
        c, hl = self.critic, self.critic.hl
        batch = torch.arange(b.state.shape[0], device=b.state.device)
        # 2. y bootstraps from the best policy chunk at s_{t+H} (lower target head per chunk)
        next_q = hl.to_value(c.q_logits(b.next_embedding, b.next_state, chunks_next, net=self.target_q))
        bootstrap = next_q.min(0).values.max(-1).values  # (E, B, K) -> (B,)
        y = bellman_target(b.chunk_return, b.discount, bootstrap)
        # 3. V's target: the distribution of the best policy chunk at s_t, its lower head
        now_logits = c.q_logits(b.embedding, b.state, chunks_now, net=self.target_q)  # (E, B, K, m)
        now_q = hl.to_value(now_logits)  # (E, B, K)
        best = now_q.min(0).values.argmax(-1)  # (B,)
        head = now_q.argmin(0)[batch, best]  # (B,)
        return y, bootstrap, torch.softmax(now_logits[head, batch, best].float(), dim=-1)

    def forward(
        self, b: ChunkBatch, chunks_now: torch.Tensor, chunks_next: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``b`` of ``B`` recorded chunks; ``chunks_now`` / ``chunks_next``: ``(B, K, H, A)`` policy
        chunks at ``s_t`` / ``s_{t+H}`` -> (``loss_v + loss_q``, scalar statistics)."""
        c, hl = self.critic, self.critic.hl
        y, bootstrap, v_target = self.targets(b, chunks_now, chunks_next)
        v_logits = c.v_logits(b.embedding, b.state)
        loss_v = soft_cross_entropy(v_target, v_logits).mean()
        q_logits = c.q_logits(b.embedding, b.state, b.chunks.unsqueeze(1))[:, :, 0]
        loss_q = q_loss(q_logits, hl.to_probs(y))
        stats = {
            "loss/v": loss_v.detach(),
            "loss/q": loss_q.detach(),
            "value/v": hl.to_value(v_logits.detach()).mean(),
            "value/bootstrap_max_q": bootstrap.mean(),
            "value/bellman_target": y.mean(),
            "value/q": hl.to_value(q_logits.detach()).mean(),
        }
        return loss_v + loss_q, stats

    @torch.no_grad()
    def update_target(self, rate: float) -> None:
        torch._foreach_lerp_(list(self.target_q.parameters()), list(self.critic.q.parameters()), rate)


def sampler_for(policy: Any, batch_size: int = 512, seed: int = 0) -> ChunkSampler:
    """A :data:`ChunkSampler` for a recipe chunk policy: its ``sample_batch(obs, k)`` in batches of
    ``batch_size`` observations when it has one, else ``policy(obs_i, k)`` frame by frame (after
    ``policy.reseed(seed)`` when it has that)."""
    generator = torch.Generator().manual_seed(seed)
    if callable(getattr(policy, "reseed", None)):
        policy.reseed(seed)

    def sample(obs: dict[str, np.ndarray], k: int) -> np.ndarray:
        rows = len(next(iter(obs.values())))
        if callable(getattr(policy, "sample_batch", None)):
            parts = [
                policy.sample_batch({key: v[i : i + batch_size] for key, v in obs.items()}, k, generator)
                for i in range(0, rows, batch_size)
            ]
        else:
            parts = [np.asarray(policy({key: v[i] for key, v in obs.items()}, k))[None] for i in range(rows)]
        return np.concatenate(parts).astype(np.float32)

    return sample


def policy_chunk_table(
    sample: ChunkSampler,
    observations: dict[str, np.ndarray],
    frames: np.ndarray,
    k: int,
    horizon: int,
    block: int = 512,
    progress: bool = True,
) -> np.ndarray:
    """``(len(frames), k, horizon, A)`` policy chunks at the given frames (the first ``horizon``
    steps of each sampled chunk), sampled in blocks of frames."""
    from tqdm.auto import tqdm

    out = []
    bar = tqdm(total=len(frames), desc=f"QC: {k} policy chunks per frame", disable=not progress, leave=False)
    for i in range(0, len(frames), block):
        rows = frames[i : i + block]
        chunks = np.asarray(sample({key: v[rows] for key, v in observations.items()}, k))
        if chunks.ndim != 4 or chunks.shape[:2] != (len(rows), k):
            raise DeasError(f"the QC chunk sampler must return ({len(rows)}, {k}, H, A), got {chunks.shape}")
        if chunks.shape[2] < horizon:
            raise DeasError(
                f"the policy's chunks have {chunks.shape[2]} steps, the critic needs H = {horizon}"
            )
        out.append(chunks[:, :, :horizon])
        bar.update(len(rows))
    bar.close()
    return np.concatenate(out).astype(np.float32)


def _cached_table(out: Path, info: dict[str, Any], make: Callable[[], np.ndarray]) -> np.ndarray:
    """The chunk table saved in ``out`` when it was made with the same ``info``, else ``make()`` (saved)."""
    path, meta = out / CHUNKS_FILE, out / CHUNKS_INFO
    if path.is_file() and meta.is_file() and json.loads(meta.read_text()) == info:
        return np.load(path)
    table = make()
    tmp = out / (CHUNKS_FILE + ".tmp.npy")
    np.save(tmp, table)
    tmp.replace(path)
    meta.write_text(json.dumps(info))
    return table


def train_qc_critic(cfg: Any, sample: ChunkSampler, samples: int = 8, policy_name: str = "policy") -> Path:
    """Train the QC critic with the settings of ``cfg`` (a :class:`deas_vla.train.TrainConfig`:
    data, reward, horizon, discounts, network, steps, batch, optimiser, support, seed) on policy
    chunks from ``sample``; saves ``config.json`` + ``model.safetensors`` (load with
    ``Critic.from_pretrained``), ``eval.json`` and ``train_config.json`` in ``cfg.output`` and
    returns it. Not resumable: an interrupted run starts again (the chunk table is kept)."""
    from tqdm.auto import tqdm

    from deas_vla.checkpoint import atomic_write_json
    from deas_vla.diagnostics import heldout_diagnostics
    from deas_vla.train import new_critic, prepare_data

    if samples < 1:
        raise DeasError(f"QC needs >= 1 policy chunk per state, got {samples}")
    cfg.validate()
    out = Path(cfg.output)
    out.mkdir(parents=True, exist_ok=True)
    rollouts = cfg.load()
    data = prepare_data(cfg, rollouts)
    frames = np.unique(np.concatenate([data.train.rows.numpy(), data.train.next_rows.numpy()]))
    observations = {cfg.state_key: rollouts.state}
    if cfg.embedding_key:
        observations[cfg.embedding_key] = rollouts.embedding
    info = {
        "policy": policy_name,
        "samples": samples,
        "frames": len(frames),
        "horizon": cfg.horizon,
        "seed": cfg.seed,
    }
    table = torch.from_numpy(
        _cached_table(
            out,
            info,
            lambda: policy_chunk_table(
                sample, observations, frames, samples, cfg.horizon, progress=cfg.progress
            ),
        )
    )
    position = torch.full((rollouts.num_frames,), -1, dtype=torch.int64)
    position[torch.from_numpy(frames)] = torch.arange(len(frames))

    critic = new_critic(cfg, data, {"objective": "qc", "qc_policy_chunks": samples})
    learner = QCLearner(critic)
    optimizer = torch.optim.AdamW(
        [p for p in learner.parameters() if p.requires_grad], lr=cfg.lr, weight_decay=cfg.weight_decay
    )
    generator = torch.Generator().manual_seed(cfg.seed * 1000)
    bar = tqdm(range(cfg.steps), desc="train QC critic", disable=not cfg.progress, leave=False)
    for step in bar:
        idx = torch.randint(len(data.train), (cfg.batch_size,), generator=generator)
        b = data.train.gather(idx)
        now = table[position[data.train.rows[idx]]]
        nxt = table[position[data.train.next_rows[idx]]]
        loss, stats = learner(b, now, nxt)
        if not torch.isfinite(loss):
            raise DeasError(
                f"QC training diverged: the loss became non-finite at step {step + 1}; lower --lr"
            )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        learner.update_target(cfg.target_update)
        if (step + 1) % cfg.log_every == 0:
            bar.set_postfix(q=f"{float(stats['loss/q']):.3f}", v=f"{float(stats['loss/v']):.3f}")
    bar.close()
    ev = heldout_diagnostics(
        critic, data.val, data.episode_starts[data.val_episodes], data.labels.success[data.val_episodes]
    )
    public = {k: v for k, v in ev.items() if not k.startswith("_")}
    public["support"] = list(data.support)
    public["reward"] = data.labels.note
    critic.save_pretrained(out)
    atomic_write_json(
        {**cfg.to_dict(), "objective": "qc", "qc_policy_chunks": samples}, out / "train_config.json"
    )
    atomic_write_json(public, out / "eval.json")
    return out
