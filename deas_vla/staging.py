"""Folders written whole: built in a hidden temporary folder beside their destination, then renamed.

``deas-vla score`` and ``deas-vla guided`` write every file of their output into
:func:`temporary_beside` and move it into place with :func:`replace_folder`, so a run that fails
(a full disk, a bad input found late) leaves the destination as it was, and a destination that
exists holds the files of one run only. A run killed with SIGKILL cannot clean up: the next run
beside the same destination removes the temporary folders whose process is gone.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from deas_vla.errors import DeasError


def temporary_beside(out: str | os.PathLike, tag: str) -> Path:
    """``<parent>/.<name>.<tag>-<pid>`` for this process (not created), after removing every
    ``.<name>.<tag>-<pid>`` (and ``.<name>.<tag>-old-<pid>``) folder whose process has ended."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for stale in out.parent.glob(f".{out.name}.{tag}-*"):
        pid = stale.name.rpartition("-")[2]
        if pid.isdigit() and (int(pid) == os.getpid() or not _alive(int(pid))):
            shutil.rmtree(stale, ignore_errors=True)
    return out.parent / f".{out.name}.{tag}-{os.getpid()}"


def replace_folder(tmp: Path, out: str | os.PathLike) -> None:
    """Move the finished folder ``tmp`` to ``out``; a previous ``out`` is moved aside first and
    removed once ``tmp`` is in place (put back if the rename fails)."""
    out = Path(out)
    old = tmp.with_name(tmp.name.replace(f"-{os.getpid()}", f"-old-{os.getpid()}"))
    moved = False
    if out.is_dir() and any(out.iterdir()):
        os.replace(out, old)
        moved = True
    elif out.exists() and not out.is_dir():
        out.unlink()
    try:
        os.replace(tmp, out)
    except OSError:
        if moved:
            os.replace(old, out)
        raise
    if moved:
        shutil.rmtree(old, ignore_errors=True)


@contextmanager
def written_whole(out: str | os.PathLike, tag: str, what: str) -> Iterator[Path]:
    """The created :func:`temporary_beside` folder of ``out`` for the body to fill; then it replaces
    ``out`` (:func:`replace_folder`). An ``OSError`` on the way is one :class:`DeasError` naming
    ``--output`` and ``what``; the temporary folder is removed whatever happens."""
    tmp = temporary_beside(out, tag)
    try:
        tmp.mkdir()
        yield tmp
        replace_folder(tmp, out)
    except OSError as exc:
        raise DeasError(
            f"--output {out}: cannot write {what} ({exc.strerror or exc}); nothing was written there"
        ) from exc
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _alive(pid: int) -> bool:
    """Whether process ``pid`` exists (on this machine)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by someone else
        return True
    return True
