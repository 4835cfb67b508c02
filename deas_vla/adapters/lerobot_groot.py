"""GR00T N1.7 through LeRobot's own port (``lerobot.policies.groot``: ``GrootPolicy``, ``GR00TN17``).

The policy's randomness is one ``torch.randn`` on the global RNG in the action head
(``get_action_with_features``), so the Qwen3-VL backbone and ``_encode_features`` (the head's
``vlln`` + ``vl_self_attention`` over the backbone tokens and the state encoder) run once per
observation, and the flow-matching DiT runs on those features repeated ``N`` times along the batch
(``backbone_features``, ``state_features``, ``embodiment_id`` and the image / attention masks),
under torch's global RNG seeded from the sampler's generator. That is exactly what ``N`` full
``predict_action_chunk`` calls on the repeated observation give (``shared_prefix=False`` runs them:
the raw observation is repeated before the preprocessor, because the preprocessed
``pixel_values`` are flattened per patch and cannot be repeated by row). Each candidate goes
through the policy's postprocessor as a ``(B, H, A)`` chunk, as LeRobot decodes one, so decoding
that reads the state cached by the preprocessor (relative actions) sees the rows it belongs to.

The embedding for the critic is the mean over valid tokens (``backbone_attention_mask``) of the
backbone features after ``vlln`` + ``vl_self_attention``, the features the DEAS paper's critic
reads. ``vl_self_attention`` attends over padding too, and the processor pads prompts of a batch
to its longest one, so rows whose prompt is shorter are re-run without padding: a row's
embedding does not depend on the other rows of its batch.

:func:`check_groot_checkpoint` refuses, with one line naming the file or key, a LeRobot GR00T
checkpoint folder that cannot load here (no config / weights / processors, a ``base_model_path``
that is neither a complete local folder nor reachable, a tokenizer folder without a tokenizer).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from deas_vla.adapters.base import repeat_batch, seeded_global_rng, weights_digest
from deas_vla.adapters.lerobot import SharedPrefixAdapter
from deas_vla.errors import DeasError, read_json_object, require
from deas_vla.pooling import masked_mean

VLM_STEP = "groot_n1_7_vlm_encode_v1"
PACK_STEP = "groot_n1_7_pack_inputs_v1"
MODEL_INPUTS = ("state", "input_ids", "attention_mask", "pixel_values", "image_grid_thw", "embodiment_id")
TOKEN_KEYS = ("input_ids", "attention_mask", "mm_token_type_ids")
HEAD_INPUTS = ("state", "state_mask", "embodiment_id", "action_mask")
WEIGHT_FILES = ("model.safetensors", "model.safetensors.index.json")
TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "vocab.json")


@dataclass
class _Prefix:
    """One backbone pass: features ``(B, L, D)`` after ``vlln`` + ``vl_self_attention``, state
    features ``(B, 1, E)``, the backbone's masks ``(B, L)`` and the action head's other inputs."""

    features: torch.Tensor
    state: torch.Tensor
    attention_mask: torch.Tensor
    image_mask: torch.Tensor
    head_inputs: dict[str, torch.Tensor]


def _steps(pipeline: Any, registry_name: str) -> list[Any]:
    return [
        s for s in getattr(pipeline, "steps", []) if getattr(type(s), "_registry_name", None) == registry_name
    ]


class GrootAdapter(SharedPrefixAdapter):
    """LeRobot GR00T N1.7: backbone once, the action head on ``N`` repeated feature rows."""

    needs_task = True

    def __init__(self, policy: Any, shared_prefix: bool = True, **kwargs: Any) -> None:
        super().__init__(policy, shared_prefix=shared_prefix, **kwargs)
        model = policy._groot_model
        full = torch.empty(1, int(model.config.action_horizon), 0)
        self.chunk_size = int(policy._resolve_prediction_horizon(full))
        self.default_execute_steps = int(policy._action_queue_steps)
        self._check_embodiment()
        self._load_tokenizer()

    # ---- checks made once -----------------------------------------------------------------------
    def _check_embodiment(self) -> None:
        """The embodiment tag must be in the processor's mapping and within the model's table."""
        cfg, model_cfg = self.policy.config, self.policy._groot_model.config
        for pack in _steps(self.preprocessor, PACK_STEP):
            tag, mapping = pack.embodiment_tag, dict(pack.embodiment_mapping or {})
            if tag != cfg.embodiment_tag:
                raise DeasError(
                    f"{self.name}: the preprocessor packs embodiment {tag!r} but the policy config's "
                    f"embodiment_tag is {cfg.embodiment_tag!r}"
                )
            if tag not in mapping:
                raise DeasError(
                    f"{self.name}: embodiment_tag {tag!r} is not one the checkpoint knows (its embodiment "
                    f"mapping, embodiment_id.json or LeRobot's N1.7 table, has {sorted(mapping)})"
                )
            limit = int(model_cfg.max_num_embodiments)
            if not 0 <= int(mapping[tag]) < limit:
                raise DeasError(
                    f"{self.name}: embodiment_tag {tag!r} has id {mapping[tag]}, but the model's "
                    f"max_num_embodiments is {limit} (config.json of {cfg.base_model_path})"
                )

    def _load_tokenizer(self) -> None:
        """Load the VLM step's tokenizer and image processors now, so a bad folder fails here."""
        for step in _steps(self.preprocessor, VLM_STEP):
            try:
                step.proc  # noqa: B018 - the property loads them
            except (OSError, ValueError, TypeError, AttributeError) as exc:
                raise DeasError(
                    f"{self.name}: cannot load the tokenizer / image processor from {step.model_name!r} (the "
                    f"model_name of the {VLM_STEP} step in policy_preprocessor.json): {exc}"
                ) from exc

    # ---- observations ---------------------------------------------------------------------------
    def _required_keys(self) -> list[str]:
        return list(MODEL_INPUTS)

    def _cameras(self) -> list[str]:
        return [k for k in self.policy.config.image_features if ".empty_camera_" not in k]

    def _preprocess(self, obs: Any) -> tuple[dict[str, Any], int]:
        if hasattr(obs, "keys"):
            missing = [k for k in self._cameras() if k not in obs]
            if missing:
                raise DeasError(
                    f"observation is missing the camera(s) {missing} that {self.name} reads (it packs every "
                    f"camera of policy.config.input_features); observation keys: {sorted(map(str, obs))}"
                )
        return super()._preprocess(obs)

    # ---- the model in pieces --------------------------------------------------------------------
    def _autocast(self) -> Any:
        return torch.autocast(
            device_type=self.device.type, dtype=torch.bfloat16, enabled=bool(self.policy.config.use_bf16)
        )

    def _prefix(self, batch: dict[str, Any]) -> _Prefix:
        """The backbone and ``_encode_features`` on a preprocessed batch, as ``GR00TN17.get_action``
        runs them."""
        model = self.policy._groot_model
        inputs = self.policy._filter_groot_inputs(batch, include_action=False)
        with self._autocast():
            backbone_inputs, action_inputs = model.prepare_input(inputs)
            backbone_out = model.backbone(backbone_inputs)
            features = model.action_head._encode_features(backbone_out, action_inputs)
        return _Prefix(
            features=features["backbone_features"],
            state=features["state_features"],
            attention_mask=backbone_out["backbone_attention_mask"],
            image_mask=backbone_out["image_mask"],
            head_inputs={k: action_inputs[k] for k in HEAD_INPUTS if k in action_inputs},
        )

    def _head(self, prefix: _Prefix, n: int, generator: torch.Generator | None) -> torch.Tensor:
        """``N`` normalised chunks per row, ``(B * N, H, A)``: the action head on repeated features."""
        batch_feature = require("transformers.feature_extraction_utils", "lerobot", "the GR00T adapter")
        head = self.policy._groot_model.action_head

        def rep(x: torch.Tensor) -> torch.Tensor:
            return x.repeat_interleave(n, dim=0)

        head_inputs = batch_feature.BatchFeature(data={k: rep(v) for k, v in prefix.head_inputs.items()})
        masks = batch_feature.BatchFeature(
            data={"backbone_attention_mask": rep(prefix.attention_mask), "image_mask": rep(prefix.image_mask)}
        )
        with seeded_global_rng(generator, self.device), self._autocast():
            out = head.get_action_with_features(
                backbone_features=rep(prefix.features),
                state_features=rep(prefix.state),
                embodiment_id=head_inputs["embodiment_id"],
                backbone_output=masks,
                action_input=head_inputs,
            )
        actions = out["action_pred"]
        return actions[:, : self.policy._resolve_prediction_horizon(actions), : self.action_dim]

    def _postprocess(self, actions: torch.Tensor, b: int, n: int) -> torch.Tensor:
        """``(B * N, H, A)`` normalised -> ``(B, N, H', A)``: the postprocessor on each candidate's
        ``(B, H, A)``."""
        per = actions.reshape(b, n, *actions.shape[1:])
        return torch.stack([torch.as_tensor(self.postprocessor(per[:, i])) for i in range(n)], dim=1).float()

    def _rows(self, batch: dict[str, Any], rows: list[int], b: int) -> dict[str, Any]:
        """The model inputs of ``rows`` of a preprocessed batch, padding tokens removed (all of ``rows``
        must hold as many valid tokens); ``pixel_values`` is sliced by the patches of their images."""
        inputs = self.policy._filter_groot_inputs(batch, include_action=False)
        if any(k in inputs for k in ("pixel_values_videos", "video_grid_thw")):
            raise DeasError(
                f"{self.name}: video inputs (pixel_values_videos) are not supported by the adapter"
            )
        grid = inputs["image_grid_thw"]
        per_row, rest = divmod(int(grid.shape[0]), b)
        if rest:
            raise DeasError(f"{self.name}: {grid.shape[0]} images for a batch of {b} rows (image_grid_thw)")
        images = [i for r in rows for i in range(r * per_row, (r + 1) * per_row)]
        ends = grid.prod(dim=-1).cumsum(0)
        starts = ends - grid.prod(dim=-1)
        patches = torch.cat([torch.arange(int(starts[i]), int(ends[i])) for i in images])
        index = torch.tensor(rows)
        keep = inputs["attention_mask"][index].bool()
        out: dict[str, Any] = {}
        for key, value in inputs.items():
            if key == "pixel_values":
                out[key] = value[patches.to(value.device)]
            elif key == "image_grid_thw":
                out[key] = value[torch.tensor(images, device=value.device)]
            elif key in TOKEN_KEYS:
                out[key] = value[index][keep].reshape(len(rows), -1)
            elif torch.is_tensor(value) and value.ndim >= 1 and value.shape[0] == b:
                out[key] = value[index.to(value.device)]
            else:
                out[key] = value
        return out

    def _embedding(self, batch: dict[str, Any], prefix: _Prefix, b: int) -> torch.Tensor:
        """``(B, D)`` float32: each row's masked mean as if it were alone in its batch."""
        lengths = prefix.attention_mask.sum(dim=1)
        if bool((lengths == prefix.attention_mask.shape[1]).all()):
            return masked_mean(prefix.features, prefix.attention_mask)
        out = torch.empty(b, prefix.features.shape[-1], device=prefix.features.device)
        for length in lengths.unique().tolist():
            rows = (lengths == length).nonzero().flatten().tolist()
            sub = self._prefix(self._rows(batch, rows, b))
            out[torch.tensor(rows, device=out.device)] = masked_mean(sub.features, sub.attention_mask)
        return out

    # ---- sampling -------------------------------------------------------------------------------
    def _naive(self, obs: Any, n: int, generator: torch.Generator | None) -> torch.Tensor:
        """``(B, N, H, A)`` from one ``predict_action_chunk`` on the raw observation repeated ``N`` times."""
        raw, b = self._batched(obs)
        batch, _ = self._preprocess(repeat_batch(raw, n, b))
        with seeded_global_rng(generator, self.device):
            actions = self.policy.predict_action_chunk(batch)
        out = torch.as_tensor(self.postprocessor(actions)).float()
        return out.reshape(b, n, *out.shape[1:])

    def _sample(
        self, obs: Any, n: int, generator: torch.Generator | None, want_embedding: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        if not self.shared_prefix:
            return self._naive(obs, n, generator), (self.embed(obs) if want_embedding else None)
        batch, b = self._preprocess(obs)
        prefix = self._prefix(batch)
        chunks = self._postprocess(self._head(prefix, n, generator), b, n)
        return chunks, (self._embedding(batch, prefix, b) if want_embedding else None)

    @torch.no_grad()
    def embed(self, obs: Any) -> torch.Tensor:
        """Mean over valid tokens of the backbone features after ``vlln`` + ``vl_self_attention``:
        ``(B, D)`` float32."""
        batch, b = self._preprocess(obs)
        return self._embedding(batch, self._prefix(batch), b)

    def embedding_fingerprint(self) -> dict[str, Any]:
        model = self.policy._groot_model
        head = model.action_head
        return {
            "source": "policy",
            "policy": "groot",
            "model": "n1.7",
            "dim": int(model.config.backbone_embedding_dim),
            "features": "backbone_features after vlln + vl_self_attention",
            "select_layer": int(model.config.select_layer),
            "pooling": "mean",
            "weights": weights_digest(model.backbone, head.vlln, head.vl_self_attention),
        }


# ---- checkpoint folders ---------------------------------------------------------------------------
def _offline() -> bool:
    hub = require("huggingface_hub", "lerobot", "GR00T checkpoints")
    flag = os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in ("1", "true", "yes", "on")
    return flag or bool(hub.is_offline_mode())


def _hub_problem(repo_id: str) -> str | None:
    """Why the hub id ``repo_id`` cannot be loaded here, or ``None`` (cached, or reachable online)."""
    hub = require("huggingface_hub", "lerobot", "GR00T checkpoints")
    try:
        hub.snapshot_download(repo_id, local_files_only=True)
        return None
    except Exception:  # noqa: BLE001 - any failure means: not in the local cache
        pass
    if _offline():
        return "it is not in the local Hugging Face cache and HF_HUB_OFFLINE is set"
    try:
        hub.HfApi().model_info(repo_id, timeout=10)
    except Exception as exc:  # noqa: BLE001 - connection errors, unknown repositories, gated models
        return f"it is not in the local Hugging Face cache and the hub cannot serve it ({type(exc).__name__})"
    return None


def check_groot_base(base: str, where: str) -> None:
    """``base`` (a GR00T config's ``base_model_path``) is a complete local N1.7 folder or a hub id
    that loads here."""
    folder = Path(base).expanduser()
    if folder.is_dir():
        if not (folder / "config.json").is_file():
            raise DeasError(f"{folder / 'config.json'}: not found (base_model_path in {where})")
        if not any((folder / name).is_file() for name in WEIGHT_FILES):
            raise DeasError(
                f"{folder / WEIGHT_FILES[0]}: not found (base_model_path in {where}: a GR00T N1.7 "
                "folder holds config.json and model.safetensors)"
            )
        return
    if folder.is_absolute() or base.startswith((".", "~")) or base.count("/") != 1:
        raise DeasError(f"base_model_path {base!r} in {where}: no such folder")
    problem = _hub_problem(base)
    if problem:
        raise DeasError(
            f"base_model_path {base!r} in {where} is no folder here, and as a hub id {problem}: point "
            "base_model_path at a local GR00T N1.7 folder (config.json + model.safetensors)"
        )


def check_groot_tokenizer(model_name: str, where: str) -> None:
    """The VLM step's ``model_name`` is a folder holding a tokenizer, or a loadable hub id."""
    folder = Path(model_name).expanduser()
    if folder.is_dir():
        if not any((folder / name).is_file() for name in TOKENIZER_FILES):
            raise DeasError(
                f"{folder}: no tokenizer (none of {list(TOKENIZER_FILES)}); it is the model_name of the "
                f"{VLM_STEP} step in {where}"
            )
        return
    problem = _hub_problem(model_name) if model_name.count("/") == 1 else "no such folder"
    if problem:
        raise DeasError(
            f"the tokenizer {model_name!r} (model_name of the {VLM_STEP} step in {where}) cannot load: "
            f"{problem}"
        )


def check_groot_checkpoint(folder: str | Path) -> None:
    """A LeRobot GR00T checkpoint folder that can load here, or one DeasError naming the file or key."""
    folder = Path(folder).expanduser()
    config_file = folder / "config.json"
    if not config_file.is_file():
        raise DeasError(f"{config_file}: not found (a LeRobot GR00T checkpoint folder holds config.json)")
    config = read_json_object(config_file)
    if config.get("type") != "groot":
        raise DeasError(f"{config_file}: type is {config.get('type')!r}, not 'groot'")
    if not (folder / "model.safetensors").is_file():
        raise DeasError(f"{folder / 'model.safetensors'}: not found (the policy's weights)")
    for name in ("policy_preprocessor.json", "policy_postprocessor.json"):
        if not (folder / name).is_file():
            raise DeasError(
                f"{folder / name}: not found (save it with preprocessor/postprocessor.save_pretrained)"
            )
    base = config.get("base_model_path")
    if not isinstance(base, str) or not base:
        raise DeasError(f"{config_file}: no base_model_path (the GR00T N1.7 model the policy is built on)")
    check_groot_base(base, str(config_file))
    pre_file = folder / "policy_preprocessor.json"
    for step in read_json_object(pre_file).get("steps", []):
        if isinstance(step, dict) and step.get("registry_name") == VLM_STEP:
            name = (step.get("config") or {}).get("model_name")
            if not isinstance(name, str) or not name:
                raise DeasError(f"{pre_file}: the {VLM_STEP} step names no model_name (its tokenizer)")
            check_groot_tokenizer(name, str(pre_file))
