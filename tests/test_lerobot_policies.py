"""Every chunk-predicting LeRobot 0.6.1 policy type that builds offline from its config class.

``xvla`` (Florence-2 + BART from a config dict) and ``eo1`` (a Qwen2.5-VL saved with random
weights) run through the generic path: the raw observation repeated ``N`` times, LeRobot's
pre-processor, one ``predict_action_chunk`` on ``B * N`` rows, the post-processor. EO1's processor
flattens ``pixel_values`` per patch, which is why the observation, not the preprocessed batch, is
repeated. ``gaussian_actor``, ``tdmpc`` and ``vqbet`` build offline too, and LeRobot's own
``predict_action_chunk`` cannot serve them (shown here), so the adapter factory refuses them.
docs/policies.md has the table of every type.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

pytest.importorskip("lerobot")
pytest.importorskip("transformers")
pytestmark = [pytest.mark.lerobot, pytest.mark.usefixtures("one_torch_thread")]

from deas_vla import Critic, CriticConfig, DeasError, ValueGuidedSampler  # noqa: E402
from deas_vla.adapters import as_adapter  # noqa: E402
from deas_vla.adapters.base import draw_seed  # noqa: E402
from deas_vla.adapters.lerobot import REFUSED, RepeatedObservationAdapter  # noqa: E402
from tests.fixtures.tiny_groot import PATCH, write_tiny_qwen3_vl  # noqa: E402
from tests.fixtures.tiny_models import dataset_stats  # noqa: E402

STATE, ACTION, CHUNK, H = 4, 3, 6, 4
CAMERA = "observation.images.image"
TASKS = ["pick the cube", "open the drawer now"]


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def features(image_size: int | None = 32, env: bool = False):
    from lerobot.configs import FeatureType, PolicyFeature

    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE,))}
    if image_size:
        inputs[CAMERA] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size))
    if env:
        inputs["observation.environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(5,))
    return inputs, {"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION,))}


def build(kind: str, inputs, outputs, **kwargs):
    """``(policy, pre, post)`` of LeRobot type ``kind`` from its config class, random weights."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.get_choice_class(kind)(
        input_features=inputs, output_features=outputs, device="cpu", **kwargs
    )
    torch.manual_seed(0)
    policy = get_policy_class(kind)(cfg).eval()
    shapes = {k: tuple(v.shape) for k, v in inputs.items()}
    pre, post = make_pre_post_processors(cfg, dataset_stats=dataset_stats(shapes, ACTION))
    return policy, pre, post


def make_xvla(tokenizer: Path):
    from transformers import AutoTokenizer

    vocab = len(AutoTokenizer.from_pretrained(tokenizer))
    florence = {
        "vision_config": {
            "depths": [1, 1],
            "patch_size": [7, 3],
            "patch_stride": [4, 2],
            "patch_padding": [3, 1],
            "patch_prenorm": [False, True],
            "embed_dim": [16, 32],
            "num_heads": [1, 2],
            "num_groups": [1, 2],
            "window_size": 2,
            "projection_dim": 32,
            "drop_path_rate": 0.0,
            "max_position_embeddings": 16,
            "max_temporal_embeddings": 4,
        },
        "text_config": {
            "model_type": "bart",
            "vocab_size": vocab + 1,
            "d_model": 32,
            "encoder_layers": 1,
            "decoder_layers": 1,
            "encoder_attention_heads": 2,
            "decoder_attention_heads": 2,
            "encoder_ffn_dim": 64,
            "decoder_ffn_dim": 64,
            "max_position_embeddings": 128,
        },
        "image_token_id": vocab,
        "pad_token_id": 0,
        "bos_token_id": 1,
        "eos_token_id": 2,
    }
    return build(
        "xvla",
        *features(),
        florence_config=florence,
        tokenizer_name=str(tokenizer),
        tokenizer_max_length=16,
        hidden_size=32,
        depth=1,
        num_heads=2,
        len_soft_prompts=4,
        num_domains=2,
        dim_time=8,
        max_len_seq=64,
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        num_denoising_steps=2,
        max_state_dim=8,
        action_mode="auto",
        max_action_dim=8,
        resize_imgs_with_padding=(32, 32),
    )


def write_tiny_qwen25_vl(folder: Path, tokenizer: Path) -> Path:
    """A Qwen2.5-VL saved with random weights, the byte-level tokenizer and its processors."""
    from transformers import (
        AutoTokenizer,
        Qwen2_5_VLConfig,
        Qwen2_5_VLForConditionalGeneration,
        Qwen2VLImageProcessor,
    )
    from transformers.models.qwen2_vl.video_processing_qwen2_vl import Qwen2VLVideoProcessor

    tok = AutoTokenizer.from_pretrained(tokenizer)
    tok.save_pretrained(folder)
    ids = {t: tok.convert_tokens_to_ids(t) for t in ("<|image_pad|>", "<|video_pad|>", "<|vision_start|>")}
    config = Qwen2_5_VLConfig(
        text_config={
            "vocab_size": len(tok) + 16,  # EO1's processor adds its state / action tokens
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "max_position_embeddings": 512,
            "rope_scaling": {"type": "mrope", "mrope_section": [2, 1, 1]},
            "pad_token_id": tok.convert_tokens_to_ids("<|endoftext|>"),
        },
        vision_config={
            "depth": 2,
            "hidden_size": 32,
            "out_hidden_size": 32,
            "num_heads": 4,
            "intermediate_size": 64,
            "patch_size": PATCH,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "window_size": 16,
            "fullatt_block_indexes": [1],
        },
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=tok.convert_tokens_to_ids("<|vision_end|>"),
    )
    torch.manual_seed(0)
    Qwen2_5_VLForConditionalGeneration(config).save_pretrained(folder)
    pixels = 32 * 32
    Qwen2VLImageProcessor(
        patch_size=PATCH, temporal_patch_size=2, merge_size=2, min_pixels=pixels, max_pixels=pixels
    ).save_pretrained(folder)
    Qwen2VLVideoProcessor(patch_size=PATCH, temporal_patch_size=2, merge_size=2).save_pretrained(folder)
    return folder


def make_eo1(vlm: Path):
    return build(
        "eo1",
        *features(),
        vlm_base=str(vlm),
        image_min_pixels=32 * 32,
        image_max_pixels=32 * 32,
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        max_state_dim=8,
        max_action_dim=8,
        num_denoise_steps=2,
        dtype="float32",
    )


@pytest.fixture(scope="module")
def tokenizer(tmp_path_factory) -> Path:
    return write_tiny_qwen3_vl(tmp_path_factory.mktemp("qwen3_vl"))


@pytest.fixture(scope="module", params=["xvla", "eo1"])
def generic(request, tokenizer, tmp_path_factory):
    if request.param == "xvla":
        return make_xvla(tokenizer)
    return make_eo1(write_tiny_qwen25_vl(tmp_path_factory.mktemp("qwen25_vl"), tokenizer))


def obs(batch: int = 2) -> dict:
    g = torch.Generator().manual_seed(0)
    return {
        "observation.state": torch.randn(batch, STATE, generator=g),
        CAMERA: torch.rand(batch, 3, 32, 32, generator=g),
        "task": TASKS[:batch],
    }


def critic() -> Critic:
    torch.manual_seed(0)
    cfg = CriticConfig(
        embedding_dim=0, state_dim=STATE, action_dim=ACTION, horizon=H, q_hidden=(16,), v_hidden=(16,)
    )
    return Critic(cfg).eval()


def test_generic_path_gives_n_distinct_seeded_candidates(generic):
    policy, pre, post = generic
    adapter = as_adapter(policy, preprocessor=pre, postprocessor=post)
    assert type(adapter) is RepeatedObservationAdapter
    assert (adapter.action_dim, adapter.chunk_size) == (ACTION, CHUNK)
    sample = ValueGuidedSampler(policy, critic(), n=4, generator=0, preprocessor=pre, postprocessor=post)
    result = sample.sample(obs())
    assert result.candidates.shape == (2, 4, H, ACTION)
    gaps = (result.candidates[:, :, None] - result.candidates[:, None]).abs().amax(dim=(3, 4))
    assert gaps[:, ~torch.eye(4, dtype=torch.bool)].min() > 1e-4  # every pair of candidates differs
    again = ValueGuidedSampler(policy, critic(), n=4, generator=0, preprocessor=pre, postprocessor=post)
    assert torch.equal(again.sample(obs()).candidates, result.candidates)
    other = ValueGuidedSampler(policy, critic(), n=4, generator=1, preprocessor=pre, postprocessor=post)
    assert not torch.allclose(other.sample(obs()).candidates, result.candidates)


def test_one_candidate_is_lerobots_own_call(generic):
    """n = 1 through the repeated observation is LeRobot's pre -> predict_action_chunk -> post."""
    policy, pre, post = generic
    adapter = as_adapter(policy, preprocessor=pre, postprocessor=post)
    torch.manual_seed(draw_seed(gen(7)))
    reference = post(policy.predict_action_chunk(pre(dict(obs()))))
    assert torch.equal(adapter.sample_chunks(obs(), 1, gen(7))[:, 0], reference)


@pytest.mark.parametrize(
    ("kind", "kwargs", "error"),
    [
        ("gaussian_actor", {}, (NotImplementedError, "does not support action chunking")),
        (
            "tdmpc",
            {"latent_dim": 8, "mlp_dim": 16, "horizon": 3, "n_gaussian_samples": 8, "n_pi_samples": 4},
            (RuntimeError, "non-empty TensorList"),
        ),
        (
            "vqbet",
            {
                "n_obs_steps": 2,
                "crop_shape": None,
                "spatial_softmax_num_keypoints": 4,
                "vqvae_embedding_dim": 16,
                "vqvae_enc_hidden_dim": 16,
                "gpt_input_dim": 32,
                "gpt_output_dim": 32,
                "gpt_n_layer": 1,
                "gpt_n_head": 2,
                "gpt_hidden_dim": 32,
                "gpt_block_size": 50,
                "pretrained_backbone_weights": None,
            },
            (RuntimeError, "non-empty TensorList"),
        ),
    ],
)
def test_types_the_generic_path_cannot_drive_are_refused(kind, kwargs, error):
    """LeRobot's own predict_action_chunk on a preprocessed batch fails for these; the factory says why."""
    image = 96 if kind == "vqbet" else None  # VQ-BeT needs one camera; ResNet-18 needs > 32 px
    policy, pre, post = build(kind, *features(image, env=image is None), **kwargs)
    raw = {"observation.state": torch.randn(2, STATE), "observation.environment_state": torch.randn(2, 5)}
    if image:
        raw = {"observation.state": raw["observation.state"], CAMERA: torch.rand(2, 3, image, image)}
    policy.reset()
    with pytest.raises(error[0], match=error[1]):
        policy.predict_action_chunk(pre(raw))
    assert kind in REFUSED
    with pytest.raises(DeasError, match=rf"LeRobot policy type '{kind}' cannot be value-guided: "):
        as_adapter(policy, preprocessor=pre, postprocessor=post)
