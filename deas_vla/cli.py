"""The ``deas-vla`` command line. Each subcommand lives beside the code it drives.

A subcommand module exposes ``register(subparsers)`` which adds its parser and sets
``func=<callable(args) -> int>``. Modules are imported only to build the parser, so they must
not import heavy optional packages at module level.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from deas_vla.errors import DeasError

# (module path) of each subcommand, in the order `deas-vla --help` lists them.
_COMMANDS = [
    "deas_vla.data.synthetic",
    "deas_vla.data.inspect",
    "deas_vla.embeddings.cache",
    "deas_vla.train",
    "deas_vla.recipes.demo",
    "deas_vla.recipes.robocasa",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="deas-vla",
        description="DEAS value-guided sampling for chunk-predicting robot policies.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in _COMMANDS:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DeasError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished checkpoints and shards are kept; rerun with --resume", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
