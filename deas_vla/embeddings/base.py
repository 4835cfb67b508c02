"""The encoder interface: camera frames + task instruction (+ state) -> one embedding vector.

An :class:`Encoder` turns a batch of observations into ``(B, D)`` float32 features for the critic.
Its :attr:`~Encoder.fingerprint` is a JSON-able dict that says exactly which features these are
(``source``, model id and revision or content hashes, layer, pooling, image keys, image size,
``dim``). ``deas-vla embed`` stores it beside the cached features, the critic checkpoint records it,
and the sampler refuses to feed a critic features with another fingerprint.

Specs, as ``deas-vla embed --encoder SPEC`` takes them (:func:`encoder_from_spec`):

* ``state:key1,key2`` - low-dimensional features, the named dataset keys concatenated
  (:class:`~deas_vla.embeddings.state.StateEncoder`);
* ``policy:<checkpoint folder>`` - the policy's own backbone features through its adapter's
  ``embed(obs)`` (:class:`~deas_vla.embeddings.policy.PolicyEncoder`);
* anything else - a Hugging Face hub id or a local model folder
  (:class:`~deas_vla.embeddings.hf.HFEncoder`).
"""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from deas_vla.errors import DeasError

# Fingerprint entries that say where something was found, not what it computes: two fingerprints
# that differ only here describe the same features. A Hugging Face model is identified by the hashes
# of its files, so the same model from the hub cache and from a copied folder compare equal.
INFORMATIONAL_KEYS = frozenset({"path"})
HF_LOCATION_KEYS = frozenset({"id", "revision"})


class Encoder(abc.ABC):
    """Frozen feature extractor for the critic's embedding input.

    Attributes:
        image_keys: camera keys read from the dataset / observation, in prompt order.
        state_keys: low-dimensional keys read from the dataset / observation, concatenated in this
            order into the ``state`` argument of :meth:`encode`.
        history: frames of context per row; above 1 :meth:`encode` gets ``(B, T, ...)`` arrays
            holding each row's last ``T`` frames of its episode (the policy encoder of a policy with
            ``n_obs_steps > 1``).
    """

    image_keys: tuple[str, ...] = ()
    state_keys: tuple[str, ...] = ()
    history: int = 1

    @property
    @abc.abstractmethod
    def dim(self) -> int:
        """Size ``D`` of one embedding."""

    @property
    @abc.abstractmethod
    def fingerprint(self) -> dict[str, Any]:
        """JSON-able description of the features, with at least ``source`` and ``dim``."""

    @abc.abstractmethod
    def encode(
        self, images: Mapping[str, torch.Tensor], tasks: Sequence[str], state: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Embed a batch.

        Args:
            images: ``{key: (B, C, H, W) uint8}`` for every key of :attr:`image_keys`.
            tasks: ``B`` task instructions.
            state: ``(B, P)`` float, the :attr:`state_keys` concatenated, or ``None`` when the
                encoder reads no state.

        Returns:
            ``(B, D)`` float32 on the encoder's device.
        """

    def encode_observation(self, obs: Mapping[str, Any]) -> torch.Tensor:
        """Embed a LeRobot-style observation dict, as a control loop or the sampler has it.

        ``obs[key]`` for each image key is ``(B, C, H, W)`` or ``(C, H, W)``, float in ``[0, 1]``
        (LeRobot's convention) or uint8; channels-last ``(B, H, W, C)`` is accepted too.
        ``obs["task"]`` is a string or ``B`` strings (missing: empty instruction). State keys are
        ``(B, ...)`` or unbatched ``(...)`` arrays. Returns ``(B, D)`` float32.
        """
        missing = [k for k in (*self.image_keys, *self.state_keys) if k not in obs]
        if missing:
            raise DeasError(
                f"observation lacks {missing} needed by the {self.fingerprint['source']} encoder "
                f"(observation keys: {sorted(obs)})"
            )
        images = {k: as_uint8_images(obs[k], k) for k in self.image_keys}
        parts = [torch.as_tensor(obs[k], dtype=torch.float32) for k in self.state_keys]
        if images:
            batch = next(iter(images.values())).shape[0]
        elif parts:
            batch = parts[0].shape[0] if parts[0].ndim > 1 else 1
        else:
            raise DeasError("encoder reads neither images nor state: nothing to embed")
        state = torch.cat([p.reshape(batch, -1) for p in parts], dim=1) if parts else None
        return self.encode(images, task_list(obs.get("task"), batch), state)

    def __repr__(self) -> str:
        fp = self.fingerprint
        return f"{type(self).__name__}(source={fp.get('source')!r}, dim={self.dim})"


def as_uint8_images(value: Any, key: str) -> torch.Tensor:
    """``(B, C, H, W)`` uint8 from a camera value of an observation (see :meth:`Encoder.encode_observation`)."""
    x = torch.as_tensor(value)
    if x.ndim == 3:
        x = x.unsqueeze(0)
    if x.ndim != 4:
        raise DeasError(f"observation key '{key}' has shape {tuple(x.shape)}, expected (B, C, H, W)")
    if x.shape[1] not in (1, 3) and x.shape[-1] in (1, 3):
        x = x.permute(0, 3, 1, 2)
    if x.dtype == torch.uint8:
        return x.contiguous()
    if not torch.is_floating_point(x):
        return x.clamp(0, 255).to(torch.uint8).contiguous()
    return (x.float() * 255.0).round().clamp(0, 255).to(torch.uint8).contiguous()


def task_list(task: Any, batch: int) -> list[str]:
    """``batch`` task strings from ``None``, one string, or a sequence of ``batch`` strings."""
    if task is None:
        return [""] * batch
    if isinstance(task, str):
        return [task] * batch
    tasks = [str(t) for t in task]
    if len(tasks) == 1 and batch > 1:
        return tasks * batch
    if len(tasks) != batch:
        raise DeasError(f"observation 'task' holds {len(tasks)} strings for a batch of {batch}")
    return tasks


def fingerprint_mismatch(expected: Mapping[str, Any], actual: Mapping[str, Any]) -> str | None:
    """``None`` when two fingerprints describe the same features, else a one-line difference.

    Keys in :data:`INFORMATIONAL_KEYS` (where a model folder lies) are not compared, nor the hub
    id and revision of two Hugging Face fingerprints that both carry a weights hash.
    """
    ignore = set(INFORMATIONAL_KEYS)
    if all(fp.get("source") == "hf" and fp.get("weights_hash") for fp in (expected, actual)):
        ignore |= HF_LOCATION_KEYS
    keys = sorted((set(expected) | set(actual)) - ignore)
    diffs = [
        f"{k}: {expected.get(k, '<absent>')!r} vs {actual.get(k, '<absent>')!r}"
        for k in keys
        if _normalise(expected.get(k, "<absent>")) != _normalise(actual.get(k, "<absent>"))
    ]
    return "; ".join(diffs) if diffs else None


def _normalise(value: Any) -> Any:
    # JSON round trips turn tuples into lists; compare them alike.
    if isinstance(value, (list, tuple)):
        return [_normalise(v) for v in value]
    if isinstance(value, dict):
        return {k: _normalise(v) for k, v in value.items()}
    return value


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
    """Build an encoder from ``<hub id | folder | policy:<checkpoint> | state:key1,key2>``.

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


def encoder_from_fingerprint(
    fingerprint: Mapping[str, Any], *, device: str | None = None, dtype: str | None = None
) -> Encoder:
    """Rebuild the encoder a fingerprint describes, so a sampler can embed observations itself.

    Works for ``state`` encoders and for ``hf`` encoders whose model is in a local folder (the
    fingerprint's ``path``) or in the Hugging Face cache. The rebuilt encoder's fingerprint must
    equal the recorded one (same config, weights and processor), else a DeasError says what differs.
    Policy-backbone and dataset-column features cannot be rebuilt from a fingerprint: give the
    sampler the policy adapter or the column instead.
    """
    source = fingerprint.get("source")
    if source == "state":
        from deas_vla.embeddings.state import StateEncoder

        encoder: Encoder = StateEncoder(fingerprint["keys"], fingerprint["key_dims"])
    elif source == "hf":
        from deas_vla.embeddings.hf import HFEncoder

        path = fingerprint.get("path")
        model = path if path and Path(path).is_dir() else fingerprint["id"]
        encoder = HFEncoder(
            model,
            image_keys=fingerprint["image_keys"],
            layer=int(fingerprint["layer"]),
            revision=fingerprint.get("revision"),
            processor_kwargs=fingerprint.get("processor_kwargs"),
            device=device,
            dtype=dtype,
            local_files_only=True,
        )
    elif source == "policy":
        raise DeasError(
            "these embeddings come from a policy backbone; the sampler computes them with the "
            "policy's adapter (embed(obs)), not from the fingerprint alone"
        )
    else:
        raise DeasError(
            f"cannot rebuild an encoder for embedding source {source!r} (fingerprint {dict(fingerprint)}); "
            "known sources: 'hf', 'state', 'policy'"
        )
    diff = fingerprint_mismatch(fingerprint, encoder.fingerprint)
    if diff:
        raise DeasError(f"the rebuilt encoder differs from the recorded fingerprint: {diff}")
    return encoder
