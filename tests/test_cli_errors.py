"""Every ``error:`` path of the ``deas-vla`` command line is one line on stderr, exit status 2, no traceback.

One real process per case class: a missing or unknown dataset, a damaged dataset file, an output
that cannot be written, a bad encoder spec, a missing critic or policy folder, an unknown task or
method name.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from deas_vla.data.synthetic import write_synthetic_lerobot_v3

REPO = Path(__file__).parent.parent


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return write_synthetic_lerobot_v3(tmp_path_factory.mktemp("cli") / "data", 6, dim=1, max_steps=20)


def _cases(tmp: Path, data: Path) -> dict[str, list[str]]:
    (tmp / "file").write_text("x")
    broken = tmp / "broken"
    broken.mkdir()
    (broken / "meta").mkdir()
    (broken / "meta" / "info.json").write_text(
        json.dumps({"codebase_version": "v3.0", "features": {"action": 5}})
    )
    return {
        "missing dataset": ["inspect", "--dataset", str(tmp / "nope")],
        "unknown format": ["train-critic", "--dataset", str(tmp), "--output", str(tmp / "o1")],
        "damaged info.json": ["inspect", "--dataset", str(broken)],
        "output under a file": [
            "train-critic",
            "--dataset",
            str(data),
            "--output",
            str(tmp / "file" / "run"),
        ],
        "bad encoder spec": [
            "embed",
            "--dataset",
            str(data),
            "--encoder",
            "state:no.such.key",
            "--output",
            str(tmp / "c"),
        ],
        "missing critic": [
            "score",
            "--dataset",
            str(data),
            "--critic",
            str(tmp / "no-critic"),
            "--output",
            str(tmp / "s"),
        ],
        "policy without config": [
            "finetune",
            "--policy",
            str(tmp),
            "--dataset",
            str(data),
            "--output",
            str(tmp / "f"),
        ],
        "unknown robocasa task": [
            "robocasa",
            "evaluate",
            "--task",
            "Nope",
            "--policy",
            "a:b",
            "--critic",
            "c",
            "--output",
            "o",
        ],
        "unknown demo method": ["demo", "--methods", "nope", "--output", str(tmp / "d")],
        "guided without a policy folder": [
            "guided",
            "--policy",
            str(tmp / "no-policy"),
            "--critic",
            str(tmp / "no-critic"),
            "--output",
            str(tmp / "g"),
        ],
    }


IDS = [
    "missing dataset",
    "unknown format",
    "damaged info.json",
    "output under a file",
    "bad encoder spec",
    "missing critic",
    "policy without config",
    "unknown robocasa task",
    "unknown demo method",
    "guided without a policy folder",
]


@pytest.mark.parametrize("case", IDS)
def test_error_is_one_line_without_traceback(case: str, tmp_path: Path, dataset: Path) -> None:
    argv = _cases(tmp_path, dataset)[case]
    proc = subprocess.run(
        [sys.executable, "-m", "deas_vla.cli", *argv], cwd=REPO, capture_output=True, text=True, timeout=300
    )
    lines = [line for line in proc.stderr.splitlines() if line.strip() and "Warning" not in line]
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    errors = [line for line in lines if line.startswith("error: ")]
    assert len(errors) == 1, proc.stderr


def test_a_local_ray_address_is_named_as_given() -> None:
    """Ray resolves 127.0.0.1 to this node's IP; the error names the address the user gave first."""
    pytest.importorskip("ray")
    from deas_vla.errors import DeasError
    from deas_vla.recipes.parallel import _check_address

    with pytest.raises(DeasError) as info:
        _check_address("127.0.0.1:1")
    assert str(info.value).startswith("--ray-address 127.0.0.1:1: no Ray cluster answers at 127.0.0.1:1")
