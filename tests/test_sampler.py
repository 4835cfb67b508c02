"""ValueGuidedSampler: selection, seeding, horizons, control-loop queue and the bad-input errors."""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from deas_vla import Critic, CriticConfig, DeasError, ValueGuidedSampler
from deas_vla.adapters import PolicyAdapter, as_adapter
from deas_vla.adapters.callable import CallableAdapter

A, H, P = 3, 4, 5


def make_critic(
    embedding_dim: int = 0, fingerprint: dict | None = None, horizon: int = H, action_dim: int = A
) -> Critic:
    torch.manual_seed(0)
    cfg = CriticConfig(
        embedding_dim=embedding_dim,
        state_dim=P,
        action_dim=action_dim,
        horizon=horizon,
        q_hidden=(32, 32),
        v_hidden=(16,),
        num_bins=21,
        v_min=-5.0,
        v_max=5.0,
        embedding_fingerprint=fingerprint,
    )
    critic = Critic(cfg)
    with torch.no_grad():  # spread the scores out so selection differences are visible
        critic.q.weights[-1].mul_(20.0)
    return critic.eval()


def noisy_policy(chunk: int = H, action_dim: int = A):
    """f(obs, n) drawing candidates from torch's global RNG (reproducible through the sampler's seed)."""

    def policy(obs, n):
        b = obs["observation.state"].shape[0]
        return torch.randn(b, n, chunk, action_dim)

    return policy


def obs_batch(b: int = 2, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"observation.state": torch.randn(b, P, generator=g)}


class CountingAdapter(PolicyAdapter):
    """Fixed candidates (B, N, Hp, A) from a table; counts calls."""

    def __init__(self, candidates: torch.Tensor, fingerprint: dict | None = None, default_execute_steps=None):
        self.candidates = candidates
        self.action_dim, self.chunk_size = candidates.shape[-1], candidates.shape[2]
        self.default_execute_steps = default_execute_steps
        self.calls = 0
        self.resets = 0
        self._fp = fingerprint

    def sample_chunks(self, obs, n, generator=None):
        self.calls += 1
        return self.candidates[:, :n]

    def embed(self, obs):
        return obs["emb"]

    def embedding_fingerprint(self):
        return self._fp

    def reset(self):
        self.resets += 1


# ---- selection --------------------------------------------------------------------------------
def test_greedy_picks_argmax_and_shapes():
    sampler = ValueGuidedSampler(noisy_policy(), make_critic(), n=6, generator=0)
    obs = obs_batch(3)
    res = sampler.sample(obs)
    assert res.candidates.shape == (3, 6, H, A)
    assert res.scores.shape == (3, 6) and res.index.shape == (3,) and res.chunk.shape == (3, H, A)
    assert torch.equal(res.index, res.scores.argmax(dim=1))
    assert torch.equal(res.chunk, res.candidates[torch.arange(3), res.index])
    expected = sampler.critic.score(torch.zeros(3, 0), obs["observation.state"], res.candidates)
    torch.testing.assert_close(res.scores, expected)
    assert res.scores.std() > 0  # the test is meaningful: candidates score differently


def test_softmax_with_tiny_temperature_equals_greedy():
    critic = make_critic()
    obs = obs_batch(8)
    greedy = ValueGuidedSampler(noisy_policy(), critic, n=10, generator=3).sample(obs)
    soft = ValueGuidedSampler(
        noisy_policy(), critic, n=10, selection="softmax", temperature=1e-8, generator=3
    ).sample(obs)
    torch.testing.assert_close(soft.candidates, greedy.candidates)
    assert torch.equal(soft.index, greedy.index)


def test_softmax_uses_the_given_temperature():
    cands = torch.randn(1, 3, H, A, generator=torch.Generator().manual_seed(1)).expand(4000, 3, H, A)
    critic = make_critic()
    state = torch.zeros(4000, P)
    scores = critic.score(torch.zeros(1, 0), state[:1], cands[:1])[0]
    temperature = float(scores.max() - scores.min())
    assert temperature > 0.05
    sampler = ValueGuidedSampler(
        CountingAdapter(cands.contiguous()),
        critic,
        n=3,
        selection="softmax",
        temperature=temperature,
        generator=0,
    )
    res = sampler.sample({"observation.state": state})
    freq = torch.bincount(res.index, minlength=3).double() / 4000
    expected = torch.softmax(scores.double() / temperature, dim=0)
    assert torch.allclose(freq, expected, atol=0.03), (freq, expected)
    at_one = torch.softmax(scores.double(), dim=0)  # what a hard-coded temperature of 1.0 would give
    assert (freq - at_one).abs().max() > 0.05


def test_seeding_reproduces_candidates_and_choice():
    critic = make_critic()
    obs = obs_batch(2)
    runs = [
        ValueGuidedSampler(
            noisy_policy(), critic, n=5, selection="softmax", generator=torch.Generator().manual_seed(7)
        ).sample(obs)
        for _ in range(2)
    ]
    torch.testing.assert_close(runs[0].candidates, runs[1].candidates)
    assert torch.equal(runs[0].index, runs[1].index)
    other = ValueGuidedSampler(noisy_policy(), critic, n=5, generator=8).sample(obs)
    assert not torch.allclose(other.candidates, runs[0].candidates)
    rng_before = torch.get_rng_state()
    ValueGuidedSampler(noisy_policy(), critic, n=5, generator=9).sample(obs)
    assert torch.equal(torch.get_rng_state(), rng_before)  # the global RNG is left as it was


# ---- horizons -----------------------------------------------------------------------------------
def test_longer_chunks_are_scored_on_the_first_h_steps():
    sampler = ValueGuidedSampler(
        CallableAdapter(noisy_policy(chunk=12), action_dim=A, chunk_size=12), make_critic(), n=4, generator=0
    )
    res = sampler.sample(obs_batch(2))
    assert res.candidates.shape == (2, 4, H, A)
    assert sampler.execute_steps == H
    with pytest.raises(DeasError, match=r"execute_steps must be an integer in \[1, 4\]"):
        ValueGuidedSampler(noisy_policy(chunk=12), make_critic(), execute_steps=5)


def test_default_execute_steps_follows_the_policy():
    cands = torch.randn(1, 2, 8, A)
    assert (
        ValueGuidedSampler(CountingAdapter(cands, default_execute_steps=2), make_critic()).execute_steps == 2
    )
    assert (
        ValueGuidedSampler(CountingAdapter(cands, default_execute_steps=50), make_critic()).execute_steps == H
    )


def test_select_action_queue_and_reset():
    g = torch.Generator().manual_seed(0)
    adapter = CountingAdapter(torch.randn(1, 4, 6, A, generator=g))
    sampler = ValueGuidedSampler(adapter, make_critic(), n=4, execute_steps=3)
    obs = obs_batch(1)
    actions = [sampler.select_action(obs) for _ in range(7)]
    assert adapter.calls == 3
    chosen = sampler.sample(obs).chunk[0]
    for i, a in enumerate(actions[:3]):
        assert a.shape == (1, A)
        torch.testing.assert_close(a[0], chosen[i])
    sampler.reset()
    assert adapter.resets == 1
    sampler.select_action(obs)
    assert adapter.calls == 5  # 3 decisions + the explicit sample + a fresh decision after reset


# ---- embeddings -----------------------------------------------------------------------------------
def test_column_embedding_is_read_from_the_observation():
    fp = {"source": "column", "key": "observation.embedding", "dim": 6}
    critic = make_critic(embedding_dim=6, fingerprint=fp)
    obs = obs_batch(2)
    obs["observation.embedding"] = torch.randn(2, 6)
    res = ValueGuidedSampler(noisy_policy(), critic, n=4, generator=0).sample(obs)
    expected = critic.score(obs["observation.embedding"], obs["observation.state"], res.candidates)
    torch.testing.assert_close(res.scores, expected)
    del obs["observation.embedding"]
    with pytest.raises(DeasError, match="observation.embedding"):
        ValueGuidedSampler(noisy_policy(), critic, n=4).sample(obs)


def test_policy_embedding_fingerprints_must_match():
    fp = {"source": "policy", "policy": "x", "dim": 2, "pooling": "mean"}
    critic = make_critic(embedding_dim=2, fingerprint=fp)
    cands = torch.randn(1, 3, H, A)
    obs = {"observation.state": torch.zeros(1, P), "emb": torch.ones(1, 2)}
    res = ValueGuidedSampler(CountingAdapter(cands, fingerprint=dict(fp)), critic, n=3).sample(obs)
    torch.testing.assert_close(res.scores, critic.score(obs["emb"], obs["observation.state"], cands))
    other = dict(fp, pooling="last")
    with pytest.raises(DeasError, match=r"embedding mismatch.*\"mean\".*\"last\""):
        ValueGuidedSampler(CountingAdapter(cands, fingerprint=other), critic)
    with pytest.raises(DeasError, match="has no backbone embedding"):
        ValueGuidedSampler(CountingAdapter(cands, fingerprint=None), critic)


class Encoder:
    def __init__(self, fingerprint):
        self.fingerprint = fingerprint

    def encode_observation(self, obs):
        return obs["observation.state"][:, :3] * 2


def test_encoder_embedding_and_mismatch():
    fp = {"source": "hf", "model": "tiny", "layer": -1, "pooling": "mean", "dim": 3}
    critic = make_critic(embedding_dim=3, fingerprint=fp)
    obs = obs_batch(2)
    with pytest.raises(DeasError, match="pass encoder="):
        ValueGuidedSampler(noisy_policy(), critic)
    res = ValueGuidedSampler(noisy_policy(), critic, n=3, generator=0, encoder=Encoder(dict(fp))).sample(obs)
    expected = critic.score(obs["observation.state"][:, :3] * 2, obs["observation.state"], res.candidates)
    torch.testing.assert_close(res.scores, expected)
    moved = Encoder(dict(fp, path="/elsewhere/tiny"))  # where a model folder lies is not compared
    ValueGuidedSampler(
        noisy_policy(), make_critic(embedding_dim=3, fingerprint=dict(fp, path="/orig")), encoder=moved
    )
    with pytest.raises(DeasError, match=r"embedding mismatch.*\"layer\": -1.*\"layer\": -2"):
        ValueGuidedSampler(noisy_policy(), critic, encoder=Encoder(dict(fp, layer=-2)))


def test_embedding_without_fingerprint_or_with_unused_encoder_is_refused():
    with pytest.raises(DeasError, match="records no embedding_fingerprint"):
        ValueGuidedSampler(noisy_policy(), make_critic(embedding_dim=3))
    with pytest.raises(DeasError, match="embedding_dim = 0"):
        ValueGuidedSampler(noisy_policy(), make_critic(), encoder=Encoder({"source": "hf", "dim": 3}))


# ---- bad input -------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [0, -1, 2.5, True, "10", np.float64(3.0), np.bool_(True), None])
def test_bad_n(n):
    with pytest.raises(DeasError, match="n must be an integer >= 1"):
        ValueGuidedSampler(noisy_policy(), make_critic(), n=n)


def test_integer_like_n_execute_steps_and_seed_are_accepted():
    critic, obs = make_critic(), obs_batch(2)
    plain = ValueGuidedSampler(noisy_policy(), critic, n=3, execute_steps=2, generator=7)
    numpy = ValueGuidedSampler(
        noisy_policy(), critic, n=np.int64(3), execute_steps=np.int32(2), generator=np.int64(7)
    )
    assert (numpy.n, numpy.execute_steps) == (3, 2) and type(numpy.n) is int
    torch.testing.assert_close(numpy.sample(obs).candidates, plain.sample(obs).candidates)
    assert ValueGuidedSampler(noisy_policy(), critic, n=torch.tensor(4)).n == 4
    with pytest.raises(DeasError, match=r"execute_steps must be an integer in \[1, 4\].*2.5"):
        ValueGuidedSampler(noisy_policy(), critic, execute_steps=2.5)
    with pytest.raises(
        DeasError, match="generator must be a torch.Generator, an integer seed or None, got float 1.5"
    ):
        ValueGuidedSampler(noisy_policy(), critic, generator=1.5)
    with pytest.raises(DeasError, match=r"seed 18446744073709551616 is outside torch's seed range"):
        ValueGuidedSampler(noisy_policy(), critic, generator=2**64)


@pytest.mark.parametrize("temperature", [0.0, -1.0, float("inf"), float("nan")])
def test_bad_temperature_with_softmax(temperature):
    with pytest.raises(DeasError, match="temperature > 0"):
        ValueGuidedSampler(noisy_policy(), make_critic(), selection="softmax", temperature=temperature)
    ValueGuidedSampler(
        noisy_policy(), make_critic(), selection="greedy", temperature=temperature
    )  # unused: fine


@pytest.mark.parametrize("temperature", ["hot", None, True, 1j, [0.5]])
def test_temperature_that_is_not_a_real_number(temperature):
    for selection in ("softmax", "greedy"):
        with pytest.raises(
            DeasError, match=r"temperature must be a real number \(> 0 for softmax selection\), got"
        ):
            ValueGuidedSampler(noisy_policy(), make_critic(), selection=selection, temperature=temperature)
    sampler = ValueGuidedSampler(
        noisy_policy(), make_critic(), selection="softmax", temperature=np.float32(0.5)
    )
    assert sampler.temperature == 0.5


def test_bad_selection():
    with pytest.raises(DeasError, match="selection must be one of"):
        ValueGuidedSampler(noisy_policy(), make_critic(), selection="best")


def test_action_dim_mismatch():
    with pytest.raises(DeasError, match="action dim 4 but the critic was trained on action dim 3"):
        ValueGuidedSampler(CallableAdapter(noisy_policy(action_dim=4), action_dim=4), make_critic())
    sampler = ValueGuidedSampler(noisy_policy(action_dim=4), make_critic())  # only known after a call
    with pytest.raises(DeasError, match="action dim 4"):
        sampler.sample(obs_batch())


def test_chunk_shorter_than_horizon():
    with pytest.raises(DeasError, match="chunks of 3 steps, shorter than the critic's horizon H = 4"):
        ValueGuidedSampler(CountingAdapter(torch.randn(1, 2, 3, A)), make_critic())
    sampler = ValueGuidedSampler(noisy_policy(chunk=2), make_critic())
    with pytest.raises(DeasError, match="chunks of 2 steps"):
        sampler.sample(obs_batch())


def test_missing_state_key():
    sampler = ValueGuidedSampler(lambda obs, n: torch.randn(1, n, H, A), make_critic(), n=2)
    obs = obs_batch(1)
    obs["state"] = obs.pop("observation.state")
    with pytest.raises(DeasError, match=r"no key\(s\) \['observation.state'\].*\['state'\]"):
        sampler.sample(obs)


def test_identical_candidates_warn_once():
    cands = torch.randn(1, 1, H, A).expand(2, 5, H, A).contiguous()
    sampler = ValueGuidedSampler(CountingAdapter(cands), make_critic(), n=5)
    with pytest.warns(RuntimeWarning, match="identical candidates for all n = 5"):
        sampler.sample(obs_batch(2))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sampler.sample(obs_batch(2))  # second time: silent
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ValueGuidedSampler(CountingAdapter(cands[:, :1]), make_critic(), n=1).sample(
            obs_batch(2)
        )  # n = 1: nothing to warn


def test_wrong_candidate_count_is_refused():
    sampler = ValueGuidedSampler(lambda obs, n: torch.randn(1, n + 1, H, A), make_critic(), n=3)
    with pytest.raises(
        DeasError, match=r"shape \(1, 4, 4, 3\), expected \(B, 3, H, A\) \(n = 3 candidates per observation\)"
    ):
        sampler.sample(obs_batch(1))
    sampler = ValueGuidedSampler(CountingAdapter(torch.randn(1, 2, H, A)), make_critic(), n=3)  # any adapter
    with pytest.raises(
        DeasError,
        match=r"CountingAdapter returned candidates of shape \(1, 2, 4, 3\), expected \(B, 3, H, A\)",
    ):
        sampler.sample(obs_batch(1))


def test_candidates_for_another_batch_size_are_refused():
    sampler = ValueGuidedSampler(lambda obs, n: torch.randn(n, H, A), make_critic(), n=3)  # ignores the batch
    with pytest.raises(
        DeasError,
        match=r"state 'observation.state' has shape \(2, 5\): 2 observation\(s\), but callable .* returned "
        r"candidates for 1; the critic expects \(1, 5\)",
    ):
        sampler.sample(obs_batch(2))
    with pytest.raises(
        DeasError, match=r"state 'observation.state' has shape \(1, 4\), the critic expects \(1, 5\)"
    ):
        sampler.sample({"observation.state": torch.zeros(1, 4)})
    with pytest.raises(
        DeasError, match=r"observation 'observation.state' \(str\) is not an array of real numbers"
    ):
        sampler.sample({"observation.state": "0 0 0 0 0"})


def test_non_finite_candidates_inputs_and_scores_are_refused():
    def nan_policy(obs, n):
        out = torch.randn(2, n, H, A)
        out[1, 2, 3, 0] = float("nan")
        return out

    soft = {"selection": "softmax", "temperature": 0.5}
    with pytest.raises(
        DeasError, match=r"holding NaN or inf \(observation 1, candidate 2\) in its first H = 4 steps"
    ):
        ValueGuidedSampler(nan_policy, make_critic(), n=3, **soft).sample(obs_batch(2))
    longer = lambda obs, n: torch.cat([torch.randn(n, H, A), torch.full((n, 2, A), float("nan"))], 1)  # noqa: E731
    ValueGuidedSampler(longer, make_critic(), n=3, **soft).sample(
        obs_batch(1)
    )  # past H: never scored, never run
    obs = obs_batch(2)
    obs["observation.state"][1, 0] = float("inf")
    with pytest.raises(
        DeasError, match=r"state 'observation.state' holds NaN or inf \(observation 1 of the batch\)"
    ):
        ValueGuidedSampler(noisy_policy(), make_critic(), n=3, **soft).sample(obs)
    fp = {"source": "column", "key": "observation.embedding", "dim": 2}
    obs = dict(obs_batch(2), **{"observation.embedding": torch.tensor([[0.0, float("nan")], [0.0, 0.0]])})
    with pytest.raises(
        DeasError, match=r"embedding column 'observation.embedding' holds NaN or inf \(observation 0"
    ):
        ValueGuidedSampler(noisy_policy(), make_critic(embedding_dim=2, fingerprint=fp), n=3).sample(obs)
    broken = make_critic()
    with torch.no_grad():
        broken.q.weights[-1].fill_(float("nan"))
    with pytest.raises(DeasError, match="the critic scored finite inputs as NaN or inf"):
        ValueGuidedSampler(noisy_policy(), broken, n=3, **soft).sample(obs_batch(2))


def test_as_adapter_dispatch_and_errors():
    adapter = CallableAdapter(noisy_policy())
    assert as_adapter(adapter) is adapter
    with pytest.raises(DeasError, match="already an adapter"):
        as_adapter(adapter, action_dim=3)
    with pytest.raises(DeasError, match="cannot wrap a builtins.int"):
        as_adapter(3)
    with pytest.raises(
        DeasError, match=r"selection must be one of \['greedy', 'softmax'\], got \['greedy'\]"
    ):
        ValueGuidedSampler(noisy_policy(), make_critic(), selection=["greedy"])
    with pytest.raises(DeasError, match="must be a deas_vla.Critic"):
        ValueGuidedSampler(noisy_policy(), object())
    with pytest.raises(DeasError, match="get_action is for GR00T-style policies"):
        ValueGuidedSampler(noisy_policy(), make_critic()).get_action(obs_batch())


def test_core_imports_stay_light():
    code = (
        "import sys, deas_vla, deas_vla.sampler, deas_vla.adapters, deas_vla.adapters.lerobot, "
        "deas_vla.adapters.gr00t, deas_vla.adapters.callable\n"
        "from deas_vla.adapters import as_adapter\n"
        "as_adapter(lambda obs, n: None)\n"
        "heavy = [m for m in ('lerobot', 'transformers', 'robosuite', 'mujoco') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_state_encoder_is_rebuilt_from_the_critic_fingerprint():
    from deas_vla.embeddings.state import StateEncoder

    fp = StateEncoder(["observation.environment_state"], [3]).fingerprint
    critic = make_critic(embedding_dim=3, fingerprint=fp)
    obs = dict(obs_batch(2), **{"observation.environment_state": torch.randn(2, 3)})
    res = ValueGuidedSampler(noisy_policy(), critic, n=4, generator=0).sample(obs)
    expected = critic.score(obs["observation.environment_state"], obs["observation.state"], res.candidates)
    torch.testing.assert_close(res.scores, expected)


def test_several_state_keys_are_concatenated_in_training_order():
    torch.manual_seed(0)
    cfg = CriticConfig(
        embedding_dim=0,
        state_dim=P,
        action_dim=A,
        horizon=H,
        q_hidden=(16,),
        v_hidden=(8,),
        state_key="observation.state,gripper",
    )
    critic = Critic(cfg).eval()
    obs = {"observation.state": torch.randn(2, P - 2), "gripper": torch.randn(2, 2)}
    res = ValueGuidedSampler(noisy_policy(), critic, n=3, generator=0).sample(obs)
    state = torch.cat([obs["observation.state"], obs["gripper"]], -1)
    torch.testing.assert_close(res.scores, critic.score(None, state, res.candidates))
    with pytest.raises(DeasError, match=r"no key\(s\) \['gripper'\]"):
        ValueGuidedSampler(noisy_policy(), critic, n=3).sample({"observation.state": torch.randn(2, P - 2)})


# ---- what would otherwise end in a traceback (issue 31) -----------------------------------------------
def test_an_n_no_machine_can_hold_is_refused_before_sampling():
    calls = []

    def policy(obs, n):
        calls.append(n)
        return torch.randn(obs["observation.state"].shape[0], n, H, A)

    with pytest.raises(DeasError, match=r"n = 1000000000000 candidates per observation is more than 65536"):
        ValueGuidedSampler(policy, make_critic(), n=10**12)
    assert calls == []
    ValueGuidedSampler(policy, make_critic(), n=1 << 16)  # the limit itself is accepted


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float64, torch.float16])
def test_a_critic_cast_to_another_precision_is_refused_with_what_to_do(dtype):
    with pytest.raises(DeasError, match=rf"the critic's weights are {dtype}, .*pass critic.float\(\)"):
        ValueGuidedSampler(noisy_policy(), make_critic().to(dtype), n=4)
    # cast after the sampler was built: refused at the next decision, not an "expected scalar type" error
    sampler = ValueGuidedSampler(noisy_policy(), make_critic(), n=4)
    sampler.critic.to(dtype)
    with pytest.raises(DeasError, match=rf"the critic's weights are {dtype}"):
        sampler.sample(obs_batch(2))
    sampler.critic.float()
    assert sampler.sample(obs_batch(2)).chunk.shape == (2, H, A)


def test_a_critic_on_the_meta_device_is_refused():
    with pytest.raises(DeasError, match="on the meta device"):
        ValueGuidedSampler(noisy_policy(), make_critic().to("meta"), n=4)
