"""GR00T-style adapter against a small torch policy with Isaac-GR00T's interface and structure.

Isaac-GR00T itself is not installable here (see ``deas_vla.adapters.gr00t``); ``TinyGr00tPolicy``
follows ``Gr00tPolicy``: transforms -> ``model.prepare_input`` -> backbone -> flow-matching head
whose ``get_action`` draws ``torch.randn`` inside and rewrites ``backbone_features`` in place.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("transformers")  # the tiny GR00T model uses transformers' BatchFeature, as GR00T does

import torch  # noqa: E402
from tests.fixtures.tiny_models import TinyGr00tClient, TinyGr00tPolicy, gr00t_obs  # noqa: E402

from deas_vla import Critic, CriticConfig, DeasError, ValueGuidedSampler  # noqa: E402
from deas_vla.adapters import as_adapter  # noqa: E402
from deas_vla.adapters.base import draw_seed  # noqa: E402
from deas_vla.adapters.gr00t import Gr00tAdapter  # noqa: E402


@pytest.fixture(scope="module")
def policy():
    return TinyGr00tPolicy()


def make_critic(fingerprint=None, horizon=4, state_dim=4):
    torch.manual_seed(0)
    cfg = CriticConfig(
        embedding_dim=fingerprint["dim"] if fingerprint else 0,
        state_dim=state_dim,
        action_dim=4,
        horizon=horizon,
        q_hidden=(32,),
        v_hidden=(16,),
        embedding_fingerprint=fingerprint,
    )
    return Critic(cfg).eval()


class Calls:
    """Counts calls of a module / function and the batch size it saw."""

    def __init__(self, module):
        self.rows = []
        self.handle = module.register_forward_hook(
            lambda m, a, out: self.rows.append(out["backbone_features"].shape[0])
        )


def test_fast_path_runs_the_backbone_once_and_the_head_on_repeated_features(policy, monkeypatch):
    adapter = as_adapter(policy)
    assert isinstance(adapter, Gr00tAdapter) and adapter.fast
    assert adapter.action_keys == ["action.arm", "action.gripper"] and adapter.chunk_size == 6
    backbone = Calls(policy.model.backbone)
    head_rows = []
    original = policy.model.action_head.get_action

    def spy(backbone_output, action_input):
        head_rows.append(backbone_output["backbone_features"].shape[0])
        return original(backbone_output, action_input)

    monkeypatch.setattr(policy.model.action_head, "get_action", spy)
    chunks = adapter.sample_chunks(gr00t_obs(2), 5, torch.Generator().manual_seed(0))
    backbone.handle.remove()
    assert chunks.shape == (2, 5, 6, 4)
    assert backbone.rows == [2] and head_rows == [10]
    assert chunks.std(dim=1).mean() > 1e-3


def test_fast_path_equals_the_full_model_on_repeated_observations(policy):
    adapter = Gr00tAdapter(policy)
    g = torch.Generator().manual_seed(11)
    seed = draw_seed(torch.Generator().set_state(g.get_state()))
    ours = adapter.sample_chunks(gr00t_obs(2), 3, g)
    obs = gr00t_obs(2)
    repeated = {
        k: (np.repeat(v, 3, axis=0) if isinstance(v, np.ndarray) else [t for t in v for _ in range(3)])
        for k, v in obs.items()
    }
    torch.manual_seed(seed)
    reference = policy.get_action(repeated)  # GR00T's own path: backbone on every repeated row
    expected = np.concatenate([reference["action.arm"], reference["action.gripper"]], axis=-1).reshape(
        2, 3, 6, 4
    )
    torch.testing.assert_close(ours, torch.from_numpy(expected), atol=1e-5, rtol=1e-5)


def test_embedding_does_not_disturb_the_candidates(policy):
    adapter = Gr00tAdapter(policy)
    obs = gr00t_obs(2)
    chunks, emb = adapter.sample_and_embed(obs, 3, torch.Generator().manual_seed(2))
    torch.testing.assert_close(chunks, adapter.sample_chunks(obs, 3, torch.Generator().manual_seed(2)))
    torch.testing.assert_close(emb, adapter.embed(obs))
    assert emb.shape == (2, 16)
    fp = adapter.embedding_fingerprint()
    assert fp["source"] == "policy" and fp["policy"] == "gr00t" and fp["dim"] == 16


def test_sampler_get_action_and_proprio_on_unbatched_obs(policy):
    adapter = Gr00tAdapter(policy)
    critic = make_critic(fingerprint=adapter.embedding_fingerprint())
    sampler = ValueGuidedSampler(policy, critic, n=4, generator=0)
    obs = gr00t_obs(None)  # (T, ...) without a batch dimension, as GR00T's loops pass it
    action = sampler.get_action(obs)
    assert set(action) == {"action.arm", "action.gripper"}
    assert action["action.arm"].shape == (4, 3) and action["action.gripper"].shape == (4, 1)
    chosen = sampler.last_result.chunk[0].numpy()
    np.testing.assert_allclose(
        np.concatenate([action["action.arm"], action["action.gripper"]], -1), chosen, rtol=1e-6
    )
    expected_state = np.concatenate([obs["state.arm"][-1], obs["state.gripper"][-1]])
    np.testing.assert_allclose(
        sampler.adapter.state(obs, "observation.state")[0].numpy(), expected_state, rtol=1e-6
    )
    batched = sampler.get_action(gr00t_obs(2))
    assert batched["action.arm"].shape == (2, 4, 3)


def test_stated_part_order_is_used_both_ways(policy):
    adapter = Gr00tAdapter(
        policy, action_keys=["action.gripper", "action.arm"], state_keys=["state.gripper", "state.arm"]
    )
    obs = gr00t_obs(1)
    chunks = adapter.sample_chunks(obs, 2, torch.Generator().manual_seed(0))
    default = Gr00tAdapter(policy).sample_chunks(obs, 2, torch.Generator().manual_seed(0))
    torch.testing.assert_close(chunks[..., 0], default[..., 3])  # gripper first
    parts = adapter.split_actions(chunks[:, 0], obs)
    np.testing.assert_allclose(parts["action.arm"], default[:, 0, :, :3].numpy(), rtol=1e-6)
    np.testing.assert_allclose(
        adapter.state(obs, "observation.state")[0, 0].numpy(), obs["state.gripper"][0, -1, 0]
    )


def test_remote_client_falls_back_to_n_calls(policy):
    client = TinyGr00tClient(policy)
    adapter = as_adapter(client)
    assert isinstance(adapter, Gr00tAdapter) and not adapter.fast
    chunks = adapter.sample_chunks(gr00t_obs(2), 3, torch.Generator().manual_seed(0))
    assert chunks.shape == (2, 3, 6, 4) and client.calls == 3
    assert chunks.std(dim=1).mean() > 1e-3
    assert adapter.embedding_fingerprint() is None
    fp = Gr00tAdapter(policy).embedding_fingerprint()
    with pytest.raises(DeasError, match="has no backbone embedding"):
        ValueGuidedSampler(client, make_critic(fingerprint=fp))
    with pytest.raises(DeasError, match="no in-process model"):
        Gr00tAdapter(client, fast=True)


def test_bad_gr00t_inputs(policy):
    adapter = Gr00tAdapter(policy)
    obs = gr00t_obs(1)
    del obs["video.ego"]
    with pytest.raises(DeasError, match=r"missing \['video.ego'\]"):
        adapter.sample_chunks(obs, 2)
    with pytest.raises(DeasError, match="action dim 4 but the critic was trained on action dim 5"):
        sampler = ValueGuidedSampler(
            policy, Critic(CriticConfig(embedding_dim=0, state_dim=4, action_dim=5, horizon=4))
        )
        sampler.sample(gr00t_obs(1))
    with pytest.raises(DeasError, match="chunks of 6 steps, shorter than the critic's horizon H = 8"):
        ValueGuidedSampler(policy, make_critic(horizon=8))
