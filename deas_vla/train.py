"""Critic training: rollouts -> labelled chunks -> DEAS updates -> checkpoints -> a saved critic.

Runs through Hugging Face accelerate (``accelerate launch deas-vla train-critic ...`` for several
GPUs; a plain call runs on one device or the CPU). Resumable: ``--resume`` restores weights,
target network, optimiser, step and sampler RNG from the newest complete checkpoint, so a run that
is killed and resumed ends with the same weights as one never stopped.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from deas_vla.checkpoint import (
    atomic_write_json,
    latest_checkpoint,
    load_checkpoint,
    optimizer_from_tensors,
    optimizer_to_tensors,
    save_checkpoint,
)
from deas_vla.critic import Critic, CriticConfig, EnsembleMLP
from deas_vla.data.chunks import ChunkBatch, ChunkIndex
from deas_vla.data.episodes import Rollouts
from deas_vla.data.rewards import REWARD_MODES, TERMINAL_RULES, Labels, label_rewards
from deas_vla.errors import DeasError
from deas_vla.losses import bellman_target, expectile_weights, q_loss, value_loss
from deas_vla.metrics import auroc, calibration
from deas_vla.support import SUPPORT_TYPES, data_centric_support, return_factor, universal_support


def _f(default: Any, help: str, **kw: Any) -> Any:
    if isinstance(default, tuple):
        return field(default_factory=lambda: default, metadata={"help": help, **kw})
    return field(default=default, metadata={"help": help, **kw})


@dataclass
class TrainConfig:
    """Every knob of ``deas-vla train-critic``; defaults follow the paper's VLA (RoboCasa) runs."""

    dataset: str = _f("", "rollout dataset: LeRobot v3.0 / v2.1 folder or robomimic/RoboCasa HDF5 file")
    output: str = _f("runs/critic", "output folder (critic, checkpoints, logs)")
    action_key: str = _f("action", "action column")
    state_key: str = _f("observation.state", "proprioception column(s), comma-separated; '' for none")
    embedding_key: str | None = _f(
        None, "dataset column used as the embedding (e.g. observation.environment_state)"
    )
    embeddings: str | None = _f(None, "embedding cache folder written by `deas-vla embed`")
    reward_key: str = _f("next.reward", "reward column")
    success_key: str = _f("next.success", "per-frame success column")
    done_key: str = _f("next.done", "per-frame done column")
    reward: str = _f("auto", "reward rule", choices=REWARD_MODES)
    terminal: str = _f("success", "which episode ends are terminal (no bootstrap)", choices=TERMINAL_RULES)
    stage_key: str | None = _f(None, "per-frame completed-stage count, for --reward stage")
    num_stages: int | None = _f(None, "number of stages, for --reward stage")
    horizon: int = _f(16, "action chunk length H")
    gamma1: float = _f(0.9, "discount inside a chunk")
    gamma2: float = _f(0.99, "per-step discount between chunks (applied as gamma2^H)")
    expectile: float = _f(0.7, "IQL expectile tau for V")
    steps: int = _f(30000, "gradient steps")
    batch_size: int = _f(64, "batch size per process")
    lr: float = _f(3e-4, "Adam learning rate")
    weight_decay: float = _f(0.0, "AdamW weight decay")
    q_hidden: tuple[int, ...] = _f((512, 512, 512, 512), "Q MLP widths, comma-separated")
    v_hidden: tuple[int, ...] = _f((256, 256, 256, 256), "V MLP widths, comma-separated")
    num_q: int = _f(2, "Q ensemble size")
    num_bins: int = _f(101, "HL-Gauss bins")
    sigma_ratio: float = _f(0.75, "HL-Gauss sigma / bin width")
    support: str = _f("universal", "HL-Gauss support type", choices=SUPPORT_TYPES)
    v_min: float | None = _f(None, "explicit support minimum (overrides --support)")
    v_max: float | None = _f(None, "explicit support maximum (overrides --support)")
    target_update: float = _f(0.005, "Polyak rate of the target Q")
    val_fraction: float = _f(0.1, "fraction of episodes held out for diagnostics")
    seed: int = _f(0, "random seed")
    save_every: int = _f(1000, "checkpoint every N steps")
    eval_every: int = _f(1000, "held-out diagnostics every N steps")
    log_every: int = _f(50, "scalars every N steps")
    resume: bool = _f(False, "continue from the newest checkpoint in --output")
    progress: bool = _f(True, "show a progress bar")

    def validate(self, require_dataset: bool = True) -> None:
        checks = [
            ("--horizon", self.horizon >= 1, "must be >= 1"),
            ("--gamma1", 0 < self.gamma1 <= 1, "must be in (0, 1]"),
            ("--gamma2", 0 < self.gamma2 <= 1, "must be in (0, 1]"),
            ("--expectile", 0 < self.expectile < 1, "must be in (0, 1)"),
            ("--steps", self.steps >= 1, "must be >= 1"),
            ("--batch-size", self.batch_size >= 1, "must be >= 1"),
            ("--lr", self.lr > 0 and math.isfinite(self.lr), "must be > 0"),
            ("--weight-decay", self.weight_decay >= 0, "must be >= 0"),
            ("--num-q", self.num_q >= 1, "must be >= 1"),
            ("--num-bins", self.num_bins >= 2, "must be >= 2"),
            ("--sigma-ratio", self.sigma_ratio > 0, "must be > 0"),
            ("--target-update", 0 < self.target_update <= 1, "must be in (0, 1]"),
            ("--val-fraction", 0 <= self.val_fraction < 1, "must be in [0, 1)"),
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
        if self.support not in SUPPORT_TYPES:
            raise DeasError(f"--support must be one of {list(SUPPORT_TYPES)}, got {self.support!r}")
        if (self.v_min is None) != (self.v_max is None):
            raise DeasError("--v-min and --v-max go together")
        if self.v_min is not None and not self.v_min < self.v_max:
            raise DeasError(f"--v-min must be < --v-max, got {self.v_min} and {self.v_max}")
        if require_dataset and not self.dataset:
            raise DeasError("--dataset is required")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["q_hidden"], d["v_hidden"] = list(self.q_hidden), list(self.v_hidden)
        return d


# Fields that may differ between a run and its resumption.
_RESUMABLE_CHANGES = {"steps", "resume", "progress", "save_every", "eval_every", "log_every"}


# ---- data preparation -------------------------------------------------------------------------
@dataclass
class PreparedData:
    """Everything training needs, as tensors, plus what the diagnostics need."""

    train: ChunkIndex
    val: ChunkIndex | None
    val_episodes: np.ndarray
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
    from deas_vla.data.load import load_rollouts

    if rollouts is None:
        rollouts = load_rollouts(
            cfg.dataset,
            action_key=cfg.action_key,
            state_key=cfg.state_key,
            embedding_key=cfg.embedding_key,
            reward_key=cfg.reward_key,
            success_key=cfg.success_key,
            done_key=cfg.done_key,
            extra_keys=(cfg.stage_key,) if cfg.stage_key else (),
        )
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
    try:
        val = ChunkIndex(episodes=val_eps, **common) if len(val_eps) else None
    except DeasError:
        val = None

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
    return PreparedData(train, val, val_eps, labels, rollouts.episode_starts, fingerprint, stats, support)


# ---- the learner -------------------------------------------------------------------------------
class Learner(nn.Module):
    """Critic + target Q; ``forward(batch)`` returns the DEAS losses (one module, so DDP syncs it)."""

    def __init__(self, critic: Critic, expectile: float) -> None:
        super().__init__()
        self.critic = critic
        self.target_q: EnsembleMLP = copy.deepcopy(critic.q).requires_grad_(False)
        self.expectile = expectile

    def forward(self, b: ChunkBatch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        c, hl = self.critic, self.critic.hl
        chunks = b.chunks.unsqueeze(1)
        with torch.no_grad():
            tq_logits = c.q_logits(b.embedding, b.state, chunks, net=self.target_q)[:, :, 0]  # (E, B, m)
            tq = hl.to_value(tq_logits)  # (E, B)
            lower = tq.argmin(0)  # (B,)
            batch = torch.arange(tq.shape[1], device=tq.device)
            tq_min, tq_min_logits = tq[lower, batch], tq_logits[lower, batch]
            next_v = hl.to_value(c.v_logits(b.next_embedding, b.next_state))
            y = bellman_target(b.chunk_return, b.discount, next_v)
            target_probs = hl.to_probs(y)
        v_logits = c.v_logits(b.embedding, b.state)
        v = hl.to_value(v_logits).detach()
        loss_v = value_loss(v_logits, tq_min_logits, expectile_weights(tq_min, v, self.expectile))
        q_logits = c.q_logits(b.embedding, b.state, chunks)[:, :, 0]
        loss_q = q_loss(q_logits, target_probs)
        stats = {
            "loss/v": loss_v.detach(),
            "loss/q": loss_q.detach(),
            "value/v": v.mean(),
            "value/q_target_min": tq_min.mean(),
            "value/bellman_target": y.mean(),
            "value/q": hl.to_value(q_logits.detach()).mean(),
        }
        return loss_v + loss_q, stats

    @torch.no_grad()
    def update_target(self, rate: float) -> None:
        torch._foreach_lerp_(list(self.target_q.parameters()), list(self.critic.q.parameters()), rate)


# ---- diagnostics --------------------------------------------------------------------------------
@torch.no_grad()
def evaluate(critic: Critic, data: PreparedData, batch: int = 4096) -> dict[str, Any]:
    """AUROC of V(s_0) for episode success and Q calibration on the held-out episodes."""
    if data.val is None:
        return {"note": "no held-out episodes (raise --val-fraction to get diagnostics)"}
    idx = data.val
    dev = critic.embedding_mean.device
    starts = torch.from_numpy(data.episode_starts[data.val_episodes])
    v0 = critic.value(idx.embedding[starts].to(dev), idx.state[starts].to(dev)).cpu().numpy()
    success = data.labels.success[data.val_episodes]
    # V at every frame, for the bootstrap of time-limited tails
    v_all = torch.zeros(idx.embedding.shape[0])
    rows = torch.unique(idx.next_rows)
    for part in rows.split(batch):
        v_all[part] = critic.value(idx.embedding[part].to(dev), idx.state[part].to(dev)).cpu()
    mc = idx.monte_carlo_returns(v_all).numpy()
    q = np.concatenate(
        [
            critic.score(b.embedding.to(dev), b.state.to(dev), b.chunks.unsqueeze(1).to(dev))[:, 0]
            .cpu()
            .numpy()
            for b in (idx.gather(p) for p in torch.arange(len(idx)).split(batch))
        ]
    )
    return {
        "episodes": int(len(data.val_episodes)),
        "success_rate": float(success.mean()) if len(success) else float("nan"),
        "v_start_auroc": auroc(v0, success),
        "v_start_success_mean": float(v0[success].mean()) if success.any() else float("nan"),
        "v_start_failure_mean": float(v0[~success].mean()) if (~success).any() else float("nan"),
        "q_calibration": calibration(q, mc),
        "_v0": v0.tolist(),
        "_success": success.tolist(),
    }


def plot_diagnostics(ev: dict[str, Any], path: Path) -> Path | None:
    """Reliability diagram of Q and V(s_0) by episode outcome; ``None`` without matplotlib or held-out data."""
    if "q_calibration" not in ev:
        return None
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    bins = ev["q_calibration"].get("bins", [])
    if bins:
        x, y = [b["predicted"] for b in bins], [b["actual"] for b in bins]
        lo, hi = min(x + y), max(x + y)
        ax1.plot([lo, hi], [lo, hi], "k--", lw=1, label="calibrated")
        ax1.plot(x, y, "o-", label="critic")
    ax1.set(xlabel="predicted Q (min over heads)", ylabel="realised return", title="Q calibration (held out)")
    ax1.legend()
    v0, s = np.asarray(ev["_v0"]), np.asarray(ev["_success"], dtype=bool)
    if len(v0):
        ax2.hist([v0[s], v0[~s]], bins=20, label=["successful", "failed"], color=["tab:green", "tab:red"])
    ax2.set(xlabel="V(s_0)", ylabel="episodes", title=f"V at episode start, AUROC {ev['v_start_auroc']:.3f}")
    ax2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---- the loop -----------------------------------------------------------------------------------
def _check_resume(cfg: TrainConfig, out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise DeasError(f"--output {out} is a file, not a folder")
    saved_path = out / "train_config.json"
    has_ckpt = latest_checkpoint(out / "checkpoints") is not None
    if not cfg.resume:
        if has_ckpt:
            raise DeasError(
                f"{out}: already holds checkpoints; pass --resume to continue or choose another --output"
            )
        return
    if not saved_path.is_file():
        raise DeasError(f"{out}: nothing to resume (no train_config.json); drop --resume to start a new run")
    try:
        saved = json.loads(saved_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DeasError(
            f"{saved_path}: unreadable ({exc}); cannot check that --resume uses the same settings"
        ) from exc
    now = cfg.to_dict()
    diff = sorted(k for k in now if k not in _RESUMABLE_CHANGES and saved.get(k) != now[k])
    if diff:
        raise DeasError(f"{saved_path}: --resume with changed settings {diff}; resume with the same settings")


def train_critic(cfg: TrainConfig, rollouts: Rollouts | None = None) -> Path:
    """Train a DEAS critic as configured; returns the folder holding ``config.json`` + ``model.safetensors``.

    ``rollouts`` trains on data already in memory instead of reading ``cfg.dataset``.
    """
    from accelerate import Accelerator
    from tqdm.auto import tqdm

    cfg.validate(require_dataset=rollouts is None)
    out = Path(cfg.output)
    _check_resume(cfg, out)
    accelerator = Accelerator()
    data = prepare_data(cfg, rollouts)
    log = accelerator.print
    log(
        f"deas-vla: {len(data.train)} train chunks, {0 if data.val is None else len(data.val)} held-out; "
        f"reward: {data.labels.note}; support [{data.support[0]:.3f}, {data.support[1]:.3f}]"
    )
    if data.labels.mode == "success" and cfg.gamma1 < cfg.gamma2:
        log(
            "deas-vla: warning: sparse +1 rewards with gamma1 < gamma2 can rank not finishing above finishing; "
            "use --reward success-cost (default) or gamma1 == gamma2"
        )

    fp, emb_dim = data.fingerprint, data.train.embedding.shape[1]
    critic_cfg = CriticConfig(
        embedding_dim=emb_dim,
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
        embedding_fingerprint=fp,
        state_key=cfg.state_key,
        action_key=cfg.action_key,
        metadata={
            "gamma1": cfg.gamma1,
            "gamma2": cfg.gamma2,
            "expectile": cfg.expectile,
            "reward": data.labels.mode,
            "dataset": str(cfg.dataset),
        },
    )
    torch.manual_seed(cfg.seed)
    critic = Critic(critic_cfg)
    for name, (mean, std) in data.stats.items():
        critic.set_normalization(name, mean, std)
    learner = Learner(critic, cfg.expectile)
    optimizer = torch.optim.AdamW(
        [p for p in learner.parameters() if p.requires_grad], lr=cfg.lr, weight_decay=cfg.weight_decay
    )
    generator = torch.Generator().manual_seed(cfg.seed * 1000 + accelerator.process_index)
    step = 0
    ckpt_root = out / "checkpoints"
    if cfg.resume and (ckpt := latest_checkpoint(ckpt_root)) is not None:
        tensors, state = load_checkpoint(ckpt)
        learner.load_state_dict(
            {
                **{f"critic.{k}": v for k, v in tensors["model"].items()},
                **{f"target_q.{k}": v for k, v in tensors["target"].items()},
            }
        )
        optimizer_from_tensors(optimizer, tensors["optimizer"], state["optimizer"])
        generator.set_state(tensors["rng"][f"generator.{accelerator.process_index}"])
        step = int(state["step"])
        log(f"deas-vla: resumed from {ckpt} at step {step}")
    if accelerator.is_main_process:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(cfg.to_dict(), out / "train_config.json")

    learner, optimizer = accelerator.prepare(learner, optimizer)
    device = accelerator.device
    writer = _summary_writer(out / "tensorboard") if accelerator.is_main_process else None
    core: Learner = accelerator.unwrap_model(learner)
    bar = tqdm(
        total=cfg.steps,
        initial=step,
        desc="train-critic",
        disable=not (cfg.progress and accelerator.is_main_process),
        dynamic_ncols=True,
    )
    t0, n_samples = time.perf_counter(), 0
    metrics_path = out / "metrics.jsonl"
    while step < cfg.steps:
        batch = data.train.sample(cfg.batch_size, generator).to(device)
        loss, stats = learner(batch)
        optimizer.zero_grad(set_to_none=True)
        accelerator.backward(loss)
        optimizer.step()
        core.update_target(cfg.target_update)
        step += 1
        n_samples += cfg.batch_size
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            scalars = {k: float(v) for k, v in stats.items()}
            now = time.perf_counter()  # throughput over the last logging window
            scalars["samples_per_s"] = n_samples * accelerator.num_processes / (now - t0)
            t0, n_samples = now, 0
            bar.set_postfix(q=f"{scalars['loss/q']:.3f}", v=f"{scalars['loss/v']:.3f}")
            if accelerator.is_main_process:
                _log_scalars(writer, metrics_path, step, scalars)
        if accelerator.is_main_process and (step % cfg.eval_every == 0 or step == cfg.steps):
            ev = evaluate(core.critic, data)
            _log_scalars(writer, metrics_path, step, _flat_eval(ev))
        if step % cfg.save_every == 0 or step == cfg.steps:
            _save(accelerator, core, optimizer, generator, step, ckpt_root)
    bar.close()
    if accelerator.is_main_process:
        core.critic.save_pretrained(out)
        ev = evaluate(core.critic, data)
        plot = plot_diagnostics(ev, out / "diagnostics.png")
        public = {k: v for k, v in ev.items() if not k.startswith("_")}
        public["support"] = list(data.support)
        public["reward"] = data.labels.note
        atomic_write_json(public, out / "eval.json")
        log(_summary_line(public, plot))
        if writer is not None:
            writer.close()
    accelerator.wait_for_everyone()
    return out


def _save(accelerator, core: Learner, optimizer, generator: torch.Generator, step: int, root: Path) -> None:
    states = generator.get_state().unsqueeze(0)
    if accelerator.num_processes > 1:  # NCCL gathers device tensors only
        states = accelerator.gather(states.to(accelerator.device)).cpu()
    if not accelerator.is_main_process:
        return
    opt_tensors, opt_meta = optimizer_to_tensors(optimizer)
    save_checkpoint(
        root,
        step,
        {
            "model": core.critic.state_dict(),
            "target": core.target_q.state_dict(),
            "optimizer": opt_tensors,
            "rng": {f"generator.{i}": s for i, s in enumerate(states)},
        },
        {"step": step, "optimizer": opt_meta},
    )


def _summary_writer(path: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard not installed: metrics.jsonl still has everything
        return None
    return SummaryWriter(str(path))


def _log_scalars(writer, path: Path, step: int, scalars: dict[str, float]) -> None:
    if writer is not None:
        for k, v in scalars.items():
            writer.add_scalar(k, v, step)
    with open(path, "a") as f:
        f.write(json.dumps({"step": step, **scalars}) + "\n")


def _flat_eval(ev: dict[str, Any]) -> dict[str, float]:
    flat = {f"heldout/{k}": v for k, v in ev.items() if isinstance(v, float | int) and not k.startswith("_")}
    for k in ("mae", "pearson", "slope"):
        if k in ev.get("q_calibration", {}):
            flat[f"heldout/q_{k}"] = ev["q_calibration"][k]
    return flat


def _summary_line(ev: dict[str, Any], plot: Path | None) -> str:
    if "v_start_auroc" not in ev:
        return f"deas-vla: {ev.get('note', '')}"
    cal = ev["q_calibration"]
    return (
        f"deas-vla: held-out {ev['episodes']} episodes: V(s0) AUROC {ev['v_start_auroc']:.3f}, "
        f"Q MAE {cal.get('mae', float('nan')):.3f}, Pearson {cal.get('pearson', float('nan')):.3f}"
        + (f"; plot {plot}" if plot else "")
    )


# ---- CLI ----------------------------------------------------------------------------------------
def add_config_arguments(parser: argparse.ArgumentParser, cls: type = TrainConfig) -> None:
    """One ``--flag`` per dataclass field, with its help text and default."""
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        kw: dict[str, Any] = {"help": f"{f.metadata['help']} (default: {default})", "default": default}
        if "choices" in f.metadata:
            kw["choices"] = f.metadata["choices"]
        if isinstance(default, bool):
            kw["action"] = argparse.BooleanOptionalAction
        elif isinstance(default, tuple):
            kw["type"] = _widths
        elif f.type in ("int", "int | None"):
            kw["type"] = int
        elif f.type in ("float", "float | None"):
            kw["type"] = float
        if f.name == "dataset":
            kw["required"] = True
        parser.add_argument(flag, **kw)


def _widths(text: str) -> tuple[int, ...]:
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers like 512,512,512,512, got {text!r}"
        ) from exc
    return widths


def _run(args: argparse.Namespace) -> int:
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    cfg = TrainConfig(**{k: v for k, v in vars(args).items() if k in names})
    out = train_critic(cfg)
    print(f"critic saved to {out} (load with deas_vla.Critic.from_pretrained('{out}'))")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train-critic",
        help="train a DEAS critic on a folder of rollouts",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_arguments(p)
    p.set_defaults(func=_run)
