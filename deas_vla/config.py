"""Dataclass configs: one ``option(...)`` per field, strict conversion from JSON, and back.

Every command and every saved model is described by a dataclass whose fields carry a help text
(and, for commands, whether they are required). :func:`from_dict` turns JSON (a saved
``config.json``, a ``train_config.json``) into such a dataclass with the *real* type hints
(``typing.get_type_hints``), refusing wrong types, unknown keys and non-finite floats with one
:class:`~deas_vla.errors.DeasError` naming the file and the field; :func:`to_dict` is its inverse.
The CLI (:mod:`deas_vla.cli`) builds its flags from the same hints.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, Union

from deas_vla.errors import DeasError


@dataclass(frozen=True)
class Command:
    """One ``deas-vla`` command: ``run(config) -> exit status`` for a config dataclass."""

    name: str
    config: type
    run: Callable[[Any], int | None]
    help: str
    description: str | None = None


def option(
    default: Any = dataclasses.MISSING,
    *,
    help: str,
    required: bool = False,
    choices: tuple | list | None = None,
    flag: str | None = None,
    metavar: str | None = None,
) -> Any:
    """A dataclass field with its CLI help; ``required`` fields get a placeholder default.

    A mutable default (list, dict, tuple) is wrapped in a factory. ``flag`` overrides the flag name
    derived from the field name (``state_key`` -> ``--state-key``).
    """
    meta = {"help": help, "required": required}
    if choices is not None:
        meta["choices"] = tuple(choices)
    if flag is not None:
        meta["flag"] = flag
    if metavar is not None:
        meta["metavar"] = metavar
    if isinstance(default, list | dict | tuple):
        value = default
        return dataclasses.field(default_factory=lambda: type(value)(value), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def unwrap_optional(tp: Any) -> tuple[Any, bool]:
    """``X | None`` -> ``(X, True)``; any other type -> ``(type, False)``."""
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def field_types(cls: type) -> dict[str, Any]:
    """The resolved type hint of every dataclass field of ``cls``."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-able dict of a config dataclass (tuples become lists)."""

    def plain(v: Any) -> Any:
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return {f.name: plain(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """``value`` (from JSON) as type ``tp``, or a DeasError naming ``where``."""
    tp, optional = unwrap_optional(tp)
    if value is None:
        if optional or tp is Any:
            return None
        raise DeasError(f"{where} must not be null")
    if tp is Any:
        return value
    origin = typing.get_origin(tp)
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise DeasError(f"{where} must be one of {list(typing.get_args(tp))}, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise DeasError(f"{where} must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise DeasError(f"{where} must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise DeasError(f"{where} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise DeasError(f"{where} must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise DeasError(f"{where} must be a string, got {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise DeasError(f"{where} must be a list, got {value!r}")
        args = typing.get_args(tp)
        item = args[0] if args else Any
        items = [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise DeasError(f"{where} must be an object, got {value!r}")
        return dict(value)
    raise TypeError(f"config type {tp!r} of {where} is not supported")  # a programming error


def from_dict(cls: type, data: Any, where: str, *, allow_unknown: bool = False) -> Any:
    """Build config dataclass ``cls`` from JSON ``data``; ``where`` names the file in errors."""
    if not isinstance(data, dict):
        raise DeasError(f"{where}: expected a JSON object, got {type(data).__name__}")
    types_ = field_types(cls)
    unknown = sorted(set(data) - set(types_))
    if unknown and not allow_unknown:
        raise DeasError(f"{where}: unknown field(s) {unknown}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    missing = [
        name
        for name, f in fields.items()
        if name not in data and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise DeasError(f"{where}: missing field(s) {missing}")
    kwargs = {k: _coerce(v, types_[k], f"{where}: field {k!r}") for k, v in data.items() if k in types_}
    try:
        return cls(**kwargs)
    except DeasError as exc:
        raise DeasError(f"{where}: {exc}") from exc


def save_config(cfg: Any, path: Any) -> None:
    """Write ``cfg`` as JSON to ``path`` atomically (the config a command ran with, beside its outputs)."""
    from deas_vla.checkpoint import atomic_write_json

    atomic_write_json(to_dict(cfg), path)


def flag_name(f: dataclasses.Field) -> str:
    """The CLI flag of a config field: ``state_key`` -> ``--state-key`` (or its ``flag`` metadata)."""
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


def command_line(command: str, cfg: Any, always: tuple[str, ...] = ()) -> str:
    """The ``deas-vla <command> ...`` line that reproduces ``cfg``: the ``always`` fields, required
    ones, and every field that differs from its default, in the CLI's own flag syntax."""
    import shlex

    default_cfg = {
        f.name: (f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default)
        for f in dataclasses.fields(cfg)
    }
    parts = ["deas-vla", *command.split()]
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.name not in always and not f.metadata.get("required") and value == default_cfg[f.name]:
            continue
        flag = flag_name(f)
        if isinstance(value, bool):
            parts.append(flag if value else "--no-" + flag[2:])
        elif isinstance(value, tuple):
            parts += [flag, ",".join(str(v) for v in value)]
        elif isinstance(value, list):
            for v in value:
                parts += [flag, str(v)]
        elif value is not None:
            parts += [flag, str(value)]
    return " ".join(shlex.quote(p) for p in parts)
