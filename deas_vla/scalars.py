"""Training scalars: one strict-JSON line per logging step in ``metrics.jsonl``, and TensorBoard
event files beside it when tensorboard is installed (``metrics.jsonl`` alone holds everything)."""

from __future__ import annotations

from pathlib import Path

from deas_vla.checkpoint import json_dumps


class ScalarLog:
    """``log(step, {name: value})`` appends to ``<folder>/metrics.jsonl`` and ``<folder>/tensorboard/``."""

    def __init__(self, folder: Path) -> None:
        self.path = Path(folder) / "metrics.jsonl"
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard not installed: metrics.jsonl still has everything
            self.writer = None
        else:
            self.writer = SummaryWriter(str(Path(folder) / "tensorboard"))

    def log(self, step: int, scalars: dict[str, float]) -> None:
        if self.writer is not None:
            for k, v in scalars.items():
                self.writer.add_scalar(k, v, step)
        with open(self.path, "a") as f:
            f.write(json_dumps({"step": step, **scalars}) + "\n")

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
