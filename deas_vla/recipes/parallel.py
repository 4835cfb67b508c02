"""Evaluate several methods on the same seeds, and collect rollouts, on a process pool or on Ray.

Each worker builds the env and one runner per method once (``build(arg)``, a top-level function
so it can be sent to a spawned process or a Ray worker), then runs jobs: a block of a few seeds
of one method, returning their records (outcome, length, decision statistics, V traces). Results
are put back in seed order, so the outcome depends neither on the number of workers nor on the
executor. The reference method's episodes are kept to trace ``V(s_t)`` along them with a critic
``build`` names.

Executors (:class:`ExecutorOptions`, three flags a recipe config inherits)::

    --executor local                 a pool of ``workers`` spawned processes (the default; 1: this process)
    --executor ray [--ray-address A] one Ray actor per worker: A = auto (the running cluster),
                                     host:port or ray://host:port; no address: a local Ray instance
    --gpus-per-worker G              GPUs each Ray worker asks for (VLA evaluation); 0 on CPU

API for a recipe (the demo does exactly this; RoboCasa wires it the same way)::

    @dataclass
    class MyConfig(ExecutorOptions):              # adds --executor, --ray-address, --gpus-per-worker
        workers: int = option(2, help="evaluation processes")
        ...

    results, traces, ok = evaluate_all(build_workbench, cfg, methods, seeds, n,
                                       workers=cfg.workers, threads=cfg.threads, executor=cfg)
    col = collect(env, runner, root, episodes, ...,
                  episode_source=episode_source(cfg, make_env, runner, workers=cfg.workers))

``build_workbench(cfg) -> Workbench`` runs in every worker. ``episode_source`` returns ``None``
for the local executor (``collect`` runs the episodes itself, in this process) and, for Ray, a function
``seeds -> iterator of Episode`` in seed order: the episodes run on Ray workers (``make_env()``
and a pickled copy of the policy, reseeded per episode, as ``collect`` does) and ``collect``
writes the LeRobot dataset from the driver (one writer), so resume-after-interrupt is unchanged.

On Ray, a worker that dies mid-block (a crash, an OOM kill, a lost node) is replaced and its
block is run again from its first seed; a block's records are only kept when the whole block
returns, so nothing is counted twice. The rerun is stated in the log; a block whose worker dies
:data:`MAX_TRIES` times is an error. An exception raised by the env or the policy in a worker is
raised as is. A Ray address that does not answer is one error before any work. Importing this
module does not import ray.
"""

from __future__ import annotations

import os
import socket
import sys
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from deas_vla.config import option
from deas_vla.errors import DeasError, require
from deas_vla.recipes.methods import EpisodeRecord, Method, evaluate_method, records_result, value_traces
from deas_vla.recipes.stats import MethodResult

EXECUTORS = ("local", "ray")
#: a block whose Ray worker dies this many times stops the run
MAX_TRIES = 3


@dataclass
class ExecutorOptions:
    """Where rollouts and evaluation episodes run; a recipe's config inherits these three flags
    (a subclass that defines ``__post_init__`` calls ``super().__post_init__()``)."""

    executor: str = option(
        "local",
        help="where episodes run: local (a process pool of --workers) or ray (one Ray actor per worker)",
        choices=EXECUTORS,
    )
    ray_address: str | None = option(
        None,
        help="Ray cluster for --executor ray: auto (the running one), host:port or ray://host:port "
        "(default: start a local Ray instance)",
    )
    gpus_per_worker: float = option(0.0, help="GPUs each Ray worker asks for (VLA evaluation); 0 on CPU")

    def __post_init__(self) -> None:
        self.check_executor()

    def check_executor(self) -> None:
        """Refuse a bad combination with one message."""
        if self.executor not in EXECUTORS:
            raise DeasError(f"unknown --executor {self.executor!r}; valid: {', '.join(EXECUTORS)}")
        if self.gpus_per_worker < 0:
            raise DeasError(f"--gpus-per-worker must be >= 0, got {self.gpus_per_worker}")
        if self.executor != "ray" and (self.ray_address is not None or self.gpus_per_worker):
            raise DeasError("--ray-address and --gpus-per-worker need --executor ray")


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---- the work one worker does ---------------------------------------------------------------------
@dataclass
class Workbench:
    """What a worker evaluates with: the env, a runner per method name, and the critic (plus its
    embedding key) that traces V along the reference method's episodes (``None``: no traces)."""

    env: Any
    runners: dict[str, Any]
    trace_critic: Any = None
    embedding_key: str | None = None


_WORKER: dict[str, Any] = {}


def pool_threads(threads: int, workers: int, cpus: int | None = None) -> int:
    """Torch threads for each of ``workers`` local pool processes: ``threads``, but no more than the
    ``cpus`` (default: this process's CPUs) shared out, so that a pool never oversubscribes the cores
    (``--threads 2`` with 2 workers on 2 cores made a pixel evaluation about 3x slower)."""
    if cpus is None:
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(int(threads), int(cpus) // max(1, int(workers))))


def _init(build: Callable[[Any], Any], arg: Any, threads: int) -> None:
    """Build this worker's bench. What the build raises is kept and raised by the worker's first
    job instead (:func:`_bench`), so it reaches the driver as that job's error, the worker's own
    one line, rather than as a broken pool and a traceback printed by each worker."""
    import torch

    _WORKER.clear()
    torch.set_num_threads(threads)
    try:
        _WORKER["bench"] = build(arg)
    except Exception as exc:
        _WORKER["error"] = exc


def _bench() -> Any:
    if "error" in _WORKER:
        raise _WORKER["error"]
    return _WORKER["bench"]


def _run(job: tuple[str, tuple[int, ...], bool]) -> list[EpisodeRecord]:
    """The records of one block of seeds of one method (V traced along them for the reference)."""
    method, seeds, trace = job
    bench: Workbench = _bench()
    runner = bench.runners[method]
    keep = trace and bench.trace_critic is not None
    out = []
    for seed in seeds:
        runner.decisions = []
        res, eps = evaluate_method(bench.env, runner, method, [seed], progress=False, keep_episodes=keep)
        out.append(
            EpisodeRecord(
                seed=int(seed),
                success=bool(res.successes[0]),
                length=int(res.lengths[0]),
                seconds=res.seconds,
                decisions=[(float(d["spread"]), float(d["diversity"])) for d in runner.decisions],
                trace=value_traces(bench.trace_critic, eps, bench.embedding_key)[0] if keep else None,
            )
        )
    return out


def _collector(make: tuple[Callable[[], Any], Any]) -> tuple[Any, Any]:
    make_env, policy = make
    return make_env(), policy


def _run_episodes(seeds: tuple[int, ...]) -> list[Any]:
    """The episodes of ``seeds`` with the worker's (env, policy), each policy reseeded first (as ``collect`` does)."""
    from deas_vla.recipes.robosuite_env import run_episode

    env, policy = _bench()
    out = []
    for seed in seeds:
        policy.reset(int(seed))
        out.append(run_episode(env, policy, int(seed)))
    return out


# ---- Ray ------------------------------------------------------------------------------------------
def _ray_errors(ray: Any) -> tuple[type[BaseException], ...]:
    """The Ray exceptions that mean the worker (not the code it ran) is gone."""
    names = ("RayActorError", "WorkerCrashedError", "OutOfMemoryError", "NodeDiedError", "ObjectLostError")
    return tuple(getattr(ray.exceptions, n) for n in names if hasattr(ray.exceptions, n))


def _check_address(address: str) -> None:
    """DeasError unless the Ray cluster at ``address`` (``auto``, ``host:port``) answers on TCP
    within 5 s (``ray.init`` itself retries a dead address for minutes)."""
    if address.startswith("ray://"):
        target = address[len("ray://") :]
    else:
        try:
            from ray._private.services import canonicalize_bootstrap_address_or_die

            target = canonicalize_bootstrap_address_or_die(address)
        except ConnectionError as exc:
            raise DeasError(
                f"--ray-address {address}: {str(exc).splitlines()[0]} (start one with `ray start --head`, "
                "or leave --ray-address out to start a local Ray instance)"
            ) from None
        except ImportError:  # a Ray without that helper: check host:port ourselves
            target = address
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit():
        raise DeasError(f"--ray-address {address}: expected auto, host:port or ray://host:port")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=5):
            pass
    except OSError as exc:
        # Ray turns 127.0.0.1 / localhost into this node's IP: name what the user gave, then that
        shown = target if address == "auto" else address
        resolved = "" if address.endswith(target) or target == shown else f" (which Ray resolves to {target})"
        raise DeasError(
            f"--ray-address {address}: no Ray cluster answers at {shown}{resolved} ({exc.strerror or exc}); "
            "start one with `ray start --head`, or leave --ray-address out to start a local Ray instance"
        ) from None


@contextmanager
def ray_session(options: ExecutorOptions) -> Iterator[Any]:
    """The ``ray`` module, connected: to ``options.ray_address``, to the instance this process
    already started (``ray.init`` before), or to a local instance started here (and shut down after)."""
    ray = require("ray", "ray", "--executor ray")
    if ray.is_initialized():
        yield ray
        return
    address = options.ray_address
    if address:
        _check_address(address)
    try:
        ray.init(address=address or None, include_dashboard=False, logging_level="ERROR", log_to_driver=True)
    except (ConnectionError, RuntimeError, TimeoutError, ValueError) as exc:
        raise DeasError(
            f"cannot start or reach Ray (--ray-address {address}): {str(exc).splitlines()[0]}"
        ) from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _worker_count(ray: Any, workers: int, cpus: float, gpus: float) -> int:
    """How many workers of ``cpus`` + ``gpus`` the cluster can hold at once (at most ``workers``)."""
    have = ray.cluster_resources()
    fits = [workers, int(have.get("CPU", 0) // cpus) if cpus else workers]
    if gpus:
        if have.get("GPU", 0) < gpus:
            raise DeasError(
                f"--gpus-per-worker {gpus:g}: the Ray cluster has {have.get('GPU', 0):g} GPU(s); lower it "
                "(0 on CPU) or add GPU nodes"
            )
        fits.append(int(have["GPU"] // gpus))
    n = max(1, min(fits))
    if n < workers:
        _say(f"ray: the cluster holds {n} worker(s) of {cpus:g} CPU + {gpus:g} GPU at once, not {workers}")
    return n


def ray_imap(
    options: ExecutorOptions,
    build: Callable[[Any], Any],
    arg: Any,
    fn: Callable[[Any], Any],
    jobs: Sequence[Any],
    workers: int,
    threads: int = 1,
    describe: Callable[[Any], str] = str,
) -> Iterator[tuple[int, Any]]:
    """``(i, fn(jobs[i]))`` as each job finishes, on ``workers`` Ray actors that each ran
    ``build(arg)`` once (with ``threads`` torch threads). A job whose actor dies is rerun from the
    start on a new actor (said in the log, :data:`MAX_TRIES` tries), so each job is yielded once.
    Closing the iterator (or an interrupt) cancels what is running and stops the actors."""
    with ray_session(options) as ray:
        lost = _ray_errors(ray)
        cpus, gpus = float(threads), float(options.gpus_per_worker)

        @ray.remote(num_cpus=cpus, num_gpus=gpus, max_restarts=0)
        class Worker:
            def __init__(self) -> None:
                self.ready = False

            def call(self, job: Any) -> Any:
                if not self.ready:  # built in the first call: its errors come back as the job's
                    _init(build, arg, threads)
                    self.ready = True
                return fn(job)

        n = min(len(jobs), _worker_count(ray, workers, cpus, gpus))
        actors = [Worker.remote() for _ in range(n)]
        todo = deque(range(len(jobs)))
        tries = [0] * len(jobs)
        running: dict[Any, tuple[int, int]] = {}

        def submit(a: int) -> None:
            if todo:
                j = todo.popleft()
                tries[j] += 1
                running[actors[a].call.remote(jobs[j])] = (a, j)

        try:
            for a in range(n):
                submit(a)
            while running:
                [ref], _ = ray.wait(list(running), num_returns=1)
                a, j = running.pop(ref)
                try:
                    out = ray.get(ref)
                except lost as exc:
                    reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                    if tries[j] >= MAX_TRIES:
                        raise DeasError(
                            f"ray: the worker running {describe(jobs[j])} died {tries[j]} times; giving up "
                            f"(last: {type(exc).__name__}: {reason[:200]})"
                        ) from None
                    _say(
                        f"ray: the worker running {describe(jobs[j])} died ({type(exc).__name__}); "
                        f"rerunning those seeds on a new worker (try {tries[j] + 1} of {MAX_TRIES})"
                    )
                    ray.kill(actors[a])
                    actors[a] = Worker.remote()
                    todo.appendleft(j)
                    submit(a)
                    continue
                except ray.exceptions.RayTaskError as exc:  # the env or policy raised: raise it as is
                    cause = getattr(exc, "cause", None)
                    raise (cause if isinstance(cause, BaseException) else exc) from None
                submit(a)
                yield j, out
        finally:  # what is still running stops with its actor
            for actor in actors:
                ray.kill(actor)


# ---- evaluation -----------------------------------------------------------------------------------
def _describe(job: tuple[str, tuple[int, ...], bool]) -> str:
    method, seeds, _ = job
    return f"{method} seeds {seeds[0]}..{seeds[-1]}" if len(seeds) > 1 else f"{method} seed {seeds[0]}"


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
    executor: ExecutorOptions | None = None,
    on_method: Callable[[str, list[EpisodeRecord]], Any] | None = None,
) -> tuple[list[MethodResult], list[np.ndarray], list[bool]]:
    """Every method on ``seeds`` in ``workers`` processes (local executor, 1: in this one) or Ray
    actors (``executor.executor == "ray"``). Returns the results in ``methods`` order, the V traces
    along the reference method's episodes and their outcomes; identical for every executor and
    worker count. ``on_method(name, records)`` is called as soon as all of one method's seeds are
    done, with its :class:`~deas_vla.recipes.methods.EpisodeRecord` list in seed order (traced
    for the reference only), e.g. to keep them."""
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
    left = Counter(job[0] for job in jobs)
    outs: dict[int, list[EpisodeRecord]] = {}

    def records_of(name: str) -> list[EpisodeRecord]:  # in job order, i.e. seed order
        return [e for j in range(len(jobs)) if jobs[j][0] == name for e in outs[j]]

    for j, out in _job_outputs(build, arg, jobs, workers, threads, executor):
        outs[j] = out
        bar.update(len(jobs[j][1]))
        name = jobs[j][0]
        left[name] -= 1
        if on_method is not None and left[name] == 0:
            on_method(name, records_of(name))
    bar.close()
    return merge_results(methods, seeds, n, {m.name: records_of(m.name) for m in methods}, reference)


def _job_outputs(
    build: Callable[[Any], Workbench],
    arg: Any,
    jobs: Sequence[tuple[str, tuple[int, ...], bool]],
    workers: int,
    threads: int,
    executor: ExecutorOptions | None,
) -> Iterator[tuple[int, dict[str, Any]]]:
    """``(j, record of jobs[j])`` as the jobs finish (in job order, but for Ray)."""
    if executor is not None and executor.executor == "ray":
        yield from ray_imap(executor, build, arg, _run, jobs, workers, threads, describe=_describe)
    elif workers == 1:
        _init(build, arg, threads)
        for j, job in enumerate(jobs):
            yield j, _run(job)
    else:
        from concurrent.futures import ProcessPoolExecutor
        from multiprocessing import get_context

        with ProcessPoolExecutor(
            workers,
            mp_context=get_context("spawn"),
            initializer=_init,
            initargs=(build, arg, pool_threads(threads, workers)),
        ) as pool:
            yield from enumerate(pool.map(_run, jobs))


def merge_results(
    methods: Sequence[Method],
    seeds: Sequence[int],
    n: int,
    records: dict[str, Sequence[EpisodeRecord]],
    reference: str,
) -> tuple[list[MethodResult], list[np.ndarray], list[bool]]:
    """The per-method results from each method's episode ``records`` (in seed order), the V traces
    along the reference method's episodes and their outcomes (empty where it was not traced)."""
    results: list[MethodResult] = []
    traces: list[np.ndarray] = []
    trace_success: list[bool] = []
    for m in methods:
        mine = list(records.get(m.name, ()))
        if [e.seed for e in mine] != [int(s) for s in seeds]:  # a block counted twice or lost: never silently
            raise DeasError(f"{m.name}: {len(mine)} outcomes for {len(seeds)} seeds, or not in seed order")
        r = records_result(m, n, mine)
        if m.name == reference and mine and all(e.trace is not None for e in mine):
            traces = [np.asarray(e.trace, dtype=np.float64) for e in mine]
            trace_success = list(r.successes)
        results.append(r)
    return results, traces, trace_success


# ---- collection -----------------------------------------------------------------------------------
def episode_source(
    options: ExecutorOptions,
    make_env: Callable[[], Any],
    policy: Any,
    workers: int = 2,
    threads: int = 1,
    block: int = 2,
) -> Callable[[Sequence[int]], Iterator[Any]] | None:
    """For ``collect(..., episode_source=...)``: a function ``seeds -> iterator of Episode`` in seed
    order, run by ``workers`` local processes or, with ``--executor ray``, Ray actors; ``None``
    (collect in this process) for one local worker. ``make_env()`` (e.g.
    ``functools.partial(RobosuiteEnv, env.config)``) and ``policy`` (an ``EpisodePolicy``,
    pickled) are sent to each worker, which runs blocks of ``block`` seeds; the driver receives
    whole episodes and writes them itself, so an interrupted collection resumes as a local one."""
    if options.executor != "ray" and workers <= 1:
        return None

    def blocks_of(seeds: Sequence[int]) -> list[tuple[int, ...]]:
        seeds = [int(s) for s in seeds]
        return [tuple(seeds[i : i + block]) for i in range(0, len(seeds), block)]

    def local(seeds: Sequence[int]) -> Iterator[Any]:
        from concurrent.futures import ProcessPoolExecutor
        from multiprocessing import get_context

        with ProcessPoolExecutor(
            workers,
            mp_context=get_context("spawn"),
            initializer=_init,
            initargs=(_collector, (make_env, policy), pool_threads(threads, workers)),
        ) as pool:
            futures = [pool.submit(_run_episodes, b) for b in blocks_of(seeds)]
            try:
                for future in futures:  # in seed order
                    yield from future.result()
            finally:
                for future in futures:
                    future.cancel()

    def on_ray(seeds: Sequence[int]) -> Iterator[Any]:
        blocks = blocks_of(seeds)
        held: dict[int, list[Any]] = {}
        nxt = 0
        run = ray_imap(
            options,
            _collector,
            (make_env, policy),
            _run_episodes,
            blocks,
            workers,
            threads,
            describe=lambda b: f"collection seeds {b[0]}..{b[-1]}",
        )
        try:
            for j, episodes in run:
                held[j] = episodes
                while nxt in held:  # in seed order, whatever order the blocks finish in
                    yield from held.pop(nxt)
                    nxt += 1
        finally:
            run.close()

    return on_ray if options.executor == "ray" else local


def measure_ray_overhead(options: ExecutorOptions, calls: int = 200) -> dict[str, float]:
    """Seconds per no-op Ray round trip: a task, and a call of a ready actor (for the benchmark)."""
    with ray_session(options) as ray:

        @ray.remote(num_cpus=1)
        def noop(x: Any) -> Any:
            return x

        @ray.remote(num_cpus=1)
        class Echo:
            def call(self, x: Any) -> Any:
                return x

        ray.get(noop.remote(0))
        t0 = time.perf_counter()
        for i in range(calls):
            ray.get(noop.remote(i))
        task = (time.perf_counter() - t0) / calls
        echo = Echo.remote()
        ray.get(echo.call.remote(0))
        t0 = time.perf_counter()
        for i in range(calls):
            ray.get(echo.call.remote(i))
        actor = (time.perf_counter() - t0) / calls
        ray.kill(echo)
    return {"task_s": task, "actor_call_s": actor}
