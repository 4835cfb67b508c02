"""Fingerprints: JSON-able dicts that say exactly which features (or data) something holds.

An embedding fingerprint (``source``, model hashes, layer, pooling, dtype, ``dim``, ...) travels
with every cache and critic checkpoint; two fingerprints describe the same features when
:func:`fingerprint_mismatch` finds no difference, and :func:`check_fingerprint` turns a difference
into one :class:`~deas_vla.errors.DeasError` line. :func:`file_digest` and :func:`array_digest`
are the content hashes fingerprints are made of. :func:`dataset_fingerprint` is the one record of
which frames a dataset holds (counts, the (episode, frame) index, the actions), which the
embedding cache and the scores of ``deas-vla score`` extend with what else they read;
:func:`dataset_mismatch` says which part of two such records differs, and
:func:`describe_encoder` names an embedding fingerprint in a message. This module imports nothing
else of deas-vla's but its errors, so every other module may import it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from deas_vla.errors import DeasError

# Fingerprint entries that say where something was found, not what it computes: two fingerprints
# that differ only here describe the same features. A Hugging Face model is identified by the hashes
# of its files, so the same model from the hub cache and from a copied folder compare equal.
INFORMATIONAL_KEYS = frozenset({"path"})
HF_LOCATION_KEYS = frozenset({"id", "revision"})

_BLOCK = 1 << 20
_FILE_DIGESTS: dict[tuple[str, int, int], str] = {}


def canonical(fingerprint: Mapping[str, Any] | None) -> str:
    """A fingerprint as sorted JSON, so tuples and lists or key order do not matter."""
    return json.dumps(fingerprint, sort_keys=True, default=str)


def fingerprint_mismatch(expected: Mapping[str, Any], actual: Mapping[str, Any]) -> str | None:
    """``None`` when two fingerprints describe the same features, else a one-line difference.

    Keys in :data:`INFORMATIONAL_KEYS` (where a model folder lies) are not compared, nor the hub
    id and revision of two Hugging Face fingerprints that both carry a weights hash.
    """
    ignore = set(INFORMATIONAL_KEYS)
    if all(fp.get("source") == "hf" and fp.get("weights_hash") for fp in (expected, actual)):
        ignore |= HF_LOCATION_KEYS
    keys = sorted((set(expected) | set(actual)) - ignore)
    diffs = [
        f"{k}: {expected.get(k, '<absent>')!r} vs {actual.get(k, '<absent>')!r}"
        for k in keys
        if _normalise(expected.get(k, "<absent>")) != _normalise(actual.get(k, "<absent>"))
    ]
    return "; ".join(diffs) if diffs else None


def check_fingerprint(expected: Mapping[str, Any], actual: Any, what: str, *, hint: str = "") -> None:
    """Raise a DeasError unless ``actual`` describes the same features as ``expected``.

    ``what`` names the two sides, e.g. ``"the cache holds encoder A, this run uses B"``; the message
    is ``"<what> (<differences>)"`` followed by ``hint`` (what to do about it) when given.
    """
    if not isinstance(actual, Mapping):
        raise DeasError(f"{what}: its fingerprint is {actual!r}, not a mapping")
    diff = fingerprint_mismatch(expected, actual)
    if diff:
        raise DeasError(f"{what} ({diff}){'; ' + hint if hint else ''}")


def file_digest(path: str | Path) -> str:
    """SHA-256 of a file's whole content, read in 1 MiB blocks, as 32 hex digits (about 1 GB/s).

    Cached in this process by (resolved path, size, modification time), so a file is read once per
    process however many fingerprints include it. Raises DeasError when it cannot be read.
    """
    resolved = Path(path).resolve()
    try:
        stat = resolved.stat()
        key = (str(resolved), stat.st_size, stat.st_mtime_ns)
        if key in _FILE_DIGESTS:
            return _FILE_DIGESTS[key]
        h = hashlib.sha256()
        with open(resolved, "rb", buffering=0) as fh:
            buf = bytearray(_BLOCK)
            view = memoryview(buf)
            while n := fh.readinto(buf):
                h.update(view[:n])
    except OSError as exc:
        raise DeasError(f"{path}: cannot read for hashing ({exc.strerror or exc})") from exc
    _FILE_DIGESTS[key] = h.hexdigest()[:32]
    return _FILE_DIGESTS[key]


def array_digest(*arrays: np.ndarray) -> str:
    """SHA-256 of arrays' dtypes, shapes and bytes, as 16 hex digits."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.data)
    return h.hexdigest()[:16]


def text_digest(items: Any) -> str:
    """SHA-256 of a sequence of strings (NUL-separated), as 16 hex digits."""
    h = hashlib.sha256()
    for item in items:
        h.update(str(item).encode() + b"\0")
    return h.hexdigest()[:16]


def row_index(rollouts: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(episode_index (T,), frame_index (T,))`` int64 of every row of a ``Rollouts``."""
    episodes = np.repeat(rollouts.episode_index.astype(np.int64), rollouts.episode_lengths)
    if rollouts.frame_index is not None:
        frames = rollouts.frame_index.astype(np.int64)
    else:
        frames = np.arange(rollouts.num_frames, dtype=np.int64) - np.repeat(
            rollouts.episode_starts, rollouts.episode_lengths
        )
    return episodes, frames


def dataset_fingerprint(rollouts: Any, **parts: Any) -> dict[str, Any]:
    """Which frames a ``Rollouts`` holds: format, counts, the hash of its (episode, frame) index,
    its action key and the hash of its ``(T, A)`` actions (``source``, where it was read, is
    informational); ``parts`` adds what else a user of the frames read (hashes of other columns)."""
    episodes, frames = row_index(rollouts)
    return {
        "source": str(rollouts.source),
        "format": rollouts.format,
        "num_episodes": int(rollouts.num_episodes),
        "num_frames": int(rollouts.num_frames),
        "index_hash": array_digest(episodes, frames),
        "action_key": rollouts.keys.get("action", "action"),
        "action_hash": array_digest(np.asarray(rollouts.action, dtype=np.float32)),
        **parts,
    }


def dataset_mismatch(expected: Mapping[str, Any], actual: Mapping[str, Any]) -> str | None:
    """``None`` when two dataset fingerprints agree on every entry but ``source``, else the entries
    that differ (nested records by dotted name), e.g. ``"labels.success_hash: 'ab..' vs 'cd..'"``."""
    diffs: list[str] = []

    def walk(a: Any, b: Any, name: str) -> None:
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            for k in sorted(set(a) | set(b)):
                if not name and k == "source":
                    continue
                walk(a.get(k, "<absent>"), b.get(k, "<absent>"), f"{name}.{k}" if name else str(k))
        elif _normalise(a) != _normalise(b):
            diffs.append(f"{name}: {a!r} vs {b!r}")

    walk(expected, actual, "")
    return "; ".join(diffs) if diffs else None


def describe_encoder(fp: Mapping[str, Any] | None) -> str:
    """An embedding fingerprint in a few words, e.g. ``"hf:HuggingFaceTB/SmolVLM-256M (dim 576)"``."""
    if not fp:
        return "no embedding"
    name = fp.get("id") or fp.get("keys") or fp.get("key") or fp.get("path") or ""
    return f"{fp.get('source')}:{name} (dim {fp.get('dim')})"


def _normalise(value: Any) -> Any:
    # JSON round trips turn tuples into lists; compare them alike.
    if isinstance(value, (list, tuple)):
        return [_normalise(v) for v in value]
    if isinstance(value, dict):
        return {k: _normalise(v) for k, v in value.items()}
    return value
