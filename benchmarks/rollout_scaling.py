"""Evaluation episodes/s with 1 and 2 workers, on the local process pool and on Ray, measured in one process.

The workload is the demo's evaluation: robosuite Lift (real physics, headless) driven by the
scripted base policy, run by :func:`deas_vla.recipes.parallel.evaluate_all` exactly as
``deas-vla demo`` runs it (``--executor local`` or ``ray``, ``--workers 1|2``, 1 torch thread each).

* Throughput is measured inside the workers: every episode's own wall time is taken in the worker
  that runs it (:class:`~deas_vla.recipes.methods.EpisodeRecord` ``seconds``), so spawning workers,
  importing robosuite and building the env (a few seconds per worker) are not counted. With ``W``
  workers each busy for the whole evaluation, the rate is ``W x episodes / (summed episode
  seconds)``. The wall time of each run, start-up included, is printed too.
* Each setting runs ``--repeats`` times; the median and the spread (min..max) are printed.
* Scaling efficiency = rate with 2 workers / (2 x rate with 1 worker) = mean episode time with 1
  worker / with 2; above 100% it is noise (a 2-core machine cannot do better than 2x), so it is
  refused and the spread printed instead.
* Ray's per-task overhead: the round trip of a no-op task and of a call to a ready actor (what
  each block of seeds costs on top of its episodes), against the time of one episode.

Ray runs on a local instance, ``ray.init(num_cpus=2)`` (``--ray-address`` to use a cluster).

Run: ``MUJOCO_GL=egl python benchmarks/rollout_scaling.py [--episodes 16] [--repeats 3] [--max-steps 80]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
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
    """``(wall seconds, result)`` of one evaluation of the base policy on ``seeds``; the result's
    ``seconds`` is the sum of the episodes' own times, taken inside the workers."""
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


def spread(values: list[float], digits: int = 2) -> str:
    """``median (min..max)`` of ``values``."""
    return f"{statistics.median(values):.{digits}f} ({min(values):.{digits}f}..{max(values):.{digits}f})"


def efficiency_line(name: str, one: list[float], two: list[float]) -> str:
    """The 2-worker / 1-worker ratio and scaling efficiency from the rates of each repeat; an
    efficiency above 100% is refused (it is noise), with the spread of both rates."""
    ratio = statistics.median(two) / statistics.median(one)
    eff = ratio / 2
    if eff > 1.0:
        return (
            f"  {name}: 2 workers / 1 worker = {ratio:.2f}x, an efficiency above 100% on 2 workers is noise, not "
            f"a measurement (episodes/s, 1 worker {spread(one)}, 2 workers {spread(two)}): run more --episodes "
            f"or --repeats on an idle machine"
        )
    return f"  {name}: 2 workers / 1 worker = {ratio:.2f}x (scaling efficiency {eff:.0%})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--episodes", type=int, default=16, help="seeds of each run")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each setting (median and spread)")
    parser.add_argument("--max-steps", type=int, default=80, help="episode time limit")
    parser.add_argument(
        "--ray-address", default=None, help="a Ray cluster (default: a local ray.init(num_cpus=2))"
    )
    args = parser.parse_args()
    if args.episodes < 2 or args.repeats < 1:
        parser.error("--episodes must be >= 2 and --repeats >= 1")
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
        f"{args.repeats} runs of {args.episodes} episodes per setting; ray {ray.__version__} started in "
        f"{ray_start:.1f} s"
    )
    rates: dict[tuple[str, int], list[float]] = {}
    outcomes = {}
    for name, opts in (("local", local), ("ray", ray_opts)):
        for workers in (1, 2):
            walls = []
            for _ in range(args.repeats):
                wall, res = timed_eval(arg, seeds, workers, opts)
                walls.append(wall)
                rates.setdefault((name, workers), []).append(workers * args.episodes / res.seconds)
                outcomes[name, workers, len(walls)] = (res.successes, res.lengths)
            print(
                f"  {name:5s} {workers} worker(s): {spread(rates[name, workers])} episodes/s in the workers; "
                f"{args.episodes} episodes in {spread(walls, 1)} s wall (start-up included)"
            )
    assert len(set(map(str, outcomes.values()))) == 1, "the executors disagree on the outcomes"
    episode_s = 1.0 / statistics.median(rates["local", 1])
    over = measure_ray_overhead(ray_opts)
    ray.shutdown()

    print("ratios (medians):")
    for name in ("local", "ray"):
        print(efficiency_line(name, rates[name, 1], rates[name, 2]))
    for workers in (1, 2):
        ratio = statistics.median(rates["ray", workers]) / statistics.median(rates["local", workers])
        print(f"  ray / local, {workers} worker(s): {ratio:.2f}x")
    print(
        f"  Ray per-task overhead: {over['task_s'] * 1e3:.2f} ms per no-op task, {over['actor_call_s'] * 1e3:.2f} ms "
        f"per actor call = {over['actor_call_s'] / episode_s:.2%} of one episode ({episode_s:.2f} s)"
    )
    print("  outcomes identical across executors, worker counts and repeats: yes")


if __name__ == "__main__":
    main()
