"""The evaluation cache of a demo run: each method's outcomes on a seed list, kept in
``<run>/evaluations/`` and reused by any later evaluation that would run the same thing.

An entry is keyed by what decides the outcomes, not by the method's name: the selection rule, the
content (sha256) of the policy's and the critic's weights, configs and processors (and of the base
policy where the critic reads its features), N and the temperature where the selection uses them,
the env settings, the training seed and the seeds. So a rerun that adds a method evaluates only
that method; a retrained critic or policy (new weights) is evaluated again; and round 1 of
``--rounds`` (``finetuned`` / ``finetuned-deas`` over round 1's policy and critic) reuses the
``base`` / ``deas-base`` entries it repeats episode by episode. The V traces along the reference
method's episodes are kept with its entry, with the critic that traced them; traces by another
critic (a retrained DEAS critic) run the reference method's episodes again.

Each entry is written atomically as soon as its method's last seed is done (an interrupted
evaluation keeps the methods it finished). An entry that cannot be read, or whose stored key
differs from its file name's, stops the run with an error naming the file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

import deas_vla
from deas_vla.errors import DeasError
from deas_vla.recipes.evaluate import Method, new_result, policy_name, select_methods
from deas_vla.recipes.stats import MethodResult

CACHE_DIR = "evaluations"
#: bump when the evaluation itself (episode loop, runners, selection) changes what an entry means
FORMAT = 1
#: the files of a policy or critic folder that decide what it does (not its logs or train records)
_INPUT_GLOBS = ("config.json", "*.safetensors", "policy_*processor*.json")


def folder_fingerprint(folder: str | Path) -> str:
    """sha256 over the names and bytes of ``folder``'s weights, config and processor files."""
    folder = Path(folder)
    files = sorted({p for pattern in _INPUT_GLOBS for p in folder.glob(pattern) if p.is_file()})
    if not any(p.suffix == ".safetensors" for p in files) or not (folder / "config.json").is_file():
        raise DeasError(f"{folder}: no config.json and *.safetensors to evaluate (an unfinished stage?)")
    h = hashlib.sha256()
    for p in files:
        h.update(p.name.encode() + b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def _reads_base_features(critic_dir: str) -> bool:
    fp = json.loads((Path(critic_dir) / "config.json").read_text()).get("embedding_fingerprint") or {}
    return fp.get("source") == "policy"


class EvalCache:
    """Entries ``<folder>/<sha256 of key>.json`` of :func:`evaluate_cached`, for one :class:`BenchSpec`."""

    def __init__(self, folder: Path, spec: Any) -> None:
        self.folder, self.spec = Path(folder), spec
        self._fingerprints: dict[str, str] = {}

    def _fingerprint(self, source: str) -> str:
        if source == "scripted":
            return "scripted"
        if source not in self._fingerprints:
            self._fingerprints[source] = folder_fingerprint(source)
        return self._fingerprints[source]

    def key(self, method: Method, seeds: Sequence[int]) -> dict[str, Any]:
        """What decides ``method``'s outcomes on ``seeds`` under this spec (JSON-able)."""
        spec = self.spec
        name = policy_name(method, spec.policies)
        key: dict[str, Any] = {
            "format": FORMAT,
            "deas_vla": deas_vla.__version__,
            "selection": method.selection,
            "policy": self._fingerprint(spec.policies[name]),
            "critic": None,
            "env": dataclasses.asdict(spec.env),
            "task": spec.task,
            "seed": spec.seed,
            "seeds": [int(s) for s in seeds],
        }
        if method.critic is not None:
            if method.critic not in spec.critics:
                raise DeasError(f"method {method.name} needs the {method.critic!r} critic")
            critic = spec.critics[method.critic]
            key["critic"] = self._fingerprint(critic)
            key["n"] = spec.n
            if method.selection == "softmax":
                key["temperature"] = spec.temperature
            if _reads_base_features(critic):
                key["features_of"] = self._fingerprint(spec.policies["base"])
        return key

    def path(self, key: dict[str, Any]) -> Path:
        digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()
        return self.folder / f"{digest[:32]}.json"

    def get(self, method: Method, seeds: Sequence[int], trace_critic: str | None) -> dict[str, Any] | None:
        """The entry of ``method`` on ``seeds`` (with V traces by ``trace_critic`` when given), or ``None``."""
        key = self.key(method, seeds)
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            entry = json.loads(path.read_text())
            stored, outcome = entry["key"], entry["result"]
            complete = len(outcome["successes"]) == len(outcome["lengths"]) == len(key["seeds"])
        except (ValueError, KeyError, TypeError) as exc:
            raise DeasError(
                f"{path}: unreadable evaluation cache entry ({exc}); delete it to evaluate again"
            ) from None
        if stored != json.loads(json.dumps(key)) or not complete:
            raise DeasError(
                f"{path}: this evaluation cache entry is not the evaluation its name says (key or "
                f"outcome count differs); delete it to evaluate again"
            )
        if trace_critic is not None and entry.get("traced_by") != self._fingerprint(trace_critic):
            return None
        return entry

    def put(
        self,
        method: Method,
        result: MethodResult,
        traces: Sequence[np.ndarray],
        trace_critic: str | None,
    ) -> Path:
        from deas_vla.checkpoint import atomic_write_json

        key = self.key(method, result.seeds)
        entry = {
            "key": key,
            "method": method.name,
            "result": {
                "successes": [bool(s) for s in result.successes],
                "lengths": [int(k) for k in result.lengths],
                "seconds": result.seconds,
                "score_spread": result.score_spread,
                "diversity": result.diversity,
            },
            "traced_by": self._fingerprint(trace_critic) if traces and trace_critic else None,
            "traces": [np.asarray(t, dtype=np.float64).tolist() for t in traces],
        }
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.path(key)
        atomic_write_json(entry, path)
        return path


def _result(method: Method, n: int, seeds: Sequence[int], entry: dict[str, Any]) -> MethodResult:
    r = new_result(method, n)
    out = entry["result"]
    r.seeds = [int(s) for s in seeds]
    r.successes, r.lengths, r.seconds = list(out["successes"]), list(out["lengths"]), float(out["seconds"])
    r.score_spread, r.diversity = out["score_spread"], out["diversity"]
    return r


def evaluate_cached(
    folder: Path,
    build: Any,
    spec: Any,
    seeds: Sequence[int],
    *,
    reference: str = "base",
    workers: int = 1,
    threads: int = 1,
    progress: bool = True,
    executor: Any = None,
) -> tuple[list[MethodResult], list[np.ndarray], list[bool], list[str]]:
    """:func:`~deas_vla.recipes.parallel.evaluate_all` of ``spec.methods`` (a
    :class:`~deas_vla.recipes.workbench.BenchSpec`) on ``seeds``, running only the methods that
    ``folder`` holds no entry for. Returns the results in table order, the V traces along the
    reference method's episodes (when ``spec.trace``) and their outcomes, and the names reused."""
    from deas_vla.recipes.parallel import evaluate_all

    methods = select_methods(spec.methods, reference=reference)
    cache = EvalCache(folder, spec)
    trace_critic = spec.critics.get("deas") if spec.trace else None
    found = {m.name: cache.get(m, seeds, trace_critic if m.name == reference else None) for m in methods}
    todo = [m for m in methods if found[m.name] is None]
    fresh: dict[str, MethodResult] = {}
    traces: list[np.ndarray] = []
    trace_success: list[bool] = []
    if todo:
        by_name = {m.name: m for m in todo}

        def keep(result: MethodResult, tr: list[np.ndarray], ok: list[bool]) -> None:
            cache.put(by_name[result.name], result, tr, trace_critic)

        results, traces, trace_success = evaluate_all(
            build,
            dataclasses.replace(spec, methods=tuple(m.name for m in todo)),
            todo,
            seeds,
            spec.n,
            workers=workers,
            threads=threads,
            progress=progress,
            reference=reference,
            executor=executor,
            on_method=keep,
        )
        fresh = {r.name: r for r in results}
    ref = found.get(reference)
    if ref is not None and trace_critic is not None:
        traces = [np.asarray(t, dtype=np.float64) for t in ref["traces"]]
        trace_success = list(ref["result"]["successes"])
    out = [fresh[m.name] if m.name in fresh else _result(m, spec.n, seeds, found[m.name]) for m in methods]
    return out, traces, trace_success, [m.name for m in methods if found[m.name] is not None]
