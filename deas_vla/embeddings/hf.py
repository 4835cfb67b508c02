"""Frozen Hugging Face model features: ``AutoModel`` + ``AutoProcessor`` from a hub id or a folder.

Two processor contracts are understood:

* **vlm** - a multimodal processor with an ``image_token`` (SmolVLM / Idefics3, PaliGemma and
  anything built the same way): every camera and the task instruction go into ONE prompt
  (the processor's chat template when it has one, else ``<image>`` per camera followed by the
  instruction); the chosen hidden layer of the language model is mean-pooled over the valid
  tokens (``attention_mask``), so ``D`` = the text hidden size.
* **towers** - a vision tower with or without a text tower (SigLIP, CLIP, their vision-only
  models): each camera's chosen vision layer is mean-pooled over patches, the instruction's text
  layer over its valid tokens, and the parts are concatenated in ``image_keys`` order, text last:
  ``D = n_cameras * vision_hidden (+ text_hidden)``.

Models run in eval mode under ``torch.inference_mode``, batched, on the chosen device and dtype
(bfloat16 by default on CUDA, float32 on CPU; the fingerprint records it); pooling happens in
float32. Weights are loaded from safetensors files only (never a pickled ``pytorch_model.bin``),
and the fingerprint hashes their whole content.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import inspect
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from deas_vla.embeddings.base import Encoder, check_images
from deas_vla.errors import DeasError, require
from deas_vla.fingerprint import file_digest
from deas_vla.pooling import masked_mean

_PROCESSOR_FILES = (
    "preprocessor_config.json",
    "processor_config.json",
    "tokenizer.json",
    "tokenizer_config.json",
    "special_tokens_map.json",
    "added_tokens.json",
    "chat_template.jinja",
    "chat_template.json",
    "vocab.json",
    "merges.txt",
    "tokenizer.model",
    "spiece.model",
)
_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def resolve_device_dtype(device: str | None, dtype: str | None) -> tuple[torch.device, torch.dtype]:
    """Default ``cuda`` + bfloat16 when CUDA is available, else ``cpu`` + float32."""
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if dtype is None:
        return dev, torch.bfloat16 if dev.type == "cuda" else torch.float32
    if dtype not in _DTYPES:
        raise DeasError(f"--dtype {dtype!r}: choose one of {sorted(_DTYPES)}")
    return dev, _DTYPES[dtype]


class HFEncoder(Encoder):
    """Features of a frozen transformers model (see the module docstring for what is pooled).

    Args:
        model: a hub id (``HuggingFaceTB/SmolVLM-256M-Instruct``) or a local folder holding the
            model and its processor files.
        image_keys: cameras, in prompt order.
        layer: index into the model's ``hidden_states`` (``0`` = embeddings, ``-1`` = last layer).
        revision: hub revision (branch, tag or commit).
        device, dtype: see :func:`resolve_device_dtype`.
        local_files_only: load only from the folder or the Hugging Face cache, never the network.
        processor_kwargs: extra keyword arguments for every processor call, e.g.
            ``{"do_image_splitting": False}`` for SmolVLM; recorded in the fingerprint.
    """

    def __init__(
        self,
        model: str | Path,
        *,
        image_keys: Sequence[str],
        layer: int = -1,
        revision: str | None = None,
        device: str | None = None,
        dtype: str | None = None,
        local_files_only: bool = False,
        processor_kwargs: Mapping[str, Any] | None = None,
    ) -> None:
        if not image_keys:
            raise DeasError(f"Hugging Face encoder {model}: no camera keys given")
        self.image_keys = tuple(image_keys)
        self.layer = int(layer)
        self.processor_kwargs = dict(processor_kwargs or {})
        self.device, self.torch_dtype = resolve_device_dtype(device, dtype)
        self._model, self._processor, folder, hub_id = _load(
            str(model), revision, local_files_only, self.torch_dtype
        )
        self._model.to(self.device).eval().requires_grad_(False)
        image_processor_cls = require("transformers", "vlm", "the Hugging Face encoder").ImageProcessingMixin
        self._image_processor = getattr(self._processor, "image_processor", self._processor)
        self._tokenizer = getattr(self._processor, "tokenizer", None)
        if not isinstance(self._image_processor, image_processor_cls):
            raise DeasError(
                f"{model}: its processor ({type(self._processor).__name__}) has no image processor"
            )
        self.text = False
        if isinstance(getattr(self._processor, "image_token", None), str) and self._tokenizer is not None:
            self.mode = "vlm"
            self.prompt = "chat" if getattr(self._processor, "chat_template", None) else "plain"
            self.reads_task = True
        elif hasattr(self._model, "vision_model"):
            self.mode = "towers"
            self.prompt = "none"
            self.text = hasattr(self._model, "text_model") and self._tokenizer is not None
            self.reads_task = self.text
        else:
            raise DeasError(
                f"{model}: {type(self._model).__name__} with {type(self._processor).__name__} is neither a "
                "multimodal model whose processor has an image_token (SmolVLM, Idefics3, PaliGemma) nor a "
                "model with a vision_model tower (SigLIP, CLIP)"
            )
        # One tiny forward pass gives the number of hidden states and the true output size.
        with torch.inference_mode():
            stacks = self._hidden_stacks(*self._probe())
        n_layers = min(len(h) for h, _ in stacks)
        if not -n_layers <= self.layer < n_layers:
            raise DeasError(
                f"{model}: --layer {self.layer} out of range; the model has {n_layers} hidden states"
            )
        self._dim = sum(int(h[self.layer].shape[-1]) for h, _ in stacks)
        self._fingerprint = {
            "source": "hf",
            "id": hub_id or folder.name,
            "revision": _commit_of(folder) if hub_id else None,
            "path": None if hub_id else str(folder.resolve()),
            "config_hash": _hash_files(folder, ("config.json",)),
            "weights_hash": _weights_hash(folder),
            "processor_hash": _hash_files(folder, _PROCESSOR_FILES),
            "processor_kwargs": self.processor_kwargs,
            "mode": self.mode,
            "prompt": self.prompt,
            "layer": self.layer,
            "pooling": "mean",
            "image_keys": list(self.image_keys),
            "image_size": _size_dict(getattr(self._image_processor, "size", None)),
            "dtype": str(self.torch_dtype).removeprefix("torch."),
            "dim": self._dim,
        }
        if self.mode == "towers":
            self._fingerprint["text"] = self.text

    @property
    def dim(self) -> int:
        return self._dim

    @property
    def fingerprint(self) -> dict[str, Any]:
        return dict(self._fingerprint)

    @torch.inference_mode()
    def encode(
        self, images: Mapping[str, torch.Tensor], tasks: Sequence[str], state: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``{key: (B, C, H, W) uint8}`` + ``B`` instructions -> ``(B, D)`` float32 (``state`` unused)."""
        check_images(images, self.image_keys, len(tasks), "hf")
        frames = {k: images[k].cpu() for k in self.image_keys}
        stacks = self._hidden_stacks(frames, list(tasks))
        return torch.cat([masked_mean(h[self.layer], mask) for h, mask in stacks], dim=1)

    # ---- forward passes --------------------------------------------------------------------------
    def _probe(self) -> tuple[dict[str, torch.Tensor], list[str]]:
        return {k: torch.zeros(1, 3, 32, 32, dtype=torch.uint8) for k in self.image_keys}, ["probe"]

    def _hidden_stacks(self, frames: dict[str, torch.Tensor], tasks: list[str]) -> list[tuple[tuple, Any]]:
        """``[(hidden_states, mask or None), ...]``: one stack (vlm) or one per camera (+ text)."""
        if self.mode == "vlm":
            return [self._forward_vlm(frames, tasks)]
        return self._forward_towers(frames, tasks)

    def _forward_vlm(self, frames: dict[str, torch.Tensor], tasks: list[str]) -> tuple[tuple, torch.Tensor]:
        n = len(self.image_keys)
        if self.prompt == "chat":
            texts = [
                self._processor.apply_chat_template(
                    [{"role": "user", "content": [{"type": "image"}] * n + [{"type": "text", "text": t}]}],
                    add_generation_prompt=False,
                    tokenize=False,
                )
                for t in tasks
            ]
        else:
            texts = [self._processor.image_token * n + t for t in tasks]
        per_sample = [[frames[k][b] for k in self.image_keys] for b in range(len(tasks))]
        inputs = self._processor(
            text=texts, images=per_sample, return_tensors="pt", padding=True, **self.processor_kwargs
        )
        mask = inputs["attention_mask"]
        inputs = inputs.to(self.device)
        for key, value in inputs.items():
            if torch.is_floating_point(value):
                inputs[key] = value.to(self.torch_dtype)
        return self._model(**inputs, output_hidden_states=True).hidden_states, mask

    def _forward_towers(self, frames: dict[str, torch.Tensor], tasks: list[str]) -> list[tuple[tuple, Any]]:
        stacks: list[tuple[tuple, Any]] = []
        for k in self.image_keys:
            pixels = self._image_processor(list(frames[k]), return_tensors="pt", **self.processor_kwargs)
            px = pixels["pixel_values"].to(self.device, self.torch_dtype)
            stacks.append((_hidden_states(self._model.vision_model, pixel_values=px), None))
        if self.text:
            tok = self._tokenizer
            padding = "max_length" if (tok.model_max_length or 10**9) <= 1024 else True
            enc = tok(tasks, padding=padding, truncation=True, return_tensors="pt")
            mask = enc.get("attention_mask")
            if mask is None and tok.pad_token_id is not None:
                mask = (enc["input_ids"] != tok.pad_token_id).long()
            accepted = inspect.signature(self._model.text_model.forward).parameters
            kwargs = {k: v.to(self.device) for k, v in enc.items() if k in accepted}
            stacks.append((_hidden_states(self._model.text_model, **kwargs), mask))
        return stacks


def _hidden_states(tower: torch.nn.Module, **inputs: Any) -> tuple[torch.Tensor, ...]:
    """``hidden_states`` of a transformer tower: the input of its first layer, then every layer's output.

    Captured with hooks on ``tower.encoder.layers``: the towers inside dual encoders (SigLIP, CLIP)
    do not return ``hidden_states`` themselves in transformers 5.
    """
    encoder = getattr(tower, "encoder", None)
    layers = getattr(encoder, "layers", None) or getattr(encoder, "layer", None)
    if not isinstance(layers, torch.nn.ModuleList) or len(layers) == 0:
        raise DeasError(f"{type(tower).__name__}: no encoder.layers to take hidden states from")
    captured: list[torch.Tensor] = []

    def first(value: Any) -> torch.Tensor:
        return value[0] if isinstance(value, (tuple, list)) else value

    def before(_module, args, kwargs):
        captured.append(first(args) if args else kwargs["hidden_states"])

    def after(_module, _args, _kwargs, output):
        captured.append(first(output))

    handles = [layers[0].register_forward_pre_hook(before, with_kwargs=True)]
    handles += [layer.register_forward_hook(after, with_kwargs=True) for layer in layers]
    try:
        tower(**inputs)
    finally:
        for h in handles:
            h.remove()
    return tuple(captured)


def _load(model: str, revision: str | None, local_files_only: bool, dtype: torch.dtype):
    """(model, processor, folder, hub id or None); DeasError when it cannot be loaded."""
    transformers = require("transformers", "vlm", "the Hugging Face encoder")
    from huggingface_hub import constants

    folder = Path(model).expanduser()
    is_dir = folder.is_dir()
    if not is_dir and os.path.lexists(folder):  # a local path, never a hub id to retry for
        try:
            folder.stat()
            why = "is a file, not a model folder"
        except OSError as exc:
            why = f"cannot be followed ({exc.strerror})"
        raise DeasError(f"--encoder {model}: {why}; pass a model folder or a Hugging Face hub id")
    if is_dir and not any(folder.glob("*.safetensors")):
        pickled = sorted(p.name for p in folder.glob("*.bin"))
        if pickled:
            raise DeasError(
                f"{folder}: holds {', '.join(pickled)} but no .safetensors weights; deas-vla loads "
                "safetensors only (a .bin file is a pickle, which can run code). Convert it once where you "
                f'trust the file: python -c "from transformers import AutoModel; '
                f"AutoModel.from_pretrained('{folder}').save_pretrained('{folder}')\""
            )
    offline = local_files_only or constants.HF_HUB_OFFLINE or is_dir
    attempts = (True,) if offline else (True, False)
    errors = []
    for cached_only in attempts:
        kwargs = {"local_files_only": cached_only}
        if not is_dir and revision:
            kwargs["revision"] = revision
        try:
            with _quiet_transformers(transformers):
                processor = transformers.AutoProcessor.from_pretrained(
                    str(folder) if is_dir else model, **kwargs
                )
                net = transformers.AutoModel.from_pretrained(
                    str(folder) if is_dir else model, dtype=dtype, use_safetensors=True, **kwargs
                )
                config_file = transformers.utils.cached_file(
                    str(folder) if is_dir else model, "config.json", **kwargs
                )
        except (OSError, ValueError, KeyError) as exc:
            errors.append(exc)
            continue
        return net, processor, Path(config_file).parent, None if is_dir else model
    if not is_dir and "safetensors" in str(errors[-1]):
        raise DeasError(
            f"cannot load encoder {model!r} as safetensors ({str(errors[-1]).splitlines()[0]}); deas-vla never "
            f'loads pickled .bin weights. Convert them once where you trust the file: python -c "from '
            f"transformers import AutoModel; AutoModel.from_pretrained('{model}', use_safetensors=False)"
            ".save_pretrained('<folder>')\" and pass --encoder <folder>"
        )
    if is_dir:
        raise DeasError(
            f"{folder}: cannot load a transformers model and processor from this folder ({errors[-1]})"
        )
    raise DeasError(
        f"cannot load encoder {model!r}: it is not a local folder and not in the Hugging Face cache "
        f"({str(errors[-1]).splitlines()[0]}). Downloading from the hub needs network access: on a machine "
        f"with network run `hf download {model} --local-dir <folder>`, copy the folder here and pass "
        "--encoder <folder>"
    )


@contextlib.contextmanager
def _quiet_transformers(transformers):
    """Silence transformers' load report and weight-loading bar (e.g. the LM head a base model skips)."""
    logging = transformers.utils.logging
    level, bars = logging.get_verbosity(), logging.is_progress_bar_enabled()
    logging.set_verbosity_error()
    logging.disable_progress_bar()
    try:
        yield
    finally:
        logging.set_verbosity(level)
        if bars:
            logging.enable_progress_bar()


def _commit_of(folder: Path) -> str | None:
    # The Hugging Face cache stores a revision under .../snapshots/<commit>/.
    return folder.name if folder.parent.name == "snapshots" else None


def _hash_files(folder: Path, names: Sequence[str]) -> str | None:
    h = hashlib.sha256()
    found = False
    for name in names:
        path = folder / name
        if path.is_file():
            found = True
            h.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16] if found else None


def _weights_hash(folder: Path) -> str | None:
    """Digest of every safetensors weight file's name and whole content (the files that are loaded)."""
    files = sorted(p for p in folder.iterdir() if p.suffix == ".safetensors" and p.is_file())
    if not files:
        return None
    h = hashlib.sha256()
    for path in files:
        h.update(f"{path.name}\0{file_digest(path)}\0".encode())
    return h.hexdigest()[:16]


def _size_dict(size: Any) -> Any:
    """The image processor's target size as plain JSON (``SizeDict`` / dict / int)."""
    if size is None or isinstance(size, (int, float, str)):
        return size
    if dataclasses.is_dataclass(size):
        size = dataclasses.asdict(size)
    if isinstance(size, Mapping):
        return {k: v for k, v in size.items() if v is not None}
    return json.loads(json.dumps(size, default=str))
