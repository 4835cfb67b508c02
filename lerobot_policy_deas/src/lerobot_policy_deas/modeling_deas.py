"""``DeasPolicy``: a LeRobot ``PreTrainedPolicy`` that runs ``deas_vla.ValueGuidedSampler``.

Loading a guided folder (``DeasPolicy.from_pretrained("guided/")``, or LeRobot's ``make_policy``
for ``--policy.path=guided/``) loads the base LeRobot policy with its own class and its own
processor files, loads the critic, checks they fit (action dim, chunk length, embedding
fingerprint, and what ``deas-vla guided`` recorded) and builds the sampler; every mismatch is one
:class:`~deas_vla.errors.DeasError` line naming the file. LeRobot's own errors (a missing
optional dependency of the base policy, a damaged processor file) are not caught.

Which side normalises what is described in :mod:`lerobot_policy_deas.processor_deas`:
``select_action`` takes the raw observation and returns the action in the environment's scale.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import (
    ACTION,
    POLICY_POSTPROCESSOR_DEFAULT_NAME,
    POLICY_PREPROCESSOR_DEFAULT_NAME,
)

from deas_vla.critic import Critic
from deas_vla.errors import DeasError
from deas_vla.fingerprint import canonical
from deas_vla.policy_config import read_policy_config
from deas_vla.sampler import ValueGuidedSampler

from .configuration_deas import DeasConfig
from .processor_deas import make_deas_pre_post_processors

logger = logging.getLogger(__name__)

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
BASE_DIR = "base"
CRITIC_DIR = "critic"
PREPROCESSOR_FILE = f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json"
POSTPROCESSOR_FILE = f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json"


def resolve(path: str | os.PathLike | None, root: Path | None, what: str, where: str) -> Path:
    """``path`` (absolute, or relative to the guided folder ``root``) as a Path; a DeasError if unset."""
    if not path:
        raise DeasError(f"{where}: {what} is not set (a guided folder names its base policy and critic)")
    p = Path(path).expanduser()
    return p if p.is_absolute() or root is None else root / p


def critic_embedding(critic: Critic) -> str:
    """The critic's embedding fingerprint as canonical JSON (what ``DeasConfig.critic_embedding`` records)."""
    return canonical(critic.config.embedding_fingerprint)


def base_action_dim(cfg: PreTrainedConfig) -> int | None:
    feature = (cfg.output_features or {}).get(ACTION)
    return int(feature.shape[0]) if feature is not None else None


def read_base_config(base_dir: Path, where: str) -> PreTrainedConfig:
    """The base policy's config (read by :func:`deas_vla.policy_config.read_policy_config`), after
    checking its weights and processor files are there."""
    cfg = read_policy_config(
        base_dir,
        f"base_policy_path in {where}",
        role="base policy",
        refuse={"deas": "the base policy is itself a guided (deas) policy; point at its base instead"},
        wrap_parse_errors=False,  # LeRobot's own parse errors are kept as they are
    )
    for name in (WEIGHTS_NAME, PREPROCESSOR_FILE, POSTPROCESSOR_FILE):
        if not (base_dir / name).is_file():
            hint = (
                " (save them with preprocessor.save_pretrained / postprocessor.save_pretrained)"
                if "processor" in name
                else ""
            )
            raise DeasError(f"{base_dir / name}: not found (the base policy named in {where}){hint}")
    return cfg


def load_base(base_dir: Path, device: str, where: str) -> tuple[PreTrainedPolicy, Any, Any]:
    """The base LeRobot policy and its own (pre, post) pipelines, on ``device``."""
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = read_base_config(base_dir, where)
    cfg.device = device
    cfg.pretrained_path = base_dir
    policy = get_policy_class(cfg.type).from_pretrained(str(base_dir), config=cfg)
    steps = json.loads((base_dir / PREPROCESSOR_FILE).read_text()).get("steps", [])
    overrides = (
        {"device_processor": {"device": device}}
        if any(s.get("registry_name") == "device_processor" for s in steps if isinstance(s, dict))
        else {}
    )
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(base_dir), preprocessor_overrides=overrides)
    return policy, pre, post


def load_critic(critic_dir: Path, device: str, where: str) -> Critic:
    if not critic_dir.is_dir():
        raise DeasError(f"{critic_dir}: critic folder not found (critic_path in {where})")
    return Critic.from_pretrained(critic_dir, device=device)


def check_fit(
    config: DeasConfig, base_cfg: PreTrainedConfig, critic: Critic, base_dir: Path, critic_dir: Path
) -> None:
    """Base and critic agree with each other and with what ``deas-vla guided`` recorded."""
    base_file, critic_file = base_dir / CONFIG_NAME, critic_dir / CONFIG_NAME
    a_base, a_critic = base_action_dim(base_cfg), critic.config.action_dim
    if a_base is None:
        raise DeasError(f"{base_file}: the base policy has no {ACTION!r} output feature")
    if a_base != a_critic:
        raise DeasError(
            f"{critic_file}: the critic was trained on action dim {a_critic}, but the base policy "
            f"({base_file}) outputs action dim {a_base}"
        )
    if config.base_policy_type is not None and config.base_policy_type != base_cfg.type:
        raise DeasError(
            f"{base_file}: base policy type {base_cfg.type!r}, but the guided config recorded {config.base_policy_type!r}"
        )
    if config.action_dim is not None and config.action_dim != a_base:
        raise DeasError(
            f"{base_file}: base policy action dim {a_base}, but the guided config recorded {config.action_dim}"
        )
    if config.critic_horizon is not None and config.critic_horizon != critic.config.horizon:
        raise DeasError(
            f"{critic_file}: critic horizon {critic.config.horizon}, but the guided config recorded {config.critic_horizon}"
        )
    if config.critic_embedding is not None and config.critic_embedding != critic_embedding(critic):
        raise DeasError(
            f"{critic_file}: embedding fingerprint {critic_embedding(critic)} differs from the one the guided "
            f"config recorded ({config.critic_embedding}): the critic was replaced"
        )
    check_input_widths(base_cfg, critic, base_file, critic_file)


def _width(feature: Any) -> int:
    n = 1
    for d in feature.shape:
        n *= int(d)
    return n


def check_input_widths(base_cfg: PreTrainedConfig, critic: Critic, base_file: Path, critic_file: Path) -> None:
    """The critic's state keys and embedding column, where they are input features of the base
    policy, have the widths the critic was trained on (the sampler reads them from the same
    observation the base policy gets, flattened per observation)."""
    from deas_vla.conditioning import raw_input_features

    c = critic.config
    inputs = raw_input_features(dict(base_cfg.input_features or {}), base_file.parent)  # (without the advantage label)
    reads = []
    if c.state_dim:
        keys = [k.strip() for k in (c.state_key or "").split(",") if k.strip()]
        reads.append(("state", keys, c.state_dim))
    fp = c.embedding_fingerprint or {}
    if c.embedding_dim and fp.get("source") == "column" and fp.get("key"):
        reads.append(("embedding column", [fp["key"]], c.embedding_dim))
    for what, keys, want in reads:
        if not keys or not all(k in inputs for k in keys):
            continue  # not an input of the base policy: checked on the first observation
        have = sum(_width(inputs[k]) for k in keys)
        if have != want:
            shapes = ", ".join(f"{k} {list(inputs[k].shape)}" for k in keys)
            raise DeasError(
                f"{critic_file}: the critic reads the {what} {','.join(keys)!r} as {want} values per "
                f"observation, but the base policy ({base_file}) takes it as {have} ({shapes}): train the "
                "critic on the base policy's own inputs"
            )


def _check_json(path: Path) -> None:
    """A DeasError naming ``path`` unless it is a readable JSON object (LeRobot's own parser
    reports a file cut short as a bare JSONDecodeError that names no file)."""
    if not path.is_file():
        raise DeasError(f"{path}: not found (a guided folder is written by `deas-vla guided`)")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DeasError(
            f"{path}: not readable JSON ({exc}); write the guided folder again with `deas-vla guided`"
        ) from exc
    if not isinstance(data, dict):
        raise DeasError(f"{path}: expected a JSON object, found {type(data).__name__}")


class DeasPolicy(PreTrainedPolicy):
    """A LeRobot base policy whose chunks a DEAS critic picks; LeRobot's type ``"deas"``.

    ``DeasPolicy(config)`` loads the base policy and critic named by ``config`` (relative paths
    against ``config.pretrained_path``); or pass them built: ``DeasPolicy(config, base_policy=...,
    base_preprocessor=..., base_postprocessor=..., critic=...)``. The base policy and critic are
    submodules (``.base``, ``.critic``), so ``.to(device)`` and ``.eval()`` reach them; load it on
    the device it runs on (``--policy.device``), since the base pipelines move data there.
    """

    config_class = DeasConfig
    name = "deas"

    def __init__(
        self,
        config: DeasConfig,
        base_policy: PreTrainedPolicy | None = None,
        critic: Critic | None = None,
        base_preprocessor: Any = None,
        base_postprocessor: Any = None,
        root: str | os.PathLike | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(config)
        kwargs.pop("dataset_stats", None)  # make_policy passes these for dataset-built policies
        kwargs.pop("dataset_meta", None)
        if kwargs:
            raise TypeError(f"DeasPolicy got unexpected keyword arguments {sorted(kwargs)}")
        root_dir = (
            Path(root)
            if root is not None
            else (Path(config.pretrained_path) if config.pretrained_path else None)
        )
        where = str(root_dir / CONFIG_NAME) if root_dir is not None else "the deas policy config"
        device = str(config.device or "cpu")
        self.base_dir = (
            resolve(config.base_policy_path, root_dir, "base_policy_path", where)
            if base_policy is None
            else None
        )
        self.critic_dir = (
            resolve(config.critic_path, root_dir, "critic_path", where) if critic is None else None
        )
        if base_policy is None:
            base_policy, base_preprocessor, base_postprocessor = load_base(self.base_dir, device, where)
        elif base_preprocessor is None or base_postprocessor is None:
            raise DeasError(
                "DeasPolicy(base_policy=...) needs base_preprocessor= and base_postprocessor= too"
            )
        if critic is None:
            critic = load_critic(self.critic_dir, device, where)
        check_fit(
            config,
            base_policy.config,
            critic,
            self.base_dir or Path("<base policy>"),
            self.critic_dir or Path("<critic>"),
        )
        if not config.input_features:
            config.input_features = dict(base_policy.config.input_features)
        if not config.output_features:
            config.output_features = dict(base_policy.config.output_features)
        self.base = base_policy
        self.critic = critic
        self.base_preprocessor, self.base_postprocessor = base_preprocessor, base_postprocessor
        critic_file = (self.critic_dir / CONFIG_NAME) if self.critic_dir else "critic"
        try:
            self.sampler = ValueGuidedSampler(
                base_policy,
                critic,
                n=config.n,
                selection=config.selection,
                temperature=config.temperature,
                execute_steps=config.execute_steps,
                generator=config.seed,
                preprocessor=base_preprocessor,
                postprocessor=base_postprocessor,
            )
        except DeasError as exc:
            raise DeasError(
                f"{critic_file}: does not fit the base policy ({self.base_dir or 'given'}): {exc}"
            ) from exc

    # ---- persistence --------------------------------------------------------------------------
    @classmethod
    def from_pretrained(
        cls,
        pretrained_name_or_path: str | Path,
        *,
        config: DeasConfig | None = None,
        force_download: bool = False,
        resume_download: bool | None = None,
        proxies: dict | None = None,
        token: str | bool | None = None,
        cache_dir: str | Path | None = None,
        local_files_only: bool = False,
        revision: str | None = None,
        strict: bool = False,
        **kwargs: Any,
    ) -> DeasPolicy:
        """Load a guided folder (or a hub repo holding one): its config, base policy and critic."""
        del strict, resume_download
        root = Path(str(pretrained_name_or_path)).expanduser()
        if not root.is_dir() and os.path.lexists(root):  # a local path, never a hub id to retry for
            try:
                root.stat()
                why = "is a file, not a guided folder"
            except OSError as exc:
                why = f"cannot be followed ({exc.strerror})"
            raise DeasError(f"{root}: {why} (a guided folder is written by `deas-vla guided`)")
        if not root.is_dir():
            from huggingface_hub import snapshot_download

            root = Path(
                snapshot_download(
                    str(pretrained_name_or_path),
                    revision=revision,
                    cache_dir=cache_dir,
                    force_download=force_download,
                    proxies=proxies,
                    token=token,
                    local_files_only=local_files_only,
                )
            )
        if config is None:
            _check_json(root / CONFIG_NAME)
            config = PreTrainedConfig.from_pretrained(root)
        if not isinstance(config, DeasConfig):
            raise DeasError(
                f"{root / CONFIG_NAME}: policy type {config.type!r} is not a guided policy (type 'deas'); "
                f"load it with its own class, or wrap it with `deas-vla guided`"
            )
        policy = cls(config, root=root, **kwargs)
        policy.to(config.device)
        policy.eval()
        return policy

    def _save_pretrained(
        self, save_directory: Path, state_dict: dict[str, torch.Tensor] | None = None
    ) -> None:
        """Write a self-contained guided folder: ``config.json``, this policy's processor files,
        ``base/`` (policy + its processors) and ``critic/``; the config then names them relatively."""
        del state_dict
        save_directory = Path(save_directory)
        self.base.save_pretrained(save_directory / BASE_DIR)
        self.base_preprocessor.save_pretrained(save_directory / BASE_DIR)
        self.base_postprocessor.save_pretrained(save_directory / BASE_DIR)
        self.critic.save_pretrained(save_directory / CRITIC_DIR)
        config = self.config
        saved = dict(
            base_policy_path=config.base_policy_path,
            critic_path=config.critic_path,
            pretrained_path=config.pretrained_path,
        )
        try:
            config.base_policy_path, config.critic_path, config.pretrained_path = BASE_DIR, CRITIC_DIR, None
            config.base_policy_type = self.base.config.type
            config.action_dim = base_action_dim(self.base.config)
            config.critic_horizon = self.critic.config.horizon
            config.critic_embedding = critic_embedding(self.critic)
            config._save_pretrained(save_directory)
        finally:
            for k, v in saved.items():
                setattr(config, k, v)
        pre, post = make_deas_pre_post_processors(config)
        pre.save_pretrained(save_directory)
        post.save_pretrained(save_directory)

    # ---- LeRobot policy interface -------------------------------------------------------------
    def reset(self) -> None:
        """Episode start: drop queued actions and the base policy's observation history."""
        self.sampler.reset()

    @torch.no_grad()
    def select_action(self, batch: dict[str, torch.Tensor], **kwargs: Any) -> torch.Tensor:
        """The next action ``(B, A)`` for a raw observation batch, in the environment's action scale."""
        if kwargs.get("noise") is not None:
            raise DeasError(
                "DeasPolicy draws each candidate's noise itself; select_action(noise=...) is not supported"
            )
        return self.sampler.select_action(batch)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, torch.Tensor], **kwargs: Any) -> torch.Tensor:
        """A fresh decision: the chosen chunks ``(B, H, A)`` (first H steps), unnormalised."""
        if kwargs.get("noise") is not None:
            raise DeasError("DeasPolicy draws each candidate's noise itself; noise= is not supported")
        return self.sampler.sample(batch).chunk

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict | None]:
        raise DeasError(
            "a deas policy is inference-only: train the base policy with lerobot-train and the critic with "
            "`deas-vla train-critic`, then combine them with `deas-vla guided`"
        )

    def get_optim_params(self) -> dict:
        return self.forward({})  # type: ignore[return-value]  # refuses with the message above
