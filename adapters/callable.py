"""Adapter for a plain function ``f(obs, n) -> (N, H, A)`` (or ``(B, N, H, A)`` for a batch).

If ``f`` accepts a ``generator`` keyword it is handed the sampler's ``torch.Generator``; otherwise
``f`` runs with torch's global RNG seeded from that generator (and restored afterwards), so
candidates drawn with ``torch.randn`` are reproducible from the sampler's seed either way.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from deas_vla.adapters.base import PolicyAdapter, check_chunks, seeded_global_rng
from deas_vla.errors import DeasError


class CallableAdapter(PolicyAdapter):
    """Wraps ``fn(obs, n)`` returning ``(N, H, A)`` (one observation) or ``(B, N, H, A)``.

    ``action_dim`` / ``chunk_size`` may be given to let the sampler check them before the first
    call. Returned arrays (numpy or torch) are taken as unnormalised actions.
    """

    def __init__(
        self, fn: Callable[..., Any], action_dim: int | None = None, chunk_size: int | None = None
    ) -> None:
        self.fn = fn
        self.action_dim = action_dim
        self.chunk_size = chunk_size
        try:
            params = inspect.signature(fn).parameters
        except (TypeError, ValueError):  # builtins without a signature
            params = {}
        self._takes_generator = "generator" in params or any(
            p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()
        )

    @property
    def name(self) -> str:
        return f"callable {getattr(self.fn, '__qualname__', type(self.fn).__name__)}"

    def sample_chunks(self, obs: Any, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        if self._takes_generator:
            out = self.fn(obs, n, generator=generator)
        else:
            with seeded_global_rng(generator):
                out = self.fn(obs, n)
        if isinstance(out, np.ndarray):
            out = torch.from_numpy(out)
        if not torch.is_tensor(out):
            raise DeasError(
                f"{self.name} returned a {type(out).__name__}, expected an (N, H, A) tensor or array"
            )
        out = out.float()
        if out.ndim == 3:
            out = out.unsqueeze(0)
        return check_chunks(out, None, n, self.name)
