"""Evaluate several methods on the same seeds in a pool of worker processes.

Each worker builds the env and one runner per method once (``build(arg)``, a top-level function
so it can be sent to a spawned process), then runs jobs of a few seeds of one method. Results are
put back in seed order, so the outcome does not depend on the number of workers. The reference
method's episodes are kept to trace ``V(s_t)`` along them with a critic ``build`` names.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from deas_vla.recipes.evaluate import Method, decision_stats, evaluate_method, new_result, value_traces
from deas_vla.recipes.stats import MethodResult


@dataclass
class Workbench:
    """What a worker evaluates with: the env, a runner per method name, and the critic (plus its
    embedding key) that traces V along the reference method's episodes (``None``: no traces)."""

    env: Any
    runners: dict[str, Any]
    trace_critic: Any = None
    embedding_key: str | None = None


_WORKER: dict[str, Any] = {}


def _init(build: Callable[[Any], Workbench], arg: Any, threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
    _WORKER["bench"] = build(arg)


def _run(job: tuple[str, tuple[int, ...], bool]) -> dict[str, Any]:
    method, seeds, trace = job
    bench: Workbench = _WORKER["bench"]
    runner = bench.runners[method]
    runner.decisions = []
    keep = trace and bench.trace_critic is not None
    res, eps = evaluate_method(bench.env, runner, method, seeds, progress=False, keep_episodes=keep)
    return {
        "method": method,
        "successes": res.successes,
        "lengths": res.lengths,
        "seconds": res.seconds,
        "decisions": runner.decisions,
        "traces": value_traces(bench.trace_critic, eps, bench.embedding_key) if keep else [],
    }


def evaluate_all(
    build: Callable[[Any], Workbench],
    arg: Any,
    methods: Sequence[Method],
    seeds: Sequence[int],
    n: int,
    workers: int = 1,
    threads: int = 1,
    progress: bool = True,
    reference: str = "base",
) -> tuple[list[MethodResult], list[np.ndarray], list[bool]]:
    """Every method on ``seeds`` in ``workers`` processes (1: in this one). Returns the results in
    ``methods`` order, the V traces along the reference method's episodes and their outcomes."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from tqdm.auto import tqdm

    seeds = [int(s) for s in seeds]
    size = max(1, min(5, len(seeds) // (2 * workers) or 1))
    jobs = [
        (m.name, tuple(seeds[i : i + size]), m.name == reference)
        for m in methods
        for i in range(0, len(seeds), size)
    ]
    bar = tqdm(
        total=len(methods) * len(seeds),
        desc=f"evaluate ({len(methods)} methods)",
        disable=not progress,
        leave=False,
    )
    outs: list[dict[str, Any]] = []
    if workers == 1:
        _init(build, arg, threads)
        for job in jobs:
            outs.append(_run(job))
            bar.update(len(job[1]))
    else:
        with ProcessPoolExecutor(
            workers, mp_context=get_context("spawn"), initializer=_init, initargs=(build, arg, threads)
        ) as pool:
            for job, out in zip(jobs, pool.map(_run, jobs), strict=True):
                outs.append(out)
                bar.update(len(job[1]))
    bar.close()
    results: list[MethodResult] = []
    traces: list[np.ndarray] = []
    trace_success: list[bool] = []
    for m in methods:
        mine = [o for o in outs if o["method"] == m.name]
        r = new_result(m, n)
        r.seeds = list(seeds)
        r.successes = [s for o in mine for s in o["successes"]]
        r.lengths = [k for o in mine for k in o["lengths"]]
        r.seconds = sum(o["seconds"] for o in mine)
        decision_stats(r, [d for o in mine for d in o["decisions"]])
        if m.name == reference:
            traces = [t for o in mine for t in o["traces"]]
            trace_success = list(r.successes) if traces else []
        results.append(r)
    return results, traces, trace_success
