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
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

STAGES_FILE = "stages.json"
TIMINGS_FILE = "timings.json"


def prepare_stages(run: Path, settings: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Delete ``run/<stage>`` for every stage whose ``settings`` differ from the recorded ones,
    record the new settings; returns the stages deleted."""
    path = run / STAGES_FILE
    old = json.loads(path.read_text()) if path.is_file() else {}
    new = {k: dict(v) for k, v in settings.items()}
    dropped = []
    for name, value in new.items():
        if name in old and old[name] != json.loads(json.dumps(value)) and (run / name).exists():
            shutil.rmtree(run / name)
            dropped.append(name)
    run.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({**old, **new}, indent=2))
    return dropped


class StageTimer:
    """Wall time per stage, kept in ``run/timings.json`` across reruns."""

    def __init__(self, run: Path, say: Callable[[str], Any] = print) -> None:
        self.file = run / TIMINGS_FILE
        self.saved: dict[str, float] = json.loads(self.file.read_text()) if self.file.is_file() else {}
        self.timings: dict[str, str] = {}
        self.say = say
        self.t_all = time.perf_counter()

    def done(self, name: str, t0: float, reused: bool = False) -> None:
        """Stage ``name`` started at ``t0`` is finished; a reused stage keeps its earlier time."""
        if reused and name in self.saved:
            self.timings[name] = f"{self.saved[name]:.0f} s (earlier run, reused)"
        else:
            self.saved[name] = round(time.perf_counter() - t0, 1)
            self.timings[name] = f"{self.saved[name]:.0f} s"
        self.file.write_text(json.dumps(self.saved, indent=2))
        self.say(f"[demo] {name}: {self.timings[name]}")

    def total(self) -> dict[str, str]:
        self.timings["total (this run)"] = f"{time.perf_counter() - self.t_all:.0f} s"
        return self.timings
