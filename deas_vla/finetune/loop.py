"""The training loop of ``deas-vla finetune``: :func:`finetune` (set-up, resume, loop, save) around
:func:`update_step`, one gradient step as ``lerobot-train``'s ``update_policy`` takes it."""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from deas_vla.checkpoint import (
    RunFolder,
    _honour_umask,
    atomic_write_json,
    load_checkpoint,
    optimizer_from_tensors,
    optimizer_to_tensors,
)
from deas_vla.conditioning import condition_policy, sampling_config
from deas_vla.config import to_dict
from deas_vla.errors import DeasError
from deas_vla.finetune.config import CONFIG_FILE, PATH_FIELDS, RESUMABLE_CHANGES, WEIGHTS_FILE, FinetuneConfig
from deas_vla.finetune.data import (
    FrameSource,
    check_features,
    frame_loader,
    open_datasets,
    open_metas,
    to_policy_batch,
)
from deas_vla.finetune.frame_weights import FrameWeights, frame_weights
from deas_vla.finetune.policy import build_optimizer, build_policy, supports_loss_weights
from deas_vla.scalars import ScalarLog
from deas_vla.weights import weight_stats


def weighted_loss(per_sample: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``per_sample (B,)``, ``weights (B,)`` -> the weighted mean loss."""
    return (per_sample * weights).sum() / (weights.sum() + 1e-6)  # sum(w l) / sum(w), as lerobot-train RA-BC


def update_step(
    policy: Any,
    batch: dict[str, Any],
    optimizer: torch.optim.Optimizer,
    accelerator: Any,
    scheduler: Any = None,
    grad_clip: float = 0.0,
    loss_weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One gradient step on a preprocessed ``batch``; returns ``(loss, grad_norm)`` (0-d tensors, detached).

    The policy's own ``forward`` loss (with ``loss_weights (B,)``: its per-sample losses,
    ``reduction="none"``, combined by :func:`weighted_loss`), backward through ``accelerator``,
    gradient clipping at ``grad_clip`` (0: none, the norm is still measured), the optimiser and
    scheduler steps, and the policy's ``update()`` hook where it has one (EMA, target networks).
    """
    with accelerator.autocast():
        if loss_weights is not None:
            per_sample, _ = policy.forward(batch, reduction="none")
            loss = weighted_loss(per_sample, loss_weights)
        else:
            loss, _ = policy.forward(batch)
    accelerator.backward(loss)
    if grad_clip > 0:
        grad_norm = accelerator.clip_grad_norm_(policy.parameters(), grad_clip)
    else:
        grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), float("inf"))
    optimizer.step()
    optimizer.zero_grad()
    if scheduler is not None:
        scheduler.step()
    core = accelerator.unwrap_model(policy)
    if hasattr(core, "update"):
        core.update()
    return loss.detach(), torch.as_tensor(grad_norm).detach()


class _Window:
    """The scalars logged every ``--log-every`` steps, averaged over the steps since the last log."""

    def __init__(self) -> None:
        self.t0, self.frames, self.loss, self.weight_mean, self.ess = time.perf_counter(), 0, [], [], []

    def add(self, loss: float, batch_weights: np.ndarray) -> None:
        stats = weight_stats(batch_weights)  # finite for weights near the float64 limit
        self.frames += len(batch_weights)
        self.loss.append(loss)
        self.weight_mean.append(stats["mean"])
        self.ess.append(stats["ess_fraction"])

    def scalars(self, lr: float, grad_norm: float, processes: int, stats: dict[str, Any]) -> dict[str, float]:
        return {
            "loss": float(np.mean(self.loss)),
            "lr": lr,
            "grad_norm": grad_norm,
            "batch/weight_mean": weight_stats(np.array(self.weight_mean))["mean"],
            "batch/ess_fraction": float(np.mean(self.ess)),
            "frames_per_s": self.frames * processes / (time.perf_counter() - self.t0),
            **{f"weights/{k}": v for k, v in stats.items()},
        }


def check_output(cfg: FinetuneConfig, out: Path) -> None:
    """Refuse an ``--output`` that is a file, one of the run's inputs (fine-tuning would overwrite the
    base policy's ``model.safetensors`` or the ``--policy-config`` file), or inside a ``--dataset``."""
    if out.exists() and not out.is_dir():
        raise DeasError(f"--output {out}: is a file, not a folder")
    where = out.resolve()
    config_dir = None
    if cfg.policy_config is not None:
        config_dir = Path(cfg.policy_config)
        config_dir = config_dir if config_dir.is_dir() else config_dir.parent
    inputs = [("--policy", cfg.policy), ("--policy-config", config_dir), ("--critic", cfg.critic)]
    inputs += [("--scores", s) for s in cfg.scores]
    for flag, path in inputs:
        if path is not None and Path(path).resolve() == where:
            raise DeasError(
                f"--output {out}: is the {flag} folder; fine-tuning writes config.json, model.safetensors "
                "and checkpoints there and would overwrite it; choose another --output"
            )
    for d in cfg.dataset:
        root = Path(d).resolve()
        if where == root or root in where.parents:
            raise DeasError(f"--output {out}: is inside --dataset {d}; choose a folder outside the dataset")


def _describe(cfg: FinetuneConfig, fw: FrameWeights, num_datasets: int) -> str:
    s = fw.stats
    return (
        f"deas-vla: {s['frames']} frames in {num_datasets} dataset(s), mode {cfg.mode} by {cfg.weighting}: "
        f"weights mean {s['mean']:.3g} max {s['max']:.3g}, {s['zero_fraction']:.1%} zero, "
        f"effective sample size {s['ess']:.0f} ({s['ess_fraction']:.1%}); each batch draws "
        + ", ".join(f"{n['batch_share']:.0%} from {Path(n['dataset']).name}" for n in fw.notes if "batch_share" in n)
    )


def finetune(cfg: FinetuneConfig) -> Path:
    """Weighted behaviour cloning as configured; returns the output folder (a LeRobot checkpoint).

    Stable API: ``finetune(FinetuneConfig(dataset=[...], policy=... | policy_config=..., scores=[...],
    mode=..., steps=..., output=...))``. Raises :class:`DeasError` on bad input: scores of another
    dataset or critic, NaN / inf advantages, all-zero weights, ``mode="filtered"`` without success
    labels, a policy folder without a LeRobot config, ``beta <= 0``, ``positive_fraction`` outside
    (0, 1], ``weighting="loss"`` for a policy whose ``forward`` has no ``reduction``.
    """
    from accelerate import Accelerator

    cfg.validate()
    out = Path(cfg.output)
    check_output(cfg, out)
    accelerator = Accelerator(cpu=cfg.device == "cpu")
    with RunFolder(
        out,
        "finetune",
        CONFIG_FILE,
        to_dict(cfg),
        cfg.resume,
        RESUMABLE_CHANGES,
        PATH_FIELDS,
        defaults=to_dict(FinetuneConfig()),
        main_process=accelerator.is_main_process,
        log=accelerator.print,
    ) as run:
        _finetune(cfg, run, accelerator)
    return out


def _finetune(cfg: FinetuneConfig, run: RunFolder, accelerator: Any) -> None:
    """:func:`finetune` inside its locked output folder ``run``."""
    from tqdm.auto import tqdm

    device, log, out = accelerator.device, accelerator.print, run.out
    # the policy needs only the datasets' metadata; the datasets are then opened with its delta_timestamps
    metas = open_metas(cfg)
    policy, pre, post = build_policy(cfg, metas, device)
    datasets = open_datasets(cfg, metas, policy.config)
    check_features(policy.config, datasets, cfg.dataset)
    if cfg.weighting == "loss" and not supports_loss_weights(policy):
        raise DeasError(
            f"--weighting loss: the {policy.config.type!r} policy's forward takes no reduction='none' "
            "(only pi0, pi05, smolvla do in LeRobot 0.6); use --weighting sample"
        )
    drop_last = int(getattr(policy.config, "drop_n_last_frames", 0) or 0)
    fw = frame_weights(sampling_config(cfg), datasets, drop_last)
    cond = condition_policy(cfg, policy, pre, datasets, drop_last)  # None unless --mode advantage-conditioned
    if cond is not None:
        policy, pre = cond.policy, cond.pre
        fw.notes.append({"conditioning": cond.stats(fw.drawable)})
    log(_describe(cfg, fw, len(datasets)))
    optimizer, scheduler, grad_clip = build_optimizer(policy, cfg)

    torch.manual_seed(cfg.seed + 1)  # the policy's own noise (diffusion timesteps, VAE latents, dropout)
    step = run.resume_from(lambda ckpt: _restore(ckpt, policy, optimizer, scheduler))
    run.write_config()
    if accelerator.is_main_process:
        atomic_write_json({"stats": fw.stats, "datasets": fw.notes}, out / WEIGHTS_FILE)

    source = FrameSource(datasets, cfg.cache_frames, cfg.camera_cache_mb)
    loader = frame_loader(source, fw.cdf, cfg, step, pin_memory=device.type == "cuda")
    policy, optimizer = accelerator.prepare(policy, optimizer)
    core = accelerator.unwrap_model(policy)
    camera_keys = {k for ds in datasets for k in ds.meta.camera_keys}
    scalars_log = ScalarLog(out) if accelerator.is_main_process else None
    bar = tqdm(
        total=cfg.steps,
        initial=step,
        desc="finetune",
        dynamic_ncols=True,
        disable=not (cfg.progress and accelerator.is_main_process),
    )
    window = _Window()
    policy.train()
    for rows, batch in loader:
        if cond is not None:
            batch = cond.label(batch, rows)
        batch = to_policy_batch(batch, camera_keys, pre)
        loss_weights = fw.loss[rows].to(device) if cfg.weighting == "loss" else None
        loss, grad_norm = update_step(
            policy, batch, optimizer, accelerator, scheduler, grad_clip, loss_weights
        )
        step += 1
        bar.update(1)
        loss_value = float(loss)
        if not math.isfinite(loss_value):
            raise DeasError(
                f"fine-tuning diverged: the loss is {loss_value} at step {step} "
                f"(--lr {optimizer.param_groups[0]['lr']}); no policy was saved; lower --lr"
            )
        window.add(loss_value, fw.weights[rows.numpy()])
        if step % cfg.log_every == 0 or step == cfg.steps:
            scalars = window.scalars(
                float(optimizer.param_groups[0]["lr"]), float(grad_norm), accelerator.num_processes, fw.stats
            )
            window = _Window()
            bar.set_postfix(loss=f"{scalars['loss']:.4f}")
            if accelerator.is_main_process:
                scalars_log.log(step, scalars)
        if (step % cfg.save_every == 0 or step == cfg.steps) and accelerator.is_main_process:
            _save(run, core, optimizer, scheduler, step)
    bar.close()
    if accelerator.is_main_process:
        core.eval()
        with run.writing("the fine-tuned policy"):
            _save_final(core, pre, post, out)
        scalars_log.close()
    accelerator.wait_for_everyone()
    # a process group left to the interpreter's exit can abort a rank there (gloo's threads)
    accelerator.end_training()


# ---- checkpoints ------------------------------------------------------------------------------------
def _rng_tensors() -> dict[str, torch.Tensor]:
    out = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            out[f"cuda.{i}"] = s
    return out


def _set_rng(tensors: dict[str, torch.Tensor]) -> None:
    torch.set_rng_state(tensors["torch"])
    if torch.cuda.is_available():
        states = [tensors[k] for k in sorted(tensors) if k.startswith("cuda.")]
        if len(states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(states)


def _scheduler_state(scheduler: Any) -> dict[str, Any] | None:
    if scheduler is None:
        return None
    return {k: v for k, v in scheduler.state_dict().items() if k != "lr_lambdas"}


def _save_final(policy: Any, pre: Any, post: Any, out: Path) -> None:
    """LeRobot's ``save_pretrained`` files, written into a temporary folder and renamed into ``out``
    (the weights last: a folder with ``model.safetensors`` is complete), with the umask's modes."""
    # named .*.tmp, so the next run sweeps what a killed write leaves
    tmp = Path(tempfile.mkdtemp(dir=out, prefix=".final.", suffix=".tmp"))
    try:
        policy.save_pretrained(tmp)
        pre.save_pretrained(tmp)
        post.save_pretrained(tmp)
        files = sorted(p for p in tmp.iterdir() if p.is_file())
        files.sort(key=lambda p: p.name == "model.safetensors")
        for f in files:
            _honour_umask(f)  # safetensors creates its files 0600
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
            os.replace(f, out / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _save(run: RunFolder, core: Any, optimizer: Any, scheduler: Any, step: int) -> Path:
    """The checkpoint of ``step``: weights, optimiser, torch RNG, scheduler (what ``--resume`` restores)."""
    opt_tensors, opt_meta = optimizer_to_tensors(optimizer)
    return run.save(
        step,
        {"model": core.state_dict(), "optimizer": opt_tensors, "rng": _rng_tensors()},
        {"step": step, "optimizer": opt_meta, "scheduler": _scheduler_state(scheduler)},
    )


def _restore(ckpt: Path, policy: Any, optimizer: Any, scheduler: Any) -> tuple[dict, dict]:
    """Load ``ckpt`` into the policy, optimiser, scheduler and torch RNG (a DeasError if it does not fit)."""
    expected = {
        "model": {k: v.shape for k, v in policy.state_dict().items()},
        "optimizer": {},
        "rng": {"torch": None},
    }
    tensors, state = load_checkpoint(ckpt, expected)
    try:
        policy.load_state_dict(tensors["model"])
        optimizer_from_tensors(optimizer, tensors["optimizer"], state["optimizer"])
        if scheduler is not None and state.get("scheduler"):
            scheduler.load_state_dict(
                {**state["scheduler"], "lr_lambdas": [None] * len(optimizer.param_groups)}
            )
        _set_rng(tensors["rng"])
    except (RuntimeError, KeyError, ValueError, TypeError, IndexError) as exc:
        raise DeasError(f"{ckpt}: does not fit this run ({type(exc).__name__}: {exc})") from exc
    return tensors, state


def run(cfg: FinetuneConfig) -> int:
    """``deas-vla finetune``: fine-tune, then say how to load the result."""
    out = finetune(cfg)
    print(
        f"fine-tuned policy saved to {out} (load with PreTrainedPolicy.from_pretrained('{out}') and "
        f"make_pre_post_processors(cfg, pretrained_path='{out}'), or lerobot-eval --policy.path={out})"
    )
    return 0
