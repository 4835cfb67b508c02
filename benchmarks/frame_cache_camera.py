"""``finetune``'s frame cache on a camera dataset against decoding every frame at every step, in one process.

The naive way is what ``LeRobotDataset`` does on its own: every read decodes the frame from the
episode's video. ``finetune`` keeps decoded camera images as uint8 (``--camera-cache-mb``), so a
frame is decoded once. Both train the demo's pixel Diffusion policy (LeRobot's ResNet-18, random
weights, U-Net 32/64/128, H = 16) from a fresh config on the same LeRobot v3.0 video dataset,
``embed_throughput``'s moving images written by lerobot, at 64 px and batch 32 as ``deas-vla demo
--observation pixels --quick``.
Frames/s are measured after a warm-up window long enough for the cache to hold almost every frame.
It also prints the cost of one read, decoded and cached.

Run: ``.venv/bin/python benchmarks/frame_cache_camera.py [--steps 70 --warmup 40 --episodes 8]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.embed_throughput import CAMERA, write_dataset  # noqa: E402
from benchmarks.finetune_throughput import finetune_rate  # noqa: E402


def read_costs(dataset: Path) -> tuple[float, float]:
    """Seconds per read: the first pass decodes every frame, the second reads the cache."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from deas_vla.finetune import FrameSource

    ds = LeRobotDataset("deas/bench", root=dataset, delta_timestamps={"action": [i / 20 for i in range(16)]})
    source = FrameSource([ds], cache=True, camera_cache_mb=2048)
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        for row in range(len(source)):
            source[row]
        times.append((time.perf_counter() - t0) / len(source))
    return times[0], times[1]


def main() -> None:
    from deas_vla.recipes.demo.diffusion import write_policy_config

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=70)
    ap.add_argument("--warmup", type=int, default=40)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ds = write_dataset(tmp / "ds", args.episodes, args.frames, args.size)
        decoded, cached = read_costs(ds)
        config = write_policy_config(
            tmp / "cfg",
            state_dim=8,
            env_dim=None,
            action_dim=7,
            horizon=16,
            camera=CAMERA.removeprefix("observation.images."),
            camera_size=args.size,
        )
        run = (args.steps, args.batch, args.warmup)
        naive = finetune_rate(ds, None, config, tmp / "naive", *run, camera_cache_mb=0)
        fast = finetune_rate(ds, None, config, tmp / "cache", *run, camera_cache_mb=2048)
    n = args.episodes * args.frames
    print(
        f"one read of a {args.size} px frame: decoded {decoded * 1e3:.2f} ms, cached {cached * 1e3:.3f} ms "
        f"({decoded / cached:.0f}x), {n} frames"
    )
    print(f"finetune, every frame decoded (--camera-cache-mb 0): {naive:7.1f} frames/s")
    print(
        f"finetune, decoded frames cached as uint8:            {fast:7.1f} frames/s  ratio {fast / naive:.2f}x"
    )


if __name__ == "__main__":
    main()
