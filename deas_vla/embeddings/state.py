"""Low-dimensional features: selected state keys concatenated, for simulators without cameras.

Examples: robosuite's ``object-state`` (the objects' poses), LeRobot's
``observation.environment_state``. The values are passed through unchanged (the critic normalises
its inputs with dataset statistics).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from deas_vla.embeddings.base import Encoder
from deas_vla.errors import DeasError


class StateEncoder(Encoder):
    """Concatenates ``keys`` (sizes ``key_dims``) into one ``(B, sum(key_dims))`` float32 vector."""

    reads_task = False

    def __init__(self, keys: Sequence[str], key_dims: Sequence[int]) -> None:
        if len(keys) != len(key_dims) or not keys:
            raise DeasError(f"state encoder: {len(keys)} keys but {len(key_dims)} sizes")
        self.state_keys = tuple(keys)
        self.key_dims = tuple(int(d) for d in key_dims)

    @classmethod
    def from_dataset(cls, keys: Sequence[str], dataset: str | Path) -> StateEncoder:
        """Sizes of ``keys`` as the dataset stores them (any format ``load_rollouts`` reads)."""
        from deas_vla.data.load import list_keys

        available = list_keys(dataset)
        # HDF5 keys may be named with or without their "obs/" group, as load_rollouts accepts them.
        found = {k: next((c for c in (k, f"obs/{k}") if c in available), None) for k in keys}
        missing = [k for k, c in found.items() if c is None]
        if missing:
            raise DeasError(
                f"{dataset}: state key(s) {missing} not in the dataset; its keys are {sorted(available)}"
            )
        dims = [int(np.prod(available[c]["shape"], dtype=np.int64)) for c in found.values()]
        return cls(keys, dims)

    @property
    def dim(self) -> int:
        return sum(self.key_dims)

    @property
    def fingerprint(self) -> dict[str, Any]:
        return {
            "source": "state",
            "keys": list(self.state_keys),
            "key_dims": list(self.key_dims),
            "dim": self.dim,
        }

    def encode(
        self, images: Mapping[str, torch.Tensor], tasks: Sequence[str], state: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``state`` ``(B, P)`` (the keys concatenated) as ``(B, P)`` float32; images and tasks are unused."""
        if state is None:
            raise DeasError(f"state encoder needs the keys {list(self.state_keys)}; got no state")
        state = torch.as_tensor(state, dtype=torch.float32)
        if state.ndim != 2 or state.shape[1] != self.dim:
            raise DeasError(
                f"state encoder over {list(self.state_keys)} expects (B, {self.dim}), got {tuple(state.shape)}"
            )
        return state
