"""The evaluation cache of a demo run: each method's outcome on each seed, kept in
``<run>/evaluations/`` and reused by any later evaluation that runs the same thing on that seed.

An entry holds one method's episodes, seed by seed, keyed by what decides the outcomes, not by
the method's name: the selection rule, the content (sha256) of the policy's and the critic's
weights, configs and processors (and of the base policy where the critic reads its features), N
and the temperature where the selection uses them, the env settings and the training seed. So a
rerun that adds a method evaluates only that method; one that adds episodes
(``--eval-episodes 450`` after 150) runs only the new seeds; a retrained critic or policy (new
weights) is evaluated again; and round 1 of ``--rounds`` (``finetuned`` / ``finetuned-deas`` over
round 1's policy and critic) reuses the ``base`` / ``deas-base`` episodes it repeats. The V traces
along the reference method's episodes are kept with them, with the critic that traced them; a
seed without a trace by the critic asked for (a retrained DEAS critic) is run again.

An episode's outcome depends only on its seed (the env and every runner are reseeded per
episode), which is what makes a seed's record reusable; a seed run again that comes back with
another outcome or length than its record stops the run with an error, since the evaluation is
then not repeatable and no cached table can be trusted. Each entry is written atomically as soon as
its method's last seed of the evaluation is done (an interrupted evaluation keeps the methods it
finished). Each entry carries a checksum (sha256) of its records: one whose records do not
match it (an edited or damaged file), one that cannot be read, whose stored key differs from its
file name's, or with a malformed seed record stops the run with an error naming the file (and the
seed). An entry without a checksum is refused too, with the command that adds one to records the
user trusts (``python -m deas_vla.recipes.demo.eval_cache --add-checksums <run>/evaluations``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

import deas_vla
from deas_vla.errors import DeasError
from deas_vla.recipes.methods import EpisodeRecord, Method, policy_name, records_result, select_methods
from deas_vla.recipes.stats import MethodResult

CACHE_DIR = "evaluations"
#: the parts of an entry its checksum covers
_CHECKED = ("method", "traced_by", "episodes")
#: bump when the evaluation itself (episode loop, runners, selection) changes what an entry means
FORMAT = 2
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


def records_checksum(entry: dict[str, Any]) -> str:
    """sha256 of an entry's records (method, tracing critic, episodes), as its JSON file holds them."""
    from deas_vla.checkpoint import json_dumps

    return hashlib.sha256(json_dumps({k: entry.get(k) for k in _CHECKED}, sort_keys=True).encode()).hexdigest()


def add_checksums(folder: str | Path) -> list[Path]:
    """Give every entry in ``folder`` that has no checksum one of its records as they are; returns
    the files changed. Only for records you trust: the checksum vouches for whatever they hold."""
    from deas_vla.checkpoint import atomic_write_json
    from deas_vla.recipes.stage_cache import read_json

    changed = []
    for path in sorted(Path(folder).glob("*.json")):
        entry = read_json(path, "an evaluation cache entry", "delete it to evaluate again")
        if isinstance(entry, dict) and "checksum" not in entry:
            entry["checksum"] = records_checksum(entry)
            atomic_write_json(entry, path)
            changed.append(path)
    return changed


def _reads_base_features(critic_dir: str) -> bool:
    from deas_vla.recipes.stage_cache import read_json

    config = read_json(Path(critic_dir) / "config.json", "the critic's config", f"delete {critic_dir} to train it again")
    fp = config.get("embedding_fingerprint") or {}
    return fp.get("source") == "policy"


def _to_json(e: EpisodeRecord) -> dict[str, Any]:
    return {
        "success": bool(e.success),
        "length": int(e.length),
        "seconds": float(e.seconds),
        "decisions": [[float(x), float(y)] for x, y in e.decisions],
        "trace": None if e.trace is None else np.asarray(e.trace, dtype=np.float64).tolist(),
    }


def _from_json(seed: str, rec: dict[str, Any]) -> EpisodeRecord:
    """The record of ``seed``; a ``KeyError`` / ``TypeError`` / ``ValueError`` where it is malformed."""
    success, length = rec["success"], rec["length"]
    if not isinstance(success, bool) or not isinstance(length, int) or length < 0:
        raise ValueError(f"success {success!r} / length {length!r}")
    trace = rec["trace"]
    return EpisodeRecord(
        seed=int(seed),
        success=success,
        length=length,
        seconds=float(rec["seconds"]),
        decisions=[(float(x), float(y)) for x, y in rec["decisions"]],
        trace=None if trace is None else np.asarray(trace, dtype=np.float64),
    )


class EvalCache:
    """Entries ``<folder>/<sha256 of key>.json`` of :func:`evaluate_cached`, for one :class:`BenchSpec`:
    per method, its :class:`~deas_vla.recipes.methods.EpisodeRecord` by seed."""

    def __init__(self, folder: Path, spec: Any) -> None:
        self.folder, self.spec = Path(folder), spec
        self._fingerprints: dict[str, str] = {}

    def _fingerprint(self, source: str) -> str:
        if source == "scripted":
            return "scripted"
        if source not in self._fingerprints:
            self._fingerprints[source] = folder_fingerprint(source)
        return self._fingerprints[source]

    def key(self, method: Method) -> dict[str, Any]:
        """What decides ``method``'s outcome on any seed under this spec (JSON-able)."""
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

    def _read(self, method: Method) -> tuple[Path, dict[str, Any], dict[int, EpisodeRecord]]:
        """``(path, entry, records by seed)`` of ``method``'s entry (an empty one where none is kept)."""
        key = self.key(method)
        path = self.path(key)
        if not path.is_file():
            return path, {"key": key, "method": method.name, "traced_by": None, "episodes": {}}, {}
        try:
            entry = json.loads(path.read_text())
            stored, episodes = entry["key"], entry["episodes"]
            if not isinstance(episodes, dict):
                raise TypeError("episodes is not a mapping of seeds")
        except (ValueError, KeyError, TypeError) as exc:
            raise DeasError(
                f"{path}: unreadable evaluation cache entry ({exc}); delete it to evaluate again"
            ) from None
        if "checksum" not in entry:
            raise DeasError(
                f"{path}: this evaluation cache entry carries no checksum of its records; if you trust them, "
                f"add one with `python -m {__name__} --add-checksums {self.folder}`, else delete it to "
                "evaluate again"
            )
        if entry["checksum"] != records_checksum(entry):
            raise DeasError(
                f"{path}: the records of this evaluation cache entry do not match their checksum (the file "
                "was edited or damaged); delete it to evaluate again"
            )
        if stored != json.loads(json.dumps(key)):
            raise DeasError(
                f"{path}: this evaluation cache entry is not the evaluation its name says (its key "
                f"differs); delete it to evaluate again"
            )
        records = {}
        for seed, rec in episodes.items():
            try:
                records[int(seed)] = _from_json(seed, rec)
            except (ValueError, KeyError, TypeError) as exc:
                raise DeasError(
                    f"{path}: seed {seed}: malformed episode record ({exc}); delete the file to "
                    f"evaluate again"
                ) from None
        return path, entry, records

    def records(self, method: Method, trace_critic: str | None = None) -> dict[int, EpisodeRecord]:
        """``method``'s kept episodes by seed; with ``trace_critic``, only those whose V trace that
        critic made (the others must run again to be traced)."""
        _, entry, records = self._read(method)
        if trace_critic is None:
            return records
        if entry["traced_by"] != self._fingerprint(trace_critic):
            return {}
        return {s: e for s, e in records.items() if e.trace is not None}

    def put(self, method: Method, records: Sequence[EpisodeRecord], trace_critic: str | None) -> Path:
        """Add ``records`` (traced by ``trace_critic`` where they carry traces) to ``method``'s
        entry, atomically. A seed kept with another outcome or length is an error."""
        from deas_vla.checkpoint import atomic_write_json

        path, entry, kept = self._read(method)
        episodes = entry["episodes"]
        if any(e.trace is not None for e in records):
            if trace_critic is None:
                raise DeasError(f"{method.name}: traced episodes need the critic that traced them")
            by = self._fingerprint(trace_critic)
            if entry["traced_by"] != by:  # traces by another critic are not this critic's: drop them
                for rec in episodes.values():
                    rec["trace"] = None
                entry["traced_by"] = by
        for e in records:
            old = kept.get(e.seed)
            if old is not None and (old.success, old.length) != (e.success, e.length):
                raise DeasError(
                    f"{path}: {method.name} on seed {e.seed} gave success {e.success} in {e.length} "
                    f"steps, but its kept episode had {old.success} in {old.length}: the evaluation "
                    f"does not repeat, so no cached result can be trusted (was the env or a runner "
                    f"changed without new weights? then raise FORMAT in {__name__})"
                )
            rec = _to_json(e)
            if rec["trace"] is None and str(e.seed) in episodes:
                rec["trace"] = episodes[str(e.seed)].get("trace")
            episodes[str(e.seed)] = rec
        entry["checksum"] = records_checksum(entry)
        self.folder.mkdir(parents=True, exist_ok=True)
        atomic_write_json(entry, path)
        return path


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
    say: Callable[[str], Any] | None = None,
) -> tuple[list[MethodResult], list[np.ndarray], list[bool], list[str]]:
    """:func:`~deas_vla.recipes.parallel.evaluate_all` of ``spec.methods`` (a
    :class:`~deas_vla.recipes.demo.workbench.BenchSpec`) on ``seeds``, running each method only on the
    seeds ``folder`` holds no episode of (methods missing the same seeds run together). Returns the
    results in table order, the V traces along the reference method's episodes (when
    ``spec.trace``) and their outcomes, and the names whose every seed was reused; ``say`` is told
    of methods reused on some seeds only."""
    from deas_vla.recipes.parallel import evaluate_all

    seeds = [int(s) for s in seeds]
    methods = select_methods(spec.methods, reference=reference)
    cache = EvalCache(folder, spec)
    trace_critic = spec.critics.get("deas") if spec.trace else None
    known = {m.name: cache.records(m, trace_critic if m.name == reference else None) for m in methods}
    missing = {m.name: tuple(s for s in seeds if s not in known[m.name]) for m in methods}
    groups: dict[tuple[int, ...], list[Method]] = {}
    for m in methods:
        if missing[m.name]:
            groups.setdefault(missing[m.name], []).append(m)
            if say is not None and len(missing[m.name]) < len(seeds):
                reused = len(seeds) - len(missing[m.name])
                say(f"evaluate: {m.name} reused on {reused} of {len(seeds)} seeds from {folder}")
    by_name = {m.name: m for m in methods}

    def keep(name: str, records: list[EpisodeRecord]) -> None:
        cache.put(by_name[name], records, trace_critic if name == reference else None)
        known[name].update({e.seed: e for e in records})

    for todo_seeds, todo in groups.items():
        evaluate_all(
            build,
            dataclasses.replace(spec, methods=tuple(m.name for m in todo)),
            todo,
            todo_seeds,
            spec.n,
            workers=workers,
            threads=threads,
            progress=progress,
            reference=reference,
            executor=executor,
            on_method=keep,
        )
    out = [records_result(m, spec.n, [known[m.name][s] for s in seeds]) for m in methods]
    traces: list[np.ndarray] = []
    trace_success: list[bool] = []
    ref = [known[reference][s] for s in seeds]
    if trace_critic is not None and all(e.trace is not None for e in ref):
        traces = [np.asarray(e.trace, dtype=np.float64) for e in ref]
        trace_success = [e.success for e in ref]
    return out, traces, trace_success, [m.name for m in methods if not missing[m.name]]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m deas_vla.recipes.demo.eval_cache --add-checksums <run>/evaluations``."""
    import argparse

    parser = argparse.ArgumentParser(description="the evaluation cache of a demo run")
    parser.add_argument(
        "--add-checksums",
        metavar="FOLDER",
        required=True,
        help="give every entry in FOLDER without a checksum one of its records as they are",
    )
    args = parser.parse_args(argv)
    try:
        changed = add_checksums(args.add_checksums)
    except DeasError as exc:
        print(f"error: {exc}")
        return 2
    print(f"{len(changed)} entr{'y' if len(changed) == 1 else 'ies'} given a checksum in {args.add_checksums}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
