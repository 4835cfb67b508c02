"""GR00T N1.7 through LeRobot's own ``lerobot.policies.groot``, on the real code at a tiny size.

The session fixture builds, offline, a random-weight Qwen3-VL + flow-matching DiT N1.7
(:mod:`tests.fixtures.tiny_groot`), the ``GrootPolicy`` LeRobot loads on it with its real
processors, and its LeRobot checkpoint folder; a module fixture writes rollouts with LeRobot's
own dataset writer (a camera, the state, two instructions of different lengths, so batches pad)
and runs the commands a user would: ``embed --encoder policy:<checkpoint>``, ``train-critic
--embeddings``, ``score``, ``guided``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("lerobot")
pytest.importorskip("tree", reason="dm-tree is not installed (pip install -e '.[lerobot]')")
pytestmark = [pytest.mark.lerobot, pytest.mark.usefixtures("one_torch_thread")]

from deas_vla import Critic, DeasError, ValueGuidedSampler, cli  # noqa: E402
from deas_vla.adapters import as_adapter  # noqa: E402
from deas_vla.adapters.base import draw_seed  # noqa: E402
from deas_vla.adapters.lerobot_groot import GrootAdapter, check_groot_checkpoint  # noqa: E402
from deas_vla.pooling import masked_mean  # noqa: E402
from tests.fixtures.tiny_groot import (  # noqa: E402
    CAMERA,
    groot_obs,
    make_groot,
    save_groot_checkpoint,
    write_tiny_groot_base,
    write_tiny_qwen3_vl,
)

TASKS = ["pick the red cube", "open the drawer and put the cup in it"]
HORIZON = 4


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="session")
def groot(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("groot")
    qwen = write_tiny_qwen3_vl(root / "qwen3_vl")
    base = write_tiny_groot_base(root / "base", qwen)
    policy, pre, post = make_groot(base, qwen)
    checkpoint = save_groot_checkpoint(root / "checkpoint", policy, pre, post)
    return {
        "root": root,
        "qwen": qwen,
        "base": base,
        "policy": policy,
        "pre": pre,
        "post": post,
        "ckpt": checkpoint,
    }


def adapter_of(groot: dict, **kwargs) -> GrootAdapter:
    return as_adapter(groot["policy"], preprocessor=groot["pre"], postprocessor=groot["post"], **kwargs)


class Rows:
    """Records the batch size of every call of a module."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.sizes: list[int] = []
        self.handle = module.register_forward_pre_hook(
            lambda _m, args: self.sizes.append(int(args[0]["input_ids"].shape[0]))
        )


# ---- the adapter on the real policy -------------------------------------------------------------
def test_one_candidate_is_lerobots_own_call(groot):
    """n = 1: exactly LeRobot's pre-processor -> predict_action_chunk -> post-processor under the seed."""
    policy, pre, post = groot["policy"], groot["pre"], groot["post"]
    adapter = adapter_of(groot)
    assert isinstance(adapter, GrootAdapter) and adapter.shared_prefix
    assert (adapter.action_dim, adapter.chunk_size, adapter.default_execute_steps) == (3, 8, 8)
    obs = groot_obs(2)
    torch.manual_seed(draw_seed(gen(3)))
    reference = post(policy.predict_action_chunk(pre(dict(obs))))
    ours = adapter.sample_chunks(obs, 1, gen(3))
    assert ours.shape == (2, 1, 8, 3) and reference.shape == (2, 8, 3)
    assert torch.equal(ours[:, 0], reference)


def test_shared_prefix_equals_the_naive_path_exactly(groot):
    """The backbone runs once per observation; candidates equal batch repetition to 0.0."""
    obs = groot_obs(2, tasks=TASKS)
    shared, naive = adapter_of(groot), adapter_of(groot, shared_prefix=False)
    rows = Rows(groot["policy"]._groot_model.backbone)
    a = shared.sample_chunks(obs, 4, gen(1))
    b = naive.sample_chunks(obs, 4, gen(1))
    rows.handle.remove()
    assert rows.sizes == [2, 8]
    assert a.shape == b.shape == (2, 4, 8, 3)
    assert torch.equal(a, b)
    assert (a[:, 1:] - a[:, :1]).abs().amax(dim=(2, 3)).min() > 1e-3  # four distinct candidates per row
    assert torch.equal(shared.sample_chunks(obs, 4, gen(1)), a)
    assert not torch.allclose(shared.sample_chunks(obs, 4, gen(2)), a)


def test_shared_prefix_equals_the_naive_path_under_bf16_autocast(groot):
    """LeRobot's default use_bf16 = True: the pieces run under the same autocast as get_action."""
    policy = groot["policy"]
    obs = groot_obs(2, tasks=TASKS)
    policy.config.use_bf16 = True
    try:
        a = adapter_of(groot).sample_chunks(obs, 3, gen(1))
        b = adapter_of(groot, shared_prefix=False).sample_chunks(obs, 3, gen(1))
        torch.manual_seed(draw_seed(gen(3)))
        reference = groot["post"](policy.predict_action_chunk(groot["pre"](dict(obs))))
        one = adapter_of(groot).sample_chunks(obs, 1, gen(3))[:, 0]
    finally:
        policy.config.use_bf16 = False
    assert torch.equal(a, b) and torch.equal(one, reference)
    assert not torch.equal(a, adapter_of(groot).sample_chunks(obs, 3, gen(1)))  # bf16 changed the numbers


def test_one_observation_without_batch_dim(groot):
    obs = {k: (v[0] if torch.is_tensor(v) else v[0]) for k, v in groot_obs(1).items()}
    shared = adapter_of(groot).sample_chunks(obs, 3, gen(5))
    naive = adapter_of(groot, shared_prefix=False).sample_chunks(obs, 3, gen(5))
    assert shared.shape == (1, 3, 8, 3) and torch.equal(shared, naive)


def test_embedding_is_per_row_and_independent_of_the_batch(groot):
    """Padding to the longest prompt would change the shorter row's mean (vl_self_attention attends
    over pad tokens); each row's embedding is the one it has alone."""
    adapter = adapter_of(groot)
    obs = groot_obs(2, tasks=TASKS)
    both = adapter.embed(obs)
    alone = [adapter.embed({k: v[i : i + 1] for k, v in obs.items()})[0] for i in range(2)]
    assert both.shape == (2, 32) and both.dtype == torch.float32
    torch.testing.assert_close(both, torch.stack(alone), atol=1e-6, rtol=0)
    batch = groot["pre"](dict(obs))
    prefix = adapter._prefix(batch)
    assert prefix.attention_mask.sum(dim=1).tolist()[0] < prefix.attention_mask.shape[1]  # row 0 is padded
    padded = masked_mean(prefix.features, prefix.attention_mask)
    assert (padded[0] - alone[0]).abs().max() > 1e-4
    chunks, emb = adapter.sample_and_embed(obs, 3, gen(0))
    torch.testing.assert_close(emb, both, atol=0, rtol=0)
    torch.testing.assert_close(chunks, adapter.sample_chunks(obs, 3, gen(0)), atol=0, rtol=0)
    fp = adapter.embedding_fingerprint()
    assert (fp["source"], fp["policy"], fp["dim"], fp["pooling"]) == ("policy", "groot", 32, "mean")


def test_refuses_a_missing_camera_and_a_missing_task(groot):
    adapter = adapter_of(groot)
    obs = groot_obs(1)
    with pytest.raises(DeasError, match=r"missing the camera\(s\) \['observation.images.front'\]"):
        adapter.sample_chunks({k: v for k, v in obs.items() if k != CAMERA}, 2)
    with pytest.raises(DeasError, match="needs the instruction under 'task'"):
        adapter.sample_chunks({k: v for k, v in obs.items() if k != "task"}, 2)


def test_embodiment_the_checkpoint_lacks(groot):
    policy, pre = groot["policy"], groot["pre"]
    pack = next(s for s in pre.steps if type(s).__name__ == "GrootN17PackInputsStep")
    for tag, message in (
        ("my_robot", r"embodiment_tag 'my_robot' is not one the checkpoint knows"),
        ("oxe_droid_relative_eef_relative_joint", r"has id 24, but the model's max_num_embodiments is 12"),
    ):
        saved = policy.config.embodiment_tag
        policy.config.embodiment_tag = pack.embodiment_tag = tag
        try:
            with pytest.raises(DeasError, match=message):
                adapter_of(groot)
        finally:
            policy.config.embodiment_tag = pack.embodiment_tag = saved


# ---- the commands on a LeRobot GR00T checkpoint -------------------------------------------------
def write_rollouts(root: Path) -> Path:
    """Three episodes, written with LeRobot's v3.0 writer: camera (PNG frames), state, action, labels."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        CAMERA: {"dtype": "image", "shape": (32, 32, 3), "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": (3,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create("deas/groot_rollouts", fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for e, length in enumerate([11, 10, 12]):
        for t in range(length):
            success = t == length - 1 and e % 2 == 0
            ds.add_frame(
                {
                    "observation.state": rng.standard_normal(4).astype(np.float32),
                    CAMERA: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
                    "action": rng.uniform(-1, 1, 3).astype(np.float32),
                    "next.reward": np.array([float(success)], np.float32),
                    "next.success": np.array([success]),
                    "next.done": np.array([t == length - 1]),
                    "task": TASKS[e % 2],
                }
            )
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def pipeline(groot, tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("groot_pipeline")
    data = write_rollouts(root / "data")
    ckpt = groot["ckpt"]
    common = ["--dataset", str(data)]
    argv = ["embed", *common, "--encoder", f"policy:{ckpt}", "--output", str(root / "cache")]
    assert cli.main([*argv, "--batch-size", "4", "--device", "cpu"]) == 0
    train = ["train-critic", *common, "--embeddings", str(root / "cache"), "--output", str(root / "critic")]
    sizes = ["--horizon", str(HORIZON), "--steps", "5", "--batch-size", "8", "--q-hidden", "16,16"]
    rest = ["--v-hidden", "16", "--save-every", "1000", "--eval-every", "1000", "--no-progress"]
    assert cli.main([*train, *sizes, *rest]) == 0
    score = ["score", *common, "--critic", str(root / "critic"), "--embeddings", str(root / "cache")]
    assert cli.main([*score, "--output", str(root / "scores"), "--no-progress"]) == 0
    guided = ["guided", "--policy", str(ckpt), "--critic", str(root / "critic"), "--n", "3"]
    assert cli.main([*guided, "--seed", "4", "--output", str(root / "guided")]) == 0
    return {"root": root, "data": data, "critic": root / "critic", "guided": root / "guided"}


def test_cached_embedding_equals_the_one_at_inference(groot, pipeline):
    """Every cached row is what the adapter embeds from that frame as a control loop hands it over
    (camera as float in [0, 1], state, instruction), one observation at a time."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from deas_vla.data.load import load_rollouts
    from deas_vla.embeddings.cache import load_embedding_cache

    cached, fp = load_embedding_cache(pipeline["root"] / "cache", load_rollouts(pipeline["data"]))
    adapter = adapter_of(groot)
    assert fp == adapter.embedding_fingerprint() and cached.shape == (33, 32)
    ds = LeRobotDataset("deas/groot_rollouts", root=pipeline["data"])
    for i in (0, 11, 32):  # one frame of each episode (both instructions)
        frame = ds[i]
        obs = {
            CAMERA: frame[CAMERA][None],
            "observation.state": frame["observation.state"][None],
            "task": [frame["task"]],
        }
        np.testing.assert_allclose(adapter.embed(obs)[0].numpy(), cached[i], atol=1e-6, rtol=0)


def test_sampler_scores_groot_candidates_with_the_policy_embedding(groot, pipeline):
    critic = Critic.from_pretrained(pipeline["critic"])
    assert critic.config.embedding_fingerprint["policy"] == "groot"
    sampler = ValueGuidedSampler(
        groot["policy"], critic, n=4, generator=0, preprocessor=groot["pre"], postprocessor=groot["post"]
    )
    obs = groot_obs(2, tasks=TASKS)
    result = sampler.sample(obs)
    assert result.candidates.shape == (2, 4, HORIZON, 3) and result.scores.shape == (2, 4)
    again = ValueGuidedSampler(
        groot["policy"], critic, n=4, generator=0, preprocessor=groot["pre"], postprocessor=groot["post"]
    ).sample(obs)
    assert torch.equal(result.candidates, again.candidates) and torch.equal(result.index, again.index)
    scores = json.loads((pipeline["root"] / "scores" / "scores.json").read_text())
    assert scores and (pipeline["root"] / "scores" / "scores.parquet").is_file()


def test_guided_folder_loads_the_way_lerobot_eval_loads_it(groot, pipeline):
    """``make_policy`` + ``make_pre_post_processors`` on the guided folder (lerobot-eval's path, with
    the dataset's features in place of an environment's), then LeRobot's select_action loop."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    from lerobot_policy_deas import DeasPolicy

    guided = pipeline["guided"]
    config = json.loads((guided / "config.json").read_text())
    assert (config["type"], config["base_policy_type"], config["n"]) == ("deas", "groot", 3)
    register_third_party_plugins()
    cfg = PreTrainedConfig.from_pretrained(guided)
    cfg.pretrained_path = guided
    meta = LeRobotDatasetMetadata("deas/groot_rollouts", root=pipeline["data"])
    policy = make_policy(cfg, ds_meta=meta).eval()
    pre, post = make_pre_post_processors(
        cfg,
        pretrained_path=str(guided),
        preprocessor_overrides={
            "device_processor": {"device": "cpu"},
            "rename_observations_processor": {"rename_map": {}},
        },
    )
    assert isinstance(policy, DeasPolicy) and isinstance(policy.sampler.adapter, GrootAdapter)
    policy.reset()
    obs = groot_obs(2, tasks=TASKS)
    actions = [post(policy.select_action(pre(dict(obs)))) for _ in range(2)]
    assert actions[0].shape == (2, 3) and torch.isfinite(actions[0]).all()
    chosen = policy.sampler.last_result.chunk
    torch.testing.assert_close(actions[1], chosen[:, 1])


# ---- bad input: one error line naming the file or key -------------------------------------------
def _copy(src: Path, dst: Path) -> Path:
    return Path(shutil.copytree(src, dst))


def _embed_error(ckpt: Path, data: Path, out: Path, capsys) -> str:
    argv = ["embed", "--dataset", str(data), "--encoder", f"policy:{ckpt}", "--output", str(out)]
    assert cli.main([*argv, "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def test_checkpoint_missing_config_weights_or_processors(groot, pipeline, tmp_path, capsys):
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json"):
        broken = _copy(groot["ckpt"], tmp_path / name)
        (broken / name).unlink()
        assert f"{broken / name}" in _embed_error(broken, pipeline["data"], tmp_path / f"o-{name}", capsys)


def test_base_model_path_missing_weights_or_a_hub_id_offline(groot, pipeline, tmp_path, capsys, monkeypatch):
    base = _copy(groot["base"], tmp_path / "base")
    (base / "model.safetensors").unlink()
    ckpt = _copy(groot["ckpt"], tmp_path / "ckpt")
    config = json.loads((ckpt / "config.json").read_text())
    (ckpt / "config.json").write_text(json.dumps({**config, "base_model_path": str(base)}))
    line = _embed_error(ckpt, pipeline["data"], tmp_path / "o1", capsys)
    assert f"{base / 'model.safetensors'}: not found (base_model_path in {ckpt / 'config.json'}" in line
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    (ckpt / "config.json").write_text(json.dumps({**config, "base_model_path": "nvidia/GR00T-N1.7-3B"}))
    line = _embed_error(ckpt, pipeline["data"], tmp_path / "o2", capsys)
    assert "base_model_path 'nvidia/GR00T-N1.7-3B'" in line and "HF_HUB_OFFLINE is set" in line
    argv = [
        "guided",
        "--policy",
        str(ckpt),
        "--critic",
        str(pipeline["critic"]),
        "--output",
        str(tmp_path / "g"),
    ]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "base_model_path 'nvidia/GR00T-N1.7-3B'" in err[0], err


def test_tokenizer_folder_without_a_tokenizer(groot, pipeline, tmp_path, capsys):
    ckpt = _copy(groot["ckpt"], tmp_path / "ckpt")
    empty = tmp_path / "no_tokenizer"
    empty.mkdir()
    for name in ("config.json", "preprocessor_config.json"):
        shutil.copy(groot["qwen"] / name, empty / name)
    pre_file = ckpt / "policy_preprocessor.json"
    spec = json.loads(pre_file.read_text())
    for step in spec["steps"]:
        if step["registry_name"] == "groot_n1_7_vlm_encode_v1":
            step["config"]["model_name"] = str(empty)
    pre_file.write_text(json.dumps(spec))
    line = _embed_error(ckpt, pipeline["data"], tmp_path / "o", capsys)
    assert f"{empty}: no tokenizer" in line and str(pre_file) in line
    with pytest.raises(DeasError, match="no tokenizer"):
        check_groot_checkpoint(ckpt)


def test_critic_embedding_from_another_backbone(groot, pipeline, tmp_path):
    """A critic trained on this GR00T's features, fed by a GR00T with other backbone weights."""
    base = write_tiny_groot_base(tmp_path / "other", groot["qwen"], seed=1)
    other, pre, post = make_groot(base, groot["qwen"])
    critic = Critic.from_pretrained(pipeline["critic"])
    with pytest.raises(DeasError, match=r"embedding mismatch: .*weights"):
        ValueGuidedSampler(other, critic, n=2, preprocessor=pre, postprocessor=post)


def test_finetune_trains_and_checkpoints_a_groot_policy(groot, pipeline, tmp_path):
    """AWR fine-tuning of the GR00T checkpoint on its scored rollouts: its tied backbone weights
    (the Qwen lm_head on the token embedding) checkpoint, the steps resume, and the result loads back
    as a GR00T policy whose weights moved."""
    from lerobot.policies.groot.modeling_groot import GrootPolicy
    from safetensors.torch import load_file

    out = tmp_path / "finetuned"
    argv = ["finetune", "--policy", str(groot["ckpt"]), "--dataset", str(pipeline["data"])]
    argv += ["--scores", str(pipeline["root"] / "scores"), "--mode", "awr", "--batch-size", "4"]
    argv += ["--save-every", "1", "--device", "cpu", "--no-progress", "--output", str(out)]
    assert cli.main([*argv, "--steps", "1"]) == 0
    assert cli.main([*argv, "--steps", "2", "--resume"]) == 0
    assert sorted(p.name for p in (out / "checkpoints").iterdir())[-1] == "step-00000002"
    tuned = GrootPolicy.from_pretrained(out)
    before = load_file(str(groot["ckpt"] / "model.safetensors"))
    after = load_file(str(out / "model.safetensors"))
    assert before.keys() == after.keys()
    assert any(not torch.equal(before[k], after[k]) for k in before)
    assert tuned.config.type == "groot"
