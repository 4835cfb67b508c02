"""The DEAS update: critic + Polyak target Q, one ``forward`` giving both losses (paper Eqs. 4-5).

Read top to bottom, one training step is:

1. the target Q ensemble scores the recorded chunk ``o_t = a_{t:t+H}``; the head with the *lower*
   expectation is V's target distribution (clipped double-Q, paper Appendix A.2);
2. V(s_t) learns by expectile-weighted cross-entropy towards it (Eq. 4, weight
   ``|tau - 1(Q < V)|``);
3. the Bellman target ``y = sum_k gamma1^k r_{t+k} + gamma2^H (1 - terminal) V(s_{t+H})`` is
   projected onto the HL-Gauss support, and every Q head learns by cross-entropy towards it (Eq. 5);
4. after the optimiser step the target Q moves towards Q by ``lerp(rate)`` (Polyak averaging).
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from deas_vla.critic import Critic, EnsembleMLP
from deas_vla.data.chunks import ChunkBatch
from deas_vla.losses import bellman_target, expectile_weights, q_loss, value_loss


class Learner(nn.Module):
    """Critic + target Q; ``forward(batch)`` returns the DEAS losses (one module, so DDP syncs it)."""

    def __init__(self, critic: Critic, expectile: float) -> None:
        super().__init__()
        self.critic = critic
        self.target_q: EnsembleMLP = copy.deepcopy(critic.q).requires_grad_(False)
        self.expectile = expectile

    def forward(self, b: ChunkBatch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``b`` of ``B`` chunks ``(B, H, A)`` -> (``loss_v + loss_q``, scalar statistics)."""
        c, hl = self.critic, self.critic.hl
        chunks = b.chunks.unsqueeze(1)
        with torch.no_grad():
            # 1. the lower-expectation head of the target Q at (s_t, o_t)
            tq_logits = c.q_logits(b.embedding, b.state, chunks, net=self.target_q)[:, :, 0]  # (E, B, m)
            tq = hl.to_value(tq_logits)  # (E, B)
            lower = tq.argmin(0)  # (B,)
            batch = torch.arange(tq.shape[1], device=tq.device)
            tq_min, tq_min_logits = tq[lower, batch], tq_logits[lower, batch]
            # 3. (target side) y from the chunk's dual-discounted return and V(s_{t+H})
            next_v = hl.to_value(c.v_logits(b.next_embedding, b.next_state))
            y = bellman_target(b.chunk_return, b.discount, next_v)
            target_probs = hl.to_probs(y)
        # 2. V: expectile-weighted cross-entropy towards the target-Q distribution (Eq. 4)
        v_logits = c.v_logits(b.embedding, b.state)
        v = hl.to_value(v_logits).detach()
        loss_v = value_loss(v_logits, tq_min_logits, expectile_weights(tq_min, v, self.expectile))
        # 3. Q: cross-entropy of every head towards HL-Gauss(y) (Eq. 5)
        q_logits = c.q_logits(b.embedding, b.state, chunks)[:, :, 0]
        loss_q = q_loss(q_logits, target_probs)
        stats = {
            "loss/v": loss_v.detach(),
            "loss/q": loss_q.detach(),
            "value/v": v.mean(),
            "value/q_target_min": tq_min.mean(),
            "value/bellman_target": y.mean(),
            "value/q": hl.to_value(q_logits.detach()).mean(),
        }
        return loss_v + loss_q, stats

    @torch.no_grad()
    def update_target(self, rate: float) -> None:
        """4. Polyak averaging: ``target <- target + rate * (q - target)``."""
        torch._foreach_lerp_(list(self.target_q.parameters()), list(self.critic.q.parameters()), rate)
