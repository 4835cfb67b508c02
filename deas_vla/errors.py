"""One exception type for everything a user can get wrong; the CLI prints it as one line."""

from __future__ import annotations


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
