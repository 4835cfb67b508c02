"""Adapter for GR00T-style policies: ``get_action(obs) -> {"action.<part>": (H, d)}``.

Covers Isaac-GR00T's ``Gr00tPolicy`` (in process) and its inference-server client
(``RobotInferenceClient``, or anything else with ``get_action`` and ``get_modality_config``).
Observations are GR00T's: ``video.<k>`` ``(T, H, W, C)`` uint8, ``state.<k>`` ``(T, d)``,
``annotation.<...>`` ``[str]``, with an optional leading batch dimension. The adapter always calls
the policy in batched form.

Order of parts (stated): actions are concatenated in the order of ``action_keys`` if given, else of
``get_modality_config()["action"].modality_keys``, else of the sorted ``action.*`` keys of the first
answer; :meth:`Gr00tAdapter.split_actions` splits them back the same way. Proprioception for the
critic is ``obs[critic.config.state_key]`` when present, else the last time step of the
``state.<k>`` arrays concatenated in the order of ``state_keys`` / the modality config's state keys
/ sorted keys.

Two paths:

* fast (in-process ``Gr00tPolicy``, detected by ``policy.model.backbone``, ``policy.model.action_head``
  and ``policy.apply_transforms``): ``apply_transforms`` -> ``model.prepare_input`` -> the backbone
  once per observation -> the backbone outputs and action inputs repeated ``N`` times along the
  batch (fresh tensors in a fresh container: the head's ``process_backbone_output`` rewrites
  ``backbone_features`` in the container it is given) -> one ``action_head.get_action`` call on the
  ``B * N`` rows -> ``policy._get_unnormalized_action``. GR00T's head draws ``torch.randn`` inside
  with no noise argument, so it runs with torch's global RNG seeded from the sampler's generator.
  ``embed`` returns the backbone features after the head's own ``vlln`` + ``vl_self_attention``,
  mean-pooled over valid tokens (the features the DEAS paper's critic reads).
* fallback (remote clients, other GR00T-style policies): ``N`` batched ``get_action`` calls. A
  remote server's randomness is its own, so candidates from a client are not reproducible from the
  sampler's seed, and there is no embedding.

What was run: Isaac-GR00T is not installable here (it pins torch 2.5.1, transformers 4.51.3 and
Python 3.10), so nothing in this module has been run against the real ``Gr00tPolicy``, its Eagle
backbone, its ``FlowmatchingActionHead`` or a real inference server. The interface and structure
were read from its public source (``gr00t/model/policy.py``, ``gr00t/model/gr00t_n1.py``,
``gr00t/model/action_head/flow_matching_action_head.py``, ``gr00t/eval/robot.py``) and the tests run
this adapter against a small torch policy built to the same interface and structure
(``tests/_tiny_models.py``: ``TinyGr00tPolicy``, ``TinyGr00tClient``).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from deas_vla.adapters.base import PolicyAdapter, seeded_global_rng, weights_digest
from deas_vla.errors import DeasError
from deas_vla.pooling import masked_mean


def _has_fast_path(policy: Any) -> bool:
    model = getattr(policy, "model", None)
    head = getattr(model, "action_head", None)
    return (
        callable(getattr(policy, "apply_transforms", None))
        and callable(getattr(policy, "_get_unnormalized_action", None))
        and callable(getattr(model, "prepare_input", None))
        and callable(getattr(model, "backbone", None))
        and callable(getattr(head, "get_action", None))
        and callable(getattr(head, "process_backbone_output", None))
    )


def _repeat_rows(container: Any, n: int, rows: int) -> Any:
    """A shallow copy of a ``BatchFeature`` / dict with every ``(rows, ...)`` tensor repeated ``n`` times per row."""
    out = copy.copy(container)
    for key, value in container.items():
        if torch.is_tensor(value) and value.ndim >= 1 and value.shape[0] == rows:
            out[key] = value.repeat_interleave(n, dim=0)
    return out


def _as_numpy(value: Any) -> np.ndarray:
    if torch.is_tensor(value):
        return value.detach().float().cpu().numpy()
    return np.asarray(value)


class Gr00tAdapter(PolicyAdapter):
    """A GR00T-style policy (module docstring). ``fast=None`` picks the fast path when available."""

    def __init__(
        self,
        policy: Any,
        action_keys: list[str] | None = None,
        state_keys: list[str] | None = None,
        fast: bool | None = None,
    ) -> None:
        self.policy = policy
        available = _has_fast_path(policy)
        if fast and not available:
            raise DeasError(
                f"{type(policy).__name__} has no in-process model (policy.model.backbone / action_head and "
                "policy.apply_transforms): use fast=False (N get_action calls)"
            )
        self.fast = available if fast is None else fast
        modality = self._modality_config()
        self.action_keys = list(action_keys) if action_keys else self._keys(modality, "action")
        self.state_keys = list(state_keys) if state_keys else self._keys(modality, "state")
        self._required = [
            k for part in ("video", "state", "language") for k in (self._keys(modality, part) or [])
        ]
        self._part_dims: dict[str, int] | None = None
        self.action_dim = None
        self.chunk_size = None
        if self.fast:
            head = policy.model.action_head
            self.chunk_size = getattr(head, "action_horizon", None)

    @property
    def name(self) -> str:
        return f"GR00T-style {type(self.policy).__name__}"

    def _modality_config(self) -> Mapping[str, Any] | None:
        get = getattr(self.policy, "get_modality_config", None)
        return get() if callable(get) else None

    @staticmethod
    def _keys(modality: Mapping[str, Any] | None, part: str) -> list[str] | None:
        if not modality or part not in modality:
            return None
        keys = getattr(modality[part], "modality_keys", None)
        if keys is None and isinstance(modality[part], Mapping):
            keys = modality[part].get("modality_keys")
        return list(keys) if keys else None

    # ---- observations ---------------------------------------------------------------------------
    def _batched(self, obs: Any) -> tuple[dict[str, Any], int, bool]:
        """``obs`` with a batch dimension, its batch size, and whether it already had one."""
        if not isinstance(obs, Mapping):
            raise DeasError(f"{self.name}: observation is a {type(obs).__name__}, expected a dict of arrays")
        missing = [k for k in self._required if k not in obs]
        if missing:
            raise DeasError(
                f"observation is missing {missing}, which {self.name} needs; it has {sorted(obs)}"
            )
        states = [k for k in obs if k.startswith("state.")]
        if not states:
            raise DeasError(f"{self.name}: observation has no 'state.<part>' arrays; it has {sorted(obs)}")
        batched = all(len(np.shape(obs[k])) >= 3 for k in states)
        if batched:
            return dict(obs), int(np.shape(obs[states[0]])[0]), True
        out = {}
        for key, value in obs.items():
            if isinstance(value, np.ndarray):
                out[key] = np.expand_dims(value, 0)
            elif torch.is_tensor(value):
                out[key] = value.unsqueeze(0)
            else:
                out[key] = value
        return out, 1, False

    def state(self, obs: Any, key: str) -> torch.Tensor:
        keys = [k.strip() for k in key.split(",") if k.strip()]
        if isinstance(obs, Mapping) and keys and all(k in obs for k in keys):
            return super().state(obs, key)
        batch, _, _ = self._batched(obs)
        keys = self.state_keys or sorted(k for k in batch if k.startswith("state."))
        missing = [k for k in keys if k not in batch]
        if missing:
            raise DeasError(f"observation is missing state parts {missing} (proprioception order {keys})")
        parts = [torch.as_tensor(np.asarray(batch[k]), dtype=torch.float32)[:, -1] for k in keys]
        return torch.cat(parts, dim=-1)

    # ---- actions --------------------------------------------------------------------------------
    def _concat(self, parts: Mapping[str, Any], rows: int) -> torch.Tensor:
        """``{"action.<k>": (rows, H, d_k)}`` -> ``(rows, H, sum d_k)`` in the stated order."""
        if self.action_keys is None:
            self.action_keys = sorted(k for k in parts if k.startswith("action."))
        missing = [k for k in self.action_keys if k not in parts]
        if missing:
            raise DeasError(f"{self.name} returned no {missing}; it returned {sorted(parts)}")
        arrays = []
        for key in self.action_keys:
            a = _as_numpy(parts[key]).astype(np.float32)
            if a.ndim == 2:  # a one-dimensional part squeezed to (rows, H)
                a = a[..., None]
            if a.ndim != 3 or a.shape[0] != rows:
                raise DeasError(f"{self.name} returned {key!r} of shape {a.shape}, expected ({rows}, H, d)")
            arrays.append(a)
        self._part_dims = {k: int(a.shape[-1]) for k, a in zip(self.action_keys, arrays, strict=True)}
        self.action_dim = sum(self._part_dims.values())
        return torch.from_numpy(np.concatenate(arrays, axis=-1))

    def split_actions(self, chunk: torch.Tensor, obs: Any) -> dict[str, np.ndarray]:
        """``(B, T, A)`` -> ``{"action.<k>": (B, T, d_k)}`` (``(T, d_k)`` for an unbatched ``obs``)."""
        if self._part_dims is None:
            raise DeasError(f"{self.name}: no actions sampled yet, so the part sizes are unknown")
        _, _, was_batched = self._batched(obs)
        a = chunk.detach().float().cpu().numpy()
        out, start = {}, 0
        for key, d in self._part_dims.items():
            part = a[..., start : start + d]
            out[key] = part if was_batched else part[0]
            start += d
        return out

    # ---- sampling -------------------------------------------------------------------------------
    def _autocast(self, device: torch.device) -> Any:
        return torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=device.type == "cuda")

    def _backbone(self, batch: dict[str, Any]) -> tuple[Any, Any, int]:
        model = self.policy.model
        normalized = self.policy.apply_transforms(batch)
        backbone_inputs, action_inputs = model.prepare_input(normalized)
        features = model.backbone(backbone_inputs)
        rows = int(features["backbone_features"].shape[0])
        return features, action_inputs, rows

    def _embedding(self, features: Any) -> torch.Tensor:
        processed = self.policy.model.action_head.process_backbone_output(copy.copy(features))
        mask = features.get("backbone_attention_mask") if hasattr(features, "get") else None
        return masked_mean(processed["backbone_features"], mask)

    def _sample(self, obs: Any, n: int, generator: torch.Generator | None, want_embedding: bool):
        batch, b, _ = self._batched(obs)
        if not self.fast:
            outs = []
            device = getattr(getattr(self.policy, "model", None), "device", None)
            for _ in range(n):
                with seeded_global_rng(generator, device):
                    outs.append(self._concat(self.policy.get_action(batch), b))
            return torch.stack(outs, dim=1), (self.embed(obs) if want_embedding else None)
        device = torch.device(getattr(self.policy.model, "device", "cpu"))
        with torch.inference_mode(), self._autocast(device):
            features, action_inputs, rows = self._backbone(batch)
            embedding = self._embedding(features) if want_embedding else None
            with seeded_global_rng(generator, device):
                out = self.policy.model.action_head.get_action(
                    _repeat_rows(features, n, rows), _repeat_rows(action_inputs, n, rows)
                )
            normalized_action = out["action_pred"].float()
        chunks = self._concat(self.policy._get_unnormalized_action(normalized_action), rows * n)
        chunks = chunks.reshape(b, n, *chunks.shape[1:])
        return chunks, (embedding.float().cpu() if embedding is not None else None)

    def sample_chunks(self, obs: Any, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        return self._sample(obs, n, generator, want_embedding=False)[0]

    def sample_and_embed(
        self, obs: Any, n: int, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self._sample(obs, n, generator, want_embedding=True)

    def embed(self, obs: Any) -> torch.Tensor:
        """Backbone features after the action head's ``vlln`` + ``vl_self_attention``, mean-pooled: ``(B, D)``."""
        if not self.fast:
            return super().embed(obs)
        batch, _, _ = self._batched(obs)
        device = torch.device(getattr(self.policy.model, "device", "cpu"))
        with torch.inference_mode(), self._autocast(device):
            features, _, _ = self._backbone(batch)
            return self._embedding(features).float().cpu()

    def embedding_fingerprint(self) -> dict[str, Any] | None:
        if not self.fast:
            return None
        model = self.policy.model
        head = model.action_head
        vlln = getattr(head, "vlln", None)
        if isinstance(vlln, torch.nn.LayerNorm):
            dim = int(vlln.normalized_shape[-1])
        else:
            dim = int(getattr(getattr(head, "config", None), "backbone_embedding_dim", 0))
        modules = [
            m for m in (model.backbone, vlln, getattr(head, "vl_self_attention", None)) if m is not None
        ]
        return {
            "source": "policy",
            "policy": "gr00t",
            "dim": dim,
            "layer": "action_head.vl_self_attention",
            "pooling": "mean",
            "weights": weights_digest(*modules),
        }


def make_gr00t_adapter(policy: Any, **kwargs: Any) -> Gr00tAdapter:
    """The GR00T-style adapter (fast path for an in-process ``Gr00tPolicy``)."""
    return Gr00tAdapter(policy, **kwargs)
