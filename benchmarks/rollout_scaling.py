"""Evaluation episodes/s with 1 and 2 workers, on the local process pool and on Ray, measured in one process.

The workload is the demo's evaluation: robosuite Lift (real physics, headless) driven by the
scripted base policy, run by :func:`deas_vla.recipes.parallel.evaluate_all` exactly as
``deas-vla demo`` runs it (``--executor local`` or ``ray``, ``--workers 1|2``, 1 torch thread each).

* Throughput is measured after start-up: each setting runs ``--small`` and ``--episodes`` seeds and
  the rate is the difference in episodes over the difference in wall time, so spawning workers,
  importing robosuite and building the env (a few seconds per worker) cancel out. The wall time of
  the larger run, start-up included, is printed too.
* Scaling efficiency = rate with 2 workers / (2 x rate with 1 worker); on 2 cores at most 1.
* Ray's per-task overhead: the round trip of a no-op task and of a call to a ready actor (what
  each block of seeds costs on top of its episodes), against the time of one episode.

Ray runs on a local instance, ``ray.init(num_cpus=2)`` (``--ray-address`` to use a cluster).

Run: ``MUJOCO_GL=egl python benchmarks/rollout_scaling.py [--episodes 16] [--max-steps 80]``.
"""

from __future__ import annotations

import argparse
import os
import time

from deas_vla.recipes.methods import select_methods
from deas_vla.recipes.parallel import ExecutorOptions, Workbench, evaluate_all, measure_ray_overhead


def build_bench(arg: tuple[str, int]) -> Workbench:
    from deas_vla.recipes.robosuite_env import EnvConfig, RobosuiteEnv
    from deas_vla.recipes.runners import BaseRunner
    from deas_vla.recipes.scripted import ScriptedPolicy

    task, max_steps = arg
    env = RobosuiteEnv(EnvConfig(task=task, max_steps=max_steps))
    return Workbench(env, {"base": BaseRunner(ScriptedPolicy(task, seed=0))})


def timed_eval(arg: tuple[str, int], seeds: list[int], workers: int, executor: ExecutorOptions) -> tuple:
    t0 = time.perf_counter()
    results, _, _ = evaluate_all(
        build_bench,
        arg,
        select_methods(["base"]),
        seeds,
        n=1,
        workers=workers,
        progress=False,
        executor=executor,
    )
    return time.perf_counter() - t0, results[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--episodes", type=int, default=16, help="seeds of the larger run")
    parser.add_argument("--small", type=int, default=4, help="seeds of the smaller run (cancels start-up)")
    parser.add_argument("--max-steps", type=int, default=80, help="episode time limit")
    parser.add_argument(
        "--ray-address", default=None, help="a Ray cluster (default: a local ray.init(num_cpus=2))"
    )
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    arg = (args.task, args.max_steps)
    seeds = list(range(5000, 5000 + args.episodes))
    local, ray_opts = ExecutorOptions(), ExecutorOptions(executor="ray", ray_address=args.ray_address)

    import ray

    t0 = time.perf_counter()
    if args.ray_address:
        ray.init(address=args.ray_address, include_dashboard=False, logging_level="ERROR")
    else:
        ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR")
    ray_start = time.perf_counter() - t0
    print(
        f"{args.task}, scripted base policy, time limit {args.max_steps} steps, {os.cpu_count()} CPUs, "
        f"runs of {args.small} and {args.episodes} episodes; ray {ray.__version__} started in {ray_start:.1f} s"
    )
    rate: dict[tuple[str, int], float] = {}
    outcomes = {}
    for name, opts in (("local", local), ("ray", ray_opts)):
        for workers in (1, 2):
            t_small, _ = timed_eval(arg, seeds[: args.small], workers, opts)
            t_big, res = timed_eval(arg, seeds, workers, opts)
            rate[name, workers] = (args.episodes - args.small) / max(t_big - t_small, 1e-9)
            outcomes[name, workers] = (res.successes, res.lengths)
            print(
                f"  {name:5s} {workers} worker(s): {rate[name, workers]:.2f} episodes/s after start-up; "
                f"{args.episodes} episodes in {t_big:.1f} s wall ({args.episodes / t_big:.2f}/s with start-up)"
            )
    assert len(set(map(str, outcomes.values()))) == 1, "the executors disagree on the outcomes"
    episode_s = 1.0 / rate["local", 1]
    over = measure_ray_overhead(ray_opts)
    ray.shutdown()

    print("ratios:")
    for name in ("local", "ray"):
        eff = rate[name, 2] / (2 * rate[name, 1])
        print(
            f"  {name}: 2 workers / 1 worker = {rate[name, 2] / rate[name, 1]:.2f}x (scaling efficiency {eff:.0%})"
        )
    for workers in (1, 2):
        print(f"  ray / local, {workers} worker(s): {rate['ray', workers] / rate['local', workers]:.2f}x")
    print(
        f"  Ray per-task overhead: {over['task_s'] * 1e3:.2f} ms per no-op task, {over['actor_call_s'] * 1e3:.2f} ms "
        f"per actor call = {over['actor_call_s'] / episode_s:.2%} of one episode ({episode_s:.2f} s)"
    )
    print("  outcomes identical across executors and worker counts: yes")


if __name__ == "__main__":
    main()
