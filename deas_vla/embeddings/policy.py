"""The policy's own backbone features as the critic's embedding, through its adapter's ``embed(obs)``.

Training on these features and feeding the same ones at inference is what the DEAS paper does
(SmolVLA / pi0: the VLM prefix; GR00T, Isaac-GR00T's or LeRobot's ``groot`` port: backbone
features after its own ``vlln`` + ``vl_self_attention``; Diffusion: its global conditioning). The fingerprint is exactly the
adapter's ``embedding_fingerprint()``, so a critic trained on a cache of these features is accepted
by ``ValueGuidedSampler`` for the same policy and refused for another.

Dataset rows become LeRobot-style observations: cameras as ``(B, C, H, W)`` float in ``[0, 1]``,
state keys split back from the concatenated ``state``, ``"task"`` strings. A policy that conditions
on ``n_obs_steps > 1`` frames (Diffusion) gets each row's history from its episode (first frame
repeated at the start), as ``(B, T, ...)`` arrays, the way it sees them in a control loop. For
other observation layouts (GR00T's ``video.<k>`` / ``state.<k>``) pass ``obs_builder``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from deas_vla.embeddings.base import Encoder
from deas_vla.errors import DeasError, require

ObsBuilder = Callable[[Mapping[str, torch.Tensor], Sequence[str], "torch.Tensor | None"], Mapping[str, Any]]


class PolicyEncoder(Encoder):
    """Embeddings from a policy backbone.

    Args:
        policy: a LeRobot ``PreTrainedPolicy``, a GR00T-style policy or an adapter
            (:func:`deas_vla.adapters.base.as_adapter` wraps it).
        image_keys, state_keys, state_dims: observation keys to read from a dataset and the size of
            each state key. Default for LeRobot policies: the visual inputs and the state /
            environment-state inputs of ``policy.config.input_features``.
        obs_builder: ``(images, tasks, state) -> observation`` for adapters that do not take
            LeRobot-style observations.
        adapter_kwargs: passed to ``as_adapter`` (e.g. ``preprocessor=``, ``postprocessor=``).
    """

    def __init__(
        self,
        policy: Any,
        *,
        image_keys: Sequence[str] | None = None,
        state_keys: Sequence[str] | None = None,
        state_dims: Sequence[int] | None = None,
        obs_builder: ObsBuilder | None = None,
        **adapter_kwargs: Any,
    ) -> None:
        from deas_vla.adapters.factory import as_adapter

        self.adapter = as_adapter(policy, **adapter_kwargs)
        fp = self.adapter.embedding_fingerprint()
        if fp is None:
            raise DeasError(
                f"{self.adapter.name} exposes no backbone embedding; use a Hugging Face or state: encoder instead"
            )
        self._fingerprint = dict(fp)
        inputs = _lerobot_inputs(self.adapter)
        if image_keys is None:
            image_keys = [
                k for k, (kind, _) in inputs.items() if kind == "VISUAL" and ".empty_camera_" not in k
            ]
        if state_keys is None:
            state_keys = [k for k, (kind, _) in inputs.items() if kind in ("STATE", "ENV")]
        if state_dims is None:
            unknown = [k for k in state_keys if k not in inputs]
            if unknown:
                raise DeasError(f"{self.adapter.name}: pass state_dims for the state keys {unknown}")
            state_dims = [int(torch.Size(inputs[k][1]).numel()) for k in state_keys]
        if len(state_dims) != len(state_keys):
            raise DeasError(f"{len(state_keys)} state keys but {len(state_dims)} state_dims")
        self.image_keys = tuple(image_keys)
        self.state_keys = tuple(state_keys)
        self.state_dims = tuple(int(d) for d in state_dims)
        self.history = int(getattr(self.adapter, "n_obs_steps", 1) or 1)
        self.obs_builder = obs_builder

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, *, image_keys: Sequence[str] | None = None, device: str | None = None
    ) -> PolicyEncoder:
        """Load a LeRobot policy checkpoint folder (``config.json``, ``model.safetensors`` and its processors)."""
        folder = Path(path).expanduser()
        if not (folder / "config.json").is_file():
            raise DeasError(
                f"{folder / 'config.json'}: not found (policy:{path} is not a LeRobot policy checkpoint folder)"
            )
        if _config_type(folder / "config.json") == "groot":
            from deas_vla.adapters.lerobot_groot import check_groot_checkpoint

            check_groot_checkpoint(folder)
        factory = require("lerobot.policies.factory", "lerobot", "policy:<checkpoint> encoders")
        configs = require("lerobot.configs.policies", "lerobot", "policy:<checkpoint> encoders")
        try:
            cfg = configs.PreTrainedConfig.from_pretrained(str(folder))
            if device is not None:
                cfg.device = device
            policy = factory.get_policy_class(cfg.type).from_pretrained(str(folder), config=cfg)
            overrides = {"device_processor": {"device": device}} if device is not None else {}
            pre, post = factory.make_pre_post_processors(
                cfg, pretrained_path=str(folder), preprocessor_overrides=overrides
            )
        except (OSError, ValueError, KeyError) as exc:
            raise DeasError(
                f"policy:{path}: cannot load the LeRobot policy and its processors ({exc})"
            ) from exc
        if image_keys is not None:
            wanted = [
                k
                for k, (kind, _) in _lerobot_inputs_of(cfg).items()
                if kind == "VISUAL" and ".empty_camera_" not in k
            ]
            missing = [k for k in wanted if k not in image_keys]
            if missing:
                raise DeasError(
                    f"policy:{path} reads camera(s) {missing} that the dataset lacks (its cameras: {list(image_keys)})"
                )
        return cls(policy, preprocessor=pre, postprocessor=post)

    @property
    def dim(self) -> int:
        return int(self._fingerprint["dim"])

    @property
    def fingerprint(self) -> dict[str, Any]:
        return dict(self._fingerprint)

    @torch.no_grad()
    def encode(
        self, images: Mapping[str, torch.Tensor], tasks: Sequence[str], state: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Cameras ``(B, C, H, W)`` uint8 (``(B, T, C, H, W)`` when ``history > 1``), tasks, state
        ``(B, P)`` / ``(B, T, P)`` -> ``(B, D)`` float32."""
        if self.obs_builder is not None:
            obs = dict(self.obs_builder(images, tasks, state))
        else:
            obs: dict[str, Any] = {k: images[k].float() / 255.0 for k in self.image_keys}
            if self.state_keys:
                if state is None:
                    raise DeasError(f"{self.adapter.name} needs the state keys {list(self.state_keys)}")
                for key, part in zip(
                    self.state_keys, state.split(list(self.state_dims), dim=-1), strict=True
                ):
                    obs[key] = part.float()
            obs["task"] = list(tasks)
        return self.encode_observation(obs)

    def encode_observation(self, obs: Mapping[str, Any]) -> torch.Tensor:
        """The adapter's ``embed(obs)`` on a raw observation (before the policy's preprocessor): ``(B, D)``."""
        out = self.adapter.embed(obs)
        return torch.as_tensor(out).float()


def _config_type(file: Path) -> str | None:
    """The ``type`` of a LeRobot config.json (``None`` when it cannot be read; LeRobot then says why)."""
    try:
        data = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return data.get("type") if isinstance(data, dict) else None


def _lerobot_inputs(adapter: Any) -> dict[str, tuple[str, tuple[int, ...]]]:
    policy = getattr(adapter, "policy", None)
    cfg = getattr(policy, "config", None)
    return _lerobot_inputs_of(cfg) if cfg is not None else {}


def _lerobot_inputs_of(cfg: Any) -> dict[str, tuple[str, tuple[int, ...]]]:
    """``{key: (feature type name, shape)}`` of a LeRobot policy config's inputs (no lerobot import)."""
    features = getattr(cfg, "input_features", None) or {}
    out = {}
    for key, feat in features.items():
        kind = getattr(getattr(feat, "type", None), "name", str(getattr(feat, "type", "")))
        out[key] = (kind, tuple(getattr(feat, "shape", ())))
    return out
