"""The demo's evaluation cache on real robosuite episodes: entries keyed by the weights a method
runs (not its name), reused by a rerun seed by seed (more episodes run only the new seeds), redone
when a critic's weights change or V traces are missing, kept per method when an evaluation stops
half way; a damaged entry, and a seed that does not repeat its kept outcome, are errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("robosuite")

from deas_vla.errors import DeasError  # noqa: E402
from deas_vla.recipes.demo.eval_cache import (  # noqa: E402
    EvalCache,
    add_checksums,
    evaluate_cached,
    folder_fingerprint,
    main,
    records_checksum,
)
from deas_vla.recipes.demo.workbench import BenchSpec, build_workbench  # noqa: E402
from deas_vla.recipes.methods import METHODS  # noqa: E402
from deas_vla.recipes.robosuite_env import EnvConfig  # noqa: E402
from tests.fixtures.tiny_models import lift_critic  # noqa: E402

pytestmark = pytest.mark.sim
SEEDS = [2000000, 2000001, 2000002]


def _critic(folder: Path, seed: int) -> str:
    lift_critic(seed).save_pretrained(folder)
    return str(folder)


def _spec(critic: str, methods=("base", "deas-base"), trace: bool = True, **policies: str) -> BenchSpec:
    return BenchSpec(
        env=EnvConfig(task="Lift", max_steps=24),
        task="Lift",
        seed=0,
        policies={"base": "scripted", **policies},
        critics={"deas": critic},
        methods=methods,
        n=3,
        temperature=1.0,
        trace=trace,
    )


def _outcomes(results) -> list[tuple[str, list[bool], list[int]]]:
    return [(r.name, r.successes, r.lengths) for r in results]


def test_reuse_by_content_not_name_and_redo_on_new_weights(tmp_path: Path) -> None:
    cache = tmp_path / "evaluations"
    critic = _critic(tmp_path / "critic", 0)
    results, traces, ok, reused = evaluate_cached(
        cache, build_workbench, _spec(critic), SEEDS, progress=False
    )
    assert reused == [] and [r.name for r in results] == ["base", "deas-base"]
    assert [r.cost for r in results] == [1, 3] and all(len(r.successes) == 3 for r in results)
    assert len(traces) == 3 and ok == results[0].successes  # V along the base's episodes
    entries = sorted(cache.glob("*.json"))
    assert len(entries) == 2
    stamps = {p: p.stat().st_mtime_ns for p in entries}

    # a rerun runs nothing and gives the same table, traces included
    again, traces2, ok2, reused = evaluate_cached(
        cache, build_workbench, _spec(critic), SEEDS, progress=False
    )
    assert reused == ["base", "deas-base"] and _outcomes(again) == _outcomes(results)
    assert [t.tolist() for t in traces2] == [t.tolist() for t in traces] and ok2 == ok
    assert again[1].score_spread == results[1].score_spread
    assert {p: p.stat().st_mtime_ns for p in entries} == stamps

    # round 1 of --rounds: the same policy and critic under other names is the same evaluation
    spec = _spec(critic, ("finetuned", "finetuned-deas"), trace=False, finetuned="scripted")
    rounds, _, _, reused = evaluate_cached(
        cache, build_workbench, spec, SEEDS, reference="finetuned", progress=False
    )
    assert reused == ["finetuned", "finetuned-deas"]
    assert [(r.successes, r.lengths) for r in rounds] == [(r.successes, r.lengths) for r in results]
    assert [r.label for r in rounds] == [METHODS["finetuned"].label, METHODS["finetuned-deas"].label]

    # other critic weights: the guided method is evaluated again, the base policy is not
    new = _critic(tmp_path / "critic2", 1)
    assert folder_fingerprint(new) != folder_fingerprint(critic)
    _, _, _, reused = evaluate_cached(cache, build_workbench, _spec(new, trace=False), SEEDS, progress=False)
    assert reused == ["base"] and len(list(cache.glob("*.json"))) == 3
    # V traced by the new critic: the base's episodes are run again (its traces were the old critic's)
    assert EvalCache(cache, _spec(new)).records(METHODS["base"], new) == {}
    res, traces3, _, reused = evaluate_cached(cache, build_workbench, _spec(new), SEEDS, progress=False)
    assert reused == ["deas-base"] and _outcomes(res[:1]) == _outcomes(results[:1])
    assert len(traces3) == 3 and [t.tolist() for t in traces3] != [t.tolist() for t in traces]
    assert sorted(EvalCache(cache, _spec(new)).records(METHODS["base"], new)) == SEEDS


class _Counting:
    """A runner that notes each seed it is reset to (the evaluation runs in this process)."""

    def __init__(self, runner, seen: list[int]) -> None:
        self.runner, self.seen = runner, seen

    def reset(self, seed: int) -> None:
        self.seen.append(seed)
        self.runner.reset(seed)

    def __call__(self, obs):
        return self.runner(obs)

    @property
    def decisions(self) -> list:  # the guided runner's decision statistics, as the evaluation reads them
        return self.runner.decisions

    @decisions.setter
    def decisions(self, value: list) -> None:
        self.runner.decisions = value


def test_more_episodes_run_only_the_new_seeds(tmp_path: Path) -> None:
    critic = _critic(tmp_path / "critic", 0)
    seen: dict[str, list[int]] = {"base": [], "deas-base": []}

    def counting(spec: BenchSpec):
        bench = build_workbench(spec)
        bench.runners = {k: _Counting(r, seen[k]) for k, r in bench.runners.items()}
        return bench

    cache = tmp_path / "evaluations"
    evaluate_cached(cache, counting, _spec(critic), SEEDS[:2], progress=False)
    assert seen == {"base": SEEDS[:2], "deas-base": SEEDS[:2]}
    messages: list[str] = []
    grown, traces, ok, reused = evaluate_cached(
        cache, counting, _spec(critic), SEEDS, progress=False, say=messages.append
    )
    assert seen == {"base": SEEDS, "deas-base": SEEDS} and reused == []  # only the third seed ran
    assert messages == [f"evaluate: {m} reused on 2 of 3 seeds from {cache}" for m in ("base", "deas-base")]
    assert len(list(cache.glob("*.json"))) == 2  # one entry per method, grown in place

    # the same table, traces and decision statistics as one evaluation of all three seeds at once
    whole, traces1, ok1, _ = evaluate_cached(
        tmp_path / "fresh", build_workbench, _spec(critic), SEEDS, progress=False
    )
    assert _outcomes(grown) == _outcomes(whole) and ok == ok1 == whole[0].successes
    assert [t.tolist() for t in traces] == [t.tolist() for t in traces1]
    assert grown[1].score_spread is not None and grown[1].score_spread == whole[1].score_spread and grown[1].diversity == whole[1].diversity
    # fewer seeds, in another order: all reused, in the order asked
    part, _, _, reused = evaluate_cached(cache, counting, _spec(critic), SEEDS[:0:-1], progress=False)
    assert reused == ["base", "deas-base"] and seen["base"] == SEEDS
    assert [r.successes for r in part] == [r.successes[:0:-1] for r in whole]


def test_a_seed_that_does_not_repeat_its_kept_outcome_stops_the_run(tmp_path: Path) -> None:
    cache = tmp_path / "evaluations"
    critic = _critic(tmp_path / "critic", 0)
    evaluate_cached(cache, build_workbench, _spec(critic, ("base",), trace=False), SEEDS, progress=False)
    (entry,) = cache.glob("*.json")
    record = json.loads(entry.read_text())
    record["episodes"][str(SEEDS[1])]["length"] += 1  # as if the env had changed under the same key
    record["checksum"] = records_checksum(record)
    entry.write_text(json.dumps(record))
    # tracing V runs the base's episodes again, which meets the altered record
    with pytest.raises(DeasError, match=rf"{entry.name}: base on seed {SEEDS[1]} gave .* does not repeat"):
        evaluate_cached(cache, build_workbench, _spec(critic, ("base",)), SEEDS, progress=False)


class _Stops:
    """A runner that stops the evaluation at its first decision, as Ctrl-C would."""

    def reset(self, seed: int) -> None:
        pass

    def __call__(self, obs):
        raise KeyboardInterrupt


def test_an_interrupted_evaluation_keeps_the_methods_it_finished(tmp_path: Path) -> None:
    cache = tmp_path / "evaluations"
    critic = _critic(tmp_path / "critic", 0)

    def breaks_guided(spec: BenchSpec):
        bench = build_workbench(spec)
        bench.runners["deas-base"] = _Stops()
        return bench

    with pytest.raises(KeyboardInterrupt):
        evaluate_cached(cache, breaks_guided, _spec(critic), SEEDS, progress=False)
    assert len(list(cache.glob("*.json"))) == 1  # base finished before the stop
    _, _, _, reused = evaluate_cached(cache, build_workbench, _spec(critic), SEEDS, progress=False)
    assert reused == ["base"]


def test_a_damaged_entry_names_its_file(tmp_path: Path) -> None:
    cache = tmp_path / "evaluations"
    critic = _critic(tmp_path / "critic", 0)
    spec = _spec(critic, ("base",), trace=False)
    evaluate_cached(cache, build_workbench, spec, SEEDS, progress=False)
    (entry,) = cache.glob("*.json")
    good = entry.read_text()
    entry.write_text(good[: len(good) // 2])
    with pytest.raises(DeasError, match=rf"{entry.name}: unreadable evaluation cache entry .*delete it"):
        evaluate_cached(cache, build_workbench, spec, SEEDS, progress=False)
    record = json.loads(good)
    record["key"]["seed"] = 1
    entry.write_text(json.dumps(record))
    with pytest.raises(DeasError, match=rf"{entry.name}: this evaluation cache entry is not the evaluation"):
        evaluate_cached(cache, build_workbench, spec, SEEDS, progress=False)
    record = json.loads(good)
    del record["episodes"][str(SEEDS[1])]["success"]
    record["checksum"] = records_checksum(record)  # past the checksum: the record itself is checked
    entry.write_text(json.dumps(record))
    with pytest.raises(DeasError, match=rf"{entry.name}: seed {SEEDS[1]}: malformed episode record"):
        evaluate_cached(cache, build_workbench, spec, SEEDS, progress=False)
    with pytest.raises(DeasError, match=r"nothing: no config.json and \*.safetensors"):
        folder_fingerprint(tmp_path / "nothing")


def test_edited_records_fail_their_checksum_and_an_entry_without_one_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    cache = tmp_path / "evaluations"
    spec = _spec(_critic(tmp_path / "critic", 0), ("base",), trace=False)
    (before,), _, _, _ = evaluate_cached(cache, build_workbench, spec, SEEDS, progress=False)
    (entry,) = cache.glob("*.json")
    good = json.loads(entry.read_text())
    edited = json.loads(entry.read_text())
    rec = edited["episodes"][str(SEEDS[0])]
    rec["success"] = not rec["success"]  # what changed the printed table before entries were checked
    entry.write_text(json.dumps(edited))
    with pytest.raises(DeasError, match=rf"{entry.name}: the records of this evaluation cache entry do not match"):
        evaluate_cached(cache, build_workbench, spec, SEEDS, progress=False)
    del good["checksum"]
    entry.write_text(json.dumps(good))
    with pytest.raises(DeasError, match=rf"{entry.name}: .* no checksum .*--add-checksums {cache}"):
        evaluate_cached(cache, build_workbench, spec, SEEDS, progress=False)
    assert main(["--add-checksums", str(cache)]) == 0
    assert "1 entry given a checksum" in capsys.readouterr().out and add_checksums(cache) == []
    (again,), _, _, reused = evaluate_cached(cache, build_workbench, spec, SEEDS, progress=False)
    assert reused == ["base"] and again.successes == before.successes


def test_a_critic_cut_short_is_the_workers_one_error_not_a_broken_pool(tmp_path: Path) -> None:
    critic = Path(_critic(tmp_path / "critic", 0))
    weights = critic / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    spec = _spec(str(critic), ("base", "deas-base"), trace=False)
    with pytest.raises(DeasError, match=r"model\.safetensors") as info:  # raised in each worker's build
        evaluate_cached(tmp_path / "evaluations", build_workbench, spec, SEEDS, workers=2, progress=False)
    assert "BrokenProcessPool" not in repr(info.value) and "\n" not in str(info.value)
