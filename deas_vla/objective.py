"""The critic update: critic + Polyak target Q, one ``forward`` giving both losses (paper Eqs. 4-5).

One training step, for a batch of recorded chunks ``(s_t, o_t = a_{t:t+H}, R_t, s_{t+H})``:

1. the targets (no gradient), by the bootstrap chosen (``--bootstrap``):

   * ``value`` (DEAS, the default): the target Q ensemble scores the recorded chunk; the head with
     the *lower* expectation is V's target distribution (clipped double-Q, paper Appendix A.2),
     and ``y = R_t + gamma2^H (1 - terminal) V(s_{t+H})`` (Eq. 5's mean);
   * ``policy-max`` (the QC baseline, Q-chunking as the paper's VLA comparison runs it): ``y = R_t
     + gamma2^H (1 - terminal) max_k min_e Qbar_e(s_{t+H}, o^k)`` over the actor's ``K``
     precomputed chunks at ``s_{t+H}`` (the SMDP Q-learning update of the paper's Sec. 3.1, its
     max over options taken over the actor's chunks); V is not in the target and learns the
     target-Q distribution of the best actor chunk at ``s_t`` (so ``V(s) ~ max_k Q(s, o^k)``),
     only so the checkpoint is complete and its held-out diagnostics mean something;

2. V(s_t) learns by cross-entropy towards its target distribution, weighted by the expectile
   weight ``|tau - 1(Q < V)|`` for DEAS (Eq. 4) and unweighted for QC;
3. ``y`` is projected onto the HL-Gauss support and every Q head learns by cross-entropy towards it
   (Eq. 5);
4. after the optimiser step the target Q moves towards Q by ``lerp(rate)`` (Polyak averaging).

DEAS and QC share everything else (network, data, chunk returns, dual discounts, terminal rule,
normalisation, target network), so comparing them compares the bootstrap alone.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from deas_vla.critic import Critic, EnsembleMLP
from deas_vla.data.chunks import ChunkBatch
from deas_vla.losses import (
    bellman_target,
    best_chunk_bootstrap,
    expectile_weights,
    q_loss,
    value_loss,
)

#: ``--bootstrap`` choices: DEAS's V(s_{t+H}), or QC's best actor chunk at s_{t+H}
BOOTSTRAPS = ("value", "policy-max")


class Learner(nn.Module):
    """Critic + target Q; ``forward(batch[, policy_now, policy_next])`` returns the losses (one
    module, so DDP syncs it). ``bootstrap`` is one of :data:`BOOTSTRAPS`."""

    def __init__(self, critic: Critic, expectile: float, bootstrap: str = "value") -> None:
        super().__init__()
        if bootstrap not in BOOTSTRAPS:
            raise ValueError(f"bootstrap must be one of {BOOTSTRAPS}, got {bootstrap!r}")
        self.critic = critic
        self.target_q: EnsembleMLP = copy.deepcopy(critic.q).requires_grad_(False)
        self.expectile = expectile
        self.bootstrap = bootstrap

    @torch.no_grad()
    def value_targets(self, b: ChunkBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """DEAS: ``(y (B,), V's target logits (B, m), their expectation (B,))``: the lower target
        head at ``(s_t, o_t)`` and the Bellman target from ``V(s_{t+H})``."""
        c, hl = self.critic, self.critic.hl
        tq_logits = c.q_logits(b.embedding, b.state, b.chunks.unsqueeze(1), net=self.target_q)[:, :, 0]
        tq = hl.to_value(tq_logits)  # (E, B)
        lower = tq.argmin(0)  # (B,)
        batch = torch.arange(tq.shape[1], device=tq.device)
        next_v = hl.to_value(c.v_logits(b.next_embedding, b.next_state))
        return bellman_target(b.chunk_return, b.discount, next_v), tq_logits[lower, batch], tq[lower, batch]

    @torch.no_grad()
    def policy_max_targets(
        self, b: ChunkBatch, policy_now: torch.Tensor, policy_next: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """QC: ``(y (B,), V's target logits (B, m), the bootstrap (B,))`` from the actor's chunks
        ``policy_now`` / ``policy_next`` ``(B, K, H, A)`` at ``s_t`` / ``s_{t+H}``: the bootstrap is
        the best chunk at ``s_{t+H}`` by its lower target head; V's target is the lower head of
        the best chunk at ``s_t``."""
        c, hl = self.critic, self.critic.hl
        batch = torch.arange(b.state.shape[0], device=b.state.device)
        next_q = hl.to_value(c.q_logits(b.next_embedding, b.next_state, policy_next, net=self.target_q))
        bootstrap = best_chunk_bootstrap(next_q)
        y = bellman_target(b.chunk_return, b.discount, bootstrap)
        now_logits = c.q_logits(b.embedding, b.state, policy_now, net=self.target_q)  # (E, B, K, m)
        now_q = hl.to_value(now_logits)  # (E, B, K)
        best = now_q.min(0).values.argmax(-1)  # (B,)
        head = now_q.argmin(0)[batch, best]  # (B,)
        return y, now_logits[head, batch, best], bootstrap

    def forward(
        self, b: ChunkBatch, policy_now: torch.Tensor | None = None, policy_next: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``b`` of ``B`` chunks ``(B, H, A)`` (and for ``policy-max`` the actor's ``(B, K, H, A)``
        chunks at ``s_t`` and ``s_{t+H}``) -> (``loss_v + loss_q``, scalar statistics)."""
        c, hl = self.critic, self.critic.hl
        # 1. the targets
        if self.bootstrap == "value":
            y, v_target_logits, target_value = self.value_targets(b)
        else:
            if policy_now is None or policy_next is None:
                raise ValueError("bootstrap 'policy-max' needs the actor's chunks at s_t and s_{t+H}")
            y, v_target_logits, target_value = self.policy_max_targets(b, policy_now, policy_next)
        # 2. V: cross-entropy towards its target distribution (Eq. 4; expectile-weighted for DEAS)
        v_logits = c.v_logits(b.embedding, b.state)
        v = hl.to_value(v_logits).detach()
        if self.bootstrap == "value":
            weights = expectile_weights(target_value, v, self.expectile)
        else:
            weights = torch.ones_like(v)
        loss_v = value_loss(v_logits, v_target_logits, weights)
        # 3. Q: cross-entropy of every head towards HL-Gauss(y) (Eq. 5)
        q_logits = c.q_logits(b.embedding, b.state, b.chunks.unsqueeze(1))[:, :, 0]
        loss_q = q_loss(q_logits, hl.to_probs(y))
        target_key = "value/q_target_min" if self.bootstrap == "value" else "value/bootstrap_max_q"
        stats = {
            "loss/v": loss_v.detach(),
            "loss/q": loss_q.detach(),
            "value/v": v.mean(),
            target_key: target_value.mean(),
            "value/bellman_target": y.mean(),
            "value/q": hl.to_value(q_logits.detach()).mean(),
        }
        return loss_v + loss_q, stats

    @torch.no_grad()
    def update_target(self, rate: float) -> None:
        """4. Polyak averaging: ``target <- target + rate * (q - target)``."""
        torch._foreach_lerp_(list(self.target_q.parameters()), list(self.critic.q.parameters()), rate)
