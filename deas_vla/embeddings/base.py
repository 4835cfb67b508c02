"""The encoder interface: camera frames + task instruction (+ state) -> one embedding vector.

An :class:`Encoder` turns a batch of observations into ``(B, D)`` float32 features for the critic.
Its :attr:`~Encoder.fingerprint` is a JSON-able dict that says exactly which features these are
(``source``, model id and revision or content hashes, layer, pooling, image keys, image size,
``dim``). ``deas-vla embed`` stores it beside the cached features, the critic checkpoint records it,
and the sampler refuses to feed a critic features with another fingerprint.

The encoders live in :mod:`~deas_vla.embeddings.state`, :mod:`~deas_vla.embeddings.hf`,
:mod:`~deas_vla.embeddings.efficientnet` and :mod:`~deas_vla.embeddings.policy`;
:mod:`deas_vla.embeddings.factory` builds one from a spec or
a fingerprint. This module imports none of them.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from typing import Any

import torch

from deas_vla.errors import DeasError


class Encoder(abc.ABC):
    """Frozen feature extractor for the critic's embedding input.

    Attributes:
        image_keys: camera keys read from the dataset / observation, in prompt order.
        state_keys: low-dimensional keys read from the dataset / observation, concatenated in this
            order into the ``state`` argument of :meth:`encode`.
        history: frames of context per row; above 1 :meth:`encode` gets ``(B, T, ...)`` arrays
            holding each row's last ``T`` frames of its episode (the policy encoder of a policy with
            ``n_obs_steps > 1``).
        reads_task: whether the features depend on the task instruction; then an observation
            must carry ``"task"`` and a cache's dataset fingerprint covers the dataset's tasks.
    """

    image_keys: tuple[str, ...] = ()
    state_keys: tuple[str, ...] = ()
    history: int = 1
    reads_task: bool = True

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
        ``obs["task"]`` is a string or ``B`` strings; an encoder that :attr:`reads_task` refuses
        an observation without it (an empty instruction gives other features than the one the
        critic was trained on; pass ``""`` explicitly if the dataset had none). State keys are
        ``(B, ...)`` or unbatched ``(...)`` arrays. Returns ``(B, D)`` float32.
        """
        missing = [k for k in (*self.image_keys, *self.state_keys) if k not in obs]
        if self.reads_task and obs.get("task") is None:
            missing.append("task")
        if missing:
            raise DeasError(
                f"observation lacks {missing} needed by the {self.fingerprint['source']} encoder "
                f"(observation keys: {sorted(obs)})"
                + (
                    "; 'task' is the instruction the features were computed with (pass '' if the "
                    "dataset had none)"
                    if "task" in missing
                    else ""
                )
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
        tasks = task_list(obs["task"], batch) if self.reads_task else [""] * batch
        return self.encode(images, tasks, state)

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


def check_images(
    images: Mapping[str, torch.Tensor], keys: Sequence[str], batch: int, encoder: str, rgb: bool = False
) -> None:
    """Every camera of ``keys`` is in ``images`` as ``(batch, C, H, W)`` uint8, with ``C`` 3 or 1 (grey)
    if ``rgb``; ``encoder`` names the encoder in the error."""
    missing = [k for k in keys if k not in images]
    if missing:
        raise DeasError(f"the {encoder} encoder needs camera(s) {missing}; got {sorted(images)}")
    for k in keys:
        x = images[k]
        if x.ndim != 4 or x.shape[0] != batch or x.dtype != torch.uint8 or (rgb and x.shape[1] not in (1, 3)):
            raise DeasError(
                f"camera '{k}': expected ({batch}, {3 if rgb else 'C'}, H, W) uint8 for {batch} tasks, "
                f"got {tuple(x.shape)} {x.dtype}"
            )


def task_list(task: Any, batch: int) -> list[str]:
    """``batch`` task strings from one string or a sequence of ``batch`` strings."""
    if isinstance(task, str):
        return [task] * batch
    tasks = [str(t) for t in task]
    if len(tasks) == 1 and batch > 1:
        return tasks * batch
    if len(tasks) != batch:
        raise DeasError(f"observation 'task' holds {len(tasks)} strings for a batch of {batch}")
    return tasks
