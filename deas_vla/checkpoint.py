"""Atomic file writes and training checkpoints: safetensors for tensors, JSON for the rest.

A checkpoint is a folder ``step-XXXXXXXX`` written under a temporary name and renamed into place,
so a run killed at any moment leaves either a complete checkpoint or none, and what a killed write
leaves behind is swept by the next run (:func:`sweep_temporaries`). :func:`load_latest` falls back
past a damaged newest checkpoint to an older complete one. Files honour the umask, so teammates on
a shared filesystem can read them. No pickle anywhere: optimiser state is flattened into named
tensors.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from deas_vla.errors import DeasError


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platform without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _honour_umask(path: str | os.PathLike, directory: bool = False) -> None:
    """``mkstemp`` / ``mkdtemp`` create 0600 / 0700 whatever the umask: give the usual modes back."""
    os.chmod(path, (0o777 if directory else 0o666) & ~_umask())


def atomic_write_bytes(data: bytes, path: str | os.PathLike) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and an atomic rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        _honour_umask(tmp)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by ``None`` (``NaN`` is not JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def json_dumps(obj: Any, **kw: Any) -> str:
    """Strict JSON (``NaN`` / ``inf`` written as ``null``)."""
    return json.dumps(json_safe(obj), allow_nan=False, **kw)


def atomic_write_json(obj: Any, path: str | os.PathLike) -> None:
    atomic_write_bytes((json_dumps(obj, indent=2, sort_keys=True) + "\n").encode(), path)


def atomic_save_safetensors(
    tensors: dict[str, torch.Tensor], path: str | os.PathLike, metadata: dict | None = None
) -> None:
    """``safetensors.torch.save_file`` through a temporary file and an atomic rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, tmp, metadata=metadata)
        _honour_umask(tmp)  # after the write: safetensors replaces the file it is given
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


# ---- optimiser state without pickle ---------------------------------------------------------------
def optimizer_to_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Split ``optimizer.state_dict()`` into named tensors and a JSON-able remainder."""
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, st in sd["state"].items():
        for name, value in st.items():
            if torch.is_tensor(value):
                tensors[f"state.{pid}.{name}"] = value
            else:
                scalars.setdefault(str(pid), {})[name] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def optimizer_from_tensors(
    optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict
) -> None:
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = value
    for pid, extra in meta.get("scalars", {}).items():
        state.setdefault(int(pid), {}).update(extra)
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


# ---- training checkpoints -------------------------------------------------------------------------
def save_checkpoint(
    root: str | os.PathLike,
    step: int,
    tensors: dict[str, dict[str, torch.Tensor]],
    state: dict[str, Any],
    keep: int = 2,
) -> Path:
    """Write ``root/step-XXXXXXXX/{<name>.safetensors..., state.json}`` atomically; keep the newest ``keep``.

    ``tensors`` maps a file stem (``"model"``, ``"target"``, ``"optimizer"``, ``"rng"``) to its tensors.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step-{step:08d}"
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=f".tmp-step-{step:08d}-"))
    try:
        _honour_umask(tmp, directory=True)
        for stem, tdict in tensors.items():
            save_file(
                {k: v.detach().contiguous().cpu() for k, v in tdict.items()}, str(tmp / f"{stem}.safetensors")
            )
        (tmp / "state.json").write_text(json_dumps(state, indent=2, sort_keys=True))
        for f in tmp.iterdir():
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_dir(root)
    complete = sorted(p for p in root.glob("step-*") if p.is_dir())
    for old in complete[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def checkpoints_newest_first(root: str | os.PathLike) -> list[Path]:
    """Every ``step-*`` folder under ``root`` with a ``state.json``, newest first."""
    root = Path(root)
    return sorted((p for p in root.glob("step-*") if (p / "state.json").is_file()), reverse=True)


def sweep_temporaries(*folders: str | os.PathLike) -> list[Path]:
    """Remove what a killed write left behind (``.tmp-step-*`` folders, ``.<name>.*.tmp`` files)."""
    removed = []
    for folder in folders:
        folder = Path(folder)
        if not folder.is_dir():
            continue
        for p in list(folder.glob(".tmp-step-*")) + list(folder.glob(".*.tmp")):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def load_checkpoint(
    path: str | os.PathLike, expected: dict[str, dict[str, torch.Size]] | None = None
) -> tuple[dict[str, dict[str, torch.Tensor]], dict[str, Any]]:
    """Read back what :func:`save_checkpoint` wrote: ``({stem: tensors}, state)``.

    ``expected`` maps each required file stem to ``{tensor name: shape}`` (a shape of ``None``
    checks presence only); any missing file, missing tensor or wrong shape is a DeasError saying
    exactly what is damaged, as are an unreadable ``state.json`` and damaged tensor files.
    """
    path = Path(path)
    try:
        state = json.loads((path / "state.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DeasError(f"{path / 'state.json'}: unreadable ({exc})") from exc
    if (
        not isinstance(state, dict)
        or not isinstance(state.get("step"), int)
        or isinstance(state.get("step"), bool)
    ):
        raise DeasError(f"{path / 'state.json'}: no integer 'step'")
    tensors = {}
    for f in sorted(path.glob("*.safetensors")):
        try:
            tensors[f.stem] = load_file(str(f))
        except Exception as exc:  # safetensors' own errors (truncated, corrupt header)
            raise DeasError(f"{f}: unreadable tensors ({exc})") from exc
    for stem, shapes in (expected or {}).items():
        if stem not in tensors:
            raise DeasError(f"{path / (stem + '.safetensors')}: missing")
        for name, shape in shapes.items():
            if name not in tensors[stem]:
                raise DeasError(f"{path / (stem + '.safetensors')}: no tensor {name!r}")
            if shape is not None and tensors[stem][name].shape != shape:
                raise DeasError(
                    f"{path / (stem + '.safetensors')}: tensor {name!r} has shape "
                    f"{tuple(tensors[stem][name].shape)}, expected {tuple(shape)}"
                )
    return tensors, state


def load_latest(
    root: str | os.PathLike,
    check: Callable[[Path], tuple[dict, dict]],
    warn: Callable[[str], Any] = lambda msg: warnings.warn(msg, RuntimeWarning, stacklevel=3),
) -> tuple[Path, dict, dict] | None:
    """The newest checkpoint under ``root`` for which ``check(path) -> (tensors, state)`` succeeds.

    A damaged newer checkpoint (truncated, missing files, wrong shapes or state keys: ``check``
    raises DeasError) is skipped with ``warn`` naming it and why; if every one is damaged, a
    DeasError lists them all. ``None`` when there is no checkpoint at all.
    """
    found = checkpoints_newest_first(root)
    problems = []
    for ckpt in found:
        try:
            tensors, state = check(ckpt)
        except DeasError as exc:
            problems.append(str(exc))
            warn(f"deas-vla: warning: skipping damaged checkpoint {ckpt}: {exc}")
            continue
        return ckpt, tensors, state
    if problems:
        raise DeasError(f"{root}: no usable checkpoint to resume from: " + "; ".join(problems))
    return None


def check_resume(
    out: Path,
    config_file: str,
    resume: bool,
    now: dict[str, Any],
    resumable: set[str],
    path_fields: tuple[str, ...] = (),
) -> None:
    """Refuse a fresh run over checkpoints, a ``--resume`` with nothing to resume, or one with changed settings.

    ``now`` is the run's config as a dict, compared with ``out/config_file`` except for the
    ``resumable`` fields; ``path_fields`` (a path or a list of paths) are compared resolved, so
    ``./data`` and ``data/`` are the same dataset.
    """
    saved_path = out / config_file
    if not resume:
        if checkpoints_newest_first(out / "checkpoints"):
            raise DeasError(
                f"{out}: already holds checkpoints; pass --resume to continue or choose another --output"
            )
        return
    if not saved_path.is_file():
        raise DeasError(f"{out}: nothing to resume (no {config_file}); drop --resume to start a new run")
    try:
        saved = json.loads(saved_path.read_text())
        if not isinstance(saved, dict):
            raise ValueError("not a JSON object")
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise DeasError(
            f"{saved_path}: unreadable ({exc}); cannot check that --resume uses the same settings"
        ) from exc

    def comparable(d: dict[str, Any]) -> dict[str, Any]:
        out_ = {k: v for k, v in d.items() if k not in resumable}
        for k in path_fields:
            v = out_.get(k)
            if isinstance(v, str) and v:
                out_[k] = str(Path(v).resolve())
            elif isinstance(v, list):
                out_[k] = [str(Path(x).resolve()) if isinstance(x, str) and x else x for x in v]
        return out_

    a, b = comparable(now), comparable(saved)
    diff = sorted(k for k in a if b.get(k) != a[k])
    if diff:
        raise DeasError(f"{saved_path}: --resume with changed settings {diff}; resume with the same settings")
