"""The distribution ships adapters/ and recipes/ as deas_vla.adapters / deas_vla.recipes, and the
core imports nothing heavy."""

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
        "deas_vla/recipes/demo.py",
        "deas_vla/embeddings/cache.py",
        "deas_vla/data/load.py",
    ):
        assert module in names, module
    assert not any(n.startswith(("adapters/", "recipes/", "tests/")) for n in names)
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    assert "deas-vla = deas_vla.cli:main" in zipfile.ZipFile(wheel).read(entry).decode()
