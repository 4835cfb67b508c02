"""The policy of ``--policy`` in the recipe's vocabulary: loaded (:func:`load_policy`), given its
view and adapter (:func:`robocasa_adapter`, a ``lerobot:`` policy's layout from its data's
``meta/modality.json``), and built once per process where the episodes run (:func:`cached_adapter`,
the critics, the collection's :class:`SpecRunner`)."""

from __future__ import annotations

import importlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deas_vla.errors import DeasError
from deas_vla.recipes.robocasa.views import ACTION_PARTS, ENV_VIEW, _adapter_class, groot_view, lerobot_view


# ---- policies from the command line ---------------------------------------------------------------------
@dataclass
class LoadedPolicy:
    """A policy for the sampler plus the adapter options it needs.

    ``kind``: ``lerobot`` (a ``lerobot:`` checkpoint, ``path`` its folder), ``gr00t`` (a factory's
    GR00T-style policy) or ``callable`` (a factory's ``f(obs, n)``).
    """

    policy: Any
    adapter_kwargs: dict[str, Any] = field(default_factory=dict)
    groot_actions: bool = False
    kind: str = "callable"
    path: str | None = None


def _load_lerobot(path: str) -> tuple[Any, dict[str, Any]]:
    """A LeRobot checkpoint folder's policy and its saved pre/post processors."""
    from deas_vla.errors import require

    cfg_path = Path(path) / "config.json"
    if not cfg_path.is_file():
        raise DeasError(
            f"--policy lerobot:{path}: {cfg_path} not found (a LeRobot checkpoint folder is expected)"
        )
    factory = require("lerobot.policies.factory", "lerobot", "loading a LeRobot policy")
    kind = json.loads(cfg_path.read_text()).get("type")
    if not kind:
        raise DeasError(f"{cfg_path} has no 'type' (which LeRobot policy it is)")
    policy = factory.get_policy_class(kind).from_pretrained(path).eval()
    pre, post = factory.make_pre_post_processors(policy.config, pretrained_path=path)
    return policy, {"preprocessor": pre, "postprocessor": post}


def load_policy(spec: str) -> LoadedPolicy:
    """``lerobot:<checkpoint folder>`` (any LeRobot policy, with the processors saved beside it) or
    ``<module>:<function>`` (a factory returning a policy the sampler takes, e.g. a GR00T policy)."""
    if spec.startswith("lerobot:"):
        path = spec[len("lerobot:") :]
        policy, kwargs = _load_lerobot(path)
        return LoadedPolicy(policy, kwargs, kind="lerobot", path=path)
    if ":" not in spec:
        raise DeasError(f"--policy {spec!r}: expected lerobot:<checkpoint> or <module>:<function>")
    module, attr = spec.rsplit(":", 1)
    try:
        fn = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise DeasError(f"--policy {spec!r}: cannot import {attr} from {module} ({exc})") from exc
    policy = fn()
    from deas_vla.adapters.gr00t import is_gr00t_policy

    groot = is_gr00t_policy(policy)
    return LoadedPolicy(policy, {}, groot_actions=groot, kind="gr00t" if groot else "callable")


def find_modality(loaded: LoadedPolicy, given: str | None) -> tuple[dict[str, Any], str]:
    """The ``meta/modality.json`` of a ``lerobot:`` policy's training data: ``given`` (a file or a
    dataset folder), else beside the checkpoint, else under the dataset root its
    ``train_config.json`` names; refused when there is none."""
    candidates: list[Path] = []
    if given:
        p = Path(given)
        candidates = [p] if p.suffix == ".json" else [p / "meta" / "modality.json", p / "modality.json"]
    else:
        ckpt = Path(loaded.path or ".")
        candidates = [ckpt / "modality.json", ckpt / "meta" / "modality.json"]
        train = ckpt / "train_config.json"
        if train.is_file():
            try:
                root = (json.loads(train.read_text()).get("dataset") or {}).get("root")
            except (ValueError, AttributeError):
                root = None
            if root:
                candidates.append(Path(root) / "meta" / "modality.json")
    for c in candidates:
        if c.is_file():
            try:
                return json.loads(c.read_text()), str(c)
            except ValueError as exc:
                raise DeasError(f"--modality {c}: not JSON ({exc})") from exc
    if given:
        raise DeasError(
            f"--modality {given}: no modality.json there (looked at {[str(c) for c in candidates]})"
        )
    raise DeasError(
        f"--policy lerobot:{loaded.path}: no modality.json says the layout of the data it was trained on "
        "(observation.state columns, image keys, action column order); pass --modality "
        "<dataset>/meta/modality.json"
    )


def _min_max(stats: Any) -> tuple[list[float], list[float]] | None:
    """``stats["action"]``'s ``min`` / ``max`` as flat lists (tensors, arrays or lists), or ``None``."""
    entry = stats.get("action") if isinstance(stats, dict) else None
    if not isinstance(entry, dict) or "min" not in entry or "max" not in entry:
        return None

    def flat(value: Any) -> list[float]:
        return np.asarray(value.tolist() if hasattr(value, "tolist") else value, dtype=float).reshape(-1).tolist()

    return flat(entry["min"]), flat(entry["max"])


def data_action_range(modality_file: str, postprocessor: Any = None) -> Any:
    """The per-dim min / max of the actions a ``lerobot:`` policy was trained on: from its saved
    postprocessor's statistics (what its outputs are unnormalised with), else from the
    ``stats.json`` beside the dataset's ``modality.json`` (RoboCasa's converter writes
    ``meta/stats.json``); ``None`` when neither has them."""
    for step in getattr(postprocessor, "steps", None) or ():
        found = _min_max(getattr(step, "stats", None))
        if found:
            return (*found, f"{type(step).__name__} statistics of the policy's saved postprocessor")
    path = Path(modality_file).parent / "stats.json"
    if not path.is_file():
        return None
    try:
        stats = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DeasError(f"{path}: not readable JSON ({exc})") from exc
    found = _min_max(stats)
    if found is None:
        raise DeasError(f"{path}: has no action min / max (expected {{\"action\": {{\"min\": [...], \"max\": [...]}}}})")
    return (*found, str(path))


def robocasa_adapter(loaded: LoadedPolicy, modality: str | None = None) -> Any:
    """``loaded`` in the recipe's vocabulary (:mod:`deas_vla.recipes.robocasa.cli`'s docstring): its
    view and its adapter, with GR00T's action parts requested in :data:`ACTION_PARTS` order."""
    from deas_vla.adapters.factory import as_adapter

    if loaded.kind == "lerobot":
        mod, where = find_modality(loaded, modality)
        view = lerobot_view(mod, where, data_action_range(where, loaded.adapter_kwargs.get("postprocessor")))
        inner = as_adapter(loaded.policy, **loaded.adapter_kwargs)
    elif loaded.kind == "gr00t":
        if modality:
            raise DeasError(
                "--modality is for lerobot: policies; a GR00T policy's layout is its modality config"
            )
        view = groot_view(loaded.policy)
        kwargs = {"action_keys": [f"action.{n}" for n, _ in ACTION_PARTS], **loaded.adapter_kwargs}
        inner = as_adapter(loaded.policy, **kwargs)
    else:
        if modality:
            raise DeasError(
                "--modality is for lerobot: policies; a <module>:<function> callable emits env actions"
            )
        view = ENV_VIEW
        inner = as_adapter(loaded.policy, **loaded.adapter_kwargs)
    return _adapter_class()(inner, view)


class AdapterChunkPolicy:
    """A policy as ``f(obs, n) -> (n, H, A)`` through its adapter, reseeded per episode: a
    :class:`LoadedPolicy` (its own actions) or an adapter (a :class:`RoboCasaPolicyAdapter`: env actions)."""

    def __init__(self, loaded: Any) -> None:
        import torch

        from deas_vla.adapters.base import PolicyAdapter
        from deas_vla.adapters.factory import as_adapter

        if isinstance(loaded, PolicyAdapter):
            self.adapter = loaded
        else:
            self.adapter = as_adapter(loaded.policy, **loaded.adapter_kwargs)
        self.generator = torch.Generator().manual_seed(0)

    def reseed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))
        self.adapter.reset()

    def __call__(self, obs: dict[str, Any], n: int = 1, generator: Any = None) -> np.ndarray:
        from deas_vla.recipes.robosuite_env import as_policy_batch

        return self.adapter.sample_chunks(as_policy_batch(obs), n, generator or self.generator)[0].numpy()


# ---- building the policy, critics and runners where the episodes run --------------------------------
_CACHE: dict[tuple, Any] = {}


def cached_adapter(spec: str, modality: str | None) -> Any:
    """:func:`robocasa_adapter` of ``spec``, loaded once per process (a GR00T checkpoint is big)."""
    key = ("policy", spec, modality)
    if key not in _CACHE:
        _CACHE[key] = robocasa_adapter(load_policy(spec), modality)
    return _CACHE[key]


def _critic(path: str) -> Any:
    from deas_vla import Critic

    key = ("critic", str(Path(path).resolve()))
    if key not in _CACHE:
        _CACHE[key] = Critic.from_pretrained(path)
    return _CACHE[key]


class SpecRunner:
    """The collection policy as an episode runner (``reset(seed)``, ``runner(obs) -> (K, A)``) that
    pickles as its command-line spec and loads the policy where it runs (a Ray worker)."""

    def __init__(
        self, spec: str, modality: str | None, execute_steps: int | None, adapter: Any = None
    ) -> None:
        self.spec, self.modality, self.execute_steps = spec, modality, execute_steps
        self._runner = self._make(adapter) if adapter is not None else None

    def _make(self, adapter: Any) -> Any:
        from deas_vla.recipes.rollouts import ChunkPolicyRunner

        return ChunkPolicyRunner(AdapterChunkPolicy(adapter), execute_steps=self.execute_steps)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_runner": None}

    def _get(self) -> Any:
        if self._runner is None:
            self._runner = self._make(cached_adapter(self.spec, self.modality))
        return self._runner

    def reset(self, seed: int) -> None:
        self._get().reset(seed)

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        return self._get()(obs)
