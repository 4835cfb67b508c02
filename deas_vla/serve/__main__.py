"""``python -m deas_vla.serve ...``: ``deas-vla serve`` without building every other command's parser
(which imports every command module), for a robot machine where start-up time matters."""

from __future__ import annotations

import argparse
import sys

from deas_vla.cli import add_config_arguments, config_from_args
from deas_vla.errors import DeasError
from deas_vla.serve.command import COMMANDS, ServeConfig


def main(argv: list[str] | None = None) -> int:
    (command,) = COMMANDS
    parser = argparse.ArgumentParser(
        prog="python -m deas_vla.serve",
        description=command.description,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_arguments(parser, ServeConfig)
    cfg = config_from_args(ServeConfig, parser.parse_args(argv))
    try:
        return int(command.run(cfg) or 0)
    except DeasError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: {exc.filename + ': ' if exc.filename else ''}{exc.strerror or exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
