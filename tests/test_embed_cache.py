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


class Delegating(Encoder):
    """An encoder that reads what ``inner`` reads and has its dim and fingerprint."""

    def __init__(self, inner: Encoder) -> None:
        self.inner = inner
        self.image_keys, self.state_keys, self.reads_task = (
            inner.image_keys,
            inner.state_keys,
            inner.reads_task,
        )

    @property
    def dim(self) -> int:
        return self.inner.dim

    @property
    def fingerprint(self) -> dict:
        return self.inner.fingerprint


class Counting(Delegating):
    """Delegates to ``inner``, counts calls and raises KeyboardInterrupt on call ``interrupt_at`` (a Ctrl-C)."""

    def __init__(self, inner: Encoder, interrupt_at: int | None = None) -> None:
        super().__init__(inner)
        self.calls, self.interrupt_at = 0, interrupt_at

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


# ---- values, observations, precision and meta.json that the cache must not accept (issue 10) ----
class Poisoned(Delegating):
    """``inner``'s features with NaN in row ``row`` of every batch that has such a row."""

    def __init__(self, inner: Encoder, row: int) -> None:
        super().__init__(inner)
        self.row = row

    def encode(self, images, tasks, state=None):
        out = self.inner.encode(images, tasks, state).clone()
        if len(tasks) > self.row:
            out[self.row, 0] = float("nan")
        return out


def _error(call, *args, **kwargs) -> str:
    """The message of the one-line DeasError that ``call(*args, **kwargs)`` raises."""
    with pytest.raises(DeasError) as info:
        call(*args, **kwargs)
    message = str(info.value)
    assert "\n" not in message and type(info.value) is DeasError
    return message


def _poke_nan(path: Path, row: int) -> None:
    """Set element ``[row, 1]`` of the safetensors file's (T, D) float32 tensor to NaN, in place."""
    with open(path, "rb") as fh:
        n = int.from_bytes(fh.read(8), "little")
        header = json.loads(fh.read(n))
    dim = header["embedding"]["shape"][1]
    values = np.memmap(path, dtype="<f4", mode="r+", offset=8 + n, shape=tuple(header["embedding"]["shape"]))
    values[row, 1] = np.nan
    values.flush()
    assert dim > 1


@pytest.fixture
def state_cache(video_dataset, tmp_path) -> tuple[Path, Path]:  # noqa: F811
    """A copy of the video dataset and a complete state cache of it (3 episodes of 4, 5, 6 frames)."""
    import shutil

    root = shutil.copytree(video_dataset[0], tmp_path / "rollouts")
    enc = encoder_from_spec("state:observation.environment_state", dataset=root)
    return root, write_embedding_cache(root, enc, tmp_path / "cache", shard_frames=5, progress=False)


def test_nan_in_a_cache_is_refused_on_load_naming_file_episode_and_frame(state_cache, capsys) -> None:
    root, cache = state_cache
    _poke_nan(cache / "embeddings.safetensors", 4 + 2)  # episode 1, frame 2
    message = _error(load_embedding_cache, cache, load_rollouts(root))
    assert f"{cache / 'embeddings.safetensors'}: key 'embedding' has nan at episode 1 frame 2" in message
    assert "the cache is damaged" in message
    argv = [
        "train-critic",
        "--dataset",
        str(root),
        "--embeddings",
        str(cache),
        "--output",
        str(root.parent / "run"),
    ]
    capsys.readouterr()
    assert main([*argv, "--steps", "2", "--horizon", "2", "--no-progress"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0] == f"error: {message}"


def test_an_encoder_returning_nan_writes_nothing_and_a_nan_shard_is_refused(video_dataset, tmp_path) -> None:  # noqa: F811
    root, _ = video_dataset
    state = encoder_from_spec("state:observation.environment_state", dataset=root)
    out = tmp_path / "cache"
    message = _error(write_embedding_cache, root, Poisoned(state, row=3), out, batch_size=4, progress=False)
    assert "key 'embedding' has nan at episode 0 frame 3" in message and str(root) in message
    assert list((out / "shards").iterdir()) == []  # no shard holds it
    # A shard damaged on disk between runs is refused as it is read, naming the shard file.
    out = tmp_path / "interrupted"
    with pytest.raises(KeyboardInterrupt):
        write_embedding_cache(root, Counting(state, interrupt_at=2), out, shard_frames=5, progress=False)
    shard = out / "shards" / "shard-00000.safetensors"
    _poke_nan(shard, 7)  # shard 0 holds episodes 0 and 1: row 7 is episode 1 frame 3
    message = _error(write_embedding_cache, root, state, out, shard_frames=5, resume=True, progress=False)
    assert f"{shard}: key 'embedding' has nan at episode 1 frame 3" in message


def _set_parquet_column(path: Path, column: str, values: list) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    field = table.schema.field(column)
    table = table.set_column(table.schema.get_field_index(column), field, pa.array(values, field.type))
    pq.write_table(table, path)


def test_a_cache_of_other_state_values_or_instructions_is_refused(state_cache, tiny_vlm, tmp_path) -> None:  # noqa: F811
    import shutil

    import pyarrow.parquet as pq

    root, cache = state_cache
    pristine = shutil.copytree(root, tmp_path / "pristine")
    vlm = HFEncoder(tiny_vlm, image_keys=[FRONT], device="cpu")
    write_embedding_cache(root, vlm, tmp_path / "vlm", progress=False)
    data = root / "data" / "chunk-000" / "file-000.parquet"
    env = pq.read_table(data).column("observation.environment_state").to_pylist()
    env[7][2] += 1.0  # same episodes, frames and actions; one observation differs
    _set_parquet_column(data, "observation.environment_state", env)
    rollouts = load_rollouts(root)
    message = _error(load_embedding_cache, cache, rollouts)
    assert f"{cache}: the cache was computed from other observations than {root}" in message
    assert "different values of the state keys ['observation.environment_state']" in message
    load_embedding_cache(tmp_path / "vlm", rollouts)  # the VLM does not read that key
    message = _error(
        write_embedding_cache,
        root,
        encoder_from_spec("state:observation.environment_state", dataset=root),
        cache,
        resume=True,
        progress=False,
    )
    assert "belongs to another dataset" in message and "values of the state keys" in message

    tasks = pristine / "meta" / "tasks.parquet"
    _set_parquet_column(tasks, "task", ["pick the blue cube", "open the drawer"])
    message = _error(load_embedding_cache, tmp_path / "vlm", load_rollouts(pristine))
    assert "different task instructions" in message
    load_embedding_cache(cache, load_rollouts(pristine))  # a state encoder reads no instruction


def test_swapped_or_reencoded_camera_videos_are_refused(video_dataset, tiny_vlm, tmp_path) -> None:  # noqa: F811
    import shutil

    import av

    root = shutil.copytree(video_dataset[0], tmp_path / "rollouts")
    vlm = HFEncoder(tiny_vlm, image_keys=[FRONT, WRIST], device="cpu")
    cache = write_embedding_cache(root, vlm, tmp_path / "cache", progress=False)
    front = root / "videos" / FRONT / "chunk-000" / "file-000.mp4"
    wrist = root / "videos" / WRIST / "chunk-000" / "file-000.mp4"
    saved_front, saved_wrist = front.read_bytes(), wrist.read_bytes()
    front.write_bytes(saved_wrist)
    wrist.write_bytes(saved_front)
    message = _error(load_embedding_cache, cache, load_rollouts(root))
    assert f"different frames of camera(s) ['{FRONT}', '{WRIST}']" in message

    wrist.write_bytes(saved_wrist)  # wrist back in place; front re-encoded at another quality
    front.write_bytes(saved_front)
    load_embedding_cache(cache, load_rollouts(root))
    with av.open(str(front)) as src:
        pictures = [f.to_ndarray(format="rgb24") for f in src.decode(video=0)]
        rate = src.streams.video[0].average_rate
    with av.open(str(front), "w") as dst:
        stream = dst.add_stream("mpeg4", rate=rate)
        stream.width, stream.height, stream.pix_fmt = 32, 32, "yuv420p"
        for picture in pictures:
            dst.mux(stream.encode(av.VideoFrame.from_ndarray(picture, format="rgb24")))
        dst.mux(stream.encode())
    message = _error(load_embedding_cache, cache, load_rollouts(root))
    assert f"different frames of camera(s) ['{FRONT}']" in message


def test_resume_with_another_precision_is_refused(video_dataset, tiny_vlm, tmp_path) -> None:  # noqa: F811
    root, _ = video_dataset
    out = tmp_path / "cache"
    with pytest.raises(KeyboardInterrupt):
        write_embedding_cache(
            root, Counting(HFEncoder(tiny_vlm, image_keys=[FRONT], device="cpu"), 2), out, shard_frames=5
        )
    half = HFEncoder(tiny_vlm, image_keys=[FRONT], device="cpu", dtype="bfloat16")
    message = _error(write_embedding_cache, root, half, out, shard_frames=5, resume=True, progress=False)
    assert "refusing to mix embeddings" in message and "dtype: 'float32' vs 'bfloat16'" in message
    assert "pass --dtype float32 to continue it" in message


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda meta: [meta], "expected a JSON object, found list"),
        (lambda meta: meta | {"dim": "32"}, "'dim' is \"32\", expected a count"),
        (lambda meta: meta | {"dataset": meta["dataset"] | {"inputs": None}}, "'dataset.inputs' is null"),
        (
            lambda meta: meta | {"shards": [{"file": "../../victim", "episodes": [0, 3], "rows": [0, 15]}]},
            "'shards[0].file' is \"../../victim\", expected 'shards/<name>'",
        ),
        (lambda meta: meta | {"version": 1}, "not a deas-vla embedding cache of version 2"),
        (
            lambda meta: meta | {"shards": meta["shards"][:1]},
            "'shards' do not cover episodes 0..3 and rows 0..15",
        ),
    ],
)
def test_malformed_meta_json_is_one_error_naming_file_and_field(state_cache, edit, expected) -> None:
    root, cache = state_cache
    path = cache / "meta.json"
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))
    message = _error(load_embedding_cache, cache, load_rollouts(root))
    assert message.startswith(f"{path}: ") and expected in message
    state = encoder_from_spec("state:observation.environment_state", dataset=root)
    assert expected in _error(write_embedding_cache, root, state, cache, resume=True, progress=False)


# ---- several processes: accelerate launch, --num-shards / --shard-index (issue 11) ---------------
ACCELERATE = Path(__import__("sys").executable).with_name("accelerate")


def _cache_bytes(cache: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(cache.iterdir())}


def _embed_argv(root: Path, encoder: str, out: Path, *flags: str) -> list[str]:
    return [
        "embed",
        "--dataset",
        str(root),
        "--encoder",
        str(encoder),
        "--output",
        str(out),
        "--shard-frames",
        "4",  # episodes of 4, 5 and 6 frames: 3 shards
        "--batch-size",
        "3",
        "--device",
        "cpu",
        *flags,
    ]


def _launch_two(*argv: str) -> str:
    """``accelerate launch`` of ``deas-vla <argv>`` on 2 CPU processes (torchrun path, as in test_multiprocess)."""
    import os
    import socket
    import subprocess

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [str(ACCELERATE), "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1"]
    cmd += ["--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", str(port)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "ACCELERATE_USE_CPU": "1"}
    proc = subprocess.run(
        [*cmd, "-m", "deas_vla.cli", *argv], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def one_process_cache(video_dataset, tiny_vlm, tmp_path_factory) -> Path:  # noqa: F811
    out = tmp_path_factory.mktemp("one") / "cache"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # what each launched process runs with (OMP_NUM_THREADS=1)
    try:
        assert main(_embed_argv(video_dataset[0], tiny_vlm, out)) == 0
    finally:
        torch.set_num_threads(threads)
    return out


@pytest.mark.slow
def test_two_launched_processes_write_the_one_process_cache_and_resume_any_count(
    video_dataset,  # noqa: F811
    tiny_vlm,  # noqa: F811
    one_process_cache,
    tmp_path,
) -> None:
    if not ACCELERATE.exists():
        pytest.skip("the accelerate launcher is not installed beside this Python")
    root, _ = video_dataset
    out = tmp_path / "two"
    log = _launch_two(*_embed_argv(root, tiny_vlm, out))
    assert "embed [process 0 of 2]" in log and "embed [process 1 of 2]" in log
    assert _cache_bytes(out) == _cache_bytes(one_process_cache)  # meta, index and embeddings, bit for bit

    # A 3-process run killed with only process 1's shard written and process 0 cut mid-write,
    # resumed by 2 launched processes: the shards are redistributed, the kept one is not redone.
    killed = tmp_path / "killed"
    assert main(_embed_argv(root, tiny_vlm, killed, "--num-shards", "3", "--shard-index", "1")) == 0
    (killed / "shards" / ".shard-00000.safetensors.tmp-99999").write_bytes(b"half a shard")
    log = _launch_two(*_embed_argv(root, tiny_vlm, killed, "--resume"))
    assert "resuming a cache started by 3 process(es) with 2: 1 of 3 shards are kept" in log
    assert _cache_bytes(killed) == _cache_bytes(one_process_cache)
    # process 0 of 2 computed shards 0 and 2 (4 + 6 frames); process 1's shard 1 was kept, not redone
    assert "embed 0/2:   0%|          | 0/10" in log and "embed 1/2:   0%" not in log


def test_num_shards_split_join_and_refusals(
    video_dataset,  # noqa: F811
    tiny_vlm,  # noqa: F811
    one_process_cache,
    tmp_path,
    capsys,
) -> None:
    root, _ = video_dataset
    out = tmp_path / "cache"
    # process 1 of 2 (a SLURM array task) arrives first: shard 1 only, the cache stays unfinished
    assert main(_embed_argv(root, tiny_vlm, out, "--num-shards", "2", "--shard-index", "1")) == 0
    log = capsys.readouterr().out
    assert "embed [process 1 of 2]: this process's shards are written; 2 of 3 shards are still" in log
    assert sorted(p.name for p in (out / "shards").iterdir()) == ["shard-00001.safetensors"]
    # process 1 again without --resume: its own shard exists, so this is a rerun, not a sibling
    assert main(_embed_argv(root, tiny_vlm, out, "--num-shards", "2", "--shard-index", "1")) == 2
    assert "pass --resume to continue it" in capsys.readouterr().err
    # another process count without --resume: refused, saying that --resume takes any count
    assert main(_embed_argv(root, tiny_vlm, out, "--num-shards", "3", "--shard-index", "0")) == 2
    assert "(started by 2 processes; it may be resumed with any count)" in capsys.readouterr().err
    # another encoder joining is refused as in one process
    state = encoder_from_spec("state:observation.environment_state", dataset=root)
    with pytest.raises(DeasError, match="refusing to mix embeddings"):
        write_embedding_cache(root, state, out, shard_frames=4, num_shards=2, shard_index=0, progress=False)
    # process 0 arrives later without --resume: it joins its siblings' cache, writes shards 0 and 2
    # and, being the last, joins every shard: the one-process cache, bit for bit
    assert main(_embed_argv(root, tiny_vlm, out, "--num-shards", "2", "--shard-index", "0")) == 0
    assert "joining the unfinished cache its sibling processes started (1 of 3" in capsys.readouterr().out
    assert _cache_bytes(out) == _cache_bytes(one_process_cache)

    # more processes than shards, half-given or contradicting flags: one error line, nothing written
    bad = tmp_path / "bad"
    for flags, message in (
        (("--num-shards", "4", "--shard-index", "0"), "4 processes but"),
        (("--num-shards", "2"), "--num-shards and --shard-index go together"),
        (("--num-shards", "2", "--shard-index", "2"), "--shard-index must be in 0..1"),
    ):
        assert main(_embed_argv(root, tiny_vlm, bad, *flags)) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    assert "makes only 3 shard(s) of whole episodes at --shard-frames 4" in _error(
        write_embedding_cache, root, state, bad, shard_frames=4, num_shards=4, shard_index=3
    )
    assert not bad.exists()


def test_launcher_rank_is_the_split_and_flags_must_agree(monkeypatch) -> None:
    from deas_vla.embeddings.cache import resolve_split

    assert resolve_split(None, None) == (1, 0)
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    assert resolve_split(None, None) == (2, 1)
    assert resolve_split(2, 1) == (2, 1)
    with pytest.raises(DeasError, match="this is process 1 of 2 of a launcher"):
        resolve_split(4, 0)


def test_split_flags_out_of_range_name_the_flag_that_is_wrong() -> None:
    from deas_vla.embeddings.cache import resolve_split

    with pytest.raises(DeasError, match=r"^--num-shards must be >= 1, got 0$"):
        resolve_split(0, 0)
    with pytest.raises(DeasError, match=r"^--shard-index must be in 0..2 for --num-shards 3, got 3$"):
        resolve_split(3, 3)


def test_a_file_size_limit_while_writing_a_shard_is_one_error_and_resume_finishes(tmp_path) -> None:
    """`ulimit -f` (RLIMIT_FSIZE) that the index and meta.json fit under but a shard does not: one
    error line naming the shard, no partial file, and --resume without the limit completes the cache."""
    import resource
    import subprocess
    import sys

    from deas_vla.data.synthetic import write_synthetic_lerobot_v3

    root = write_synthetic_lerobot_v3(tmp_path / "rollouts", 4, max_steps=60, seed=0)
    frames = load_rollouts(root).num_frames
    out = tmp_path / "cache"
    argv = [
        "embed",
        "--dataset",
        str(root),
        "--encoder",
        "state:observation.state,observation.environment_state",  # 6 floats a frame: 24 bytes
        "--output",
        str(out),
    ]
    limit = 20 * frames  # above the index (16 bytes a frame), below the shard

    def limited() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    code = f"import sys; from deas_vla.cli import main; sys.exit(main({argv!r}))"
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, preexec_fn=limited, timeout=300
    )
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    assert proc.returncode == 2 and len(errors) == 1 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    shard = out / "shards" / "shard-00000.safetensors"
    assert errors[0].startswith(f"error: {shard}: cannot write (") and "rerun with --resume" in errors[0]
    assert (out / "index.safetensors").is_file() and not list((out / "shards").iterdir())
    assert main([*argv, "--resume"]) == 0
    emb, _ = load_embedding_cache(out, load_rollouts(root))
    assert emb.shape == (frames, 6)


def test_an_encoder_path_that_is_a_symlink_loop_is_not_tried_as_a_hub_id(video_dataset, tmp_path, capsys) -> None:  # noqa: F811
    root, _ = video_dataset
    (tmp_path / "a").symlink_to(tmp_path / "b")
    (tmp_path / "b").symlink_to(tmp_path / "a")
    argv = ["embed", "--dataset", str(root), "--encoder", str(tmp_path / "a"), "--output", str(tmp_path / "c")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"error: --encoder {tmp_path / 'a'}: cannot be followed (Too many levels of symbolic links); pass a "
        "model folder or a Hugging Face hub id"
    ]
    assert not (tmp_path / "c").exists()
