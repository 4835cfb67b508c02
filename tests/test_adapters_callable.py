"""CallableAdapter: f(obs, n) -> (N, H, A) functions, numpy or torch, with or without a generator."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deas_vla import Critic, CriticConfig, DeasError, ValueGuidedSampler
from deas_vla.adapters import as_adapter
from deas_vla.adapters.callable import CallableAdapter


def test_unbatched_numpy_output_gets_a_batch_dim():
    adapter = as_adapter(lambda obs, n: np.ones((n, 5, 2), dtype=np.float64))
    assert isinstance(adapter, CallableAdapter)
    out = adapter.sample_chunks({}, 3)
    assert out.shape == (1, 3, 5, 2) and out.dtype == torch.float32


def test_generator_is_passed_when_accepted():
    seen = []

    def policy(obs, n, generator=None):
        seen.append(generator)
        return torch.randn(n, 4, 2, generator=generator)

    g = torch.Generator().manual_seed(5)
    first = CallableAdapter(policy).sample_chunks({}, 2, g)
    assert seen == [g]
    again = CallableAdapter(policy).sample_chunks({}, 2, torch.Generator().manual_seed(5))
    torch.testing.assert_close(first, again)


def test_global_rng_is_seeded_from_the_generator_and_restored():
    def policy(obs, n):
        return torch.randn(n, 4, 2)

    adapter = CallableAdapter(policy)
    state = torch.get_rng_state()
    a = adapter.sample_chunks({}, 3, torch.Generator().manual_seed(1))
    b = adapter.sample_chunks({}, 3, torch.Generator().manual_seed(1))
    c = adapter.sample_chunks({}, 3, torch.Generator().manual_seed(2))
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)
    assert torch.equal(torch.get_rng_state(), state)


def test_bad_outputs_are_refused():
    with pytest.raises(DeasError, match="returned a list"):
        CallableAdapter(lambda obs, n: [[0.0]]).sample_chunks({}, 1)
    with pytest.raises(DeasError, match=r"shape \(2, 3\), expected \(B, N, H, A\)"):
        CallableAdapter(lambda obs, n: torch.zeros(2, 3)).sample_chunks({}, 2)
    with pytest.raises(DeasError, match="has no backbone embedding"):
        CallableAdapter(lambda obs, n: torch.zeros(n, 2, 2)).embed({})
    with pytest.raises(DeasError, match="expected a dict holding 'observation.state'"):
        CallableAdapter(lambda obs, n: torch.zeros(n, 2, 2)).state(torch.zeros(3), "observation.state")


def test_end_to_end_with_a_sampler():
    torch.manual_seed(0)
    critic = Critic(
        CriticConfig(embedding_dim=0, state_dim=2, action_dim=2, horizon=4, q_hidden=(16,), v_hidden=(8,))
    )
    sampler = ValueGuidedSampler(lambda obs, n: torch.randn(n, 6, 2), critic, n=4, generator=0)
    obs = {"observation.state": torch.tensor([0.5, -0.5])}  # unbatched state becomes (1, 2)
    res = sampler.sample(obs)
    assert res.chunk.shape == (1, 4, 2) and res.scores.shape == (1, 4)
    assert sampler.select_action(obs).shape == (1, 2)
