"""The embedding cache: `deas-vla embed` on a video dataset written by lerobot, resuming, refusals,
and `train-critic --embeddings` reading it without any encoder."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")
pytest.importorskip("av")
pytest.importorskip("lerobot")
pytestmark = [pytest.mark.lerobot]

from deas_vla.cli import main  # noqa: E402
from deas_vla.data.load import load_rollouts  # noqa: E402
from deas_vla.embeddings import encoder_from_spec, load_embedding_cache, write_embedding_cache  # noqa: E402
from deas_vla.embeddings.base import Encoder  # noqa: E402
from deas_vla.embeddings.hf import HFEncoder  # noqa: E402
from deas_vla.errors import DeasError  # noqa: E402
from tests.test_embeddings import (  # noqa: E402
    FRONT,
    WRIST,
    episode_frames,
    tiny_vlm,  # noqa: F401 - fixture
    video_dataset,  # noqa: F401 - fixture
    write_camera_dataset,
    write_tiny_idefics3,
)


class Counting(Encoder):
    """Delegates to ``inner``, counts calls and raises KeyboardInterrupt on call ``interrupt_at`` (a Ctrl-C)."""

    def __init__(self, inner: Encoder, interrupt_at: int | None = None) -> None:
        self.inner, self.calls, self.interrupt_at = inner, 0, interrupt_at
        self.image_keys, self.state_keys = inner.image_keys, inner.state_keys

    @property
    def dim(self) -> int:
        return self.inner.dim

    @property
    def fingerprint(self) -> dict:
        return self.inner.fingerprint

    def encode(self, images, tasks, state=None):
        self.calls += 1
        if self.calls == self.interrupt_at:
            raise KeyboardInterrupt
        return self.inner.encode(images, tasks, state)


@pytest.fixture(scope="module")
def vlm_encoder(tiny_vlm: Path) -> HFEncoder:  # noqa: F811
    return HFEncoder(tiny_vlm, image_keys=[FRONT, WRIST], device="cpu")


def test_embed_cli_writes_what_the_encoder_computes(video_dataset, tiny_vlm, vlm_encoder, tmp_path) -> None:  # noqa: F811
    root, episodes = video_dataset
    out = tmp_path / "cache"
    argv = ["embed", "--dataset", str(root), "--encoder", str(tiny_vlm), "--output", str(out)]
    assert main([*argv, "--batch-size", "4", "--shard-frames", "5", "--device", "cpu"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "embeddings.safetensors",
        "index.safetensors",
        "meta.json",
    ]

    rollouts = load_rollouts(root)
    emb, fp = load_embedding_cache(out, rollouts)
    assert isinstance(emb, np.memmap) and emb.shape == (15, 32) and emb.dtype == np.float32
    assert fp == vlm_encoder.fingerprint
    from safetensors.numpy import load_file

    np.testing.assert_array_equal(load_file(str(out / "embeddings.safetensors"))["embedding"], emb)
    index = load_file(str(out / "index.safetensors"))
    assert index["episode_index"].tolist() == [0] * 4 + [1] * 5 + [2] * 6
    assert index["frame_index"].tolist() == [*range(4), *range(5), *range(6)]

    # Row t is the embedding of frame t: decode episode 1 ourselves and encode it in one batch.
    from deas_vla.embeddings.video import LeRobotFrames

    frames = LeRobotFrames(root)
    images = {k: torch.from_numpy(frames.episode_frames(1, k)).permute(0, 3, 1, 2) for k in (FRONT, WRIST)}
    direct = vlm_encoder.encode(images, [episodes[1]["task"]] * 5).numpy()
    np.testing.assert_allclose(emb[4:9], direct, atol=1e-5)
    assert not np.allclose(emb[4], emb[5])

    # Running again is a no-op on a complete cache.
    assert main([*argv, "--device", "cpu"]) == 0


def test_interrupted_then_resumed_equals_one_go(video_dataset, vlm_encoder, tmp_path) -> None:  # noqa: F811
    root, _ = video_dataset
    kw = dict(batch_size=2, shard_frames=5, progress=False)
    one_go = Counting(vlm_encoder)
    write_embedding_cache(root, one_go, tmp_path / "one_go", **kw)
    assert one_go.calls == 8  # shards [ep0+ep1 = 9 rows: 5 batches], [ep2 = 6 rows: 3 batches]

    part = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        write_embedding_cache(root, Counting(vlm_encoder, interrupt_at=7), part, **kw)
    assert [p.name for p in (part / "shards").iterdir()] == ["shard-00000.safetensors"]
    with pytest.raises(DeasError, match=r"unfinished embedding cache \(1 of 2 shards\)"):
        load_embedding_cache(part, load_rollouts(root))
    with pytest.raises(DeasError, match="pass --resume"):
        write_embedding_cache(root, vlm_encoder, part, **kw)

    second = Counting(vlm_encoder)
    write_embedding_cache(root, second, part, resume=True, **kw)
    assert second.calls == 3  # only the unfinished shard
    rollouts = load_rollouts(root)
    np.testing.assert_array_equal(
        load_embedding_cache(part, rollouts)[0], load_embedding_cache(tmp_path / "one_go", rollouts)[0]
    )


def test_interrupt_through_the_cli_then_resume(video_dataset, tiny_vlm, tmp_path, monkeypatch) -> None:  # noqa: F811
    root, _ = video_dataset
    out = tmp_path / "cache"
    argv = [
        "embed",
        "--dataset",
        str(root),
        "--encoder",
        str(tiny_vlm),
        "--output",
        str(out),
        "--shard-frames",
        "5",
    ]
    real = HFEncoder.encode
    calls = {"n": 0}

    def ctrl_c_on_second_shard(self, images, tasks, state=None):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(self, images, tasks, state)

    monkeypatch.setattr(HFEncoder, "encode", ctrl_c_on_second_shard)
    assert main([*argv, "--batch-size", "16"]) == 130
    monkeypatch.setattr(HFEncoder, "encode", real)
    assert main([*argv, "--batch-size", "16"]) == 2  # unfinished, no --resume
    assert main([*argv, "--batch-size", "16", "--resume"]) == 0
    assert json.loads((out / "meta.json").read_text())["complete"] is True


def test_refuses_to_mix_encoders(video_dataset, tiny_vlm, vlm_encoder, tmp_path, capsys) -> None:  # noqa: F811
    root, _ = video_dataset
    out = tmp_path / "cache"
    write_embedding_cache(root, vlm_encoder, out, progress=False)
    other = HFEncoder(tiny_vlm, image_keys=[FRONT, WRIST], layer=1, device="cpu")
    with pytest.raises(DeasError, match=r"refusing to mix embeddings.*layer: -1 vs 1"):
        write_embedding_cache(root, other, out, resume=True, progress=False)
    retrained = write_tiny_idefics3(tmp_path / "retrained", seed=3)
    argv = ["embed", "--dataset", str(root), "--encoder", str(retrained), "--output", str(out), "--resume"]
    assert main(argv) == 2
    assert "weights_hash" in capsys.readouterr().err
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("mine")
    with pytest.raises(DeasError, match="is not an embedding cache"):
        write_embedding_cache(root, vlm_encoder, tmp_path / "notes", progress=False)
    top = HFEncoder(tiny_vlm, image_keys=["observation.images.top"], device="cpu")
    with pytest.raises(DeasError, match=r"camera key\(s\) \['observation.images.top'\] not in the dataset"):
        write_embedding_cache(root, top, tmp_path / "top", progress=False)
    assert not (tmp_path / "top").exists()  # nothing written before the inputs are checked


def test_refuses_another_dataset(video_dataset, vlm_encoder, tmp_path) -> None:  # noqa: F811
    root, episodes = video_dataset
    out = tmp_path / "cache"
    state = encoder_from_spec("state:observation.environment_state", dataset=root)
    write_embedding_cache(root, state, out, progress=False)

    shorter = write_camera_dataset(tmp_path / "shorter", episode_frames([4, 5]))
    with pytest.raises(
        DeasError, match=r"frame count mismatch: the cache holds 15 frames of 3 episodes.*9 frames of 2"
    ):
        load_embedding_cache(out, load_rollouts(shorter))
    same_shape = write_camera_dataset(tmp_path / "same_shape", episode_frames([4, 5, 6], seed=9))
    with pytest.raises(DeasError, match="another dataset.*different 'action' values"):
        load_embedding_cache(out, load_rollouts(same_shape))
    with pytest.raises(DeasError, match="belongs to another dataset"):
        write_embedding_cache(same_shape, state, out, progress=False)
    with pytest.raises(DeasError, match="not an embedding cache"):
        load_embedding_cache(tmp_path, load_rollouts(root))


def test_state_cache_feeds_train_critic_without_an_encoder(video_dataset, tmp_path, monkeypatch) -> None:  # noqa: F811
    """`train-critic --embeddings` reads the cache; the critic records the cache's fingerprint."""
    from deas_vla import Critic
    from deas_vla.embeddings import base

    root, episodes = video_dataset
    out = tmp_path / "cache"
    assert (
        main(
            [
                "embed",
                "--dataset",
                str(root),
                "--encoder",
                "state:observation.environment_state",
                "--output",
                str(out),
            ]
        )
        == 0
    )
    emb, fp = load_embedding_cache(out, load_rollouts(root))
    np.testing.assert_array_equal(emb, np.concatenate([e["observation.environment_state"] for e in episodes]))

    def no_encoders(*args, **kwargs):
        raise AssertionError("train-critic built an encoder")

    monkeypatch.setattr(base.Encoder, "encode", no_encoders)
    run = tmp_path / "critic"
    argv = ["train-critic", "--dataset", str(root), "--embeddings", str(out), "--output", str(run)]
    assert main([*argv, "--steps", "2", "--batch-size", "4", "--horizon", "2", "--no-progress"]) == 0
    critic = Critic.from_pretrained(run)
    assert critic.config.embedding_fingerprint == fp and critic.config.embedding_dim == 5


def test_state_encoder_on_hdf5(robomimic_hdf5, tmp_path) -> None:
    path, demos = robomimic_hdf5
    enc = encoder_from_spec("state:object", dataset=path)
    write_embedding_cache(path, enc, tmp_path / "cache", shard_frames=8, progress=False)
    rollouts = load_rollouts(path)
    emb, _ = load_embedding_cache(tmp_path / "cache", rollouts)
    expected = np.concatenate([demos[n]["obs"]["object"] for n in sorted(demos)]).astype(np.float32)
    np.testing.assert_array_equal(emb, expected)

    # The same dataset with its episodes in another order: rows are gathered by (episode, frame).
    order = np.arange(rollouts.num_episodes)[::-1]
    rows = np.concatenate(
        [
            np.arange(s, s + n)
            for s, n in zip(rollouts.episode_starts[order], rollouts.episode_lengths[order], strict=True)
        ]
    )
    lengths = rollouts.episode_lengths[order]
    reversed_rollouts = dataclasses.replace(
        rollouts,
        action=rollouts.action[rows],
        state=rollouts.state[rows],
        frame_index=rollouts.frame_index[rows],
        episode_index=rollouts.episode_index[order],
        episode_lengths=lengths,
        episode_starts=np.concatenate([[0], np.cumsum(lengths)[:-1]]),
        tasks=[rollouts.tasks[i] for i in order],
        reward=None,
        success=None,
        done=None,
        episode_success=None,
    )
    gathered, _ = load_embedding_cache(tmp_path / "cache", reversed_rollouts)
    assert not isinstance(gathered, np.memmap)
    np.testing.assert_array_equal(gathered, expected[rows])
    tampered = dataclasses.replace(reversed_rollouts, action=reversed_rollouts.action + 1.0)
    with pytest.raises(DeasError, match="different 'actions' values"):
        load_embedding_cache(tmp_path / "cache", tampered)
