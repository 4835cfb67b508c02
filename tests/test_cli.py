"""One way to define a command: every command's flags come from its dataclass config."""

from __future__ import annotations

import dataclasses
import json
import shlex
from dataclasses import dataclass

import pytest

from deas_vla.cli import build_parser, commands, parse
from deas_vla.config import Command, command_line, from_dict, option, save_config, to_dict
from deas_vla.errors import DeasError


def _subparser(name: str):
    parser = build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    group, _, leaf = name.rpartition(" ")
    p = action.choices[group or leaf]
    if group:
        p = next(a for a in p._actions if a.dest == f"{group}_command").choices[leaf]
    return p


def test_every_command_lists_every_config_field_with_its_help() -> None:
    names = [c.name for c in commands()]
    assert {"train-critic", "embed", "inspect", "make-dataset", "demo", "robocasa evaluate"} <= set(names)
    for cmd in commands():
        text = _subparser(cmd.name).format_help()
        for f in dataclasses.fields(cmd.config):
            flag = f.metadata.get("flag") or "--" + f.name.replace("_", "-")
            assert flag in text, (cmd.name, flag)
            first_words = " ".join(f.metadata["help"].split()[:3])
            assert first_words in " ".join(text.split()), (cmd.name, f.name)


def test_required_fields_are_required(capsys) -> None:
    with pytest.raises(SystemExit):
        parse(["train-critic"])
    assert "--dataset" in capsys.readouterr().err


@dataclass
class _Example:
    """A config with each supported field type."""

    name: str = option("", help="a required name", required=True)
    count: int | None = option(None, help="an optional integer")
    rate: float = option(0.5, help="a finite float")
    widths: tuple[int, ...] = option((4, 4), help="comma-separated widths")
    tags: list[str] = option([], help="repeatable")
    loud: bool = option(False, help="a switch")


def test_real_type_hints_drive_parsing(monkeypatch, tmp_path) -> None:
    import deas_vla.cli as cli

    def run(cfg):
        return 0

    monkeypatch.setattr(cli, "commands", lambda name=None: [Command("example", _Example, run, help="x")])
    argv = [
        "example",
        "--name",
        "a",
        "--count",
        "3",
        "--rate",
        "0.25",
        "--widths",
        "8,16",
        "--tags",
        "x",
        "--tags",
        "y",
        "--loud",
    ]
    _, cfg = cli.parse(argv)
    assert cfg == _Example(name="a", count=3, rate=0.25, widths=(8, 16), tags=["x", "y"], loud=True)
    assert isinstance(cfg.count, int)  # Optional[int] is an int, not a string
    # the saved config round-trips through JSON, and the reproducing command line parses back
    save_config(cfg, tmp_path / "cfg.json")
    assert from_dict(_Example, json.loads((tmp_path / "cfg.json").read_text()), "cfg.json") == cfg
    line = command_line("example", cfg)
    assert cli.parse(shlex.split(line)[1:])[1] == cfg
    with pytest.raises(SystemExit):
        cli.parse(["example", "--name", "a", "--count", "three"])


@pytest.mark.parametrize("cmd", commands(), ids=lambda c: c.name)
def test_each_command_config_round_trips(cmd, tmp_path) -> None:
    required = [f for f in dataclasses.fields(cmd.config) if f.metadata.get("required")]
    argv = [*cmd.name.split()]
    for f in required:
        value = f.metadata["choices"][0] if "choices" in f.metadata else str(tmp_path / f.name)
        argv += [f.metadata.get("flag") or "--" + f.name.replace("_", "-"), str(value)]
    try:
        got, cfg = parse(argv)
    except DeasError:  # a config whose __post_init__ checks the paths themselves
        pytest.skip("config validates its paths at construction")
    assert got.name == cmd.name
    assert from_dict(cmd.config, json.loads(json.dumps(to_dict(cfg))), "saved") == cfg
    assert parse(shlex.split(command_line(cmd.name, cfg))[1:])[1] == cfg


def test_from_dict_refuses_wrong_types_naming_the_field() -> None:
    with pytest.raises(DeasError, match=r"x.json: field 'count' must be an integer, got '3'"):
        from_dict(_Example, {"name": "a", "count": "3"}, "x.json")
    with pytest.raises(DeasError, match=r"x.json: field 'rate' must be finite"):
        from_dict(_Example, {"name": "a", "rate": float("inf")}, "x.json")
    with pytest.raises(DeasError, match=r"x.json: expected a JSON object"):
        from_dict(_Example, [1], "x.json")
