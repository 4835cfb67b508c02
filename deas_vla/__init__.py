"""deas-vla: DEAS value-guided sampling for chunk-predicting robot policies.

Data flows rollouts -> chunk index -> embeddings -> critic training -> checkpoint -> sampler:
``deas_vla.data`` (readers, rewards, chunks), ``deas_vla.embeddings``, ``deas_vla.train``,
``deas_vla.critic`` / ``deas_vla.checkpoint``, ``deas_vla.sampler`` and ``deas_vla.adapters``.
Importing this package loads torch only; lerobot, robosuite and transformers are imported
lazily by the modules that need them.
"""

from deas_vla.critic import Critic, CriticConfig
from deas_vla.errors import DeasError
from deas_vla.hlgauss import HLGauss

__all__ = ["Critic", "CriticConfig", "DeasError", "HLGauss", "ValueGuidedSampler"]
__version__ = "0.1.0"


def __getattr__(name: str):  # lazy: the sampler pulls in the adapters registry
    if name == "ValueGuidedSampler":
        from deas_vla.sampler import ValueGuidedSampler

        return ValueGuidedSampler
    raise AttributeError(f"module 'deas_vla' has no attribute {name!r}")
