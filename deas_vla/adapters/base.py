"""The adapter protocol between a policy and :class:`deas_vla.sampler.ValueGuidedSampler`.

An adapter turns one observation batch into ``N`` candidate action chunks per observation, in the
policy's own (unnormalised) action space, and optionally exposes the policy's backbone embedding
and the robot's state for the critic. This module holds the base class and the helpers the
adapter families share; it imports none of them (the factory that picks one,
:func:`deas_vla.adapters.factory.as_adapter`, sits above them).

This module imports torch only.
"""

from __future__ import annotations

import contextlib
import hashlib
import operator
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

    def bind_critic(self, config: Any) -> None:
        """Adapt to the critic that will score the candidates (its :class:`CriticConfig`), e.g. the
        order of action parts it was trained on; the default needs nothing from it."""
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
            x = as_float_tensor(obs[k], f"observation {k!r}")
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


def as_integer(value: Any) -> int | None:
    """``value`` as an ``int`` when it is integer-like (a Python, numpy or one-element torch integer),
    else ``None``. Bools are not integers here, nor floats such as ``2.0``."""
    if isinstance(value, bool) or str(getattr(value, "dtype", "")) in ("bool", "torch.bool"):
        return None
    try:
        return operator.index(value)
    except TypeError:
        return None


def as_float_tensor(value: Any, what: str) -> torch.Tensor:
    """``value`` (a tensor, numpy array or nested list of real numbers) as a float32 tensor.

    Anything else (strings, object arrays, ragged lists, complex numbers) is a :class:`DeasError`
    naming ``what``.
    """
    try:
        x = torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise DeasError(f"{what} ({type(value).__name__}) is not an array of real numbers ({exc})") from exc
    if x.is_complex():
        raise DeasError(f"{what} holds complex numbers ({x.dtype}), expected real numbers")
    return x.float()


def check_chunks(
    chunks: Any,
    n: int,
    who: str,
    batch: int | None = None,
    chunk_size: int | None = None,
    action_dim: int | None = None,
) -> torch.Tensor:
    """Check an adapter's output is ``(B, N, H, A)`` with ``N = n`` and the ``B``, ``H``, ``A`` given.

    The message spells out the expected shape with every size that is known (``B``, ``H``, ``A``
    stand for the others).
    """
    known = (batch, n, chunk_size, action_dim)
    wanted = ", ".join(str(v) if v is not None else name for v, name in zip(known, "BNHA", strict=True))
    shape = tuple(chunks.shape) if hasattr(chunks, "shape") else type(chunks).__name__
    if (
        not torch.is_tensor(chunks)
        or chunks.ndim != 4
        or any(v is not None and v != got for v, got in zip(known, chunks.shape, strict=True))
    ):
        raise DeasError(
            f"{who} returned candidates of shape {shape}, expected ({wanted}) (n = {n} candidates per observation)"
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
