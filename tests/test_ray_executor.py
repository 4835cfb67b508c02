"""Evaluation and collection on Ray (``--executor ray``): a local cluster ``ray.init(num_cpus=2)``,
real robosuite Lift episodes of the scripted policy, compared with the local executor (issue 11)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="ray is not installed: pip install 'deas-vla[ray]'")
pytest.importorskip("robosuite", reason="the robosuite recipes need the sim extra")

from deas_vla.errors import DeasError  # noqa: E402
from deas_vla.recipes.methods import records_result, select_methods  # noqa: E402
from deas_vla.recipes.parallel import (  # noqa: E402
    ExecutorOptions,
    Workbench,
    _check_address,
    _worker_count,
    episode_source,
    evaluate_all,
    ray_session,
)

pytestmark = pytest.mark.sim
RAY = ExecutorOptions(executor="ray")
SEEDS = [900, 901, 902, 903, 904, 905]
MAX_STEPS = 24


class DieOnce:
    """A runner whose worker process dies (``os._exit``) the first time it starts episode ``seed``."""

    def __init__(self, inner, seed: int, marker: str) -> None:
        self.inner, self.seed, self.marker = inner, seed, Path(marker)
        self.decisions = []

    def reset(self, seed: int) -> None:
        if seed == self.seed and not self.marker.exists():
            self.marker.touch()
            os._exit(1)
        self.inner.decisions = self.decisions
        self.inner.reset(seed)

    def __call__(self, obs):
        return self.inner(obs)


def build_bench(arg: dict) -> Workbench:
    from deas_vla.recipes.robosuite_env import EnvConfig, RobosuiteEnv
    from deas_vla.recipes.runners import BaseRunner
    from deas_vla.recipes.scripted import ScriptedPolicy

    env = RobosuiteEnv(EnvConfig(task="Lift", max_steps=MAX_STEPS))
    runners = {
        "base": BaseRunner(ScriptedPolicy("Lift", seed=0)),
        "bc-all": BaseRunner(ScriptedPolicy("Lift", seed=1)),
    }
    if arg.get("die_at") is not None:
        runners["bc-all"] = DieOnce(runners["bc-all"], arg["die_at"], arg["marker"])
    return Workbench(env, runners)


def broken_bench(arg: dict) -> Workbench:
    raise DeasError(f"method needs the 'deas' critic, which was not built ({arg['why']})")


@pytest.fixture(scope="module")
def cluster():
    os.environ.setdefault("MUJOCO_GL", "egl")
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers need not import tests/
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR")
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def local_results():
    methods = select_methods(["base", "bc-all"])
    return evaluate_all(build_bench, {}, methods, SEEDS, n=1, workers=1, progress=False)[0]


def _table(results) -> list[tuple]:
    return [(r.name, r.seeds, r.successes, r.lengths, r.cost, r.score_spread) for r in results]


def test_options_and_an_address_that_does_not_answer() -> None:
    with pytest.raises(DeasError, match="need --executor ray"):
        ExecutorOptions(executor="local", ray_address="auto")
    with pytest.raises(DeasError, match="--gpus-per-worker must be >= 0"):
        ExecutorOptions(executor="ray", gpus_per_worker=-1)
    t0 = time.perf_counter()
    with pytest.raises(DeasError, match=r"--ray-address 127.0.0.1:1: no Ray cluster answers at .*:1"):
        _check_address("127.0.0.1:1")
    if not ray.is_initialized():  # the session refuses before ray.init (which retries for minutes)
        with pytest.raises(DeasError, match="no Ray cluster answers"):
            with ray_session(ExecutorOptions(executor="ray", ray_address="127.0.0.1:1")):
                pass
    assert time.perf_counter() - t0 < 30
    code = "import sys, deas_vla, deas_vla.recipes.parallel, deas_vla.recipes.demo.cli; assert 'ray' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_ray_table_equals_the_local_one_and_a_dead_worker_is_rerun(
    cluster, local_results, tmp_path, capsys
) -> None:
    methods = select_methods(["base", "bc-all"])
    results = evaluate_all(build_bench, {}, methods, SEEDS, n=1, workers=2, progress=False, executor=RAY)[0]
    assert _table(results) == _table(local_results)
    assert all(len(r.successes) == len(SEEDS) for r in results)

    # the worker running bc-all's block with seed 903 dies: that block is rerun on a new worker
    capsys.readouterr()
    arg = {"die_at": 903, "marker": str(tmp_path / "died")}
    by_name = {m.name: m for m in methods}
    finished = []  # each method once, complete, as soon as its last block is back
    again = evaluate_all(
        build_bench,
        arg,
        methods,
        SEEDS,
        n=1,
        workers=2,
        progress=False,
        executor=RAY,
        on_method=lambda name, records: finished.append(records_result(by_name[name], 1, records)),
    )[0]
    assert sorted(_table(finished)) == sorted(_table(local_results))
    err = capsys.readouterr().err
    assert (tmp_path / "died").exists()
    assert "ray: the worker running bc-all seed" in err and "rerunning those seeds on a new worker" in err
    assert _table(again) == _table(local_results)  # every seed once, nothing counted twice

    with pytest.raises(DeasError, match="the Ray cluster has 0 GPU"):
        _worker_count(cluster, 2, 1.0, 1.0)
    # an error raised in a worker (here: building its runners) comes back as itself, once
    with pytest.raises(DeasError, match=r"^method needs the 'deas' critic, which was not built \(x\)$"):
        evaluate_all(broken_bench, {"why": "x"}, methods, SEEDS, n=1, workers=2, progress=False, executor=RAY)


def test_collection_on_ray_writes_from_the_driver_and_resumes(cluster, tmp_path) -> None:
    from functools import partial

    from deas_vla.data.load import load_rollouts
    from deas_vla.recipes.robosuite_env import EnvConfig, RobosuiteEnv
    from deas_vla.recipes.rollouts import ChunkPolicyRunner, collect
    from deas_vla.recipes.scripted import ScriptedPolicy

    env = RobosuiteEnv(EnvConfig(task="Lift", max_steps=MAX_STEPS))
    runner = ChunkPolicyRunner(ScriptedPolicy("Lift", seed=0))
    kw = dict(policy_name="scripted", progress=False, segment=2)
    local = collect(env, runner, tmp_path / "local", 4, **kw)

    source = episode_source(RAY, partial(RobosuiteEnv, env.config), runner, workers=2)
    assert episode_source(ExecutorOptions(), partial(RobosuiteEnv, env.config), runner, workers=1) is None

    def interrupted(seeds):  # Ctrl-C in the driver after 3 episodes came back
        for k, ep in enumerate(source(seeds)):
            if k == 3:
                raise KeyboardInterrupt
            yield ep

    with pytest.raises(KeyboardInterrupt):
        collect(env, runner, tmp_path / "ray", 4, episode_source=interrupted, **kw)
    resumed = collect(env, runner, tmp_path / "ray", 4, episode_source=source, **kw)
    assert resumed.resumed_from == 3
    assert (resumed.successes, resumed.lengths) == (local.successes, local.lengths)
    a, b = load_rollouts(tmp_path / "local"), load_rollouts(tmp_path / "ray")
    np.testing.assert_array_equal(a.action, b.action)
    np.testing.assert_array_equal(a.state, b.state)
