"""Adapter for a plain function ``f(obs, n) -> (N, H, A)`` (or ``(B, N, H, A)`` for a batch).

``f`` may be any callable, a ``torch.nn.Module`` whose ``forward(obs, n)`` does this included.

How ``f`` gets the sampler's ``torch.Generator`` ``g`` (what makes its candidates reproducible):

* when ``f``'s signature (``forward``'s for a module) has a parameter named ``generator``, it is
  called as ``f(obs, n, generator=g)`` and must draw all its randomness from ``g``
  (``torch.randn(..., generator=g)``);
* otherwise it is called as ``f(obs, n)`` with torch's global RNG seeded from ``g`` for the call
  and restored afterwards, so ``torch.randn`` / ``torch.rand`` inside it are reproducible from the
  sampler's seed (the CPU RNG, and the CUDA RNG of the device a module's parameters are on).

A bare ``**kwargs`` does not count as a ``generator`` parameter: wrappers forward it to functions
that do not take it (``nn.Module.__call__`` does exactly that), and a function that swallows it
would ignore ``g``. numpy's and Python's global RNGs are never seeded: draw from ``g`` instead.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from deas_vla.adapters.base import (
    PolicyAdapter,
    as_float_tensor,
    as_integer,
    check_chunks,
    seeded_global_rng,
)
from deas_vla.errors import DeasError

_BY_KEYWORD = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)


def _size(value: int | None, what: str) -> int | None:
    """A declared size: ``None`` or an integer >= 1."""
    if value is None:
        return None
    size = as_integer(value)
    if size is None or size < 1:
        raise DeasError(f"{what} must be an integer >= 1 or None, got {value!r}")
    return size


class CallableAdapter(PolicyAdapter):
    """Wraps ``fn(obs, n)`` returning ``(N, H, A)`` (one observation) or ``(B, N, H, A)``.

    ``action_dim`` / ``chunk_size`` may be given to let the sampler check them before the first
    call (every output is then checked against them). Returned arrays (numpy or torch) are taken
    as unnormalised actions.
    """

    def __init__(
        self, fn: Callable[..., Any], action_dim: int | None = None, chunk_size: int | None = None
    ) -> None:
        self.fn = fn
        self.action_dim = _size(action_dim, "action_dim")
        self.chunk_size = _size(chunk_size, "chunk_size")
        target = fn.forward if isinstance(fn, torch.nn.Module) else fn
        try:
            params = inspect.signature(target).parameters
        except (TypeError, ValueError):  # builtins without a signature
            params = {}
        self._takes_generator = "generator" in params and params["generator"].kind in _BY_KEYWORD
        first = next(fn.parameters(), None) if isinstance(fn, torch.nn.Module) else None
        self._device = first.device if first is not None else None

    @property
    def name(self) -> str:
        if isinstance(self.fn, torch.nn.Module):
            return f"module {type(self.fn).__name__}"
        return f"callable {getattr(self.fn, '__qualname__', type(self.fn).__name__)}"

    def sample_chunks(self, obs: Any, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``(B, N, H, A)`` float32 candidates; see the module docstring for how ``generator`` is used."""
        if self._takes_generator:
            out = self.fn(obs, n, generator=generator)
        else:
            with seeded_global_rng(generator, self._device):
                out = self.fn(obs, n)
        if not isinstance(out, (np.ndarray, torch.Tensor)):
            raise DeasError(
                f"{self.name} returned a {type(out).__name__}, expected an (N, H, A) tensor or array"
            )
        out = as_float_tensor(out, f"{self.name}'s output")
        if out.ndim == 3 and out.shape[0] == n:
            out = out.unsqueeze(0)
        elif out.ndim != 4:
            h, a = self.chunk_size or "H", self.action_dim or "A"
            raise DeasError(
                f"{self.name} returned candidates of shape {tuple(out.shape)}, expected ({n}, {h}, {a}) for one "
                f"observation or (B, {n}, {h}, {a}) for a batch (n = {n} candidates per observation)"
            )
        return check_chunks(out, n, self.name, chunk_size=self.chunk_size, action_dim=self.action_dim)
