"""Tiny, randomly initialised policies for the adapter tests (no hub, no downloads).

* :func:`write_tiny_smolvlm` writes a SmolVLM folder (config, tokenizer, processor) with
  transformers' own classes, so SmolVLA can be built with ``vlm_model_name=<folder>`` and
  ``load_vlm_weights=False``. The tokenizer carries SmolVLM's special tokens.
* :func:`make_smolvla`, :func:`make_diffusion`, :func:`make_act` build real LeRobot policies from
  their config classes plus the pre/post processors LeRobot itself makes for them.
* :class:`TinyGr00tPolicy` follows Isaac-GR00T's ``Gr00tPolicy`` interface and structure (see
  ``deas_vla.adapters.gr00t``): transforms -> ``model.prepare_input`` -> ``model.backbone`` ->
  ``model.action_head.get_action``, where the head draws ``torch.randn`` inside and rewrites
  ``backbone_features`` in ``process_backbone_output``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from transformers.feature_extraction_utils import BatchFeature

SMOLVLM_SPECIAL = {
    "fake_image_token": "<fake_token_around_image>",
    "global_image_token": "<global-img>",
    "image_token": "<image>",
    "end_of_utterance_token": "<end_of_utterance>",
}
WORDS = [
    "pick",
    "place",
    "the",
    "red",
    "blue",
    "cube",
    "up",
    "in",
    "bowl",
    "open",
    "drawer",
    "User:",
    "Assistant:",
]


def write_tiny_smolvlm(
    folder: str | Path,
    *,
    text_hidden: int = 32,
    text_layers: int = 4,
    text_heads: int = 4,
    text_kv_heads: int = 2,
    text_intermediate: int = 64,
    vision_hidden: int = 32,
    vision_layers: int = 2,
    vision_heads: int = 4,
    vision_intermediate: int = 64,
    image_size: int = 32,
    patch_size: int = 8,
    scale_factor: int = 2,
    vocab_size: int | None = None,
) -> Path:
    """Write a SmolVLM (Idefics3 architecture) config, tokenizer and processor into ``folder``.

    Defaults are tiny; pass the real SmolVLM2-500M sizes to get a full-size random model.
    ``vocab_size`` (default: the tokenizer's) only sizes the embedding table.
    """
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import (
        LlamaConfig,
        PreTrainedTokenizerFast,
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )
    from transformers.models.smolvlm.configuration_smolvlm import SmolVLMVisionConfig

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    specials = ["<unk>", "<pad>", "<|im_start|>", *SMOLVLM_SPECIAL.values()]
    letters = [chr(c) for c in range(ord("a"), ord("z") + 1)]
    vocab = {t: i for i, t in enumerate(dict.fromkeys(specials + WORDS + letters))}
    backend = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=backend,
        unk_token="<unk>",
        pad_token="<pad>",
        bos_token="<|im_start|>",
        eos_token="<end_of_utterance>",
        extra_special_tokens=dict(SMOLVLM_SPECIAL),
    )
    text = LlamaConfig(
        vocab_size=max(vocab_size or 0, len(vocab)),
        hidden_size=text_hidden,
        intermediate_size=text_intermediate,
        num_hidden_layers=text_layers,
        num_attention_heads=text_heads,
        num_key_value_heads=text_kv_heads,
        head_dim=text_hidden // text_heads,
        max_position_embeddings=512,
        pad_token_id=vocab["<pad>"],
    )
    vision = SmolVLMVisionConfig(
        hidden_size=vision_hidden,
        intermediate_size=vision_intermediate,
        num_hidden_layers=vision_layers,
        num_attention_heads=vision_heads,
        image_size=image_size,
        patch_size=patch_size,
    )
    config = SmolVLMConfig(
        text_config=text.to_dict(),
        vision_config=vision.to_dict(),
        scale_factor=scale_factor,
        image_token_id=vocab["<image>"],
        pad_token_id=vocab["<pad>"],
    )
    config.save_pretrained(folder)
    image_seq_len = (image_size // patch_size) ** 2 // scale_factor**2
    processor = SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(
            size={"longest_edge": image_size}, max_image_size={"longest_edge": image_size}
        ),
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=image_seq_len,
    )
    processor.save_pretrained(folder)
    return folder


def _stats(dim: int, scale: float = 1.0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(dim)
    mean = torch.randn(dim, generator=g) * scale
    std = torch.rand(dim, generator=g) * scale + 0.5
    return {"mean": mean, "std": std, "min": mean - 3 * std, "max": mean + 3 * std}


def dataset_stats(
    features: dict[str, tuple[int, ...]], action_dim: int
) -> dict[str, dict[str, torch.Tensor]]:
    """Non-trivial normalisation statistics, so that unnormalisation visibly changes the actions."""
    stats = {"action": _stats(action_dim, 2.0)}
    for key, shape in features.items():
        if key.startswith("observation.image"):
            c = shape[0]
            stats[key] = {
                "mean": torch.full((c, 1, 1), 0.5),
                "std": torch.full((c, 1, 1), 0.25),
                "min": torch.zeros(c, 1, 1),
                "max": torch.ones(c, 1, 1),
            }
        else:
            stats[key] = _stats(shape[0])
    return stats


def _features(inputs: dict[str, tuple[int, ...]], action_dim: int):
    from lerobot.configs import FeatureType, PolicyFeature

    def kind(key: str) -> Any:
        if key.startswith("observation.image"):
            return FeatureType.VISUAL
        if key == "observation.environment_state":
            return FeatureType.ENV
        return FeatureType.STATE

    input_features = {k: PolicyFeature(type=kind(k), shape=tuple(s)) for k, s in inputs.items()}
    output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))}
    return input_features, output_features


def _finish(policy, inputs: dict[str, tuple[int, ...]], action_dim: int):
    from lerobot.policies.factory import make_pre_post_processors

    policy.eval()
    pre, post = make_pre_post_processors(policy.config, dataset_stats=dataset_stats(inputs, action_dim))
    return policy, pre, post


def make_smolvla(
    vlm_folder: str | Path,
    *,
    action_dim: int = 3,
    state_dim: int = 4,
    chunk_size: int = 8,
    num_steps: int = 3,
    image_size: int = 32,
    num_vlm_layers: int = 4,
    **overrides: Any,
):
    """A SmolVLA with random weights on the tiny VLM in ``vlm_folder``: ``(policy, pre, post)``."""
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    inputs = {"observation.state": (state_dim,), "observation.image": (3, image_size, image_size)}
    input_features, output_features = _features(inputs, action_dim)
    cfg = SmolVLAConfig(
        input_features=input_features,
        output_features=output_features,
        vlm_model_name=str(vlm_folder),
        load_vlm_weights=False,
        chunk_size=chunk_size,
        n_action_steps=chunk_size,
        num_steps=num_steps,
        max_state_dim=8,
        max_action_dim=8,
        resize_imgs_with_padding=(image_size, image_size),
        num_vlm_layers=num_vlm_layers,
        tokenizer_max_length=16,
        device="cpu",
        **overrides,
    )
    torch.manual_seed(0)
    return _finish(SmolVLAPolicy(cfg), inputs, action_dim)


def make_diffusion(
    *,
    action_dim: int = 2,
    state_dim: int = 3,
    env_dim: int = 5,
    horizon: int = 16,
    steps: int = 4,
    scheduler: str = "DDPM",
):
    """A tiny Diffusion policy on ``observation.state`` + ``observation.environment_state``."""
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    inputs = {"observation.state": (state_dim,), "observation.environment_state": (env_dim,)}
    input_features, output_features = _features(inputs, action_dim)
    cfg = DiffusionConfig(
        input_features=input_features,
        output_features=output_features,
        n_obs_steps=2,
        horizon=horizon,
        n_action_steps=8,
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        kernel_size=3,
        n_groups=4,
        num_train_timesteps=20,
        num_inference_steps=steps,
        noise_scheduler_type=scheduler,
        pretrained_backbone_weights=None,
        device="cpu",
    )
    torch.manual_seed(0)
    return _finish(DiffusionPolicy(cfg), inputs, action_dim)


def make_act(
    *,
    action_dim: int = 2,
    state_dim: int = 3,
    image_size: int = 32,
    chunk_size: int = 10,
    use_vae: bool = True,
):
    """A tiny ACT (ResNet-18 from scratch, 1 encoder / 1 decoder layer) on ``observation.image``."""
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    inputs = {"observation.state": (state_dim,), "observation.image": (3, image_size, image_size)}
    input_features, output_features = _features(inputs, action_dim)
    cfg = ACTConfig(
        input_features=input_features,
        output_features=output_features,
        chunk_size=chunk_size,
        n_action_steps=chunk_size,
        dim_model=32,
        n_heads=2,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        n_vae_encoder_layers=1,
        latent_dim=8,
        use_vae=use_vae,
        pretrained_backbone_weights=None,
        device="cpu",
    )
    torch.manual_seed(0)
    return _finish(ACTPolicy(cfg), inputs, action_dim)


def lerobot_obs(
    batch: int,
    *,
    state_dim: int,
    image_size: int | None = None,
    env_dim: int | None = None,
    task: bool = False,
    seed: int = 0,
) -> dict[str, Any]:
    """A raw LeRobot observation batch (what ``preprocess_observation`` hands a policy)."""
    g = torch.Generator().manual_seed(seed)
    obs: dict[str, Any] = {"observation.state": torch.randn(batch, state_dim, generator=g)}
    if image_size is not None:
        obs["observation.image"] = torch.rand(batch, 3, image_size, image_size, generator=g)
    if env_dim is not None:
        obs["observation.environment_state"] = torch.randn(batch, env_dim, generator=g)
    if task:
        obs["task"] = ["pick the red cube up", "open the drawer"][:batch] + ["place the cube"] * max(
            0, batch - 2
        )
    return obs


# ---- a GR00T-style policy ------------------------------------------------------------------------
class TinyBackbone(nn.Module):
    """Video + state tokens -> ``backbone_features`` ``(B, T, D)`` and ``backbone_attention_mask``."""

    def __init__(self, image_size: int, dim: int) -> None:
        super().__init__()
        self.patch = nn.Conv2d(3, dim, kernel_size=8, stride=8)
        self.lang = nn.Embedding(64, dim)
        self.mix = nn.TransformerEncoderLayer(dim, 2, 2 * dim, dropout=0.0, batch_first=True)

    def prepare_input(self, inputs: dict) -> BatchFeature:
        return BatchFeature(data={"images": inputs["images"], "lang": inputs["lang"]})

    def forward(self, inputs: BatchFeature) -> BatchFeature:
        img = self.patch(inputs["images"]).flatten(2).transpose(1, 2)
        tokens = torch.cat([img, self.lang(inputs["lang"])], dim=1)
        feats = self.mix(tokens)
        mask = torch.ones(feats.shape[:2], dtype=torch.bool, device=feats.device)
        return BatchFeature(data={"backbone_features": feats, "backbone_attention_mask": mask})


class TinyFlowMatchingHead(nn.Module):
    """A flow-matching head with GR00T's ``get_action(backbone_output, action_input)`` contract."""

    def __init__(self, dim: int, state_dim: int, action_dim: int, horizon: int, steps: int) -> None:
        super().__init__()
        self.action_dim, self.action_horizon, self.num_inference_timesteps = action_dim, horizon, steps
        self.vlln = nn.LayerNorm(dim)
        self.vl_self_attention = nn.TransformerEncoderLayer(dim, 2, 2 * dim, dropout=0.0, batch_first=True)
        self.state_encoder = nn.Linear(state_dim, dim)
        self.action_encoder = nn.Linear(action_dim + 1, dim)
        self.model = nn.TransformerDecoderLayer(dim, 2, 2 * dim, dropout=0.0, batch_first=True)
        self.action_decoder = nn.Linear(dim, action_dim)

    def prepare_input(self, inputs: dict) -> BatchFeature:
        return BatchFeature(data={"state": inputs["state"], "embodiment_id": inputs["embodiment_id"]})

    def process_backbone_output(self, backbone_output: BatchFeature) -> BatchFeature:
        feats = self.vl_self_attention(self.vlln(backbone_output["backbone_features"]))
        backbone_output["backbone_features"] = feats  # rewrites the caller's dict, as GR00T does
        return backbone_output

    @torch.no_grad()
    def get_action(self, backbone_output: BatchFeature, action_input: BatchFeature) -> BatchFeature:
        backbone_output = self.process_backbone_output(backbone_output)
        vl = backbone_output.backbone_features
        b = vl.shape[0]
        state = self.state_encoder(action_input.state)[:, None]
        actions = torch.randn(b, self.action_horizon, self.action_dim, dtype=vl.dtype, device=vl.device)
        dt = 1.0 / self.num_inference_timesteps
        for i in range(self.num_inference_timesteps):
            t = torch.full((b, self.action_horizon, 1), i * dt, dtype=vl.dtype, device=vl.device)
            x = torch.cat([state, self.action_encoder(torch.cat([actions, t], dim=-1))], dim=1)
            out = self.model(x, vl)
            actions = actions + dt * self.action_decoder(out[:, 1:])
        return BatchFeature(data={"action_pred": actions})

    @property
    def dtype(self) -> torch.dtype:
        return next(iter(self.parameters())).dtype


class TinyGr00tModel(nn.Module):
    """``GR00T_N1``'s structure: ``prepare_input`` -> ``backbone`` -> ``action_head.get_action``."""

    def __init__(
        self, image_size: int, dim: int, state_dim: int, action_dim: int, horizon: int, steps: int
    ) -> None:
        super().__init__()
        self.backbone = TinyBackbone(image_size, dim)
        self.action_head = TinyFlowMatchingHead(dim, state_dim, action_dim, horizon, steps)
        self.calls = {"backbone": 0, "head": 0}

    @property
    def device(self) -> torch.device:
        return next(iter(self.parameters())).device

    def prepare_input(self, inputs: dict) -> tuple[BatchFeature, BatchFeature]:
        return self.backbone.prepare_input(inputs), self.action_head.prepare_input(inputs)

    def get_action(self, inputs: dict) -> BatchFeature:
        backbone_inputs, action_inputs = self.prepare_input(inputs)
        self.calls["backbone"] += 1
        backbone_outputs = self.backbone(backbone_inputs)
        self.calls["head"] += 1
        return self.action_head.get_action(backbone_outputs, action_inputs)


class ModalityConfig:
    """Isaac-GR00T's ``ModalityConfig`` fields (``delta_indices``, ``modality_keys``)."""

    def __init__(self, delta_indices: list[int], modality_keys: list[str]) -> None:
        self.delta_indices, self.modality_keys = delta_indices, modality_keys


class TinyGr00tPolicy:
    """``Gr00tPolicy``'s interface: ``get_action(obs) -> {"action.<part>": (H, d)}`` on numpy arrays.

    Observations: ``video.ego`` ``(T, H, W, 3)`` uint8, ``state.arm`` ``(T, 3)``, ``state.gripper``
    ``(T, 1)``, ``annotation.human.action.task_description`` ``[str]``; a leading batch dimension is
    optional, exactly as in GR00T. Actions: ``action.arm`` ``(H, 3)`` and ``action.gripper``
    ``(H, 1)``, unnormalised with per-part mean/std.
    """

    STATE_PARTS = {"state.arm": 3, "state.gripper": 1}
    ACTION_PARTS = {"action.arm": 3, "action.gripper": 1}

    def __init__(self, image_size: int = 16, dim: int = 16, horizon: int = 6, steps: int = 3) -> None:
        torch.manual_seed(0)
        state_dim, action_dim = sum(self.STATE_PARTS.values()), sum(self.ACTION_PARTS.values())
        self.model = TinyGr00tModel(image_size, dim, state_dim, action_dim, horizon, steps).eval()
        self.action_mean = np.linspace(-1.0, 1.0, action_dim).astype(np.float32)
        self.action_std = np.linspace(0.5, 2.0, action_dim).astype(np.float32)
        self._modality_config = {
            "video": ModalityConfig([0], ["video.ego"]),
            "state": ModalityConfig([0], list(self.STATE_PARTS)),
            "action": ModalityConfig(list(range(horizon)), list(self.ACTION_PARTS)),
            "language": ModalityConfig([0], ["annotation.human.action.task_description"]),
        }

    def get_modality_config(self) -> dict[str, ModalityConfig]:
        return self._modality_config

    def _check_state_is_batched(self, obs: dict[str, Any]) -> bool:
        return all(len(v.shape) >= 3 for k, v in obs.items() if "state" in k)

    def apply_transforms(self, obs: dict[str, Any]) -> dict[str, torch.Tensor]:
        video = np.asarray(obs["video.ego"])[:, -1]  # (B, H, W, C) last frame
        images = torch.as_tensor(video, dtype=torch.float32).permute(0, 3, 1, 2) / 255.0
        state = np.concatenate([np.asarray(obs[k])[:, -1] for k in self.STATE_PARTS], axis=-1)
        text = obs["annotation.human.action.task_description"]
        lang = torch.tensor(
            [
                [sum(map(ord, word)) % 64 for word in str(t).split()[:4]]
                + [0] * (4 - len(str(t).split()[:4]))
                for t in text
            ]
        )
        return {
            "images": images,
            "lang": lang,
            "state": torch.as_tensor(state, dtype=torch.float32),
            "embodiment_id": torch.zeros(images.shape[0], dtype=torch.long),
        }

    def _get_action_from_normalized_input(self, normalized_input: dict[str, Any]) -> torch.Tensor:
        with torch.inference_mode():
            return self.model.get_action(normalized_input)["action_pred"].float()

    def _get_unnormalized_action(self, normalized_action: torch.Tensor) -> dict[str, np.ndarray]:
        return self.unapply_transforms({"action": normalized_action.cpu()})

    def unapply_transforms(self, action: dict[str, Any]) -> dict[str, np.ndarray]:
        a = action["action"].numpy() * self.action_std + self.action_mean
        out, start = {}, 0
        for key, d in self.ACTION_PARTS.items():
            out[key] = a[..., start : start + d]
            start += d
        return out

    def get_action(self, observations: dict[str, Any]) -> dict[str, np.ndarray]:
        batched = self._check_state_is_batched(observations)
        obs = (
            observations
            if batched
            else {
                k: (np.expand_dims(v, 0) if isinstance(v, np.ndarray) else v) for k, v in observations.items()
            }
        )
        action = self._get_unnormalized_action(
            self._get_action_from_normalized_input(self.apply_transforms(obs))
        )
        if not batched:
            action = {k: np.squeeze(v, 0) for k, v in action.items()}
        return action


class TinyGr00tClient:
    """A remote-client look-alike: only ``get_action`` and ``get_modality_config`` (no ``model``)."""

    def __init__(self, policy: TinyGr00tPolicy) -> None:
        self._policy = policy
        self.calls = 0

    def get_action(self, observations: dict[str, Any]) -> dict[str, np.ndarray]:
        self.calls += 1
        return self._policy.get_action(observations)

    def get_modality_config(self) -> dict[str, ModalityConfig]:
        return self._policy.get_modality_config()


def gr00t_obs(batch: int | None, *, image_size: int = 16, seed: int = 0) -> dict[str, Any]:
    """GR00T-style observations; ``batch=None`` gives the unbatched form ``(T, ...)``."""
    rng = np.random.default_rng(seed)
    b = 1 if batch is None else batch
    obs: dict[str, Any] = {
        "video.ego": rng.integers(0, 256, (b, 1, image_size, image_size, 3), dtype=np.uint8),
        "state.arm": rng.normal(size=(b, 1, 3)).astype(np.float32),
        "state.gripper": rng.uniform(size=(b, 1, 1)).astype(np.float32),
        "annotation.human.action.task_description": ["pick the red cube", "open the drawer", "place it"][:b],
    }
    if batch is None:
        obs = {k: (v[0] if isinstance(v, np.ndarray) else v) for k, v in obs.items()}
    return obs
