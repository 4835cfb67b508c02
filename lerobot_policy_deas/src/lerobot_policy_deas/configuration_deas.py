"""``DeasConfig``: the LeRobot config of a guided policy (policy type ``"deas"``).

A guided folder (written by ``deas-vla guided``) holds this config as ``config.json``, the base
LeRobot policy (``base_policy_path``, default ``base/``: its own ``config.json``,
``model.safetensors`` and processor files), the deas-vla critic (``critic_path``, default
``critic/``) and this policy's own (thin) processor files. Relative paths are resolved against the
guided folder. Every sampling setting can be overridden from LeRobot's command line, e.g.
``lerobot-eval --policy.path=guided/ --policy.n=4 --policy.selection=softmax``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig
from lerobot.optim.optimizers import AdamConfig
from lerobot.utils.constants import ACTION

from deas_vla.errors import DeasError

SELECTIONS = ("greedy", "softmax")


@PreTrainedConfig.register_subclass("deas")
@dataclass
class DeasConfig(PreTrainedConfig):
    """A LeRobot base policy whose action chunks a DEAS critic picks (``ValueGuidedSampler``).

    Sampling settings:
        n: candidate chunks per observation (>= 1).
        selection: ``"greedy"`` (argmax of the min-over-heads Q) or ``"softmax"``.
        temperature: softmax temperature (> 0), used exactly as given.
        execute_steps: actions of the chosen chunk executed before deciding again; ``None`` =
            ``min(critic horizon H, base policy's n_action_steps)``.
        seed: seed of the sampler's own generator (candidates and softmax choices); ``None`` uses
            torch's global RNG (which ``lerobot-eval`` seeds with ``--seed``).

    Recorded by ``deas-vla guided`` and checked at load, so a guided folder whose base policy or
    critic was replaced fails with one line naming the file: ``base_policy_type``,
    ``action_dim``, ``critic_horizon`` and ``critic_embedding`` (the critic's embedding
    fingerprint as canonical JSON).
    """

    base_policy_path: str | None = None
    critic_path: str | None = None
    n: int = 10
    selection: str = "greedy"
    temperature: float = 1.0
    execute_steps: int | None = None
    seed: int | None = None

    base_policy_type: str | None = None
    action_dim: int | None = None
    critic_horizon: int | None = None
    critic_embedding: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.n, bool) or not isinstance(self.n, int) or self.n < 1:
            raise DeasError(
                f"deas policy: n must be an integer >= 1 (candidates per observation), got {self.n!r}"
            )
        if self.selection not in SELECTIONS:
            raise DeasError(
                f"deas policy: selection must be one of {list(SELECTIONS)}, got {self.selection!r}"
            )
        if not math.isfinite(float(self.temperature)) or (
            self.selection == "softmax" and self.temperature <= 0
        ):
            raise DeasError(
                f"deas policy: temperature must be a finite number (> 0 for softmax selection), got {self.temperature!r}"
            )
        if self.execute_steps is not None and (
            isinstance(self.execute_steps, bool) or self.execute_steps < 1
        ):
            raise DeasError(
                f"deas policy: execute_steps must be None or an integer >= 1, got {self.execute_steps!r}"
            )

    # ---- PreTrainedConfig's abstract interface -------------------------------------------------------
    # A guided policy is inference-only: LeRobot never loads data windows for it.
    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamConfig:
        # Nothing is trained through LeRobot (DeasPolicy.forward refuses); a preset is returned so
        # that generic config code keeps working.
        return AdamConfig()

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        if self.output_features and ACTION not in self.output_features:
            raise DeasError(
                f"deas policy: output_features has no {ACTION!r} entry (it has {sorted(self.output_features)})"
            )
