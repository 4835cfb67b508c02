"""``deas-vla train-critic``: rollouts -> labelled chunks -> DEAS updates -> checkpoints -> a critic.

The config (:class:`TrainConfig`), the data preparation (:func:`prepare_data`) and the loop
(:func:`train_critic`); the update itself is :class:`deas_vla.objective.Learner`, the held-out
diagnostics are :mod:`deas_vla.diagnostics`. ``--bootstrap`` picks the Bellman target: DEAS's
``V(s_{t+H})`` (``value``, the default) or the QC baseline's best of the actor's chunks at
``s_{t+H}`` (``policy-max``), read from a chunk table (``--policy-chunks``, a
:class:`PolicyChunks` file; :mod:`deas_vla.recipes.qc` writes one from a policy).

Runs through Hugging Face accelerate (``accelerate launch -m deas_vla.cli train-critic ...`` for
several GPUs; a plain call runs on one device or the CPU). Resumable: ``--resume`` restores weights,
target network, optimiser, step and sampler RNG from the newest complete checkpoint (falling back
past a damaged one), so a run that is killed and resumed ends with the same weights as one never
stopped. Guarded: a run that diverges stops at once with an error naming the step and keeps the
last finite checkpoint; a second run on the same ``--output`` is refused while the first holds it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from deas_vla.checkpoint import (
    RunFolder,
    atomic_save_safetensors,
    atomic_write_json,
    load_checkpoint,
    optimizer_from_tensors,
    optimizer_to_tensors,
)
from deas_vla.config import Command, option, to_dict
from deas_vla.critic import Critic, CriticConfig
from deas_vla.data.chunks import ChunkIndex
from deas_vla.data.episodes import Rollouts
from deas_vla.data.options import DatasetOptions
from deas_vla.data.rewards import REWARD_MODES, TERMINAL_RULES, Labels, label_rewards
from deas_vla.diagnostics import flat_scalars, heldout_diagnostics, plot_diagnostics, summary_line
from deas_vla.errors import DeasError
from deas_vla.fingerprint import array_digest
from deas_vla.objective import BOOTSTRAPS, Learner
from deas_vla.scalars import ScalarLog
from deas_vla.support import SUPPORT_TYPES, data_centric_support, return_factor, universal_support

# |values| the HL-Gauss support may reach: bin widths, sigma and erf arguments stay in float32 range
_SUPPORT_LIMIT = 1e30
# the largest --seed: the sampler's torch generator is seeded with seed * 1000 + process, < 2^64
_MAX_SEED = (2**64 - 1) // 1000 - 1


@dataclass
class TrainConfig(DatasetOptions):
    """Every knob of ``deas-vla train-critic``; defaults follow the paper's VLA (RoboCasa) runs."""

    embeddings: str | None = option(None, help="embedding cache folder written by `deas-vla embed`")
    output: str = option("runs/critic", help="output folder (critic, checkpoints, logs)")
    reward: str = option("auto", help="reward rule", choices=REWARD_MODES)
    terminal: str = option(
        "success", help="which episode ends are terminal (no bootstrap)", choices=TERMINAL_RULES
    )
    stage_key: str | None = option(None, help="per-frame completed-stage count, for --reward stage")
    num_stages: int | None = option(None, help="number of stages, for --reward stage")
    horizon: int = option(16, help="action chunk length H")
    gamma1: float = option(0.9, help="discount inside a chunk")
    gamma2: float = option(0.99, help="per-step discount between chunks (applied as gamma2^H)")
    expectile: float = option(0.7, help="IQL expectile tau for V")
    steps: int = option(30000, help="gradient steps")
    batch_size: int = option(64, help="batch size per process")
    lr: float = option(3e-4, help="Adam learning rate")
    weight_decay: float = option(0.0, help="AdamW weight decay")
    q_hidden: tuple[int, ...] = option((512, 512, 512, 512), help="Q MLP widths, comma-separated")
    v_hidden: tuple[int, ...] = option((256, 256, 256, 256), help="V MLP widths, comma-separated")
    num_q: int = option(2, help="Q ensemble size")
    num_bins: int = option(101, help="HL-Gauss bins")
    sigma_ratio: float = option(0.75, help="HL-Gauss sigma / bin width")
    support: str = option("universal", help="HL-Gauss support type", choices=SUPPORT_TYPES)
    v_min: float | None = option(None, help="explicit support minimum (overrides --support)")
    v_max: float | None = option(None, help="explicit support maximum (overrides --support)")
    target_update: float = option(0.005, help="Polyak rate of the target Q")
    bootstrap: str = option(
        "value",
        help="Bellman target: value = DEAS's V(s_{t+H}); policy-max = QC's best of the actor's chunks at "
        "s_{t+H} (needs --policy-chunks)",
        choices=BOOTSTRAPS,
    )
    policy_chunks: str | None = option(
        None, help="the actor's chunk table for --bootstrap policy-max (a policy_chunks.safetensors file)"
    )
    val_fraction: float = option(0.1, help="fraction of episodes held out for diagnostics")
    seed: int = option(0, help="random seed")
    save_every: int = option(1000, help="checkpoint every N steps")
    eval_every: int = option(1000, help="held-out diagnostics every N steps")
    log_every: int = option(50, help="scalars every N steps")
    resume: bool = option(False, help="continue from the newest checkpoint in --output")
    progress: bool = option(True, help="show a progress bar")

    def validate(self, require_dataset: bool = True) -> None:
        """Refuse any out-of-range or non-finite setting with the flag's name."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise DeasError(f"--{f.name.replace('_', '-')} must be a finite number, got {value}")
        checks = [
            ("--horizon", self.horizon >= 1, "must be >= 1"),
            ("--gamma1", 0 < self.gamma1 <= 1, "must be in (0, 1]"),
            ("--gamma2", 0 < self.gamma2 <= 1, "must be in (0, 1]"),
            ("--expectile", 0 < self.expectile < 1, "must be in (0, 1)"),
            ("--steps", self.steps >= 1, "must be >= 1"),
            ("--batch-size", self.batch_size >= 1, "must be >= 1"),
            ("--lr", 0 < self.lr <= 1, "must be in (0, 1]"),
            ("--weight-decay", 0 <= self.weight_decay <= 1, "must be in [0, 1]"),
            ("--num-q", self.num_q >= 1, "must be >= 1"),
            ("--num-bins", self.num_bins >= 2, "must be >= 2"),
            ("--sigma-ratio", 0 < self.sigma_ratio <= self.num_bins, "must be in (0, num_bins]"),
            ("--target-update", 0 < self.target_update <= 1, "must be in (0, 1]"),
            ("--val-fraction", 0 <= self.val_fraction < 1, "must be in [0, 1)"),
            ("--seed", 0 <= self.seed <= _MAX_SEED, f"must be in [0, {_MAX_SEED}]"),
            ("--save-every", self.save_every >= 1, "must be >= 1"),
            ("--eval-every", self.eval_every >= 1, "must be >= 1"),
            ("--log-every", self.log_every >= 1, "must be >= 1"),
            ("--q-hidden", len(self.q_hidden) >= 1 and min(self.q_hidden) >= 1, "needs positive widths"),
            ("--v-hidden", len(self.v_hidden) >= 1 and min(self.v_hidden) >= 1, "needs positive widths"),
        ]
        for flag, ok, why in checks:
            if not ok:
                raise DeasError(f"{flag} {why}, got {getattr(self, flag[2:].replace('-', '_'))}")
        if self.reward not in REWARD_MODES:
            raise DeasError(f"--reward must be one of {list(REWARD_MODES)}, got {self.reward!r}")
        if self.bootstrap not in BOOTSTRAPS:
            raise DeasError(f"--bootstrap must be one of {list(BOOTSTRAPS)}, got {self.bootstrap!r}")
        if self.bootstrap == "policy-max" and not self.policy_chunks:
            raise DeasError("--bootstrap policy-max needs --policy-chunks (the actor's chunk table)")
        if self.bootstrap != "policy-max" and self.policy_chunks:
            raise DeasError(f"--policy-chunks is read by --bootstrap policy-max only, not {self.bootstrap!r}")
        if self.support not in SUPPORT_TYPES:
            raise DeasError(f"--support must be one of {list(SUPPORT_TYPES)}, got {self.support!r}")
        if (self.v_min is None) != (self.v_max is None):
            raise DeasError("--v-min and --v-max go together")
        if self.v_min is not None:
            if not self.v_min < self.v_max:
                raise DeasError(f"--v-min must be < --v-max, got {self.v_min} and {self.v_max}")
            if max(abs(self.v_min), abs(self.v_max)) > _SUPPORT_LIMIT:
                raise DeasError(
                    f"--v-min/--v-max must lie within +-{_SUPPORT_LIMIT:g} (float32 HL-Gauss arithmetic), "
                    f"got {self.v_min} and {self.v_max}"
                )
        if require_dataset and not self.dataset:
            raise DeasError("--dataset is required")

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)


CONFIG_FILE = "train_config.json"
# Fields that may differ between a run and its resumption (a moved run folder is fine too; a moved
# chunk table is compared by its content digest instead of its path).
_RESUMABLE_CHANGES = {
    "steps",
    "resume",
    "progress",
    "save_every",
    "eval_every",
    "log_every",
    "output",
    "policy_chunks",
}
# Fields holding paths: compared resolved, so `./data` and `data/` are the same dataset.
_PATH_FIELDS = ("dataset", "embeddings")


# ---- data preparation -------------------------------------------------------------------------
@dataclass
class PreparedData:
    """Everything training needs, as tensors, plus what the diagnostics need."""

    train: ChunkIndex
    val: ChunkIndex | None
    val_episodes: np.ndarray
    val_note: str | None
    labels: Labels
    episode_starts: np.ndarray
    fingerprint: dict[str, Any] | None
    stats: dict[str, tuple[torch.Tensor, torch.Tensor]]
    support: tuple[float, float]


def _load_embedding(cfg: TrainConfig, rollouts) -> tuple[np.ndarray, dict[str, Any] | None]:
    if cfg.embeddings and cfg.embedding_key:
        raise DeasError("pass either --embeddings (a cache) or --embedding-key (a dataset column), not both")
    if cfg.embeddings:
        from deas_vla.embeddings.cache import load_embedding_cache

        emb, fp = load_embedding_cache(cfg.embeddings, rollouts)
        return np.asarray(emb, dtype=np.float32), fp
    if cfg.embedding_key:
        emb = rollouts.embedding
        return emb, {"source": "column", "key": cfg.embedding_key, "dim": int(emb.shape[1])}
    return np.zeros((rollouts.num_frames, 0), dtype=np.float32), None


def _mean_std(x: torch.Tensor, rows: torch.Tensor, block: int = 65536) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-column mean and std of ``x[rows]`` for ``x (T, D)``, in blocks of rows (``x`` may be a
    memory-mapped cache: it is never copied whole). Identity for ``D == 0``."""
    if x.shape[1] == 0:
        return torch.zeros(0), torch.ones(0)
    total = torch.zeros(x.shape[1], dtype=torch.float64)
    squares = torch.zeros(x.shape[1], dtype=torch.float64)
    for part in rows.split(block):
        chunk = x[part].double()
        total += chunk.sum(0)
        squares += (chunk * chunk).sum(0)
    mean = total / len(rows)
    var = (squares / len(rows) - mean * mean).clamp_min(0.0)
    return mean.float(), var.sqrt().float()


def prepare_data(cfg: TrainConfig, rollouts: Rollouts | None = None) -> PreparedData:
    """Read the dataset (unless ``rollouts`` is given), label rewards, split episodes, build chunk
    indices and statistics."""
    if rollouts is None:
        rollouts = cfg.load(extra=(cfg.stage_key,) if cfg.stage_key else ())
    longest = int(rollouts.episode_lengths.max())
    if longest < cfg.horizon:
        raise DeasError(
            f"{rollouts.source}: every episode is shorter than H = {cfg.horizon} frames (the longest has {longest}); "
            "lower --horizon"
        )
    labels = label_rewards(rollouts, cfg.reward, cfg.terminal, cfg.stage_key, cfg.num_stages)
    emb, fingerprint = _load_embedding(cfg, rollouts)

    nonempty = np.flatnonzero(rollouts.episode_lengths > 0)
    n_ep = len(nonempty)
    perm = nonempty[np.random.default_rng(cfg.seed).permutation(n_ep)]
    n_val = min(int(round(cfg.val_fraction * n_ep)), n_ep - 1) if n_ep > 1 else 0
    val_eps, train_eps = np.sort(perm[:n_val]), np.sort(perm[n_val:])

    e_t, p_t, a_t = (
        torch.from_numpy(np.require(x, dtype=np.float32, requirements=["C", "W"]))  # copies only if needed
        for x in (emb, rollouts.state, rollouts.action)
    )
    common = dict(
        embedding=e_t,
        state=p_t,
        action=a_t,
        reward=labels.reward,
        episode_starts=rollouts.episode_starts,
        episode_lengths=rollouts.episode_lengths,
        terminal=labels.terminal,
        horizon=cfg.horizon,
        gamma1=cfg.gamma1,
        gamma2=cfg.gamma2,
    )
    train = ChunkIndex(episodes=train_eps, **common)
    val, val_note = None, None
    if len(val_eps):
        try:
            val = ChunkIndex(episodes=val_eps, **common)
        except DeasError as exc:  # e.g. every held-out episode shorter than H: say so, train on
            val_note = f"held-out diagnostics skipped: {exc}"

    train_rows = torch.from_numpy(np.flatnonzero(np.isin(rollouts.episode_ids(), train_eps)))
    stats = {
        name: _mean_std(x, train_rows) for name, x in (("embedding", e_t), ("state", p_t), ("action", a_t))
    }

    if cfg.v_min is not None:
        support = (float(cfg.v_min), float(cfg.v_max))
    elif cfg.support == "universal":
        # time-limited episodes bootstrap past their end: their values are infinite-horizon ones
        horizon_bound = longest if labels.terminal.all() else None
        r_min, r_max = float(labels.reward.min()), float(labels.reward.max())
        support = universal_support(r_min, r_max, cfg.horizon, cfg.gamma1, cfg.gamma2, horizon_bound)
    else:
        # tails of time-limited episodes: assume the last recorded reward goes on for ever
        unending = None if cfg.gamma2 < 1 else longest
        factor = return_factor(cfg.horizon, cfg.gamma1, cfg.gamma2, unending)
        tail = torch.from_numpy(labels.reward.astype(np.float32)) * factor
        support = data_centric_support(train.monte_carlo_returns(tail).numpy())
    if not all(math.isfinite(s) and abs(s) <= _SUPPORT_LIMIT for s in support):
        raise DeasError(
            f"{rollouts.source}: rewards in [{float(labels.reward.min()):.4g}, {float(labels.reward.max()):.4g}] "
            f"give a value support [{support[0]:.4g}, {support[1]:.4g}] beyond +-{_SUPPORT_LIMIT:g}, too large for float32 "
            "HL-Gauss targets; rescale the rewards or set --v-min/--v-max"
        )
    return PreparedData(
        train, val, val_eps, val_note, labels, rollouts.episode_starts, fingerprint, stats, support
    )


# ---- the actor's chunk table (--bootstrap policy-max) -----------------------------------------------
def frames_digest(data: PreparedData) -> str:
    """A digest of the dataset's states, actions and episode starts: which frames a chunk table indexes."""
    return array_digest(data.train.state.numpy(), data.train.action.numpy(), np.asarray(data.episode_starts))


@dataclass
class PolicyChunks:
    """The actor's ``K`` chunks at frames of one dataset: QC's bootstrap candidates.

    Attributes:
        frames: ``(N,)`` int64 dataset rows, increasing.
        chunks: ``(N, K, H, A)`` float32, the actor's chunks at those frames.
        info: what made them (``policy``, ``samples``, ``horizon``, ``seed``...), plus ``dataset``
            (:func:`frames_digest` of the dataset) and ``digest`` (of ``frames`` and ``chunks``),
            which :meth:`load` checks.

    Saved as one safetensors file (tensors ``frames`` and ``chunks``, ``info`` as JSON metadata).
    """

    frames: torch.Tensor
    chunks: torch.Tensor
    info: dict[str, Any]

    def save(self, path: str | Path) -> Path:
        info = {**self.info, "digest": array_digest(self.frames.numpy(), self.chunks.numpy())}
        atomic_save_safetensors(
            {"frames": self.frames, "chunks": self.chunks}, path, metadata={"info": json.dumps(info)}
        )
        self.info = info
        return Path(path)

    @classmethod
    def read_info(cls, path: str | Path) -> dict[str, Any]:
        """The ``info`` of the table at ``path`` without reading its tensors."""
        from safetensors import safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                info = json.loads((f.metadata() or {})["info"])
        except FileNotFoundError:
            raise DeasError(f"--policy-chunks {path}: no such file") from None
        except (KeyError, ValueError, TypeError) as exc:
            raise DeasError(f"--policy-chunks {path}: no chunk table info ({exc})") from exc
        except Exception as exc:  # safetensors' own errors (truncated, not a safetensors file)
            raise DeasError(f"--policy-chunks {path}: not a readable chunk table ({exc})") from exc
        if not isinstance(info, dict) or not isinstance(info.get("digest"), str):
            raise DeasError(f"--policy-chunks {path}: its info has no digest")
        return info

    @classmethod
    def load(cls, path: str | Path) -> PolicyChunks:
        """Read and check a table: shapes, dtypes, finite values and its content digest."""
        from safetensors.torch import load_file

        info = cls.read_info(path)
        try:
            tensors = load_file(str(path))
        except Exception as exc:
            raise DeasError(f"--policy-chunks {path}: not a readable chunk table ({exc})") from exc
        frames, chunks = tensors.get("frames"), tensors.get("chunks")
        if frames is None or chunks is None:
            raise DeasError(
                f"--policy-chunks {path}: needs tensors 'frames' and 'chunks', has {sorted(tensors)}"
            )
        if frames.dtype != torch.int64 or frames.ndim != 1:
            raise DeasError(
                f"--policy-chunks {path}: 'frames' must be (N,) int64, got {tuple(frames.shape)} {frames.dtype}"
            )
        if (
            chunks.dtype != torch.float32
            or chunks.ndim != 4
            or chunks.shape[0] != len(frames)
            or chunks.shape[1] < 1
        ):
            raise DeasError(
                f"--policy-chunks {path}: 'chunks' must be ({len(frames)}, K >= 1, H, A) float32, "
                f"got {tuple(chunks.shape)} {chunks.dtype}"
            )
        if array_digest(frames.numpy(), chunks.numpy()) != info["digest"]:
            raise DeasError(
                f"--policy-chunks {path}: its tensors do not match its digest (edited or damaged)"
            )
        if not bool(torch.isfinite(chunks).all()):
            raise DeasError(f"--policy-chunks {path}: non-finite actions in 'chunks'")
        if len(frames) > 1 and not bool((frames[1:] > frames[:-1]).all()):
            raise DeasError(f"--policy-chunks {path}: 'frames' must be increasing")
        return cls(frames, chunks, info)

    def lookup_for(self, data: PreparedData, path: str | Path) -> PolicyChunkLookup:
        """Check the table fits ``data`` (same dataset, ``H``, ``A``, every frame a training chunk
        starts at or bootstraps from) and return the per-batch lookup."""
        index = data.train
        frames_total = index.state.shape[0]
        if self.info.get("dataset") != frames_digest(data):
            raise DeasError(
                f"--policy-chunks {path}: made for another dataset (its frames digest {self.info.get('dataset')!r}, "
                f"this dataset's {frames_digest(data)!r}); rebuild it for this dataset"
            )
        _, _, h, a = self.chunks.shape
        if (h, a) != (index.horizon, index.action.shape[1]):
            raise DeasError(
                f"--policy-chunks {path}: chunks of H = {h} and A = {a}, this run needs H = {index.horizon} "
                f"(--horizon) and A = {index.action.shape[1]}"
            )
        if len(self.frames) and (int(self.frames[0]) < 0 or int(self.frames[-1]) >= frames_total):
            raise DeasError(f"--policy-chunks {path}: frames outside the dataset's 0..{frames_total - 1}")
        position = torch.full((frames_total,), -1, dtype=torch.int64)
        position[self.frames] = torch.arange(len(self.frames))
        needed = torch.unique(torch.cat([index.rows, index.next_rows]))
        missing = needed[position[needed] < 0]
        if len(missing):
            raise DeasError(
                f"--policy-chunks {path}: no chunks at {len(missing)} of the {len(needed)} frames training needs "
                f"(first: frame {int(missing[0])}); build the table with the same --seed, --val-fraction and --horizon"
            )
        return PolicyChunkLookup(self.chunks, position[index.rows], position[index.next_rows])


@dataclass
class PolicyChunkLookup:
    """The actor's chunks of every training chunk's ``s_t`` and ``s_{t+H}``: table rows per chunk."""

    chunks: torch.Tensor
    now: torch.Tensor
    next: torch.Tensor

    def gather(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, K, H, A)`` chunks at ``s_t`` and at ``s_{t+H}`` of the training chunks ``idx`` ``(B,)``."""
        return self.chunks[self.now[idx]], self.chunks[self.next[idx]]


# ---- the loop -----------------------------------------------------------------------------------
def train_critic(cfg: TrainConfig, rollouts: Rollouts | None = None) -> Path:
    """Train a critic as configured (DEAS, or QC with ``bootstrap="policy-max"``); returns the folder
    holding ``config.json`` + ``model.safetensors``.

    ``rollouts`` trains on data already in memory instead of reading ``cfg.dataset``.
    """
    from accelerate import Accelerator

    cfg.validate(require_dataset=rollouts is None)
    settings = cfg.to_dict()
    if cfg.bootstrap == "policy-max":  # the table by its content: a moved or renamed copy resumes
        settings["policy_chunks_digest"] = PolicyChunks.read_info(cfg.policy_chunks)["digest"]
    accelerator = Accelerator()
    with RunFolder(
        cfg.output,
        "train-critic",
        CONFIG_FILE,
        settings,
        cfg.resume,
        _RESUMABLE_CHANGES,
        _PATH_FIELDS,
        defaults=to_dict(TrainConfig()),
        main_process=accelerator.is_main_process,
        log=accelerator.print,
    ) as run:
        return _train(cfg, run, accelerator, rollouts)


def _train(cfg: TrainConfig, run: RunFolder, accelerator, rollouts: Rollouts | None) -> Path:
    from tqdm.auto import tqdm

    log, out = accelerator.print, run.out
    data = prepare_data(cfg, rollouts)
    rollouts_from_disk = rollouts is None
    log(
        f"deas-vla: {len(data.train)} train chunks, {0 if data.val is None else len(data.val)} held-out; "
        f"reward: {data.labels.note}; support [{data.support[0]:.3f}, {data.support[1]:.3f}]"
    )
    if data.val_note:
        log(f"deas-vla: warning: {data.val_note}")
    if data.labels.mode == "success" and cfg.gamma1 < cfg.gamma2:
        log(
            "deas-vla: warning: sparse +1 rewards with gamma1 < gamma2 can rank not finishing above finishing; "
            "use --reward success-cost (default) or gamma1 == gamma2"
        )

    lookup = None
    if cfg.bootstrap == "value":
        metadata: dict[str, Any] = {"expectile": cfg.expectile}
    else:
        table = PolicyChunks.load(cfg.policy_chunks)
        lookup = table.lookup_for(data, cfg.policy_chunks)
        metadata = {"objective": "qc", "qc_policy_chunks": int(table.chunks.shape[1])}
        log(
            f"deas-vla: bootstrap from the best of {table.chunks.shape[1]} actor chunks "
            f"({table.info.get('policy', 'policy')}) at {len(table.frames)} frames"
        )
    for group in ("action", "state"):
        if rollouts_from_disk and (parts := cfg.modality_parts(group)):
            metadata[f"{group}_parts"] = parts
    critic = new_critic(cfg, data, metadata)
    learner = Learner(critic, cfg.expectile, cfg.bootstrap)
    optimizer = torch.optim.AdamW(
        [p for p in learner.parameters() if p.requires_grad], lr=cfg.lr, weight_decay=cfg.weight_decay
    )
    generator = torch.Generator().manual_seed(cfg.seed * 1000 + accelerator.process_index)
    step = run.resume_from(lambda ckpt: _restore(ckpt, learner, optimizer, generator, accelerator))
    run.write_config()

    learner, optimizer = accelerator.prepare(learner, optimizer)
    device = accelerator.device
    scalars_log = ScalarLog(out) if accelerator.is_main_process else None
    core: Learner = accelerator.unwrap_model(learner)
    params = [p for p in core.parameters()]
    bar = tqdm(
        total=cfg.steps,
        initial=step,
        desc="train-critic",
        disable=not (cfg.progress and accelerator.is_main_process),
        dynamic_ncols=True,
    )
    t0, n_samples = time.perf_counter(), 0
    # the first step whose loss is not finite, kept on the device (no host sync per step)
    first_bad = torch.full((), -1, dtype=torch.long, device=device)
    while step < cfg.steps:
        idx = torch.randint(len(data.train), (cfg.batch_size,), generator=generator)
        batch = data.train.gather(idx).to(device)
        actor = () if lookup is None else tuple(t.to(device, non_blocking=True) for t in lookup.gather(idx))
        loss, stats = learner(batch, *actor)
        first_bad = torch.where((first_bad < 0) & ~torch.isfinite(loss.detach()), step + 1, first_bad)
        optimizer.zero_grad(set_to_none=True)
        accelerator.backward(loss)
        optimizer.step()
        core.update_target(cfg.target_update)
        step += 1
        n_samples += cfg.batch_size
        bar.update(1)
        logging = step % cfg.log_every == 0 or step == cfg.steps
        saving = step % cfg.save_every == 0 or step == cfg.steps
        evaluating = step % cfg.eval_every == 0 or step == cfg.steps
        if logging or saving or evaluating:
            _stop_if_diverged(first_bad, params, step, run.last, cfg)
        if logging:
            scalars = {k: float(v) for k, v in stats.items()}
            now = time.perf_counter()  # throughput over the last logging window
            scalars["samples_per_s"] = n_samples * accelerator.num_processes / (now - t0)
            t0, n_samples = now, 0
            bar.set_postfix(q=f"{scalars['loss/q']:.3f}", v=f"{scalars['loss/v']:.3f}")
            if accelerator.is_main_process:
                scalars_log.log(step, scalars)
        if accelerator.is_main_process and evaluating and step != cfg.steps:
            scalars_log.log(step, flat_scalars(_heldout(core.critic, data)))
        if saving:
            _save(accelerator, run, core, optimizer, generator, step)
    bar.close()
    if accelerator.is_main_process:
        ev = _heldout(core.critic, data)
        scalars_log.log(step, flat_scalars(ev))
        public = {k: v for k, v in ev.items() if not k.startswith("_")}
        public["support"] = list(data.support)
        public["reward"] = data.labels.note
        core.critic.config.metadata["heldout"] = {
            k: public[k] for k in ("episodes", "v_start_auroc") if k in public
        }
        with run.writing("the trained critic"):
            core.critic.save_pretrained(out)
            atomic_write_json(public, out / "eval.json")
        plot = plot_diagnostics(ev, out / "diagnostics.png")
        log(summary_line(public, plot))
        scalars_log.close()
    accelerator.wait_for_everyone()
    # a process group left to the interpreter's exit can abort a rank there (gloo's threads)
    accelerator.end_training()
    return out


def new_critic(cfg: TrainConfig, data: PreparedData, metadata: dict[str, Any]) -> Critic:
    """A freshly initialised critic (seeded by ``cfg.seed``) sized for ``data``, holding its
    normalisation statistics, support and what it was trained on (``metadata`` adds to that)."""
    config = CriticConfig(
        embedding_dim=data.train.embedding.shape[1],
        state_dim=data.train.state.shape[1],
        action_dim=data.train.action.shape[1],
        horizon=cfg.horizon,
        q_hidden=cfg.q_hidden,
        v_hidden=cfg.v_hidden,
        num_q=cfg.num_q,
        num_bins=cfg.num_bins,
        v_min=data.support[0],
        v_max=data.support[1],
        sigma_ratio=cfg.sigma_ratio,
        embedding_fingerprint=data.fingerprint,
        state_key=cfg.state_key,
        action_key=cfg.action_key,
        metadata={
            "gamma1": cfg.gamma1,
            "gamma2": cfg.gamma2,
            "reward": data.labels.mode,
            "reward_note": data.labels.note,
            "dataset": str(cfg.dataset),
            **metadata,
        },
    )
    torch.manual_seed(cfg.seed)
    critic = Critic(config)
    for name, (mean, std) in data.stats.items():
        critic.set_normalization(name, mean, std)
    return critic


def _heldout(critic: Critic, data: PreparedData) -> dict[str, Any]:
    return heldout_diagnostics(
        critic,
        data.val,
        data.episode_starts[data.val_episodes],
        data.labels.success[data.val_episodes],
    )


def _stop_if_diverged(
    first_bad: torch.Tensor, params: list[torch.Tensor], step: int, last_ckpt: Path | None, cfg: TrainConfig
) -> None:
    bad = int(first_bad)
    weights_ok = bool(torch.stack([torch.isfinite(p).all() for p in params]).all())
    if bad < 0 and weights_ok:
        return
    when = (
        f"the loss became non-finite at step {bad}"
        if bad >= 0
        else f"the weights became non-finite by step {step}"
    )
    kept = f"the last finite checkpoint {last_ckpt} is kept" if last_ckpt else "no checkpoint was written"
    raise DeasError(
        f"training diverged: {when} (--lr {cfg.lr}, --weight-decay {cfg.weight_decay}); {kept} and no "
        "critic was saved; lower --lr"
    )


def _restore(
    ckpt: Path, learner: Learner, optimizer, generator: torch.Generator, accelerator
) -> tuple[dict, dict]:
    """Load checkpoint ``ckpt`` into the learner, optimiser and generator, or say what is damaged."""
    expected = {
        "model": {k: v.shape for k, v in learner.critic.state_dict().items()},
        "target": {k: v.shape for k, v in learner.target_q.state_dict().items()},
        "optimizer": {},
        "rng": {f"generator.{accelerator.process_index}": None},
    }
    tensors, state = load_checkpoint(ckpt, expected)
    if not isinstance(state.get("optimizer"), dict) or not isinstance(
        state["optimizer"].get("param_groups"), list
    ):
        raise DeasError(f"{ckpt / 'state.json'}: no optimizer param_groups")
    try:
        learner.load_state_dict(
            {
                **{f"critic.{k}": v for k, v in tensors["model"].items()},
                **{f"target_q.{k}": v for k, v in tensors["target"].items()},
            }
        )
        optimizer_from_tensors(optimizer, tensors["optimizer"], state["optimizer"])
        generator.set_state(tensors["rng"][f"generator.{accelerator.process_index}"])
    except (RuntimeError, KeyError, ValueError, TypeError, IndexError) as exc:
        raise DeasError(f"{ckpt}: does not fit this run ({type(exc).__name__}: {exc})") from exc
    return tensors, state


def _save(
    accelerator, run: RunFolder, core: Learner, optimizer, generator: torch.Generator, step: int
) -> None:
    """Every process's sampler RNG gathered, then one checkpoint written by the main process."""
    states = generator.get_state().unsqueeze(0)
    if accelerator.num_processes > 1:  # NCCL gathers device tensors only
        states = accelerator.gather(states.to(accelerator.device)).cpu()
    if not accelerator.is_main_process:
        return
    opt_tensors, opt_meta = optimizer_to_tensors(optimizer)
    run.save(
        step,
        {
            "model": core.critic.state_dict(),
            "target": core.target_q.state_dict(),
            "optimizer": opt_tensors,
            "rng": {f"generator.{i}": s for i, s in enumerate(states)},
        },
        {"step": step, "optimizer": opt_meta},
    )


# ---- CLI ----------------------------------------------------------------------------------------
def run(cfg: TrainConfig) -> int:
    out = train_critic(cfg)
    print(f"critic saved to {out} (load with deas_vla.Critic.from_pretrained('{out}'))")
    return 0


COMMANDS = [
    Command(
        "train-critic",
        TrainConfig,
        run,
        help="train a DEAS critic on a folder of rollouts",
        description=__doc__,
    )
]
