"""The LeRobot processor step of advantage conditioning (:mod:`deas_vla.conditioning`).

Saved by class path in a fine-tuned policy's ``policy_preprocessor.json``, so LeRobot's own
``DataProcessorPipeline.from_pretrained`` (``make_pre_post_processors``, ``lerobot-eval``) imports
it back. This module imports lerobot; ``import deas_vla`` does not import it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor.pipeline import ProcessorStep

from deas_vla.conditioning import LABEL_KEY, LABELS, ROUTES, STATE_KEY, label_text
from deas_vla.errors import DeasError


@dataclass
class AdvantageConditionStep(ProcessorStep):
    """Puts the advantage label into the policy's input.

    The label is the batch's ``observation.advantage_label`` (``(B,)``, 1.0 positive / 0.0 not:
    training), consumed here, or ``inference_label`` for every sample when the batch has none.
    ``route="task"``: the task text becomes ``"<task> Advantage: positive|negative"``;
    ``route="state"``: ``observation.state (..., D)`` becomes ``(..., D + 1)`` with +1 / -1 last.
    """

    route: str = "state"
    inference_label: str = "positive"

    def __post_init__(self) -> None:
        if self.route not in ROUTES:
            raise DeasError(
                f"advantage conditioning: route must be one of {list(ROUTES)}, got {self.route!r}"
            )
        if self.inference_label not in LABELS:
            raise DeasError(
                f"advantage conditioning: inference_label must be one of {list(LABELS)}, got {self.inference_label!r}"
            )

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        obs = dict(transition.get(TransitionKey.OBSERVATION) or {})
        label = obs.pop(LABEL_KEY, None)
        out = dict(transition)
        out[TransitionKey.OBSERVATION] = obs
        if self.route == "task":
            data = dict(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {})
            task = data.get("task")
            if task is None:
                raise DeasError("advantage conditioning (task text): the batch has no 'task'")
            tasks = [task] if isinstance(task, str) else list(task)
            flags = self._flags(label, len(tasks))
            texts = [label_text(t, bool(f)) for t, f in zip(tasks, flags, strict=True)]
            data["task"] = texts[0] if isinstance(task, str) else texts
            out[TransitionKey.COMPLEMENTARY_DATA] = data
            return out
        state = obs.get(STATE_KEY)
        if state is None:
            raise DeasError(f"advantage conditioning (state): the batch has no {STATE_KEY!r}")
        flags = self._flags(label, int(state.shape[0]) if state.ndim > 1 else 1)
        value = (2.0 * flags - 1.0).to(device=state.device, dtype=state.dtype)  # +1 positive, -1 not
        if state.ndim == 1:
            obs[STATE_KEY] = torch.cat([state, value.reshape(1)])
        else:
            extra = value.reshape(-1, *([1] * (state.ndim - 1))).expand(*state.shape[:-1], 1)
            obs[STATE_KEY] = torch.cat([state, extra], dim=-1)
        return out

    def _flags(self, label: Any, n: int) -> torch.Tensor:
        if label is None:
            return torch.full((n,), 1.0 if self.inference_label == "positive" else 0.0)
        flags = torch.as_tensor(label, dtype=torch.float32).reshape(-1).cpu()
        if flags.numel() != n:
            raise DeasError(f"advantage conditioning: {flags.numel()} labels for a batch of {n}")
        return flags

    def get_config(self) -> dict[str, Any]:
        return {"route": self.route, "inference_label": self.inference_label}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        if self.route != "state":
            return features
        obs = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        ft = obs.get(STATE_KEY)
        if ft is not None:
            obs[STATE_KEY] = PolicyFeature(type=ft.type, shape=(int(ft.shape[0]) + 1, *ft.shape[1:]))
        return {**features, PipelineFeatureType.OBSERVATION: obs}
