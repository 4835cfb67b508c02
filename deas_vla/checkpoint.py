"""Atomic file writes, training checkpoints and the resume scaffold every training command shares.

A checkpoint is a folder ``step-XXXXXXXX`` written under a temporary name and renamed into place,
so a run killed at any moment leaves either a complete checkpoint or none, and what a killed write
leaves behind is swept by the next run (:func:`sweep_temporaries`). :func:`load_latest` falls back
past a damaged newest checkpoint to an older complete one. Files honour the umask, so teammates on
a shared filesystem can read them. No pickle anywhere: optimiser state is flattened into named
tensors.

:class:`RunFolder` is a training run's output folder from start to end (``train-critic`` and
``finetune`` use it): created and proven writable, locked against a second run, checked against
the saved settings on ``--resume``, swept of temporaries, restored from the newest usable
checkpoint, checkpointed atomically, and unlocked (with nothing of a failed fresh run left behind).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import re
import shutil
import tempfile
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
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


@contextlib.contextmanager
def os_errors(path: str | os.PathLike) -> Iterator[None]:
    """Re-raise safetensors' failed writes (disk full, ``ulimit -f``: a ``SafetensorError`` ending in
    ``(os error 28)``) as the ``OSError`` they are, so callers catch one kind of write error."""
    try:
        yield
    except SafetensorError as exc:
        code = re.search(r"os error (\d+)", str(exc))
        if code is None:
            raise
        raise OSError(int(code.group(1)), os.strerror(int(code.group(1))), str(path)) from exc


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
        with os_errors(path):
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
def _unshared(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``tensors`` as safetensors takes them: contiguous, on the CPU, no two names on one storage.

    safetensors refuses tensors that share memory, which tied weights do (GR00T's and other VLMs'
    ``lm_head`` is their token embedding): each later name on a storage already seen gets a copy.
    Loading the copy back into a tied module sets the one parameter twice to the same values.
    """
    seen: set[int] = set()
    out: dict[str, torch.Tensor] = {}
    for name, tensor in tensors.items():
        t = tensor.detach().contiguous().cpu()
        if t.numel():
            ptr = t.untyped_storage().data_ptr()
            if ptr in seen:
                t = t.clone()
            seen.add(ptr)
        out[name] = t
    return out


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
            with os_errors(tmp / f"{stem}.safetensors"):
                save_file(_unshared(tdict), str(tmp / f"{stem}.safetensors"))
            _honour_umask(tmp / f"{stem}.safetensors")  # after the write: safetensors creates it 0600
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
    defaults: dict[str, Any] | None = None,
) -> None:
    """Refuse a fresh run over checkpoints, a ``--resume`` with nothing to resume, or one with changed settings.

    ``now`` is the run's config as a dict, compared with ``out/config_file`` except for the
    ``resumable`` fields; ``path_fields`` (a path or a list of paths) are compared resolved, so
    ``./data`` and ``data/`` are the same dataset. A setting the saved file lacks (it was written
    before that setting existed) compares as its value in ``defaults``. With no checkpoint under
    ``out/checkpoints`` a ``--resume`` starts afresh and its settings are not compared.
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
    if not checkpoints_newest_first(out / "checkpoints"):
        return  # no checkpoint was written under the saved settings: this run starts afresh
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

    a, b = comparable(now), comparable({**(defaults or {}), **saved})
    diff = sorted(k for k in a if b.get(k) != a[k])
    if diff:
        raise DeasError(f"{saved_path}: --resume with changed settings {diff}; resume with the same settings")


# ---- the resume scaffold --------------------------------------------------------------------------
class OutputLock:
    """An exclusive ``flock`` on ``<out>/.lock`` for the length of a run; :meth:`release` removes the file.

    The lock dies with its process (a killed run leaves at most a stale file, which locks nothing).
    ``command`` names the holder in the refusal a second run gets.
    """

    def __init__(self, out: Path, command: str) -> None:
        self.path = out / ".lock"
        for _ in range(10):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
                os.close(fd)
                raise DeasError(
                    f"{out}: another {command} run (pid {holder}) is writing to this folder; "
                    "wait for it to finish or choose another --output"
                ) from None
            try:  # the file we locked may have been removed by the run that just released it
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        else:  # pragma: no cover - ten releases in a row under our feet
            raise DeasError(f"{out}: cannot lock {self.path} (it keeps being replaced)")
        self._fd = fd
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)

    def release(self) -> None:
        self.path.unlink(missing_ok=True)
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)


def prepare_output(out: Path) -> bool:
    """Create ``out`` and prove it is writable before any data is read; ``True`` when this call created it."""
    for parent in (out, *out.parents):
        if parent.exists():
            if not parent.is_dir():
                raise DeasError(f"--output {out}: {parent} is a file, not a folder")
            break
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as exc:
        raise DeasError(f"--output {out}: not writable ({exc.strerror or exc})") from exc
    return created


class RunFolder:
    """The output folder of one resumable training run, from start to end.

    Use::

        with RunFolder(out, "train-critic", "train_config.json", cfg_dict, cfg.resume,
                       resumable={"steps", "resume", ...}, path_fields=("dataset",),
                       defaults=defaults_dict, main_process=acc.is_main_process, log=acc.print) as run:
            ...  # read data, build model + optimiser
            step = run.resume_from(lambda ckpt: restore(ckpt))  # 0 for a fresh run
            run.write_config()
            while step < steps:
                ...
                if saving and acc.is_main_process:
                    run.save(step, {"model": ..., "optimizer": ..., "rng": ...}, {"step": step, ...})
            with run.writing("the trained critic"):
                ...  # the final files; an OSError becomes one error naming the intact checkpoint

    Entering (every process checks, the main process writes):

    1. ``out`` is created and proven writable (``--output`` under a file or read-only: one error);
    2. the main process takes :class:`OutputLock` (a second run on ``out`` is refused);
    3. :func:`check_resume`: a fresh run over checkpoints, a ``--resume`` with nothing to resume,
       or one whose settings differ from ``out/config_file``'s while checkpoints exist (except
       ``resumable``; ``path_fields`` compared resolved; keys the saved file lacks take
       ``defaults``) is refused;
    4. what a killed write left (``.tmp-step-*``, ``.*.tmp``) is removed and logged.

    Leaving releases the lock and removes ``.lock``, on success and on every error; a failed run
    that created ``out`` and wrote nothing else removes it too. :attr:`last` is the newest
    checkpoint written or resumed from (``None`` before the first); ``out/checkpoints`` keeps the
    newest ``keep``.
    """

    def __init__(
        self,
        out: str | os.PathLike,
        command: str,
        config_file: str,
        config: dict[str, Any],
        resume: bool,
        resumable: set[str],
        path_fields: tuple[str, ...] = (),
        defaults: dict[str, Any] | None = None,
        main_process: bool = True,
        log: Callable[[str], Any] = print,
        keep: int = 2,
    ) -> None:
        self.out = Path(out)
        self.ckpt_root = self.out / "checkpoints"
        self.command, self.config_file, self.config = command, config_file, config
        self.resume, self.resumable, self.path_fields = resume, resumable, path_fields
        self.defaults, self.main_process, self.log, self.keep = defaults, main_process, log, keep
        self.last: Path | None = None
        self._lock: OutputLock | None = None
        self._created = False

    def __enter__(self) -> RunFolder:
        if self.main_process:
            self._created = prepare_output(self.out)
            self._lock = OutputLock(self.out, self.command)
        try:
            check_resume(
                self.out,
                self.config_file,
                self.resume,
                self.config,
                self.resumable,
                self.path_fields,
                self.defaults,
            )
            if self.main_process:
                for p in sweep_temporaries(self.out, self.ckpt_root):
                    self.log(f"deas-vla: removed {p}, left by an interrupted write")
        except BaseException:
            self.close(failed=True)
            raise
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        self.close(failed=exc_type is not None)

    def close(self, failed: bool = False) -> None:
        """Release the lock (removing ``.lock``); after a failure, remove ``out`` if this run made it
        and it is empty."""
        if self._lock is None:
            return
        self._lock.release()
        self._lock = None
        if failed and self._created:
            with contextlib.suppress(OSError):
                self.out.rmdir()  # only if empty: whatever the run wrote is kept

    def resume_from(self, restore: Callable[[Path], tuple[dict, dict]]) -> int:
        """The step to start from: 0 for a fresh run (or a ``--resume`` that finds no checkpoint),
        else the ``step`` of the newest checkpoint ``restore(path) -> (tensors, state)`` accepts
        (it loads the weights, optimiser and RNG, raising DeasError for a damaged checkpoint,
        which is skipped with a warning; see :func:`load_latest`)."""
        if not self.resume:
            return 0
        found = load_latest(self.ckpt_root, restore, warn=self.log)
        if found is None:
            return 0
        self.last, _, state = found
        step = int(state["step"])
        self.log(f"deas-vla: resumed from {self.last} at step {step}")
        return step

    def write_config(self) -> None:
        """``out/config_file`` (the settings a ``--resume`` is checked against), by the main process."""
        if self.main_process:
            atomic_write_json(self.config, self.out / self.config_file)

    def save(self, step: int, tensors: dict[str, dict[str, torch.Tensor]], state: dict[str, Any]) -> Path:
        """:func:`save_checkpoint` into ``out/checkpoints`` (main process only); a failed write
        (disk full, ``ulimit -f``) is one DeasError naming the step and the intact previous checkpoint."""
        try:
            self.last = save_checkpoint(self.ckpt_root, step, tensors, state, keep=self.keep)
        except OSError as exc:
            kept = "no earlier checkpoint exists"
            if self.last:
                kept = f"the previous checkpoint {self.last} is intact"
            raise DeasError(
                f"{self.ckpt_root}: cannot write the checkpoint of step {step} ({exc.strerror or exc}); {kept}: "
                "free space and rerun with --resume"
            ) from exc
        return self.last

    @contextlib.contextmanager
    def writing(self, what: str) -> Iterator[None]:
        """Turn an OSError while writing the run's final files into one DeasError naming ``what``
        and the checkpoint that is intact."""
        try:
            with os_errors(self.out):
                yield
        except OSError as exc:
            kept = f"the checkpoint {self.last} is intact" if self.last else "no checkpoint was written"
            raise DeasError(
                f"{self.out}: cannot write {what} ({exc.strerror or exc}); {kept}: free space and rerun with --resume"
            ) from exc
