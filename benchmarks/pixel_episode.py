"""Pixel evaluation episodes/s with the camera rendered on every step against only where the policy looks, in one process.

The workload is ``deas-vla demo --observation pixels``'s evaluation loop: robosuite Lift (real
physics, headless, ``MUJOCO_GL=egl``) with one camera, chunks of ``--chunk`` actions (the demo's
Diffusion policy executes H = 16), driven by the scripted policy so that the policy's own cost does
not hide the env's. The naive way renders every step, as :func:`run_episode` does when it records
frames (``record=True``, which also keeps the observation dicts, a negligible cost); evaluation
(``record=False``) renders the camera only on the last step of each chunk, the one whose image the
policy reads. Both runs see the same seeds and take the same actions (checked).

Run: ``MUJOCO_GL=egl .venv/bin/python benchmarks/pixel_episode.py [--episodes 4 --size 84 --chunk 16]``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--camera", default="agentview")
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")

    from deas_vla.recipes.robosuite_env import EnvConfig, RobosuiteEnv, run_episode, seeds
    from deas_vla.recipes.scripted import ScriptedPolicy

    env = RobosuiteEnv(EnvConfig(task="Lift", cameras=(args.camera,), camera_size=args.size))
    policy = ScriptedPolicy("Lift", seed=0)

    def chunk_fn(obs: dict) -> np.ndarray:
        return policy(obs, 1)[0][: args.chunk]

    eval_seeds = seeds("dev", args.episodes)
    run_episode(env, chunk_fn, eval_seeds[0], record=False)  # warm-up: EGL context, first render
    rates, actions = {}, {}
    for record in (True, False):
        t0, steps, acts = time.perf_counter(), 0, []
        for seed in eval_seeds:
            policy.reseed(seed)
            ep = run_episode(env, chunk_fn, seed, record=record)
            steps += len(ep)
            acts.append(ep.actions)
        seconds = time.perf_counter() - t0
        rates[record], actions[record] = steps / seconds, np.concatenate(acts)
        print(
            f"{'every step (record=True)' if record else 'at decisions (record=False)':28s} "
            f"{args.episodes} episodes, {steps} steps in {seconds:.1f} s: {rates[record]:.1f} steps/s"
        )
    np.testing.assert_array_equal(actions[True], actions[False])
    print(f"camera at {args.size} px, chunks of {args.chunk}: rendering at decisions only is "
          f"{rates[False] / rates[True]:.2f}x the naive rate (same actions)")
    env.close()


if __name__ == "__main__":
    main()
