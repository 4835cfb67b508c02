"""The policy of ``deas-vla finetune``: a LeRobot checkpoint or a fresh policy from a config, with its own
processors, optimiser and scheduler presets (as ``lerobot-train`` builds them)."""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any

import torch

from deas_vla.errors import DeasError, require
from deas_vla.finetune.config import FinetuneConfig
from deas_vla.policy_config import read_policy_config

# a guided folder is the base policy plus a sampler: there are no weights of its own to fine-tune
_REFUSED_TYPES = {"deas": "a guided (deas) policy folder; fine-tune its base policy instead"}


def read_config(path: str | Path, flag: str) -> Any:
    """The LeRobot ``PreTrainedConfig`` named by ``flag`` (``--policy`` / ``--policy-config``)."""
    return read_policy_config(path, flag, refuse=_REFUSED_TYPES)


def _processor_files(path: Path) -> list[str]:
    return sorted(p.name for p in path.glob("policy_*processor*.json"))


def _check_tensor_files(folder: Path, flag: str) -> None:
    """Every ``*.safetensors`` of ``folder`` opens (a cut-short or damaged file is named, not a traceback)."""
    from safetensors import safe_open

    for file in sorted(folder.glob("*.safetensors")):
        try:
            with safe_open(str(file), framework="pt") as f:
                f.keys()
        except Exception as exc:  # safetensors raises its own SafetensorError, or OSError
            raise DeasError(
                f"{file}: unreadable safetensors file ({type(exc).__name__}: {exc}); the {flag} checkpoint "
                "is damaged (cut short?)"
            ) from exc


def build_policy(cfg: FinetuneConfig, metas: list[Any], device: torch.device) -> tuple[Any, Any, Any]:
    """``(policy, preprocessor, postprocessor)``: the checkpoint's, or a fresh one from ``policy_config``
    whose features come from the first dataset and whose normalisation stats from all (``metas``:
    their ``LeRobotDatasetMetadata``)."""
    factory = require("lerobot.policies.factory", "lerobot", "deas-vla finetune")
    if cfg.policy is not None:
        path = Path(cfg.policy)
        policy_cfg = read_config(path, "--policy")
        if not path.is_dir() or not (path / "model.safetensors").is_file():
            raise DeasError(f"--policy {path}: no model.safetensors (pass a LeRobot checkpoint folder)")
        if not _processor_files(path):
            raise DeasError(
                f"--policy {path}: no policy_preprocessor.json / policy_postprocessor.json (LeRobot >= 0.4 "
                "saves its normalisation stats there)"
            )
        _check_tensor_files(path, "--policy")
        policy_cls = factory.get_policy_class(policy_cfg.type)
        policy_cfg.device = device.type
        try:
            policy = policy_cls.from_pretrained(str(path), config=policy_cfg)
            pre, post = factory.make_pre_post_processors(
                policy.config,
                pretrained_path=str(path),
                preprocessor_overrides={"device_processor": {"device": device.type}},
            )
        except (
            OSError,
            RuntimeError,
            KeyError,
            ValueError,
        ) as exc:  # weights or stats not fitting the config
            raise DeasError(
                f"--policy {path}: LeRobot cannot load this checkpoint ({type(exc).__name__}: {exc})"
            ) from exc
    else:
        compute_stats = require("lerobot.datasets.compute_stats", "lerobot", "deas-vla finetune")
        policy_cfg = read_config(cfg.policy_config, "--policy-config")
        policy_cfg.device = device.type
        policy_cfg.pretrained_path = None
        torch.manual_seed(cfg.seed)  # fresh weights are a function of the seed
        try:
            policy = factory.make_policy(policy_cfg, ds_meta=metas[0])
        except (ValueError, KeyError) as exc:
            raise DeasError(f"--policy-config {cfg.policy_config}: cannot build the policy ({exc})") from exc
        stats = compute_stats.aggregate_stats([m.stats for m in metas])
        pre, post = factory.make_pre_post_processors(policy.config, dataset_stats=stats)
    policy.to(device)
    return policy, pre, post


def supports_loss_weights(policy: Any) -> bool:
    """Whether ``policy.forward`` takes ``reduction=`` (per-sample losses), as lerobot-train requires for RA-BC."""
    try:
        return "reduction" in inspect.signature(policy.forward).parameters
    except (TypeError, ValueError):
        return False


def build_optimizer(policy: Any, cfg: FinetuneConfig) -> tuple[torch.optim.Optimizer, Any, float]:
    """``(optimizer, scheduler or None, grad_clip_norm)`` from the policy's own presets (``--lr`` overrides
    the preset's learning rate; ``--no-scheduler`` drops the scheduler)."""
    preset = policy.config.get_optimizer_preset()
    if cfg.lr is not None:
        preset.lr = cfg.lr
    optimizer = preset.build(policy.get_optim_params())
    sched_preset = policy.config.get_scheduler_preset() if cfg.scheduler else None
    scheduler = sched_preset.build(optimizer, cfg.steps) if sched_preset is not None else None
    return optimizer, scheduler, float(getattr(preset, "grad_clip_norm", 0.0) or 0.0)
