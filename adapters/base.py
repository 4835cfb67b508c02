"""The adapter protocol between a policy and :class:`deas_vla.sampler.ValueGuidedSampler`.

An adapter turns one observation batch into ``N`` candidate action chunks per observation, in the
policy's own (unnormalised) action space, and optionally exposes the policy's backbone embedding
and the robot's proprioception for the critic. :func:`as_adapter` wraps a LeRobot
``PreTrainedPolicy``, a GR00T-style policy (``get_action(obs) -> {"action.<part>": ...}``) or a
plain callable ``f(obs, n) -> (N, H, A)`` in the right adapter; it never imports lerobot or
Isaac-GR00T to decide.

This module imports torch only.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import sys
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from typing import Any

import torch

from deas_vla.errors import DeasError


class PolicyAdapter(ABC):
    """What the sampler needs from a policy.

    ``action_dim`` and ``chunk_size`` may be ``None`` when they are only known after a first call
    (plain callables); the sampler then checks them on the first sample.
    ``default_execute_steps`` is how many steps of a chunk the policy itself executes before it
    re-plans (LeRobot's ``n_action_steps``), or ``None``.
    """

    action_dim: int | None = None
    chunk_size: int | None = None
    default_execute_steps: int | None = None

    @property
    def name(self) -> str:
        """A short human-readable name of the wrapped policy, used in error messages."""
        return type(self).__name__

    @abstractmethod
    def sample_chunks(self, obs: Any, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` candidate chunks per observation: ``(B, N, H, A)`` float, unnormalised actions."""

    def sample_and_embed(
        self, obs: Any, n: int, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, N, H, A)`` candidates and the ``(B, D)`` backbone embedding of ``obs``.

        Adapters whose sampling already runs the backbone override this to run it once.
        """
        return self.sample_chunks(obs, n, generator), self.embed(obs)

    def embed(self, obs: Any) -> torch.Tensor:
        """The policy backbone's embedding of ``obs``: ``(B, D)``."""
        raise DeasError(
            f"{self.name} has no backbone embedding: train the critic on a dataset column or an encoder "
            "(deas_vla.embeddings) instead of source 'policy'"
        )

    def embedding_fingerprint(self) -> dict[str, Any] | None:
        """Where :meth:`embed` comes from (``{"source": "policy", "dim": D, ...}``), or ``None``."""
        return None

    def state(self, obs: Any, key: str) -> torch.Tensor:
        """The robot state the critic reads: ``obs[key]`` as ``(B, P)`` (last step of a time axis).

        ``key`` may list several comma-separated keys (as ``--state-key`` does at training); their
        values are concatenated in that order. ``key == ""`` reads no state: ``(B, 0)``.
        """
        if not isinstance(obs, Mapping):
            raise DeasError(
                f"{self.name}: observation is a {type(obs).__name__}, expected a dict holding {key!r}"
            )
        keys = [k.strip() for k in key.split(",") if k.strip()]
        missing = [k for k in keys if k not in obs]
        if missing:
            raise DeasError(
                f"observation has no key(s) {missing} (the critic's state_key {key!r}); it has {sorted(map(str, obs))}"
            )
        parts = []
        for k in keys:
            x = torch.as_tensor(obs[k]).float()
            if x.ndim == 1:
                x = x.unsqueeze(0)
            elif x.ndim == 3:
                x = x[:, -1]
            if x.ndim != 2:
                raise DeasError(f"observation {k!r} has shape {tuple(x.shape)}, expected (B, P) or (B, T, P)")
            parts.append(x)
        if not parts:
            return torch.zeros(1, 0)
        return torch.cat(parts, dim=-1)

    def observe(self, obs: Any) -> None:  # noqa: B027 - optional hook, most adapters keep no history
        """Called by ``ValueGuidedSampler.select_action`` on every control step (history keeping)."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget any history; called by ``ValueGuidedSampler.reset`` (episode start)."""


# ---- helpers shared by the adapters ---------------------------------------------------------------
def draw_seed(generator: torch.Generator | None) -> int | None:
    """A 63-bit seed from ``generator`` (``None`` without one)."""
    if generator is None:
        return None
    return int(torch.randint(0, 2**62, (1,), generator=generator, device=generator.device).item())


@contextlib.contextmanager
def seeded_global_rng(
    generator: torch.Generator | None, device: torch.device | str | None = None
) -> Iterator[None]:
    """Run a block whose randomness comes from torch's global RNG (``torch.randn`` inside a policy)
    with a seed drawn from ``generator``, restoring the global RNG afterwards. No-op without one."""
    seed = draw_seed(generator)
    if seed is None:
        yield
        return
    device = torch.device(device) if device is not None else torch.device("cpu")
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.default_generator.manual_seed(seed)  # not torch.manual_seed: it would reseed every GPU
        if devices:
            with torch.cuda.device(device):
                torch.cuda.manual_seed(seed)
        yield


def randn(
    shape: tuple[int, ...], generator: torch.Generator | None, device: torch.device, dtype: torch.dtype
) -> torch.Tensor:
    """Standard normal noise drawn on ``generator``'s device, then moved to ``device``."""
    gen_device = generator.device if generator is not None else device
    return torch.randn(shape, generator=generator, device=gen_device, dtype=torch.float32).to(device, dtype)


def repeat_batch(batch: Mapping[str, Any], n: int, batch_size: int) -> dict[str, Any]:
    """Repeat every batch entry ``n`` times along dim 0, each row ``n`` times in a row (``b0 b0 b1 b1``).

    Tensors and arrays with ``batch_size`` rows and lists/tuples of ``batch_size`` items are repeated;
    anything else (scalars, per-call metadata) is kept as is.
    """
    out: dict[str, Any] = {}
    for key, value in batch.items():
        if torch.is_tensor(value) and value.ndim >= 1 and value.shape[0] == batch_size:
            out[key] = value.repeat_interleave(n, dim=0)
        elif (
            hasattr(value, "shape")
            and hasattr(value, "repeat")
            and len(value.shape) >= 1
            and value.shape[0] == batch_size
        ):
            out[key] = value.repeat(n, axis=0)  # numpy
        elif isinstance(value, (list, tuple)) and len(value) == batch_size:
            out[key] = type(value)(item for item in value for _ in range(n))
        else:
            out[key] = value
    return out


def check_chunks(chunks: torch.Tensor, batch: int | None, n: int, who: str) -> torch.Tensor:
    """Check an adapter's output is ``(B, N, H, A)`` with the expected ``B`` and ``N``."""
    if not torch.is_tensor(chunks) or chunks.ndim != 4:
        shape = tuple(chunks.shape) if hasattr(chunks, "shape") else type(chunks).__name__
        raise DeasError(f"{who} returned candidates of shape {shape}, expected (B, N, H, A)")
    if chunks.shape[1] != n or (batch is not None and chunks.shape[0] != batch):
        raise DeasError(
            f"{who} returned candidates of shape {tuple(chunks.shape)}, expected ({batch}, {n}, H, A)"
        )
    return chunks


def weights_digest(*modules: torch.nn.Module, values_per_tensor: int = 256) -> str:
    """A cheap identity of some modules' weights: names, shapes and the first values of every tensor.

    It tells a fine-tuned backbone from its base model without hashing every parameter. Values are
    rounded to bfloat16 first, so the same weights held in float32 or bfloat16 give the same digest.
    """
    h = hashlib.sha1()
    for module in modules:
        for name, p in module.state_dict().items():
            if not torch.is_tensor(p):
                continue
            h.update(f"{name}:{tuple(p.shape)}".encode())
            head = p.detach().flatten()[:values_per_tensor].to("cpu")
            if head.is_floating_point():
                head = head.to(torch.bfloat16)
            h.update(head.to(torch.float64).numpy().tobytes())
    return h.hexdigest()[:16]


def canonical(fingerprint: Mapping[str, Any] | None) -> str:
    """A fingerprint as sorted JSON, so tuples and lists or key order do not matter."""
    return json.dumps(fingerprint, sort_keys=True, default=str)


def masked_mean(tokens: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean over valid tokens: ``(B, L, D), (B, L) bool -> (B, D)`` float32."""
    tokens = tokens.float()
    if mask is None:
        return tokens.mean(dim=1)
    m = mask.to(tokens.dtype).unsqueeze(-1)
    return (tokens * m).sum(dim=1) / m.sum(dim=1).clamp_min(1.0)


# ---- auto-wrapping ------------------------------------------------------------------------------
def _is_lerobot_policy(policy: Any) -> bool:
    """``isinstance(policy, PreTrainedPolicy)`` without importing lerobot when it is not loaded."""
    pretrained = sys.modules.get("lerobot.policies.pretrained")
    if pretrained is not None and isinstance(policy, pretrained.PreTrainedPolicy):
        return True
    return any(
        cls.__name__ == "PreTrainedPolicy" and cls.__module__.startswith("lerobot.")
        for cls in type(policy).__mro__
    )


def _is_gr00t_policy(policy: Any) -> bool:
    """Isaac-GR00T's ``BasePolicy`` contract: ``get_action(obs)`` plus ``get_modality_config()`` or a GR00T class."""
    if not callable(getattr(policy, "get_action", None)):
        return False
    names = {cls.__name__ for cls in type(policy).__mro__}
    return callable(getattr(policy, "get_modality_config", None)) or bool(
        names & {"Gr00tPolicy", "RobotInferenceClient", "BasePolicy"}
    )


def as_adapter(policy: Any, **kwargs: Any) -> PolicyAdapter:
    """Wrap ``policy`` in the adapter of its family; an adapter instance is returned as is.

    ``kwargs`` go to the adapter: LeRobot takes ``preprocessor=``, ``postprocessor=`` (and
    ``pretrained_path=``); GR00T-style takes ``action_keys=``, ``state_keys=``; a callable takes
    ``action_dim=``, ``chunk_size=``.
    """
    if isinstance(policy, PolicyAdapter):
        if kwargs:
            raise DeasError(
                f"{policy.name} is already an adapter; adapter options {sorted(kwargs)} cannot be applied"
            )
        return policy
    if _is_lerobot_policy(policy):
        from deas_vla.adapters.lerobot import make_lerobot_adapter

        return make_lerobot_adapter(policy, **kwargs)
    if _is_gr00t_policy(policy):
        from deas_vla.adapters.gr00t import make_gr00t_adapter

        return make_gr00t_adapter(policy, **kwargs)
    if callable(policy):
        from deas_vla.adapters.callable import CallableAdapter

        return CallableAdapter(policy, **kwargs)
    raise DeasError(
        f"cannot wrap a {type(policy).__module__}.{type(policy).__name__}: expected a LeRobot PreTrainedPolicy, "
        "a GR00T-style policy with get_action(obs), a callable f(obs, n) -> (N, H, A) or a PolicyAdapter"
    )
