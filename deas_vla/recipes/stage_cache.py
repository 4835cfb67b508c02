"""The stage cache of a recipe run: reuse every finished stage whose settings did not change.

A run folder holds one subfolder per stage (``rollouts/``, ``critic_h16/``, ...) and
``stages.json``: what each stage's output depended on the last time. :func:`prepare_stages`
deletes the output of every stage whose settings changed (it is redone) and keeps the others (they
are reused or resumed by the stage itself). :class:`StageTimer` records each stage's wall time in
``timings.json``; a reused stage reports the time it took when it was made.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from deas_vla.errors import DeasError

STAGES_FILE = "stages.json"
TIMINGS_FILE = "timings.json"


def read_json(path: Path, what: str, fix: str) -> Any:
    """The JSON value in ``path``; a file cut short or not JSON is a :class:`DeasError` naming it,
    saying what it holds (``what``) and what to do (``fix``)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise DeasError(f"{path}: cannot read {what} ({reason}); {fix}") from None


def prepare_stages(
    run: Path, settings: Mapping[str, Mapping[str, Any]], renamed: Mapping[str, str] | None = None
) -> list[str]:
    """Delete ``run/<stage>`` for every stage whose ``settings`` differ from the recorded ones,
    record the new settings; returns the stages deleted.

    ``renamed`` maps a stage's folder to the folder name the same stage had in runs made with
    other names (``{"critic_h8": "critic_h16"}``): a folder recorded under that other name with
    exactly these settings is moved to the stage's name, so it is reused rather than redone.
    """
    path = run / STAGES_FILE
    old = (
        read_json(
            path,
            "the record of what each stage was made with",
            f"without it no stage of {run} can be reused safely: delete the folder {run} to start over",
        )
        if path.is_file()
        else {}
    )
    if not isinstance(old, dict):
        raise DeasError(f"{path}: not a record of stages (a JSON object); delete the folder {run} to start over")
    new = {k: json.loads(json.dumps(dict(v))) for k, v in settings.items()}
    for name, before in (renamed or {}).items():
        if (
            name not in old
            and old.get(before) == new.get(name)
            and (run / before).is_dir()
            and not (run / name).exists()
        ):
            (run / before).rename(run / name)
            old[name] = old.pop(before)
    dropped = []
    for name, value in new.items():
        if name in old and old[name] != value and (run / name).exists():
            shutil.rmtree(run / name)
            dropped.append(name)
    run.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({**old, **new}, indent=2))
    return dropped


class StageTimer:
    """Wall time per stage, kept in ``run/timings.json`` across reruns (an unreadable file only
    loses the earlier times)."""

    def __init__(self, run: Path, say: Callable[[str], Any] = print) -> None:
        self.file = run / TIMINGS_FILE
        try:
            saved = json.loads(self.file.read_text()) if self.file.is_file() else {}
        except (OSError, UnicodeDecodeError, ValueError):
            saved = {}
        self.saved: dict[str, float] = saved if isinstance(saved, dict) else {}
        self.timings: dict[str, str] = {}
        self.say = say
        self.t_all = time.perf_counter()

    def done(self, name: str, t0: float, reused: bool = False) -> None:
        """Stage ``name`` started at ``t0`` is finished; a reused stage keeps its earlier time."""
        if reused and isinstance(self.saved.get(name), int | float):
            self.timings[name] = f"{self.saved[name]:.0f} s (earlier run, reused)"
        else:
            self.saved[name] = round(time.perf_counter() - t0, 1)
            self.timings[name] = f"{self.saved[name]:.0f} s"
        self.file.write_text(json.dumps(self.saved, indent=2))
        self.say(f"[demo] {name}: {self.timings[name]}")

    @contextmanager
    def stage(self, name: str, reused: bool = False) -> Iterator[None]:
        """Time the body as stage ``name`` (``reused``: it was finished before this run)."""
        t0 = time.perf_counter()
        yield
        self.done(name, t0, reused)

    def total(self) -> dict[str, str]:
        """Every stage's time so far plus this run's total, as the report prints them."""
        self.timings["total (this run)"] = f"{time.perf_counter() - self.t_all:.0f} s"
        return self.timings
