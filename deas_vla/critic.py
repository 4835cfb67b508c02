"""The DEAS critic: an ensemble of distributional Q heads over (s, a_{t:t+H}) and a V head over s.

``s`` is a frozen embedding ``e`` (VLM features or any state vector) together with the robot's
proprioception ``p``. Inputs are normalised inside the model with dataset statistics that are
saved with the weights, so callers always pass raw values.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from deas_vla.errors import DeasError
from deas_vla.hlgauss import HLGauss

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"


@dataclass
class CriticConfig:
    """Shapes and sizes of a :class:`Critic`; saved as ``config.json`` beside ``model.safetensors``.

    ``embedding_fingerprint`` records where the embedding came from (``{"source": ..., "dim": ...}``)
    so the sampler can refuse to feed a different one at inference.
    """

    embedding_dim: int
    state_dim: int
    action_dim: int
    horizon: int = 16
    q_hidden: tuple[int, ...] = (512, 512, 512, 512)
    v_hidden: tuple[int, ...] = (256, 256, 256, 256)
    num_q: int = 2
    num_bins: int = 101
    v_min: float = -100.0
    v_max: float = 0.0
    sigma_ratio: float = 0.75
    embedding_fingerprint: dict[str, Any] | None = None
    state_key: str = "observation.state"
    action_key: str = "action"
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.q_hidden = tuple(int(h) for h in self.q_hidden)
        self.v_hidden = tuple(int(h) for h in self.v_hidden)
        checks = {
            "embedding_dim": self.embedding_dim >= 0,
            "state_dim": self.state_dim >= 0,
            "action_dim": self.action_dim >= 1,
            "horizon": self.horizon >= 1,
            "num_q": self.num_q >= 1,
            "num_bins": self.num_bins >= 2,
            "q_hidden": len(self.q_hidden) >= 1 and min(self.q_hidden) >= 1,
            "v_hidden": len(self.v_hidden) >= 1 and min(self.v_hidden) >= 1,
            "v_max": self.v_max > self.v_min,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise DeasError(f"invalid CriticConfig field(s) {bad}: {self}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["q_hidden"], d["v_hidden"] = list(self.q_hidden), list(self.v_hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CriticConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise DeasError(f"unknown CriticConfig keys {unknown}")
        return cls(**d)


class EnsembleMLP(nn.Module):
    """``E`` independent MLPs (Linear -> LayerNorm -> GELU blocks, then Linear) run as batched matmuls.

    The input is given in parts that broadcast against each other, ``[(B, 1, d_1), (B, N, d_2)]``:
    the first layer multiplies each part by its own slice of the weight, so a state shared by ``N``
    candidate chunks goes through the first layer once, not ``N`` times.
    """

    def __init__(self, num_members: int, in_dims: list[int], hidden: tuple[int, ...], out_dim: int) -> None:
        super().__init__()
        self.in_dims = list(in_dims)
        dims = [sum(in_dims), *hidden, out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(dims[:-1], dims[1:], strict=True):
            bound = 1.0 / math.sqrt(max(fan_in, 1))
            self.weights.append(
                nn.Parameter(torch.empty(num_members, fan_in, fan_out).uniform_(-bound, bound))
            )
            self.biases.append(nn.Parameter(torch.empty(num_members, 1, fan_out).uniform_(-bound, bound)))
        self.ln_weights = nn.ParameterList([nn.Parameter(torch.ones(num_members, 1, h)) for h in hidden])
        self.ln_biases = nn.ParameterList([nn.Parameter(torch.zeros(num_members, 1, h)) for h in hidden])

    def forward(self, parts: list[torch.Tensor]) -> torch.Tensor:
        """``[(B, K_i, d_i)]`` with each ``K_i`` in ``{1, N}`` -> ``(E, B, N, out_dim)``."""
        w0 = self.weights[0]
        h = None
        offset = 0
        for x, d in zip(parts, self.in_dims, strict=True):
            if d:  # (B*K, d) @ (E, d, h): one matmul per part, no copy of the weight slice
                term = torch.matmul(x.reshape(-1, d), w0[:, offset : offset + d]).view(
                    w0.shape[0], *x.shape[:2], -1
                )
                h = term if h is None else h + term
            offset += d
        e, b = w0.shape[0], parts[0].shape[0]
        n = max(x.shape[1] for x in parts)
        if h is None:  # every part has zero width
            h = w0.new_zeros(e, b, n, w0.shape[-1])
        h = h.expand(e, b, n, h.shape[-1]).reshape(e, b * n, -1) + self.biases[0]
        for i in range(len(self.ln_weights)):
            h = F.gelu(torch.addcmul(self.ln_biases[i], F.layer_norm(h, h.shape[-1:]), self.ln_weights[i]))
            h = torch.baddbmm(self.biases[i + 1], h, self.weights[i + 1])
        return h.reshape(e, b, n, -1)


class Critic(nn.Module):
    """DEAS critic: ``num_q`` distributional Q heads on ``[e, p, flatten(a)]`` and one V head on ``[e, p]``.

    Each head outputs ``num_bins`` logits over the HL-Gauss support ``[v_min, v_max]``.
    """

    def __init__(self, config: CriticConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.hl = HLGauss(c.v_min, c.v_max, c.num_bins, c.sigma_ratio)
        chunk_dim = c.horizon * c.action_dim
        self.q = EnsembleMLP(c.num_q, [c.embedding_dim, c.state_dim, chunk_dim], c.q_hidden, c.num_bins)
        self.v = EnsembleMLP(1, [c.embedding_dim, c.state_dim], c.v_hidden, c.num_bins)
        for name, dim in (
            ("embedding", c.embedding_dim),
            ("state", c.state_dim),
            ("action", c.action_dim),
        ):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))

    # ---- normalisation -------------------------------------------------------------------------
    def set_normalization(self, name: str, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Store dataset statistics for ``name`` in ``{"embedding", "state", "action"}`` (``(D,)`` each)."""
        buf_mean, buf_std = getattr(self, f"{name}_mean"), getattr(self, f"{name}_std")
        mean, std = torch.as_tensor(mean, dtype=torch.float32), torch.as_tensor(std, dtype=torch.float32)
        if mean.shape != buf_mean.shape or std.shape != buf_std.shape:
            raise DeasError(
                f"{name} statistics have shape {tuple(mean.shape)}, expected {tuple(buf_mean.shape)}"
            )
        buf_mean.copy_(mean)
        # a column constant in training (a fixed gripper, padding) must not amplify noise by 1e6
        constant = std < 1e-3 * mean.abs().clamp_min(1.0)
        buf_std.copy_(torch.where(constant, torch.ones_like(std), std))

    def _state_parts(
        self, embedding: torch.Tensor | None, state: torch.Tensor | None, batch: int | None = None
    ) -> list[torch.Tensor]:
        c = self.config
        dev = self.embedding_mean.device
        sizes = {
            name: x.shape[0] for name, x in (("embedding", embedding), ("state", state)) if x is not None
        }
        if batch is not None:
            sizes["chunks"] = batch
        if len(set(sizes.values())) > 1:
            raise DeasError(f"critic inputs disagree on the batch size B: {sizes}")
        b = next(iter(sizes.values()), 1)
        e = torch.zeros(b, 0, device=dev) if embedding is None else embedding.to(dev, torch.float32)
        p = torch.zeros(b, 0, device=dev) if state is None else state.to(dev, torch.float32)
        for x, dim, name in ((e, c.embedding_dim, "embedding"), (p, c.state_dim, "state")):
            if x.ndim != 2 or x.shape[1] != dim:
                raise DeasError(f"critic expects {name} of shape (B, {dim}), got {tuple(x.shape)}")
        e = (e - self.embedding_mean) / self.embedding_std
        p = (p - self.state_mean) / self.state_std
        return [e.unsqueeze(1), p.unsqueeze(1)]

    def _chunk_part(self, chunks: torch.Tensor) -> torch.Tensor:
        c = self.config
        if chunks.ndim != 4 or chunks.shape[2] != c.horizon or chunks.shape[3] != c.action_dim:
            raise DeasError(
                f"critic expects chunks of shape (B, N, {c.horizon}, {c.action_dim}), got {tuple(chunks.shape)}"
            )
        a = (chunks.to(self.action_mean.device, torch.float32) - self.action_mean) / self.action_std
        return a.flatten(2)

    # ---- logits (used by training) --------------------------------------------------------------
    def q_logits(
        self,
        embedding: torch.Tensor | None,
        state: torch.Tensor | None,
        chunks: torch.Tensor,
        net: EnsembleMLP | None = None,
    ) -> torch.Tensor:
        """``(B, De), (B, Dp), (B, N, H, A) -> (E, B, N, m)`` logits; ``net`` swaps in a target copy of ``q``."""
        action = self._chunk_part(chunks)
        parts = [*self._state_parts(embedding, state, batch=action.shape[0]), action]
        return (net or self.q)(parts)

    def v_logits(self, embedding: torch.Tensor | None, state: torch.Tensor | None) -> torch.Tensor:
        """``(B, De), (B, Dp) -> (B, m)`` logits of V."""
        return self.v(self._state_parts(embedding, state))[0, :, 0]

    # ---- inference ----------------------------------------------------------------------------
    @torch.no_grad()
    def score(
        self, embedding: torch.Tensor | None, state: torch.Tensor | None, chunks: torch.Tensor
    ) -> torch.Tensor:
        """Q of each candidate chunk as the minimum over heads: ``(B, De), (B, Dp), (B, N, H, A) -> (B, N)``."""
        return self.hl.to_value(self.q_logits(embedding, state, chunks)).amin(0)

    @torch.no_grad()
    def value(self, embedding: torch.Tensor | None, state: torch.Tensor | None) -> torch.Tensor:
        """V(s): ``(B, De), (B, Dp) -> (B,)``."""
        return self.hl.to_value(self.v_logits(embedding, state))

    # ---- persistence --------------------------------------------------------------------------
    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        """Write ``config.json`` and ``model.safetensors`` into ``directory`` (each file atomically)."""
        from deas_vla.checkpoint import atomic_save_safetensors, atomic_write_json

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        atomic_save_safetensors(self.state_dict(), directory / WEIGHTS_NAME)
        atomic_write_json(self.config.to_dict(), directory / CONFIG_NAME)
        return directory

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, device: str | torch.device = "cpu") -> Critic:
        """Load a critic saved by :meth:`save_pretrained`."""
        from safetensors.torch import load_file

        directory = Path(directory)
        cfg_path, w_path = directory / CONFIG_NAME, directory / WEIGHTS_NAME
        for p in (cfg_path, w_path):
            if not p.is_file():
                raise DeasError(f"{p}: not found (a critic folder holds {CONFIG_NAME} and {WEIGHTS_NAME})")
        try:
            config = CriticConfig.from_dict(json.loads(cfg_path.read_text()))
        except (json.JSONDecodeError, TypeError) as exc:
            raise DeasError(f"{cfg_path}: not a valid critic config ({exc})") from exc
        model = cls(config)
        try:
            state = load_file(str(w_path), device=str(device))
        except Exception as exc:  # safetensors raises its own error types
            raise DeasError(f"{w_path}: unreadable safetensors file ({exc})") from exc
        expected = model.state_dict()
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        wrong = sorted(k for k in set(expected) & set(state) if expected[k].shape != state[k].shape)
        if missing or unexpected or wrong:
            raise DeasError(
                f"{w_path}: does not match {cfg_path} (missing {missing[:5]}, unexpected {unexpected[:5]}, "
                f"wrong shape {wrong[:5]})"
            )
        model.load_state_dict(state, strict=True)
        return model.to(device).eval()
