"""Build an encoder from a spec (``deas-vla embed --encoder SPEC``) or from a recorded fingerprint.

Specs, as ``deas-vla embed --encoder SPEC`` takes them (:func:`encoder_from_spec`):

* ``state:key1,key2`` - low-dimensional features, the named dataset keys concatenated
  (:class:`~deas_vla.embeddings.state.StateEncoder`);
* ``policy:<checkpoint folder>`` - the policy's own backbone features through its adapter's
  ``embed(obs)`` (:class:`~deas_vla.embeddings.policy.PolicyEncoder`);
* ``efficientnet-lite0`` - frozen ImageNet EfficientNet-Lite0 features of each camera, weights
  shipped in a pip package (:class:`~deas_vla.embeddings.efficientnet.EfficientNetEncoder`);
* anything else - a Hugging Face hub id or a local model folder
  (:class:`~deas_vla.embeddings.hf.HFEncoder`).

This module sits above the encoders (it imports them lazily, so importing it loads neither
transformers nor lerobot); :mod:`deas_vla.embeddings.base` does not import it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from deas_vla.embeddings.base import Encoder
from deas_vla.errors import DeasError
from deas_vla.fingerprint import check_fingerprint


def encoder_from_spec(
    spec: str,
    *,
    dataset: str | Path | None = None,
    image_keys: Sequence[str] | None = None,
    layer: int = -1,
    device: str | None = None,
    dtype: str | None = None,
    local_files_only: bool = False,
    processor_kwargs: Mapping[str, Any] | None = None,
) -> Encoder:
    """Build an encoder from ``<hub id | folder | policy:<checkpoint> | state:key1,key2 | efficientnet-lite0>``.

    Args:
        spec: see the module docstring.
        dataset: a LeRobot dataset folder; the state encoder reads its keys' sizes there, and the
            image encoders default to all of its cameras.
        image_keys: cameras to embed, in prompt order (default: every camera of ``dataset``).
        layer: hidden layer of a Hugging Face model to pool (``-1``: the last).
        device, dtype: where and in which precision a model runs (default: ``cuda`` with
            bfloat16 when available, else ``cpu`` with float32).
        local_files_only: never contact the Hugging Face hub.
        processor_kwargs: extra arguments for every call of a Hugging Face processor.
    """
    spec = spec.strip()
    if not spec:
        raise DeasError("--encoder is empty; pass a hub id, a model folder, policy:<folder> or state:<keys>")
    if spec.startswith("state:"):
        from deas_vla.embeddings.state import StateEncoder

        keys = [k.strip() for k in spec[len("state:") :].split(",") if k.strip()]
        if not keys:
            raise DeasError(f"--encoder {spec!r} names no keys; write state:key1,key2")
        if dataset is None:
            raise DeasError(f"--encoder {spec!r} needs the dataset to learn the size of each key")
        return StateEncoder.from_dataset(keys, dataset)
    if dataset is not None and image_keys is None:
        from deas_vla.embeddings.video import camera_keys

        image_keys = camera_keys(dataset)
    if spec.startswith("policy:"):
        from deas_vla.embeddings.policy import PolicyEncoder

        return PolicyEncoder.from_checkpoint(spec[len("policy:") :], image_keys=image_keys, device=device)
    if spec == "efficientnet-lite0" and not Path(spec).is_dir():
        from deas_vla.embeddings.efficientnet import EfficientNetEncoder

        return EfficientNetEncoder(image_keys or (), device=device, dtype=dtype)
    from deas_vla.embeddings.hf import HFEncoder

    if not image_keys:
        raise DeasError(
            f"--encoder {spec!r}: no camera keys (the dataset has no image or video features); "
            "use a state:<keys> encoder for low-dimensional data"
        )
    return HFEncoder(
        spec,
        image_keys=image_keys,
        layer=layer,
        device=device,
        dtype=dtype,
        local_files_only=local_files_only,
        processor_kwargs=processor_kwargs,
    )


def encoder_from_fingerprint(fingerprint: Mapping[str, Any], *, device: str | None = None) -> Encoder:
    """Rebuild the encoder a fingerprint describes, so a sampler can embed observations itself.

    Works for ``state`` and ``efficientnet`` encoders and for ``hf`` encoders whose model is in a local folder (the
    fingerprint's ``path``) or in the Hugging Face cache; a Hugging Face model runs on ``device``
    (default: cuda when available) in the precision the fingerprint records, whatever the machine.
    The rebuilt encoder's fingerprint must equal the recorded one (same config, weights, processor
    and dtype), else a DeasError says what differs. Policy-backbone and dataset-column features
    cannot be rebuilt from a fingerprint: give the sampler the policy adapter or the column instead.
    """
    source = fingerprint.get("source")
    if source == "state":
        from deas_vla.embeddings.state import StateEncoder

        keys, dims = _fields(fingerprint, "keys", "key_dims")
        encoder: Encoder = StateEncoder(keys, dims)
    elif source == "hf":
        from deas_vla.embeddings.hf import HFEncoder

        image_keys, layer, dtype = _fields(fingerprint, "image_keys", "layer", "dtype")
        path = fingerprint.get("path")
        model = path if path and Path(path).is_dir() else _fields(fingerprint, "id")[0]
        encoder = HFEncoder(
            model,
            image_keys=image_keys,
            layer=int(layer),
            revision=fingerprint.get("revision"),
            processor_kwargs=fingerprint.get("processor_kwargs"),
            device=device,
            dtype=dtype,
            local_files_only=True,
        )
    elif source == "efficientnet":
        from deas_vla.embeddings.efficientnet import EfficientNetEncoder

        image_keys, dtype = _fields(fingerprint, "image_keys", "dtype")
        encoder = EfficientNetEncoder(image_keys, device=device, dtype=dtype)
    elif source == "policy":
        raise DeasError(
            "these embeddings come from a policy backbone; the sampler computes them with the "
            "policy's adapter (embed(obs)), not from the fingerprint alone"
        )
    else:
        raise DeasError(
            f"cannot rebuild an encoder for embedding source {source!r} (fingerprint {dict(fingerprint)}); "
            "known sources: 'hf', 'state', 'efficientnet', 'policy'"
        )
    check_fingerprint(
        fingerprint, encoder.fingerprint, "the rebuilt encoder differs from the recorded fingerprint"
    )
    return encoder


def _fields(fingerprint: Mapping[str, Any], *names: str) -> list[Any]:
    """The fingerprint's values of ``names``; a DeasError naming the first one it lacks."""
    missing = [n for n in names if n not in fingerprint]
    if missing:
        raise DeasError(
            f"the recorded {fingerprint.get('source')} fingerprint has no {missing[0]!r} (it was made by an "
            f"older deas-vla or edited): {dict(fingerprint)}; embed the dataset again and retrain the critic"
        )
    return [fingerprint[n] for n in names]
