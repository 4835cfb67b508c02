"""One exception type for everything a user can get wrong; the CLI prints it as one line."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


class DeasError(Exception):
    """A user-facing error: bad input, a wrong flag, a missing file or key.

    The message must name the file, key or shape that is wrong. ``deas-vla`` prints it as a single
    ``error: ...`` line and exits with status 2, never with a traceback.
    """


class MissingDependencyError(DeasError, ImportError):
    """An optional extra (lerobot, robosuite, transformers, ...) is not installed."""


def require(module: str, extra: str, what: str) -> object:
    """Import an optional heavy module lazily, or raise a message naming the pip extra.

    Example: ``lerobot = require("lerobot", "lerobot", "the LeRobot adapter")``.
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingDependencyError(
            f"{what} needs `{module}`, which is not installed ({exc}). "
            f"Install it with: pip install 'deas-vla[{extra}]'"
        ) from exc


def require_device(device: object, flag: str) -> None:
    """Refuse a CUDA device when torch sees no CUDA GPU, naming ``flag`` (``--device`` or a keyword).

    Without this the first tensor moved there fails deep inside a loader with a message that names
    the file being read, not the device.
    """
    import torch

    dev = torch.device(device) if not isinstance(device, torch.device) else device
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise DeasError(
            f"{flag} {device}: torch sees no CUDA GPU here (torch.cuda.is_available() is False); use cpu"
        )


def read_json_object(path: Path) -> dict[str, Any]:
    """The JSON object in ``path``; a :class:`DeasError` naming the file when it cannot be read or
    parsed, or holds something other than an object."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DeasError(f"{path}: cannot read JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise DeasError(f"{path}: expected a JSON object")
    return data
