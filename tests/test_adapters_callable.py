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
    with pytest.raises(
        DeasError,
        match=r"shape \(2, 3\), expected \(2, H, A\) for one observation or \(B, 2, H, A\) for a batch",
    ):
        CallableAdapter(lambda obs, n: torch.zeros(2, 3)).sample_chunks({}, 2)
    with pytest.raises(DeasError, match=r"shape \(3, 4, 2\), expected \(2, H, A\) for one observation"):
        CallableAdapter(lambda obs, n: torch.zeros(n + 1, 4, 2)).sample_chunks({}, 2)
    with pytest.raises(DeasError, match=r"shape \(1, 2, 5, 2\), expected \(B, 2, 4, 2\) \(n = 2 candidates"):
        CallableAdapter(lambda obs, n: torch.zeros(n, 5, 2), action_dim=2, chunk_size=4).sample_chunks({}, 2)
    with pytest.raises(DeasError, match=r"output holds complex numbers \(torch.complex64\)"):
        CallableAdapter(lambda obs, n: torch.zeros(n, 4, 2, dtype=torch.complex64)).sample_chunks({}, 2)
    with pytest.raises(DeasError, match=r"output \(ndarray\) is not an array of real numbers"):
        CallableAdapter(lambda obs, n: np.array([[["a"]]] * n, dtype=object)).sample_chunks({}, 2)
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


@pytest.mark.parametrize("size", ["2", 0, True, 2.5])
def test_declared_sizes_must_be_integers(size):
    with pytest.raises(DeasError, match=r"action_dim must be an integer >= 1 or None, got"):
        CallableAdapter(lambda obs, n: torch.zeros(n, 4, 2), action_dim=size)
    with pytest.raises(DeasError, match=r"chunk_size must be an integer >= 1 or None, got"):
        CallableAdapter(lambda obs, n: torch.zeros(n, 4, 2), chunk_size=size)
    assert CallableAdapter(lambda obs, n: None, action_dim=np.int64(2)).action_dim == 2


class ModulePolicy(torch.nn.Module):
    """A policy as a module: ``forward(obs, n)`` draws from torch's global RNG."""

    def __init__(self) -> None:
        super().__init__()
        self.head = torch.nn.Linear(2, 8)

    def forward(self, obs: dict, n: int) -> torch.Tensor:
        return self.head(torch.randn(n, 2)).reshape(n, 4, 2)


class ModuleWithGenerator(ModulePolicy):
    def forward(self, obs: dict, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.head(torch.randn(n, 2, generator=generator)).reshape(n, 4, 2)


def critic_for(action_dim: int = 2, horizon: int = 4) -> Critic:
    torch.manual_seed(0)
    cfg = CriticConfig(
        embedding_dim=0, state_dim=2, action_dim=action_dim, horizon=horizon, q_hidden=(16,), v_hidden=(8,)
    )
    return Critic(cfg).eval()


@pytest.mark.parametrize("module_cls", [ModulePolicy, ModuleWithGenerator])
def test_a_module_is_called_by_its_forward_signature_and_is_reproducible(module_cls):
    torch.manual_seed(0)
    module = module_cls()
    obs = {"observation.state": torch.zeros(1, 2)}
    runs = [ValueGuidedSampler(module, critic_for(), n=3, generator=4).sample(obs) for _ in range(2)]
    torch.testing.assert_close(runs[0].candidates, runs[1].candidates)
    other = ValueGuidedSampler(module, critic_for(), n=3, generator=5).sample(obs)
    assert not torch.allclose(other.candidates, runs[0].candidates)
    assert as_adapter(module).name == f"module {module_cls.__name__}"


def test_kwargs_do_not_receive_the_generator_and_the_global_rng_is_seeded():
    seen: list[dict] = []

    def policy(obs, n, **kwargs):  # e.g. a wrapper; it would ignore a generator passed in kwargs
        seen.append(kwargs)
        return torch.randn(n, 4, 2)

    adapter = CallableAdapter(policy)
    state = torch.get_rng_state()
    a = adapter.sample_chunks({}, 3, torch.Generator().manual_seed(1))
    b = adapter.sample_chunks({}, 3, torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, adapter.sample_chunks({}, 3, torch.Generator().manual_seed(2)))
    assert seen == [{}, {}, {}]
    assert torch.equal(torch.get_rng_state(), state)


def test_keyword_only_generator_is_passed():
    seen = []

    def policy(obs, n, *, generator):
        seen.append(generator)
        return torch.zeros(n, 4, 2)

    g = torch.Generator()
    CallableAdapter(policy).sample_chunks({}, 2, g)
    assert seen == [g]
