"""Pick the adapter for a policy: :func:`as_adapter`.

The factory sits above the adapter families (``deas_vla.adapters.lerobot``, ``.gr00t``,
``.callable``), which sit above :mod:`deas_vla.adapters.base`; nothing below imports it back, as
LeRobot keeps ``policies/factory.py`` apart from ``policies/pretrained.py``. It never imports
lerobot or Isaac-GR00T to decide (the family modules load them lazily too), so this module
imports torch only.
"""

from __future__ import annotations

import sys
from typing import Any

from deas_vla.adapters.base import PolicyAdapter
from deas_vla.adapters.callable import CallableAdapter
from deas_vla.adapters.gr00t import is_gr00t_policy, make_gr00t_adapter
from deas_vla.adapters.lerobot import make_lerobot_adapter
from deas_vla.errors import DeasError


def _is_lerobot_policy(policy: Any) -> bool:
    """``isinstance(policy, PreTrainedPolicy)`` without importing lerobot when it is not loaded."""
    pretrained = sys.modules.get("lerobot.policies.pretrained")
    if pretrained is not None and isinstance(policy, pretrained.PreTrainedPolicy):
        return True
    return any(
        cls.__name__ == "PreTrainedPolicy" and cls.__module__.startswith("lerobot.")
        for cls in type(policy).__mro__
    )


def as_adapter(policy: Any, **kwargs: Any) -> PolicyAdapter:
    """Wrap ``policy`` in the adapter of its family; an adapter instance is returned as is.

    ``policy`` is a LeRobot ``PreTrainedPolicy``, a GR00T-style policy (``get_action(obs) ->
    {"action.<part>": ...}``), a callable ``f(obs, n) -> (N, H, A)`` (a ``torch.nn.Module`` whose
    ``forward(obs, n)`` does that included) or a :class:`PolicyAdapter`. ``kwargs`` go to the
    adapter: LeRobot takes ``preprocessor=``, ``postprocessor=`` (and ``pretrained_path=``);
    GR00T-style takes ``action_keys=``, ``state_keys=``; a callable takes ``action_dim=``,
    ``chunk_size=``.
    """
    if isinstance(policy, PolicyAdapter):
        if kwargs:
            raise DeasError(
                f"{policy.name} is already an adapter; adapter options {sorted(kwargs)} cannot be applied"
            )
        return policy
    if _is_lerobot_policy(policy):
        return make_lerobot_adapter(policy, **kwargs)
    if is_gr00t_policy(policy):
        return make_gr00t_adapter(policy, **kwargs)
    if callable(policy):
        return CallableAdapter(policy, **kwargs)
    raise DeasError(
        f"cannot wrap a {type(policy).__module__}.{type(policy).__name__}: expected a LeRobot PreTrainedPolicy, "
        "a GR00T-style policy with get_action(obs), a callable f(obs, n) -> (N, H, A) or a PolicyAdapter"
    )
