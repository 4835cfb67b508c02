"""LeRobot adapters on real policies built from their config classes (random weights, no hub)."""

from __future__ import annotations

import warnings

import pytest

pytest.importorskip("lerobot")
pytest.importorskip("transformers")
pytest.importorskip("diffusers")
pytestmark = [pytest.mark.lerobot]

import torch  # noqa: E402

from deas_vla import Critic, CriticConfig, DeasError, ValueGuidedSampler  # noqa: E402
from deas_vla.adapters import as_adapter  # noqa: E402
from deas_vla.adapters.lerobot import (  # noqa: E402
    ACTAdapter,
    DiffusionAdapter,
    FlowMatchingVLAAdapter,
    LeRobotAdapter,
)
from tests.fixtures.tiny_models import (  # noqa: E402
    _finish,
    lerobot_obs,
    make_act,
    make_diffusion,
    make_smolvla,
    tiny_diffusion_config,
    write_tiny_smolvlm,
)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def make_critic(action_dim: int, horizon: int, state_dim: int, fingerprint: dict | None = None) -> Critic:
    torch.manual_seed(0)
    dim = fingerprint["dim"] if fingerprint else 0
    cfg = CriticConfig(
        embedding_dim=dim,
        state_dim=state_dim,
        action_dim=action_dim,
        horizon=horizon,
        q_hidden=(32, 32),
        v_hidden=(16,),
        num_bins=21,
        embedding_fingerprint=fingerprint,
    )
    return Critic(cfg).eval()


class BatchSizes:
    """Records the batch size of every forward output of a module."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.sizes: list[int] = []

        def record(_module, _args, out):
            tensor = out if torch.is_tensor(out) else out[0]
            self.sizes.append(int(tensor.shape[0]))

        self.handle = module.register_forward_hook(record)


# ---- SmolVLA ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def smolvla(tmp_path_factory):
    folder = write_tiny_smolvlm(tmp_path_factory.mktemp("tiny_smolvlm"))
    return make_smolvla(folder)


@pytest.fixture()
def vla_obs():
    return lerobot_obs(2, state_dim=4, image_size=32, task=True)


def test_smolvla_shared_prefix_equals_naive_repetition(smolvla, vla_obs):
    policy, pre, post = smolvla
    adapter = as_adapter(policy, preprocessor=pre, postprocessor=post)
    assert isinstance(adapter, FlowMatchingVLAAdapter) and adapter.shared_prefix
    assert (adapter.action_dim, adapter.chunk_size) == (3, 8)
    vision = BatchSizes(policy.model.vlm_with_expert.get_vlm_model().vision_model)
    shared = adapter.sample_chunks(vla_obs, 5, gen(1))
    assert vision.sizes == [2]  # the prefix runs once per observation, not per candidate
    naive_adapter = FlowMatchingVLAAdapter(policy, shared_prefix=False, preprocessor=pre, postprocessor=post)
    naive = naive_adapter.sample_chunks(vla_obs, 5, gen(1))
    assert vision.sizes == [2, 10]
    vision.handle.remove()
    assert shared.shape == (2, 5, 8, 3)
    torch.testing.assert_close(shared, naive, atol=1e-5, rtol=1e-5)
    assert shared.std(dim=1).mean() > 1e-2  # candidates differ
    torch.testing.assert_close(adapter.sample_chunks(vla_obs, 5, gen(1)), shared)  # seeded
    assert not torch.allclose(adapter.sample_chunks(vla_obs, 5, gen(2)), shared)


def test_smolvla_candidates_are_unnormalised_like_lerobot(smolvla, vla_obs):
    policy, pre, post = smolvla
    adapter = as_adapter(policy, preprocessor=pre, postprocessor=post)
    noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim, generator=gen(3))
    reference = post(policy.predict_action_chunk(pre(dict(vla_obs)), noise=noise))  # LeRobot's own way, n = 1
    ours = adapter.sample_chunks(vla_obs, 1, gen(3))[:, 0]
    torch.testing.assert_close(ours, reference, atol=1e-5, rtol=1e-5)


def test_smolvla_embedding_and_policy_fingerprint(smolvla, vla_obs):
    policy, pre, post = smolvla
    adapter = as_adapter(policy, preprocessor=pre, postprocessor=post)
    chunks, emb = adapter.sample_and_embed(vla_obs, 3, gen(0))
    assert emb.shape == (2, 32)
    torch.testing.assert_close(emb, adapter.embed(vla_obs))
    torch.testing.assert_close(chunks, adapter.sample_chunks(vla_obs, 3, gen(0)))
    fp = adapter.embedding_fingerprint()
    assert fp["source"] == "policy" and fp["dim"] == 32 and fp["policy"] == "smolvla"
    critic = make_critic(3, 6, 4, fingerprint=fp)
    sampler = ValueGuidedSampler(policy, critic, n=3, generator=0, preprocessor=pre, postprocessor=post)
    res = sampler.sample(vla_obs)
    assert res.candidates.shape == (2, 3, 6, 3)  # chunk 8 > H = 6: the first 6 steps are scored
    torch.testing.assert_close(res.scores, critic.score(emb, vla_obs["observation.state"], res.candidates))
    assert sampler.execute_steps == 6
    with torch.no_grad():
        policy.model.state_proj.weight[0, 0] += 1.0  # "fine-tuned": the embedding is no longer the same
    try:
        with pytest.raises(DeasError, match="embedding mismatch"):
            ValueGuidedSampler(policy, critic, preprocessor=pre, postprocessor=post)
    finally:
        with torch.no_grad():
            policy.model.state_proj.weight[0, 0] -= 1.0


def test_smolvla_bad_observations(smolvla, vla_obs):
    policy, pre, post = smolvla
    adapter = as_adapter(policy, preprocessor=pre, postprocessor=post)
    no_task = {k: v for k, v in vla_obs.items() if k != "task"}
    with pytest.raises(DeasError, match="needs the instruction under 'task'"):
        adapter.sample_chunks(no_task, 2)
    no_image = {k: v for k, v in vla_obs.items() if k != "observation.image"}
    with pytest.raises(DeasError, match=r"none of the cameras \['observation.image'\]"):
        adapter.sample_chunks(no_image, 2)
    no_state = {k: v for k, v in vla_obs.items() if k != "observation.state"}
    with pytest.raises(DeasError, match=r"missing \['observation.state'\]"):
        adapter.sample_chunks(no_state, 2)
    with pytest.raises(DeasError, match="needs its processors"):
        as_adapter(policy)
    for task, count in ((["pick the red cube up"], 1), ("pick the red cube up", 1), (["a", "b", "c"], 3)):
        with pytest.raises(DeasError, match=rf"'task' holds {count} instruction\(s\) for a batch of 2"):
            adapter.sample_chunks(dict(vla_obs, task=task), 2)
    with pytest.raises(DeasError, match=r"'task' must hold one instruction string per observation, got 3"):
        adapter.sample_chunks(dict(vla_obs, task=3), 2)
    one = {k: v[:1] for k, v in vla_obs.items()}
    assert adapter.sample_chunks(dict(one, task="pick the red cube up"), 2).shape == (1, 2, 8, 3)


def test_action_dim_and_horizon_checks_against_a_lerobot_policy(smolvla):
    policy, pre, post = smolvla
    with pytest.raises(DeasError, match="action dim 3 but the critic was trained on action dim 7"):
        ValueGuidedSampler(policy, make_critic(7, 4, 4), preprocessor=pre, postprocessor=post)
    with pytest.raises(DeasError, match="chunks of 8 steps, shorter than the critic's horizon H = 16"):
        ValueGuidedSampler(policy, make_critic(3, 16, 4), preprocessor=pre, postprocessor=post)


# ---- Diffusion ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def diffusion():
    return make_diffusion()


def diff_obs(seed: int = 0):
    return lerobot_obs(2, state_dim=3, env_dim=5, seed=seed)


def test_diffusion_full_horizon_from_independent_noise(diffusion):
    policy, pre, post = diffusion
    adapter = as_adapter(policy, preprocessor=pre, postprocessor=post)
    assert isinstance(adapter, DiffusionAdapter)
    assert adapter.chunk_size == 15 and adapter.default_execute_steps == 8  # horizon 16 - n_obs_steps 2 + 1
    chunks = adapter.sample_chunks(diff_obs(), 4, gen(0))
    assert chunks.shape == (2, 4, 15, 2)
    assert chunks.std(dim=1).mean() > 1e-2
    torch.testing.assert_close(
        adapter.sample_chunks(diff_obs(), 4, gen(0)), chunks
    )  # DDPM's step noise is seeded too
    assert not torch.allclose(adapter.sample_chunks(diff_obs(), 4, gen(1)), chunks)


def test_diffusion_matches_lerobot_on_its_n_action_steps():
    policy, pre, post = make_diffusion(
        scheduler="DDIM"
    )  # deterministic steps: only the initial noise is random
    adapter = as_adapter(policy, preprocessor=pre, postprocessor=post)
    g = gen(4)
    ours = adapter.sample_chunks(diff_obs(), 3, g)
    noise = torch.randn(6, 16, 2, generator=gen(4))
    batch = pre(dict(diff_obs()))
    stacked = {k: torch.stack([v, v], dim=1) for k, v in batch.items() if k.startswith("observation.")}
    stacked = {k: v.repeat_interleave(3, dim=0) for k, v in stacked.items()}
    policy.reset()
    reference = post(
        policy.predict_action_chunk(stacked, noise=noise)
    )  # LeRobot keeps n_action_steps = 8 from step 1
    torch.testing.assert_close(ours[:, :, :8].reshape(6, 8, 2), reference, atol=1e-5, rtol=1e-5)


def test_diffusion_keeps_the_observation_history(diffusion):
    policy, pre, post = diffusion
    adapter = DiffusionAdapter(policy, preprocessor=pre, postprocessor=post)
    first, second = diff_obs(0), diff_obs(1)
    both = {
        k: torch.stack([first[k], second[k]], dim=1) for k in first
    }  # (B, n_obs_steps, ...) given directly
    adapter.observe(first)
    adapter.observe(second)
    with_history = adapter.embed(second)
    torch.testing.assert_close(with_history, adapter.embed(both))
    adapter.reset()
    assert not torch.allclose(adapter.embed(second), with_history)  # fresh: (second, second)
    adapter.observe(lerobot_obs(1, state_dim=3, env_dim=5))
    with pytest.raises(DeasError, match="observation batch size changed"):
        adapter.sample_chunks(diff_obs(), 2)


def test_diffusion_in_a_control_loop(diffusion):
    policy, pre, post = diffusion
    sampler = ValueGuidedSampler(
        policy, make_critic(2, 8, 3), n=3, generator=0, preprocessor=pre, postprocessor=post
    )
    assert sampler.execute_steps == 8
    first, second = diff_obs(0), diff_obs(1)
    actions = [sampler.select_action(first) for _ in range(8)]
    torch.testing.assert_close(torch.stack(actions, dim=1), sampler.last_result.chunk)
    state = sampler.generator.get_state()
    sampler.select_action(second)  # the 9th step decides again, conditioned on (first, second)
    both = {k: torch.stack([first[k], second[k]], dim=1) for k in first}
    replay = DiffusionAdapter(policy, preprocessor=pre, postprocessor=post)
    expected = replay.sample_chunks(both, 3, torch.Generator().set_state(state))[:, :, :8]
    torch.testing.assert_close(sampler.last_result.candidates, expected)


def test_generic_batch_repetition_is_seeded(diffusion):
    policy, pre, post = diffusion
    adapter = LeRobotAdapter(
        policy, preprocessor=pre, postprocessor=post
    )  # predict_action_chunk on B * N rows
    obs = {
        k: torch.stack([v, v], dim=1) for k, v in diff_obs().items()
    }  # (B, n_obs_steps, ...) given directly
    a = adapter.sample_chunks(obs, 3, gen(0))
    assert a.shape == (2, 3, 8, 2)  # LeRobot's own n_action_steps
    torch.testing.assert_close(adapter.sample_chunks(obs, 3, gen(0)), a)
    assert a.std(dim=1).mean() > 1e-2


# ---- ACT ------------------------------------------------------------------------------------------
def test_act_draws_the_latent_from_the_prior():
    policy, pre, post = make_act()
    adapter = as_adapter(policy, preprocessor=pre, postprocessor=post)
    assert isinstance(adapter, ACTAdapter)
    obs = lerobot_obs(2, state_dim=3, image_size=32)
    chunks = adapter.sample_chunks(obs, 4, gen(0))
    assert chunks.shape == (2, 4, 10, 2)
    assert chunks.std(dim=1).mean() > 1e-3
    torch.testing.assert_close(adapter.sample_chunks(obs, 4, gen(0)), chunks)
    deterministic = post(policy.predict_action_chunk(pre(dict(obs))))  # the hook is gone afterwards
    torch.testing.assert_close(post(policy.predict_action_chunk(pre(dict(obs)))), deterministic)
    assert not torch.allclose(chunks[:, 0], deterministic)


def test_act_without_vae_is_deterministic_and_the_sampler_warns():
    policy, pre, post = make_act(use_vae=False)
    sampler = ValueGuidedSampler(policy, make_critic(2, 10, 3), n=4, preprocessor=pre, postprocessor=post)
    obs = lerobot_obs(1, state_dim=3, image_size=32)
    with pytest.warns(RuntimeWarning, match="identical candidates"):
        sampler.sample(obs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sampler.sample(obs)


# ---- observation shapes are checked against policy.config.input_features, before the preprocessor --
def test_diffusion_wrong_state_sizes_name_the_key_and_both_shapes(diffusion):
    policy, pre, post = diffusion
    sampler = ValueGuidedSampler(policy, make_critic(2, 8, 3), n=2, preprocessor=pre, postprocessor=post)
    with pytest.raises(
        DeasError,
        match=r"observation 'observation.state' has shape \(2, 4\), but LeRobot diffusion policy takes "
        r"\(B, 3\) or \(B, 2, 3\) \(policy.config.input_features\['observation.state'\].shape = \(3,\)\)",
    ):
        sampler.sample(lerobot_obs(2, state_dim=4, env_dim=5))
    with pytest.raises(DeasError, match=r"'observation.environment_state' has shape \(2, 4\).*\(B, 5\)"):
        sampler.select_action(lerobot_obs(2, state_dim=3, env_dim=4))  # the history path checks too
    sampler.reset()
    assert sampler.sample(lerobot_obs(2, state_dim=3, env_dim=5)).chunk.shape == (2, 8, 2)


def test_diffusion_batch_and_history_mismatches(diffusion):
    policy, pre, post = diffusion
    adapter = as_adapter(policy, preprocessor=pre, postprocessor=post)
    obs = diff_obs()
    obs["observation.environment_state"] = obs["observation.environment_state"][:1]
    with pytest.raises(
        DeasError, match=r"disagree on the batch size.*'observation.state' 2.*environment_state' 1"
    ):
        adapter.sample_chunks(obs, 2)
    three = {k: torch.stack([v, v, v], dim=1) for k, v in diff_obs().items()}
    with pytest.raises(DeasError, match=r"shape \(2, 3, 3\): a history of 3 steps.*n_obs_steps = 2"):
        adapter.sample_chunks(three, 2)
    mixed = dict(
        diff_obs(), **{"observation.state": torch.stack([diff_obs()["observation.state"]] * 2, dim=1)}
    )
    with pytest.raises(
        DeasError,
        match=r"only some .* history: \['observation.state'\] do, \['observation.environment_state'\]",
    ):
        adapter.sample_chunks(mixed, 2)
    unbatched = {k: v[0] for k, v in diff_obs().items()}  # one observation without a batch dim is fine
    assert adapter.sample_chunks(unbatched, 2).shape == (1, 2, 15, 2)


def test_act_wrong_state_size_and_channels_last_images():
    policy, pre, post = make_act()
    adapter = as_adapter(policy, preprocessor=pre, postprocessor=post)
    with pytest.raises(
        DeasError, match=r"'observation.state' has shape \(2, 4\), but LeRobot act policy takes \(B, 3\) \("
    ):
        adapter.sample_chunks(lerobot_obs(2, state_dim=4, image_size=32), 2)
    hwc = lerobot_obs(2, state_dim=3, image_size=32)
    hwc["observation.image"] = hwc["observation.image"].permute(0, 2, 3, 1)
    with pytest.raises(
        DeasError,
        match=r"'observation.image' has shape \(2, 32, 32, 3\).*takes \(B, 3, H, W\), channels first",
    ):
        adapter.sample_chunks(hwc, 2)
    # ACT's backbone takes any image size: only the channels are checked
    assert adapter.sample_chunks(lerobot_obs(2, state_dim=3, image_size=48), 2).shape == (2, 2, 10, 2)


def make_image_diffusion(crop_shape: tuple[int, int] | None):
    """A tiny Diffusion policy on ``observation.state`` (3) + a 64x64 camera (ResNet-18, random weights)."""
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    inputs = {"observation.state": (3,), "observation.image": (3, 64, 64)}
    cfg = tiny_diffusion_config(
        inputs, 2, num_inference_steps=2, crop_shape=crop_shape, spatial_softmax_num_keypoints=4
    )
    torch.manual_seed(0)
    return _finish(DiffusionPolicy(cfg), inputs, 2)


def test_diffusion_without_crop_or_resize_needs_the_exact_image_size():
    policy, pre, post = make_image_diffusion(crop_shape=None)
    adapter = as_adapter(policy, preprocessor=pre, postprocessor=post)
    assert adapter.sample_chunks(lerobot_obs(2, state_dim=3, image_size=64), 2).shape == (2, 2, 15, 2)
    with pytest.raises(
        DeasError,
        match=r"'observation.image' has shape \(2, 3, 72, 72\).*takes \(B, 3, 64, 64\) or \(B, 2, 3, 64, 64\)",
    ):
        adapter.sample_chunks(lerobot_obs(2, state_dim=3, image_size=72), 2)
    cropped, pre, post = make_image_diffusion(crop_shape=(48, 48))  # a centre crop takes other sizes
    adapter = as_adapter(cropped, preprocessor=pre, postprocessor=post)
    assert adapter.sample_chunks(lerobot_obs(2, state_dim=3, image_size=72), 2).shape == (2, 2, 15, 2)
