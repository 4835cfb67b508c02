"""Policy adapters for :class:`deas_vla.sampler.ValueGuidedSampler`, one module per policy family.

``deas_vla.adapters.lerobot`` (LeRobot ``PreTrainedPolicy``: Diffusion, ACT, SmolVLA, pi0/pi05, any
other), ``deas_vla.adapters.gr00t`` (Isaac-GR00T-style ``get_action`` policies and clients) and
``deas_vla.adapters.callable`` (``f(obs, n) -> (N, H, A)``) build on ``deas_vla.adapters.base``
(the :class:`PolicyAdapter` protocol and shared helpers); ``deas_vla.adapters.factory`` sits on top
and picks one (:func:`as_adapter`). Family modules import their heavy libraries lazily; importing
this package loads torch only.
"""

from deas_vla.adapters.base import PolicyAdapter
from deas_vla.adapters.factory import as_adapter

__all__ = ["PolicyAdapter", "as_adapter"]
