"""The DEAS update told apart from its plausible mutations (each test fails on one of them).

Swapped expectile weights, V learning from the higher target head, a target copied fully each
step, changed defaults, a success before the end marked terminal, skipped normalisation: each
gives the same answer as the right code on data whose outcomes do not depend on the actions, so
these tests use data and set-ups where they do not.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deas_vla.critic import Critic, CriticConfig
from deas_vla.data.chunks import ChunkIndex
from deas_vla.data.episodes import Rollouts
from deas_vla.data.rewards import label_rewards
from deas_vla.losses import expectile_weights
from deas_vla.objective import Learner
from deas_vla.train import TrainConfig, train_critic
from tests.fixtures.problems import countdown_rollouts


def bandit_rollouts(num_episodes: int = 400, seed: int = 0) -> Rollouts:
    """One-step episodes from one state: action 0 costs -1, action 1 costs 0, half each, terminal."""
    rng = np.random.default_rng(seed)
    action = rng.integers(0, 2, size=num_episodes).astype(np.float32)[:, None]
    return Rollouts(
        source="<bandit>",
        format="memory",
        action=action,
        state=np.zeros((num_episodes, 1), dtype=np.float32),
        episode_index=np.arange(num_episodes),
        episode_starts=np.arange(num_episodes),
        episode_lengths=np.ones(num_episodes, dtype=np.int64),
        reward=(action[:, 0] - 1.0).astype(np.float32),
        success=np.ones(num_episodes, dtype=bool),
        frame_index=np.zeros(num_episodes, dtype=np.int64),
        tasks=[""] * num_episodes,
    )


def test_v_sits_at_the_tau_expectile_of_an_action_dependent_q(tmp_path) -> None:
    # Q(a=0) = -1, Q(a=1) = 0, each half the data: V is the tau-expectile -(1 - tau) = -0.3 for
    # tau = 0.7; swapped weights (tau <-> 1 - tau) give -0.7, plain regression -0.5.
    torch.set_num_threads(1)
    cfg = TrainConfig(
        output=str(tmp_path / "bandit"),
        horizon=1,
        reward="reward",
        steps=1200,
        batch_size=128,
        lr=3e-3,
        q_hidden=(32, 32),
        v_hidden=(32, 32),
        v_min=-2.0,
        v_max=1.0,
        val_fraction=0.0,
        save_every=10_000,
        eval_every=10_000,
        progress=False,
    )
    critic = Critic.from_pretrained(train_critic(cfg, bandit_rollouts()))
    s = torch.zeros(1, 1)
    q = critic.score(None, s, torch.tensor([[[[0.0]], [[1.0]]]]))[0]
    assert q[0] == pytest.approx(-1.0, abs=0.08) and q[1] == pytest.approx(0.0, abs=0.08)
    assert float(critic.value(None, s)[0]) == pytest.approx(-0.3, abs=0.06)


def test_expectile_weights_favour_q_above_v() -> None:
    w = expectile_weights(torch.tensor([1.0, -1.0]), torch.tensor([0.0, 0.0]), 0.7)
    assert w.tolist() == pytest.approx([0.7, 0.3])


def _peaked(critic: Critic, value: float) -> torch.Tensor:
    centers = torch.linspace(critic.config.v_min, critic.config.v_max, critic.config.num_bins)
    return -((centers - value) ** 2) * 50.0


def test_v_learns_from_the_lower_of_two_target_heads() -> None:
    r = countdown_rollouts(num_episodes=10, max_len=12)
    labels = label_rewards(r, "success-cost", "success")
    index = ChunkIndex(
        episodes=np.arange(r.num_episodes),
        embedding=torch.zeros(r.num_frames, 0),
        state=torch.from_numpy(r.state),
        action=torch.from_numpy(r.action),
        reward=labels.reward,
        episode_starts=r.episode_starts,
        episode_lengths=r.episode_lengths,
        terminal=labels.terminal,
        horizon=4,
        gamma1=0.9,
        gamma2=0.99,
    )
    critic = Critic(
        CriticConfig(
            embedding_dim=0,
            state_dim=1,
            action_dim=2,
            horizon=4,
            q_hidden=(8,),
            v_hidden=(8,),
            v_min=-2,
            v_max=2,
        )
    )
    learner = Learner(critic, expectile=0.7)
    with torch.no_grad():  # head 0 says +0.5 everywhere, head 1 says -0.5
        learner.target_q.weights[-1].zero_()
        learner.target_q.biases[-1][0, 0] = _peaked(critic, 0.5)
        learner.target_q.biases[-1][1, 0] = _peaked(critic, -0.5)
    _, stats = learner(index.sample(32, torch.Generator().manual_seed(0)))
    assert float(stats["value/q_target_min"]) == pytest.approx(-0.5, abs=0.02)


def test_update_target_is_a_lerp_by_the_rate() -> None:
    critic = Critic(
        CriticConfig(embedding_dim=0, state_dim=1, action_dim=1, horizon=2, q_hidden=(4,), v_hidden=(4,))
    )
    learner = Learner(critic, expectile=0.7)
    with torch.no_grad():
        for p in critic.q.parameters():
            p.fill_(1.0)
        for p in learner.target_q.parameters():
            p.fill_(0.0)
    learner.update_target(0.25)
    for p in learner.target_q.parameters():
        assert torch.allclose(p, torch.full_like(p, 0.25))


def test_training_moves_the_target_slowly(tmp_path) -> None:
    from safetensors.torch import load_file

    cfg = TrainConfig(
        output=str(tmp_path / "run"),
        horizon=4,
        steps=5,
        batch_size=16,
        q_hidden=(16,),
        v_hidden=(16,),
        val_fraction=0.0,
        save_every=5,
        progress=False,
    )
    train_critic(cfg, countdown_rollouts(num_episodes=10, max_len=12))
    ckpt = tmp_path / "run" / "checkpoints" / "step-00000005"
    model, target = load_file(ckpt / "model.safetensors"), load_file(ckpt / "target.safetensors")
    # after 5 Polyak steps at 0.005 the target is still almost its initial copy, not the trained Q
    moved = (model["q.weights.0"] - target["weights.0"]).abs().max()
    assert moved > 1e-4


def test_paper_defaults() -> None:
    t = TrainConfig()
    assert (t.horizon, t.gamma1, t.gamma2, t.expectile, t.target_update) == (16, 0.9, 0.99, 0.7, 0.005)
    assert (t.sigma_ratio, t.num_bins, t.num_q, t.steps, t.batch_size) == (0.75, 101, 2, 30000, 64)
    assert t.q_hidden == (512,) * 4 and t.v_hidden == (256,) * 4
    c = CriticConfig(embedding_dim=1, state_dim=1, action_dim=1)
    assert (c.sigma_ratio, c.num_bins, c.horizon, c.num_q) == (0.75, 101, 16, 2)


def test_a_success_before_the_last_frame_is_not_terminal() -> None:
    r = countdown_rollouts(num_episodes=2, min_len=8, max_len=8)
    r.success[:] = False
    r.success[3] = True  # episode 0 succeeds mid-way, then goes on
    r.success[15] = True  # episode 1 succeeds at its last frame
    labels = label_rewards(r, "success-cost", "success")
    assert labels.terminal.tolist() == [False, True]
    assert labels.success.tolist() == [True, True]


def test_normalisation_uses_the_stored_statistics() -> None:
    torch.manual_seed(0)
    cfg = CriticConfig(embedding_dim=3, state_dim=2, action_dim=2, horizon=3, q_hidden=(16,), v_hidden=(16,))
    a, b = Critic(cfg), Critic(cfg)
    b.load_state_dict(a.state_dict())
    stats = {
        "embedding": (torch.tensor([5.0, -3.0, 100.0]), torch.tensor([2.0, 0.5, 40.0])),
        "state": (torch.tensor([-7.0, 0.2]), torch.tensor([3.0, 0.01])),
        "action": (torch.tensor([1.0, -1.0]), torch.tensor([0.1, 4.0])),
    }
    for name, (m, s) in stats.items():
        a.set_normalization(name, m, s)
    e, p, ch = torch.randn(4, 3), torch.randn(4, 2), torch.randn(4, 5, 3, 2)
    raw = (e * stats["embedding"][1] + stats["embedding"][0], p * stats["state"][1] + stats["state"][0])
    raw_chunks = ch * stats["action"][1] + stats["action"][0]
    torch.testing.assert_close(a.score(*raw, raw_chunks), b.score(e, p, ch))
    torch.testing.assert_close(a.value(*raw), b.value(e, p))
    assert not torch.allclose(a.score(e, p, ch), b.score(e, p, ch))
