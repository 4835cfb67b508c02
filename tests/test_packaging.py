"""Every module's import path is its file's path, the wheel ships them all, and the core imports
nothing heavy."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_import_deas_vla_loads_no_heavy_optional_module():
    code = (
        "import sys, deas_vla, deas_vla.train, deas_vla.data.load, deas_vla.sampler, deas_vla.embeddings; "
        "print(sorted({'lerobot', 'robosuite', 'mujoco', 'transformers'} & set(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def _module_files() -> list[Path]:
    return sorted((ROOT / "deas_vla").rglob("*.py"))


def test_every_module_imports_by_the_path_of_its_file():
    names = [".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__") for p in _module_files()]
    assert "deas_vla.recipes.demo.cli" in names and "deas_vla.adapters.lerobot" in names
    code = (
        "import importlib, sys\n"
        f"for name in {names!r}:\n"
        "    module = importlib.import_module(name)\n"
        "    assert module.__file__ is not None\n"
        "    print(name, module.__file__)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    for line, path in zip(out.stdout.splitlines(), _module_files(), strict=True):
        assert Path(line.split(" ", 1)[1]).resolve() == path.resolve(), line


def test_no_package_folder_outside_deas_vla():
    assert not (ROOT / "adapters").exists() and not (ROOT / "recipes").exists()
    for folder in {p.parent for p in _module_files()}:
        assert (folder / "__init__.py").is_file(), f"{folder} is not a package"


def test_wheel_contains_adapters_and_recipes_under_deas_vla(tmp_path):
    pytest.importorskip("setuptools")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("deas_vla-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for module in (
        "deas_vla/adapters/base.py",
        "deas_vla/adapters/lerobot.py",
        "deas_vla/adapters/gr00t.py",
        "deas_vla/recipes/demo/cli.py",
        "deas_vla/recipes/robocasa/cli.py",
        "deas_vla/embeddings/cache.py",
        "deas_vla/data/load.py",
    ):
        assert module in names, module
    assert not any(n.startswith(("adapters/", "recipes/", "tests/")) for n in names)
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    assert "deas-vla = deas_vla.cli:main" in zipfile.ZipFile(wheel).read(entry).decode()


def test_no_import_crosses_from_the_core_to_the_lerobot_plugin():
    """The plugin (lerobot_policy_deas) imports the core; the core never imports the plugin, not even
    lazily: `deas-vla guided` reaches it through the plugin's `deas_vla.commands` entry point."""
    import ast
    import importlib.metadata

    crossing = []
    for path in _module_files():
        for node in ast.walk(ast.parse(path.read_text())):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            crossing += [f"{path.relative_to(ROOT)}: {n}" for n in names if n.split(".")[0] == "lerobot_policy_deas"]
    assert crossing == []
    plugin_toml = (ROOT / "lerobot_policy_deas" / "pyproject.toml").read_text()
    assert '[project.entry-points."deas_vla.commands"]' in plugin_toml
    assert 'guided = "lerobot_policy_deas.guided:COMMANDS"' in plugin_toml
    if "lerobot_policy_deas" in {d.metadata.get("Name") for d in importlib.metadata.distributions()}:
        eps = importlib.metadata.entry_points(group="deas_vla.commands")
        assert [(e.name, e.value) for e in eps] == [("guided", "lerobot_policy_deas.guided:COMMANDS")]
