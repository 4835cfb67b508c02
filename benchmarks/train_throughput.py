"""Critic-training throughput, as ratios measured in one process.

(a) The chunk-batch pipeline alone (no model): deas-vla's chunk index against what a LeRobot user
    would write, ``LeRobotDataset(..., delta_timestamps=...)`` + ``torch.utils.data.DataLoader``,
    on the same LeRobot v3.0 dataset written by lerobot itself. Target: >= 20x.
(b) End-to-end ``train_critic`` samples/s against a pure-tensor loop of the same critic on
    pre-made tensors (paper size: 2x512x4 Q, 256x4 V, 2048-d embedding, H = 16, A = 12,
    batch 256). Target: >= 50%.

Run: ``.venv/bin/python benchmarks/train_throughput.py [--episodes 40 --frames 250]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

H, A, P, FPS = 16, 12, 16, 20


def write_dataset(root: Path, episodes: int, frames: int, emb_dim: int) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (P,), "names": None},
        "observation.embedding": {"dtype": "float32", "shape": (emb_dim,), "names": None},
        "action": {"dtype": "float32", "shape": (A,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create("bench/rollouts", fps=FPS, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for e in range(episodes):
        success = e % 3 == 0
        for t in range(frames):
            last = t == frames - 1
            ds.add_frame({
                "observation.state": rng.normal(size=P).astype(np.float32),
                "observation.embedding": rng.normal(size=emb_dim).astype(np.float32),
                "action": rng.normal(size=A).astype(np.float32),
                "next.reward": np.array([float(success and last)], np.float32),
                "next.success": np.array([success and last]),
                "next.done": np.array([last]),
                "task": "bench",
            })
        ds.save_episode()
    ds.finalize()


def naive_items_per_s(root: Path, batches: int, batch_size: int, workers: int) -> float:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    delta = {"action": [i / FPS for i in range(H)], "observation.state": [0.0, H / FPS],
             "observation.embedding": [0.0, H / FPS], "next.reward": [i / FPS for i in range(H)]}
    ds = LeRobotDataset("bench/rollouts", root=root, delta_timestamps=delta)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=workers,
                                         generator=torch.Generator().manual_seed(0))
    it = iter(loader)
    next(it)  # worker start-up and first batch are not counted
    t0 = time.perf_counter()
    for _ in range(batches):
        b = next(it)
    dt = time.perf_counter() - t0
    assert b["action"].shape[1:] == (H, A)
    return batches * batch_size / dt


def ours_items_per_s(root: Path, batches: int, batch_size: int) -> tuple[float, float]:
    from deas_vla.data.load import load_rollouts
    from deas_vla.train import TrainConfig, prepare_data

    t0 = time.perf_counter()
    r = load_rollouts(root, embedding_key="observation.embedding")
    data = prepare_data(TrainConfig(dataset=str(root), horizon=H, embedding_key="observation.embedding"), r)
    build = time.perf_counter() - t0
    g = torch.Generator().manual_seed(0)
    data.train.sample(batch_size, g)
    t0 = time.perf_counter()
    for _ in range(batches):
        b = data.train.sample(batch_size, g)
    dt = time.perf_counter() - t0
    assert b.chunks.shape[1:] == (H, A)
    return batches * batch_size / dt, build


def end_to_end(steps: int, batch_size: int, emb_dim: int) -> tuple[float, float]:
    from deas_vla import Critic, CriticConfig
    from deas_vla.data.episodes import Rollouts
    from deas_vla.objective import Learner
    from deas_vla.train import TrainConfig, train_critic

    rng = np.random.default_rng(0)
    n_ep, length = 60, 200
    t = n_ep * length
    succ = np.zeros(t, bool)
    succ[np.arange(length - 1, t, length)[::2]] = True
    r = Rollouts(source="<bench>", format="memory", action=rng.normal(size=(t, A)).astype(np.float32),
                 state=rng.normal(size=(t, P)).astype(np.float32), episode_index=np.arange(n_ep),
                 episode_starts=np.arange(0, t, length), episode_lengths=np.full(n_ep, length),
                 success=succ, embedding=rng.normal(size=(t, emb_dim)).astype(np.float32))
    with tempfile.TemporaryDirectory() as tmp:
        # throughput is logged per window: the second window of steps // 2 excludes the warm-up
        cfg = TrainConfig(output=tmp, steps=steps, batch_size=batch_size, horizon=H, embedding_key="emb",
                          save_every=10**9, eval_every=10**9, log_every=steps // 2, progress=False, val_fraction=0.0)
        train_critic(cfg, r)
        rows = [json.loads(x) for x in (Path(tmp) / "metrics.jsonl").read_text().splitlines()]
        ours = [r["samples_per_s"] for r in rows if "samples_per_s" in r][-1]
    # the same critic and optimiser on one batch of pre-made tensors: no data pipeline at all
    torch.manual_seed(0)
    critic = Critic(CriticConfig(embedding_dim=emb_dim, state_dim=P, action_dim=A, horizon=H, v_min=-60, v_max=0))
    learner = Learner(critic, 0.7)
    opt = torch.optim.AdamW([p for p in learner.parameters() if p.requires_grad], lr=3e-4)
    from deas_vla.data.chunks import ChunkBatch

    b = ChunkBatch(torch.randn(batch_size, emb_dim), torch.randn(batch_size, P), torch.randn(batch_size, H, A),
                   torch.randn(batch_size), torch.full((batch_size,), 0.85), torch.randn(batch_size, emb_dim),
                   torch.randn(batch_size, P))
    for i in range(steps):
        if i == steps // 2:
            t0 = time.perf_counter()
        loss, _ = learner(b)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        learner.update_target(0.005)
    pure = (steps - steps // 2) * batch_size / (time.perf_counter() - t0)
    return ours, pure


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--frames", type=int, default=250)
    ap.add_argument("--pipeline-emb-dim", type=int, default=512)
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--steps", type=int, default=60)
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "rollouts"
        t0 = time.perf_counter()
        write_dataset(root, args.episodes, args.frames, args.pipeline_emb_dim)
        print(f"wrote {args.episodes} x {args.frames} frames with lerobot in {time.perf_counter() - t0:.1f}s")
        naive0 = naive_items_per_s(root, args.batches, 256, 0)
        naive2 = naive_items_per_s(root, args.batches, 256, 2)
        ours, build = ours_items_per_s(root, 200, 256)
    print(f"(a) chunk batches (H={H}, next state, {args.pipeline_emb_dim}-d embedding, batch 256):")
    print(f"    LeRobotDataset+DataLoader: {naive0:,.0f} items/s (0 workers), {naive2:,.0f} items/s (2 workers)")
    print(f"    deas-vla chunk index:      {ours:,.0f} items/s (one-off load + index {build:.2f}s)")
    print(f"    ratio vs best naive: {ours / max(naive0, naive2):,.0f}x   (target >= 20x)")
    e2e, pure = end_to_end(args.steps, 256, 2048)
    print("(b) training, paper-size critic (2x512x4 Q, 256x4 V, 2048-d embedding, H=16, A=12, batch 256):")
    print(f"    pure-tensor loop: {pure:,.0f} samples/s   train_critic: {e2e:,.0f} samples/s")
    print(f"    ratio: {e2e / pure:.0%}   (target >= 50%)")


if __name__ == "__main__":
    main()
