"""DEAS losses as small pure functions (paper: Method, "Distributional RL for enhanced stability")."""

from __future__ import annotations

import torch


def soft_cross_entropy(target_probs: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """``-sum_i p_i log softmax(logits)_i`` over the last dim: ``(..., m), (..., m) -> (...)``."""
    return -(target_probs * torch.log_softmax(logits.float(), dim=-1)).sum(-1)


def expectile_weights(q: torch.Tensor, v: torch.Tensor, tau: float) -> torch.Tensor:
    """IQL's asymmetric weight ``|tau - 1(Q < V)|``: ``(B,), (B,) -> (B,)`` (paper Eq. 4, alpha_t)."""
    return torch.where(q < v, 1.0 - tau, tau).to(q.dtype)


def value_loss(v_logits: torch.Tensor, target_q_logits: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Expectile-weighted cross-entropy from the target-Q distribution to V (paper Eq. 4).

    Args:
        v_logits: ``(B, m)`` logits of V(s_t).
        target_q_logits: ``(B, m)`` logits of the target-Q head with the lower expectation at (s_t, o_t).
        weights: ``(B,)`` expectile weights from :func:`expectile_weights`.
    """
    target = torch.softmax(target_q_logits.float(), dim=-1)
    return (weights * soft_cross_entropy(target, v_logits)).mean()


def q_loss(q_logits: torch.Tensor, target_probs: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of every Q head against the HL-Gauss histogram of the Bellman target (paper Eq. 5).

    Args:
        q_logits: ``(E, B, m)`` logits of the E ensemble heads.
        target_probs: ``(B, m)`` HL-Gauss probabilities of ``y``.
    Returns the sum over heads of the batch-mean cross-entropy.
    """
    return soft_cross_entropy(target_probs.unsqueeze(0), q_logits).mean(-1).sum()


def bellman_target(
    chunk_return: torch.Tensor, discount: torch.Tensor, next_value: torch.Tensor
) -> torch.Tensor:
    """``y = sum_k gamma1^k r_{t+k} + gamma2^H (1 - terminal) V(s_{t+H})`` (paper Eq. 5's mean).

    ``discount`` is ``gamma2^H * (1 - terminal)`` per sample; all three are ``(B,)``.
    """
    return chunk_return + discount * next_value


def best_chunk_bootstrap(next_q: torch.Tensor) -> torch.Tensor:
    """QC's bootstrap ``max_k min_e Qbar_e(s_{t+H}, o^k)`` (paper Sec. 3.1's SMDP update, its max over
    options taken over the actor's K chunks; clipped double Q over the E heads): ``(E, B, K) -> (B,)``."""
    return next_q.min(0).values.max(-1).values
