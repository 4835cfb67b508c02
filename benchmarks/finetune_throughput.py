"""``finetune`` throughput against a plain LeRobot loop of the same policy on the same data, in one process.

The plain loop is what a LeRobot user writes: ``LeRobotDataset(delta_timestamps=...)`` +
``DataLoader(shuffle=True)`` + the policy's preprocessor + ``forward`` / ``backward`` / AdamW. Both
train the same fresh LeRobot ``DiffusionPolicy`` (the demo's size: U-Net 32/64/128, H = 16) on the
same LeRobot v3.0 dataset written by lerobot, with batch 64; ``finetune`` samples by AWR weights
from a scores file. Frames/s are measured after a warm-up window, for ``finetune`` with its frame
cache (default) and without it (``cache_frames=False``). Target: >= 0.9x (weighting costs nothing).

Run: ``.venv/bin/python benchmarks/finetune_throughput.py [--steps 60 --episodes 20 --frames 100]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.test_finetune's writers

from tests.test_finetune import write_dataset, write_scores  # noqa: E402


def diffusion_config(folder: Path) -> Path:
    """The demo's small diffusion preset, saved as LeRobot's ``config.json`` in ``folder``."""
    from deas_vla.recipes.demo.diffusion import tiny_diffusion_config

    folder.mkdir(parents=True, exist_ok=True)
    tiny_diffusion_config(horizon=16)._save_pretrained(folder)
    return folder / "config.json"


def plain_loop(dataset: Path, config: Path, steps: int, batch: int, warmup: int) -> float:
    """Frames/s of a hand-written LeRobot training loop (after ``warmup`` steps)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    meta = LeRobotDatasetMetadata("local/bench", root=dataset)
    cfg = PreTrainedConfig.from_pretrained(config.parent)
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(policy.config, dataset_stats=aggregate_stats([meta.stats]))
    ds = LeRobotDataset(
        "local/bench", root=dataset, delta_timestamps=resolve_delta_timestamps(policy.config, meta)
    )
    loader = torch.utils.data.DataLoader(ds, batch_size=batch, shuffle=True, drop_last=True)
    opt = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    policy.train()
    done, t0 = 0, None
    while done < steps:
        for b in loader:
            if done == warmup:
                t0 = time.perf_counter()
            loss, _ = policy.forward(pre(b))
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
            opt.step()
            opt.zero_grad()
            done += 1
            if done == steps:
                break
    return (steps - warmup) * batch / (time.perf_counter() - t0)


def finetune_rate(
    dataset: Path, scores: Path | None, config: Path, out: Path, steps: int, batch: int, warmup: int, **options
) -> float:
    """Frames/s of ``finetune`` from a fresh ``config`` after the first ``warmup`` steps; AWR weights
    from ``scores`` (plain BC without); ``options`` go to ``FinetuneConfig`` (e.g. ``cache_frames``)."""
    from deas_vla.finetune import FinetuneConfig, finetune

    finetune(
        FinetuneConfig(
            dataset=[str(dataset)],
            policy_config=str(config),
            scores=[] if scores is None else [str(scores)],
            mode="bc" if scores is None else "awr",
            steps=steps,
            batch_size=batch,
            log_every=warmup,
            save_every=10**9,
            scheduler=False,
            output=str(out),
            progress=False,
            device="cpu",
            **options,
        )
    )
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    timed = rows[1:]  # after the warm-up window
    frames = sum((r["step"] - p["step"]) * batch for p, r in zip(rows, timed, strict=False))
    seconds = sum(
        (r["step"] - p["step"]) * batch / r["frames_per_s"] for p, r in zip(rows, timed, strict=False)
    )
    return frames / seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ds = write_dataset(
            tmp / "ds", [args.frames] * args.episodes, [e % 2 == 0 for e in range(args.episodes)], 0
        )
        n = args.frames * args.episodes
        scores = write_scores(ds, tmp / "scores", np.random.default_rng(0).normal(size=n))
        config = diffusion_config(tmp / "cfg")
        plain = plain_loop(ds, config, args.steps, args.batch, args.warmup)
        run = (args.steps, args.batch, args.warmup)
        cached = finetune_rate(ds, scores, config, tmp / "ft", *run, cache_frames=True)
        uncached = finetune_rate(ds, scores, config, tmp / "ft2", *run, cache_frames=False)
    print(f"plain LeRobotDataset + DataLoader loop: {plain:8.1f} frames/s")
    print(f"finetune (AWR sampling, frame cache):   {cached:8.1f} frames/s  ratio {cached / plain:.2f}x")
    print(f"finetune (AWR sampling, no cache):      {uncached:8.1f} frames/s  ratio {uncached / plain:.2f}x")


if __name__ == "__main__":
    main()
