"""HL-Gauss: scalar targets as Gaussian histograms over a fixed support (Farebrother et al., 2024)."""

from __future__ import annotations

import math

import torch

from deas_vla.errors import DeasError


class HLGauss(torch.nn.Module):
    """Map scalars to histograms over ``num_bins`` equal bins on ``[v_min, v_max]`` and back.

    A target ``y`` becomes the probability mass that ``N(y, sigma^2)`` puts on each bin, divided by
    the mass inside the support (so it sums to one even for ``y`` near or beyond an edge), with
    ``sigma = sigma_ratio * bin_width``. A histogram is read back as ``sum_i p_i * centre_i``.
    """

    def __init__(self, v_min: float, v_max: float, num_bins: int = 101, sigma_ratio: float = 0.75) -> None:
        super().__init__()
        if not (math.isfinite(v_min) and math.isfinite(v_max)) or v_max <= v_min:
            raise DeasError(f"HLGauss support must satisfy v_min < v_max, got v_min={v_min}, v_max={v_max}")
        if num_bins < 2:
            raise DeasError(f"HLGauss num_bins must be >= 2, got {num_bins}")
        if sigma_ratio <= 0:
            raise DeasError(f"HLGauss sigma_ratio must be > 0, got {sigma_ratio}")
        self.v_min, self.v_max, self.num_bins = float(v_min), float(v_max), int(num_bins)
        edges = torch.linspace(self.v_min, self.v_max, self.num_bins + 1, dtype=torch.float64)
        self.sigma = sigma_ratio * (self.v_max - self.v_min) / self.num_bins
        self.register_buffer("edges", edges.float(), persistent=False)
        self.register_buffer("centers", ((edges[:-1] + edges[1:]) / 2).float(), persistent=False)

    def to_probs(self, y: torch.Tensor) -> torch.Tensor:
        """``(B,)`` scalar targets -> ``(B, m)`` bin probabilities (rows sum to 1)."""
        y = y.to(self.edges.dtype).clamp(self.v_min, self.v_max)
        cdf = torch.special.erf((self.edges - y.unsqueeze(-1)) / (math.sqrt(2.0) * self.sigma))
        mass = cdf[..., 1:] - cdf[..., :-1]
        return mass / (cdf[..., -1:] - cdf[..., :1]).clamp_min(1e-12)

    def to_value(self, logits: torch.Tensor) -> torch.Tensor:
        """``(..., m)`` logits -> ``(...)`` expected values ``sum_i softmax(logits)_i * centre_i``."""
        return torch.softmax(logits.float(), dim=-1) @ self.centers

    def extra_repr(self) -> str:
        return f"v_min={self.v_min}, v_max={self.v_max}, num_bins={self.num_bins}, sigma={self.sigma:.4g}"
