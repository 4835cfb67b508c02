"""The DEAS critic: an ensemble of distributional Q heads over (s, a_{t:t+H}) and a V head over s.

``s`` is a frozen embedding ``e`` (VLM features or any state vector) together with the robot's
proprioception ``p``. Inputs are normalised inside the model with dataset statistics that are
saved with the weights, so callers always pass raw values.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from huggingface_hub import PyTorchModelHubMixin
from torch import nn

from deas_vla.config import from_dict, to_dict
from deas_vla.errors import DeasError, require_device
from deas_vla.hlgauss import HLGauss

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
CARD_NAME = "README.md"
#: version of the config.json / model.safetensors layout this code writes and reads
FORMAT_VERSION = 1
#: no single width or input size above this is a plausible critic (refuses `proprio_dim 1e12`)
_MAX_DIM = 1 << 20
_MAX_PARAMETERS = 1 << 31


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
    format_version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        self.q_hidden = tuple(int(h) for h in self.q_hidden)
        self.v_hidden = tuple(int(h) for h in self.v_hidden)
        f32 = float(torch.finfo(torch.float32).max)
        dims = (self.embedding_dim, self.state_dim, self.action_dim, self.horizon, self.num_bins)
        checks = {
            "embedding_dim": 0 <= self.embedding_dim <= _MAX_DIM,
            "state_dim": 0 <= self.state_dim <= _MAX_DIM,
            "action_dim": 1 <= self.action_dim <= _MAX_DIM,
            "horizon": 1 <= self.horizon <= _MAX_DIM,
            "num_q": 1 <= self.num_q <= 64,
            "num_bins": 2 <= self.num_bins <= _MAX_DIM,
            "q_hidden": len(self.q_hidden) >= 1
            and 1 <= min(self.q_hidden)
            and max(self.q_hidden) <= _MAX_DIM,
            "v_hidden": len(self.v_hidden) >= 1
            and 1 <= min(self.v_hidden)
            and max(self.v_hidden) <= _MAX_DIM,
            "v_min": math.isfinite(self.v_min) and abs(self.v_min) < f32,
            "v_max": math.isfinite(self.v_max) and abs(self.v_max) < f32 and self.v_max > self.v_min,
            "sigma_ratio": math.isfinite(self.sigma_ratio) and self.sigma_ratio > 0,
            "format_version": 1 <= self.format_version <= FORMAT_VERSION,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            if bad == ["format_version"]:
                raise DeasError(
                    f"format_version {self.format_version} is newer than this deas-vla reads "
                    f"({FORMAT_VERSION}): upgrade deas-vla"
                )
            raise DeasError(
                f"invalid critic config field(s) {bad}: "
                + ", ".join(f"{k}={getattr(self, k)!r}" for k in bad)
            )
        if self.parameter_count() > _MAX_PARAMETERS or max(dims) > _MAX_DIM:
            raise DeasError(
                f"critic config asks for {self.parameter_count():,} parameters, more than {_MAX_PARAMETERS:,}"
            )

    def parameter_count(self) -> int:
        """Number of weights the config describes (to refuse absurd sizes before allocating)."""

        def mlp(members: int, fan_in: int, hidden: tuple[int, ...], out: int) -> int:
            dims = [fan_in, *hidden, out]
            return members * sum(a * b + b for a, b in zip(dims[:-1], dims[1:], strict=True))

        state = self.embedding_dim + self.state_dim
        return mlp(self.num_q, state + self.horizon * self.action_dim, self.q_hidden, self.num_bins) + mlp(
            1, state, self.v_hidden, self.num_bins
        )

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    @classmethod
    def from_dict(cls, d: Any, where: str = "critic config") -> CriticConfig:
        """Strictly typed: a field of the wrong type or an unknown key is a DeasError naming ``where``."""
        return from_dict(cls, d, where)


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


class Critic(
    nn.Module,
    PyTorchModelHubMixin,
    library_name="deas-vla",
    tags=["robotics", "value-function", "deas"],
):
    """DEAS critic: ``num_q`` distributional Q heads on ``[e, p, flatten(a)]`` and one V head on ``[e, p]``.

    Each head outputs ``num_bins`` logits over the HL-Gauss support ``[v_min, v_max]``.
    Saved and loaded through ``huggingface_hub``'s ``PyTorchModelHubMixin`` (``save_pretrained``,
    ``from_pretrained`` from a local folder or a hub id + revision, ``push_to_hub``), with this
    project's strict checks: typed config, matching shapes, finite weights.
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

    # ---- persistence (PyTorchModelHubMixin hooks) ----------------------------------------------
    def _save_pretrained(self, save_directory: Path) -> None:
        """Write ``model.safetensors``, ``config.json`` and a model card, each atomically.

        Refuses non-finite weights: a diverged critic is never written.
        """
        from deas_vla.checkpoint import atomic_save_safetensors, atomic_write_bytes, atomic_write_json

        bad = [
            k for k, v in self.state_dict().items() if v.is_floating_point() and not torch.isfinite(v).all()
        ]
        if bad:
            raise DeasError(
                f"{save_directory}: refusing to save a critic with non-finite weights in {bad[:5]}"
            )
        directory = Path(save_directory)
        atomic_save_safetensors(self.state_dict(), directory / WEIGHTS_NAME)
        atomic_write_json(self.config.to_dict(), directory / CONFIG_NAME)
        atomic_write_bytes(model_card(self.config).encode(), directory / CARD_NAME)

    @classmethod
    def from_pretrained(
        cls,
        pretrained_model_name_or_path: str | os.PathLike,
        *,
        device: str | torch.device = "cpu",
        **kwargs: Any,
    ) -> Critic:
        """Load a critic from a local folder or a hub id (``revision=`` and the other hub keywords work).

        Every failure (missing or unreadable files, a config of wrong types, weights that do not match
        the config or are not finite) is one DeasError naming the file.
        """
        require_device(device, "device")
        where = Path(pretrained_model_name_or_path)
        if where.exists() and not where.is_dir():
            raise DeasError(
                f"{where}: not a critic folder (a critic folder holds {CONFIG_NAME} and {WEIGHTS_NAME})"
            )
        if where.is_dir() and not (where / CONFIG_NAME).is_file():
            raise DeasError(
                f"{where / CONFIG_NAME}: not found (a critic folder holds {CONFIG_NAME} and {WEIGHTS_NAME})"
            )
        try:
            model = super().from_pretrained(pretrained_model_name_or_path, map_location=str(device), **kwargs)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DeasError(f"{where / CONFIG_NAME}: not valid UTF-8 JSON ({exc})") from exc
        except DeasError:
            raise
        except Exception as exc:  # huggingface_hub's errors: not found locally, offline, no such repo
            if where.is_dir():
                raise
            raise DeasError(
                f"{pretrained_model_name_or_path}: no such critic folder, and no critic could be fetched "
                f"from the Hugging Face hub ({type(exc).__name__}: {exc})"
            ) from exc
        return model

    @classmethod
    def _from_pretrained(
        cls,
        *,
        model_id: str,
        revision: str | None,
        cache_dir: str | Path | None,
        force_download: bool,
        local_files_only: bool,
        token: str | bool | None,
        map_location: str = "cpu",
        config: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> Critic:
        from safetensors.torch import load_file

        if os.path.isdir(model_id):
            w_path = Path(model_id) / WEIGHTS_NAME
            if not w_path.is_file():
                raise DeasError(
                    f"{w_path}: not found (a critic folder holds {CONFIG_NAME} and {WEIGHTS_NAME})"
                )
        else:
            from huggingface_hub import hf_hub_download

            w_path = Path(
                hf_hub_download(
                    repo_id=model_id,
                    filename=WEIGHTS_NAME,
                    revision=revision,
                    cache_dir=cache_dir,
                    force_download=force_download,
                    token=token,
                    local_files_only=local_files_only,
                )
            )
        cfg_path = w_path.parent / CONFIG_NAME
        if config is None:
            raise DeasError(f"{cfg_path}: not found (a critic folder holds {CONFIG_NAME} and {WEIGHTS_NAME})")
        model = cls(CriticConfig.from_dict(config, str(cfg_path)))
        try:
            state = load_file(str(w_path), device=str(map_location))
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
        bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
        if bad:
            raise DeasError(f"{w_path}: non-finite weights in {bad[:5]} (a diverged run?)")
        model.load_state_dict(state, strict=True)
        return model.to(map_location).eval()


def model_card(c: CriticConfig) -> str:
    """A short model card: what the critic was trained on and how to use it."""
    m = c.metadata
    heldout = m.get("heldout", {})
    auroc = heldout.get("v_start_auroc")
    lines = [
        "---",
        "library_name: deas-vla",
        "tags: [robotics, value-function, deas]",
        "---",
        "# DEAS critic",
        "",
        "A distributional critic Q(s, a_{t:t+H}) / V(s) trained with DEAS (detached value learning with",
        "action sequences) by [deas-vla](https://pypi.org/project/deas-vla/).",
        "",
        f"- data: `{m.get('dataset', 'unknown')}`",
        f"- reward rule: {m.get('reward_note', m.get('reward', 'unknown'))}",
        f"- horizon H = {c.horizon}, gamma1 = {m.get('gamma1')}, gamma2 = {m.get('gamma2')}, "
        f"expectile = {m.get('expectile')}",
        f"- support: [{c.v_min:.4g}, {c.v_max:.4g}], {c.num_bins} HL-Gauss bins (sigma = {c.sigma_ratio} bin widths)",
        f"- inputs: embedding {c.embedding_dim} ({(c.embedding_fingerprint or {}).get('source', 'none')}), "
        f"state {c.state_dim} (`{c.state_key}`), action {c.action_dim} (`{c.action_key}`)",
        "- held-out V(s_0) AUROC for success: " + ("n/a" if auroc is None else f"{auroc:.3f}"),
        "",
        "```python",
        "from deas_vla import Critic, ValueGuidedSampler",
        "critic = Critic.from_pretrained(path_or_hub_id)",
        "sampler = ValueGuidedSampler(policy, critic, n=10)",
        "```",
        "",
    ]
    return "\n".join(lines)
