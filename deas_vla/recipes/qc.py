"""The QC baseline's own part: the actor's chunk table (Q-chunking, Li et al. 2025, as the DEAS
paper's VLA comparison uses it).

QC trains the same critic as DEAS with ``deas-vla train-critic --bootstrap policy-max``: the Bellman
target bootstraps from the best of the policy's own chunks at ``s_{t+H}`` instead of from V
(:mod:`deas_vla.objective` has the update). Those chunks are sampled once, before training: the
policy being improved samples ``K`` chunks at every frame a training chunk starts at or bootstraps
from (:func:`policy_chunk_table`; batched where the policy can, e.g. a LeRobot diffusion policy;
frame by frame otherwise), and :func:`write_policy_chunks` saves them as the
:class:`deas_vla.train.PolicyChunks` file that ``--policy-chunks`` reads (reused by a rerun with
the same settings). The chunks stand in for QC's actor samples; the actor itself is frozen (the
paper's QC on a VLA: "relies on predicted action sequences from VLA for the critic update").
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from deas_vla.errors import DeasError
from deas_vla.train import PolicyChunks, TrainConfig, frames_digest, prepare_data

#: the chunk table's file name in a QC critic's folder
CHUNKS_FILE = "policy_chunks.safetensors"

#: ``sample(obs, k) -> (B, k, H, A)`` for observations ``{key: (B, D)}``
ChunkSampler = Callable[[dict[str, np.ndarray], int], np.ndarray]


def sampler_for(policy: Any, batch_size: int = 512, seed: int = 0) -> ChunkSampler:
    """A :data:`ChunkSampler` for a recipe chunk policy: its ``sample_batch(obs, k)`` in batches of
    ``batch_size`` observations when it has one, else ``policy(obs_i, k)`` frame by frame (after
    ``policy.reseed(seed)`` when it has that)."""
    generator = torch.Generator().manual_seed(seed)
    if callable(getattr(policy, "reseed", None)):
        policy.reseed(seed)

    def sample(obs: dict[str, np.ndarray], k: int) -> np.ndarray:
        rows = len(next(iter(obs.values())))
        if callable(getattr(policy, "sample_batch", None)):
            parts = [
                policy.sample_batch({key: v[i : i + batch_size] for key, v in obs.items()}, k, generator)
                for i in range(0, rows, batch_size)
            ]
        else:
            parts = [np.asarray(policy({key: v[i] for key, v in obs.items()}, k))[None] for i in range(rows)]
        return np.concatenate(parts).astype(np.float32)

    return sample


def policy_chunk_table(
    sample: ChunkSampler,
    observations: dict[str, np.ndarray],
    frames: np.ndarray,
    k: int,
    horizon: int,
    block: int = 512,
    progress: bool = True,
) -> np.ndarray:
    """``(len(frames), k, horizon, A)`` policy chunks at the given frames (the first ``horizon``
    steps of each sampled chunk), sampled in blocks of frames."""
    from tqdm.auto import tqdm

    out = []
    bar = tqdm(total=len(frames), desc=f"QC: {k} policy chunks per frame", disable=not progress, leave=False)
    for i in range(0, len(frames), block):
        rows = frames[i : i + block]
        chunks = np.asarray(sample({key: v[rows] for key, v in observations.items()}, k))
        if chunks.ndim != 4 or chunks.shape[:2] != (len(rows), k):
            raise DeasError(f"the QC chunk sampler must return ({len(rows)}, {k}, H, A), got {chunks.shape}")
        if chunks.shape[2] < horizon:
            raise DeasError(
                f"the policy's chunks have {chunks.shape[2]} steps, the critic needs H = {horizon}"
            )
        out.append(chunks[:, :, :horizon])
        bar.update(len(rows))
    bar.close()
    return np.concatenate(out).astype(np.float32)


def write_policy_chunks(
    cfg: TrainConfig, sample: ChunkSampler, samples: int, path: str | Path, policy_name: str = "policy"
) -> Path:
    """The :class:`~deas_vla.train.PolicyChunks` table of ``samples`` chunks from ``sample`` at every
    frame a training chunk of ``cfg`` (its dataset, split, horizon) starts at or bootstraps from,
    written to ``path``; a table already there made with the same settings is reused. Returns ``path``."""
    if samples < 1:
        raise DeasError(f"QC needs >= 1 policy chunk per state, got {samples}")
    cfg.validate()
    path = Path(path)
    rollouts = cfg.load()
    data = prepare_data(cfg, rollouts)
    frames = np.unique(np.concatenate([data.train.rows.numpy(), data.train.next_rows.numpy()]))
    info = {
        "policy": policy_name,
        "samples": samples,
        "frames": len(frames),
        "horizon": cfg.horizon,
        "seed": cfg.seed,
        "dataset": frames_digest(data),
    }
    if path.is_file():
        try:
            old = PolicyChunks.load(path)
        except DeasError:
            old = None
        if old is not None and {k: old.info.get(k) for k in info} == info:
            if np.array_equal(old.frames.numpy(), frames):
                return path
    observations = {cfg.state_key: rollouts.state}
    if cfg.embedding_key:
        observations[cfg.embedding_key] = rollouts.embedding
    table = policy_chunk_table(sample, observations, frames, samples, cfg.horizon, progress=cfg.progress)
    path.parent.mkdir(parents=True, exist_ok=True)
    PolicyChunks(torch.from_numpy(frames.astype(np.int64)), torch.from_numpy(table), info).save(path)
    return path
