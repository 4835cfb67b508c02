"""Pooling token features into one vector per observation, shared by encoders and adapters.

This module imports torch only; it sits below ``deas_vla.embeddings`` and ``deas_vla.adapters``.
"""

from __future__ import annotations

import torch


def masked_mean(tokens: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean over valid tokens: ``(B, L, D), (B, L) bool -> (B, D)`` float32."""
    tokens = tokens.float()
    if mask is None:
        return tokens.mean(dim=1)
    m = mask.to(tokens.dtype).unsqueeze(-1)
    return (tokens * m).sum(dim=1) / m.sum(dim=1).clamp_min(1.0)
