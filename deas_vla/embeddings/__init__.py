"""Frozen embeddings for the critic: encoders, and the on-disk cache ``deas-vla embed`` writes.

``encoder_from_spec("state:observation.environment_state", dataset=...)``,
``encoder_from_spec("HuggingFaceTB/SmolVLM-256M-Instruct", dataset=...)`` or a model folder,
``encoder_from_spec("policy:<checkpoint>")``, ``encoder_from_spec("efficientnet-lite0", dataset=...)``
(frozen ImageNet features); ``write_embedding_cache(dataset, encoder, output)``
and ``load_embedding_cache(cache_dir, rollouts) -> (embeddings (T, D), fingerprint)``.
Importing this package loads neither transformers nor lerobot.
"""

from deas_vla.embeddings.base import Encoder
from deas_vla.embeddings.cache import load_embedding_cache, write_embedding_cache
from deas_vla.embeddings.factory import encoder_from_fingerprint, encoder_from_spec
from deas_vla.fingerprint import fingerprint_mismatch

__all__ = [
    "Encoder",
    "encoder_from_fingerprint",
    "encoder_from_spec",
    "fingerprint_mismatch",
    "load_embedding_cache",
    "write_embedding_cache",
]
