"""The ``deas-vla`` command line: every command is one dataclass config and one function.

A command module exposes ``COMMANDS``, a list of :class:`Command` (name, config class, run
function). The flags are generated here from the config's real type hints
(``typing.get_type_hints``) and each field's ``option(help=..., required=...)`` metadata, as
cleanrl's ``Args`` dataclass is its whole CLI; the run function receives the config, never an
argparse namespace. Modules are imported only to build the parser, so they must not import heavy
optional packages at module level. Names with a space (``"robocasa collect"``) are subcommands of
a group.

Other installed distributions add commands through the entry-point group ``deas_vla.commands``
(name: the command, value: ``module:COMMANDS``); the ``lerobot_policy_deas`` plugin adds
``guided`` this way, so the core never imports the plugin (which imports the core). Such a
module may import heavy packages: it is loaded only when its command is named, or when every
command is listed (``deas-vla --help``).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import math
import os
import sys
import typing
from collections.abc import Callable
from typing import Any, Literal

from deas_vla.config import Command, field_types, flag_name, unwrap_optional
from deas_vla.errors import DeasError

# Modules holding commands, in the order `deas-vla --help` lists them.
_MODULES = [
    "deas_vla.data.synthetic",
    "deas_vla.data.inspect",
    "deas_vla.embeddings.cache",
    "deas_vla.train",
    "deas_vla.finetune",
    "deas_vla.serve.command",
    "deas_vla.recipes.demo.cli",
    "deas_vla.recipes.robocasa.cli",
]


# Entry-point group of the commands other distributions add.
PLUGIN_GROUP = "deas_vla.commands"
# Commands that a distribution of this repository adds, and how to install it.
PLUGIN_INSTALL = {
    "guided": "the lerobot_policy_deas plugin: pip install -e ./lerobot_policy_deas (from the deas-vla "
    "repository; `make setup` installs it)",
}


def commands(name: str | None = None) -> list[Command]:
    """Every registered command, in help order; with ``name`` (the first word of the command
    line), the plugins' commands other than ``name`` are left unloaded."""
    found = [c for m in _MODULES for c in importlib.import_module(m).COMMANDS]
    for ep in _plugin_entry_points():
        if name is None or ep.name == name:
            found += _load_plugin(ep)
    return found


def _plugin_entry_points() -> list[Any]:
    from importlib.metadata import entry_points

    return sorted(entry_points(group=PLUGIN_GROUP), key=lambda ep: ep.name)


def _load_plugin(ep: Any) -> list[Command]:
    try:
        return list(ep.load())
    except ModuleNotFoundError as exc:
        raise DeasError(
            f"deas-vla {ep.name} (from {ep.value}) needs {exc.name}, which is not installed"
            + (": pip install 'deas-vla[lerobot]'" if (exc.name or "").startswith("lerobot") else "")
        ) from exc


def _first_word(argv: list[str]) -> str | None:
    return next((a for a in argv if not a.startswith("-")), None)


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from exc
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from exc


def _comma_list(item: Callable[[str], Any]) -> Callable[[str], tuple]:
    def parse(text: str) -> tuple:
        parts = [p.strip() for p in text.split(",")] if text.strip() else []
        return tuple(item(p) for p in parts)

    return parse


_SCALARS: dict[Any, Callable[[str], Any]] = {int: _int, float: _finite_float, str: str}


def add_config_arguments(parser: argparse.ArgumentParser, cls: type) -> None:
    """One ``--flag`` per field of dataclass ``cls``, typed from its real type hints."""
    for f, tp in zip(dataclasses.fields(cls), field_types(cls).values(), strict=True):
        meta = f.metadata
        if "help" not in meta:
            raise TypeError(f"{cls.__name__}.{f.name} has no help text (declare it with option(help=...))")
        base, _ = unwrap_optional(tp)
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        required = bool(meta.get("required"))
        kw: dict[str, Any] = {"dest": f.name, "default": default, "required": required}
        kw["help"] = meta["help"] if required else f"{meta['help']} (default: {_show(default)})"
        origin, args = typing.get_origin(base), typing.get_args(base)
        if base is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif base in _SCALARS:
            kw["type"] = _SCALARS[base]
        elif origin is Literal:
            kw["type"], kw["choices"] = type(args[0]), args
        elif origin is tuple and len(args) == 2 and args[1] is Ellipsis and args[0] in _SCALARS:
            kw["type"], kw["metavar"] = _comma_list(_SCALARS[args[0]]), "A,B,..."
        elif origin is list and args and args[0] in _SCALARS:
            kw["type"], kw["action"] = _SCALARS[args[0]], "append"
            kw["default"] = None  # argparse appends to the default otherwise
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: type {tp!r} has no CLI form")
        if "choices" in meta:
            kw["choices"] = meta["choices"]
        if "metavar" in meta:
            kw["metavar"] = meta["metavar"]
        parser.add_argument(flag_name(f), **kw)


def _show(default: Any) -> str:
    if isinstance(default, tuple | list):
        return ",".join(str(x) for x in default) or "none"
    return repr(default) if isinstance(default, str) else str(default)


def config_from_args(cls: type, args: argparse.Namespace) -> Any:
    """The config ``cls`` holding the parsed flags (list fields left unset take their default)."""
    values = {}
    for f in dataclasses.fields(cls):
        value = getattr(args, f.name)
        if value is None and f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        values[f.name] = value
    return cls(**values)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``deas-vla`` parser; ``command`` (the first word of the command line) loads only that
    plugin command (see the module docstring)."""
    if command in PLUGIN_INSTALL and not any(ep.name == command for ep in _plugin_entry_points()):
        raise DeasError(f"deas-vla {command} needs {PLUGIN_INSTALL[command]}, which is not installed")
    parser = argparse.ArgumentParser(
        prog="deas-vla", description="DEAS value-guided sampling for chunk-predicting robot policies."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    groups: dict[str, argparse._SubParsersAction] = {}
    for cmd in commands(command):
        group, _, name = cmd.name.rpartition(" ")
        where = sub
        if group:
            if group not in groups:
                g = sub.add_parser(group, help=f"{group} commands")
                groups[group] = g.add_subparsers(dest=f"{group}_command", metavar="COMMAND")
                groups[group].required = True
            where = groups[group]
        p = where.add_parser(
            name,
            help=cmd.help,
            description=cmd.description or cmd.help,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        add_config_arguments(p, cmd.config)
        p.set_defaults(_command=cmd)
    return parser


def parse(argv: list[str] | None = None) -> tuple[Command, Any]:
    """``argv`` -> (command, its config); argparse exits with status 2 on a malformed flag."""
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(_first_word(argv)).parse_args(argv)
    cmd: Command = args._command
    return cmd, config_from_args(cmd.config, args)


def main(argv: list[str] | None = None) -> int:
    """``deas-vla <command> ...``: the command's exit status (2 and one ``error:`` line on bad input).

    As the program of a multi-process launch (``accelerate launch``: ``WORLD_SIZE`` > 1, ``argv``
    from the command line), the process ends with ``os._exit`` once its output is flushed: every
    file was written and closed by then, and the interpreter's own teardown could still abort the
    rank in a C++ thread of the process group ("terminate called without an active exception"),
    turning a finished run into a failed launch."""
    status = _main(argv)
    if argv is None and int(os.environ.get("WORLD_SIZE", "1") or 1) > 1:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    return status


def _main(argv: list[str] | None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        parser = build_parser(_first_word(argv))
    except DeasError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    cmd: Command = args._command
    try:
        return int(cmd.run(config_from_args(cmd.config, args)) or 0)
    except BrokenPipeError:  # the reader of stdout went away (`deas-vla inspect ... | head`)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return 128 + 13  # what a shell reports for a command stopped by SIGPIPE, without a message
    except DeasError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a disk or permission fault the command did not name itself
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted: finished checkpoints and shards are kept; rerun with --resume", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
