"""``deas-vla demo --observation pixels`` on real robosuite (MUJOCO_GL=egl) and a real (tiny) LeRobot
Diffusion policy with its own ResNet-18 from random weights: the critics are trained on the policy's
frozen features through ``deas-vla embed --encoder policy:<checkpoint>``; no EGL is one error line."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

pytest.importorskip("robosuite")
pytest.importorskip("lerobot")
pytestmark = [pytest.mark.sim, pytest.mark.lerobot]


def test_pixels_without_an_offscreen_context_is_one_error_line(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    import mujoco

    from deas_vla.cli import main

    args = ["demo", "--policy", "diffusion", "--observation", "pixels", "--quick", "--output", str(tmp_path)]
    monkeypatch.setenv("MUJOCO_GL", "glfw")
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "error: --observation pixels renders camera images headless: set MUJOCO_GL=egl (or osmesa), "
        "currently MUJOCO_GL='glfw'"
    ]

    def no_egl(*a, **k):
        raise RuntimeError("Cannot initialize a EGL device display.")

    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setattr(mujoco, "GLContext", no_egl)
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        "error: --observation pixels: MUJOCO_GL=egl cannot create an offscreen OpenGL context "
        "(Cannot initialize a EGL device display.)"
    ), err
    assert not any(tmp_path.iterdir())  # refused before any work


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("MUJOCO_GL") not in ("egl", "osmesa"), reason="needs MUJOCO_GL=egl")
def test_pixel_demo_tiny(tmp_path: Path) -> None:
    from deas_vla import Critic
    from deas_vla.recipes.demo.cli import run_demo
    from deas_vla.recipes.demo.config import DemoConfig

    cfg = DemoConfig(
        policy="diffusion",
        observation="pixels",
        quick=True,
        camera_size=32,
        output=str(tmp_path / "demo"),
        episodes=2,
        eval_episodes=1,
        bc_episodes=3,
        bc_steps=2,
        critic_steps=3,
        critic_width=32,
        critic_depth=1,
        batch_size=16,
        n=2,
        max_steps=48,
        workers=1,
        progress=False,
    )
    out = run_demo(cfg)
    run = out["run_dir"]
    assert run.name == "Lift-diffusion-pixels-quick"
    # the policy reads the camera and the proprioception, not the object poses
    pcfg = json.loads((run / "diffusion_policy" / "config.json").read_text())
    assert sorted(pcfg["input_features"]) == ["observation.images.agentview", "observation.state"]
    assert pcfg["pretrained_backbone_weights"] is None
    # the critics are trained on the policy's frozen features (the embed cache), not on object poses
    for name in ("critic_h16", "critic_h1"):
        fp = Critic.from_pretrained(run / name).config.embedding_fingerprint
        assert fp["source"] == "policy" and fp["policy"] == "diffusion", fp
    assert (run / "embeddings" / "meta.json").is_file()
    rec = json.loads((run / "results.json").read_text())
    assert [(r["method"], r["inference_cost"]) for r in rec["results"]] == [
        ("base", 1),
        ("iql-h1", 2),
        ("deas-base", 2),
    ]
    assert "camera agentview 32x32 px" in (run / "report.md").read_text()
