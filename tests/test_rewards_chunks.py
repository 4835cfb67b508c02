import itertools

import numpy as np
import pytest
import torch

from deas_vla import DeasError
from deas_vla.data.chunks import ChunkIndex
from deas_vla.data.episodes import Rollouts
from deas_vla.data.rewards import label_rewards
from deas_vla.support import data_centric_support, universal_support
from tests.fixtures.problems import dual_discounted


def _rollouts(lengths, success_last, reward=None, **kw) -> Rollouts:
    lengths = np.asarray(lengths)
    t = int(lengths.sum())
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    success = np.zeros(t, dtype=bool)
    success[(starts + lengths - 1)[np.asarray(success_last)]] = True
    return Rollouts(
        source="<test>",
        format="memory",
        action=np.arange(t, dtype=np.float32)[:, None],
        state=np.arange(t, dtype=np.float32)[:, None],
        episode_index=np.arange(len(lengths)),
        episode_starts=starts,
        episode_lengths=lengths,
        success=kw.pop("success", success),
        reward=reward,
        **kw,
    )


def _index(r, labels, h, g1=0.9, g2=0.99):
    t = torch.from_numpy
    return ChunkIndex(
        t(r.state),
        t(r.state),
        t(r.action),
        labels.reward,
        r.episode_starts,
        r.episode_lengths,
        labels.terminal,
        np.arange(r.num_episodes),
        h,
        g1,
        g2,
    )


def test_success_cost_is_default_for_sparse_success_and_terminal_on_success():
    r = _rollouts([5, 4], [True, False])
    lab = label_rewards(r)
    assert lab.mode == "success-cost"
    assert lab.reward.tolist() == [-1, -1, -1, -1, 0, -1, -1, -1, -1]
    assert lab.terminal.tolist() == [True, False] and lab.success.tolist() == [True, False]
    sparse = label_rewards(r, "success")
    assert sparse.reward.tolist() == [0, 0, 0, 0, 1, 0, 0, 0, 0]


def test_binary_reward_column_counts_as_sparse_success_and_dense_reward_is_kept():
    binary = np.array([0, 0, 1, 0, 0], dtype=np.float32)
    r = _rollouts([3, 2], [False, False], reward=binary, success=None)
    lab = label_rewards(r)
    assert lab.mode == "success-cost" and lab.terminal.tolist() == [True, False]
    dense = _rollouts([3, 2], [False, False], reward=np.array([0.5, -1, 2, 0, 0.1], np.float32), success=None)
    lab = label_rewards(dense)
    assert lab.mode == "reward" and lab.reward.tolist() == pytest.approx([0.5, -1, 2, 0, 0.1])


def test_per_episode_success_flag_and_stage_reward():
    r = _rollouts([3, 2], [False, False], success=None, episode_success=np.array([False, True]))
    lab = label_rewards(r)
    assert lab.reward.tolist() == [-1, -1, -1, -1, 0] and lab.terminal.tolist() == [False, True]
    staged = _rollouts([3], [True], extra={"stages": np.array([0, 1, 2], np.float32)})
    lab = label_rewards(staged, "stage", stage_key="stages", num_stages=2)
    assert lab.reward.tolist() == [-2, -1, 0]


def test_no_reward_information_is_a_clear_error():
    r = _rollouts([3], [False], success=None)
    with pytest.raises(DeasError, match="no reward or success information"):
        label_rewards(r)
    with pytest.raises(DeasError, match="--reward must be one of"):
        label_rewards(_rollouts([3], [True]), "bogus")


def test_chunk_index_never_bootstraps_past_an_episode_end():
    h = 3
    r = _rollouts([6, 5], [True, False])  # episode 0 terminal (rows 0-5), 1 time-limited (rows 6-10)
    lab = label_rewards(r)
    idx = _index(r, lab, h)
    rows = idx.rows.tolist()
    # terminal: every frame starts a chunk; time-limited: only t + H <= T - 1 (s_{t+H} recorded)
    assert rows == [0, 1, 2, 3, 4, 5, 6, 7]
    disc = idx.discount.numpy()
    g = 0.99**h
    assert disc.tolist() == pytest.approx([g, g, g, 0, 0, 0, g, g])
    assert idx.next_rows.tolist()[:3] == [3, 4, 5] and idx.next_rows.tolist()[6:] == [9, 10]
    # returns: rewards past the terminal end count 0
    assert idx.chunk_return[4].item() == pytest.approx(-1 + 0.9 * 0)
    assert idx.chunk_return[6].item() == pytest.approx(-(1 + 0.9 + 0.81))
    # actions past the end repeat the episode's last action
    b = idx.gather(torch.tensor([4, 5]))
    assert b.chunks[:, :, 0].tolist() == [[4, 5, 5], [5, 5, 5]]


def test_episodes_shorter_than_horizon_without_success_are_an_error():
    r = _rollouts([3, 4], [False, False])
    lab = label_rewards(r)
    with pytest.raises(DeasError, match="shorter than H"):
        _index(r, lab, 4)


def test_monte_carlo_returns_follow_the_dual_discount():
    h = 4
    r = _rollouts([11], [True])
    lab = label_rewards(r)
    idx = _index(r, lab, h)
    mc = idx.monte_carlo_returns(torch.zeros(11)).numpy()
    for t in range(11):
        assert mc[t] == pytest.approx(dual_discounted(lab.reward[t:], h, 0.9, 0.99), rel=1e-5)


@pytest.mark.parametrize("h,g1,g2,length", [(16, 0.9, 0.99, 500), (4, 0.8, 0.995, 37), (8, 0.99, 0.9, 64)])
def test_universal_support_bounds_every_return_and_is_tight(h, g1, g2, length):
    lo, hi = universal_support(-1.0, 2.0, h, g1, g2, length)
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = rng.integers(1, length + 1)
        rew = rng.uniform(-1, 2, size=n)
        assert lo - 1e-9 <= dual_discounted(rew, h, g1, g2) <= hi + 1e-9
    # constant extreme rewards over the longest episode reach the bounds (tightness)
    # constant extreme rewards over K = ceil(L / H) whole chunks reach the bounds (tightness)
    steps = h * -(-length // h)
    assert dual_discounted(np.full(steps, 2.0), h, g1, g2) == pytest.approx(hi, rel=1e-9)
    assert dual_discounted(np.full(steps, -1.0), h, g1, g2) == pytest.approx(lo, rel=1e-9)


def test_paper_formula_swaps_the_discounts():
    h, g1, g2, k = 16, 0.9, 0.99, 32
    _, hi = universal_support(0.0, 1.0, h, g1, g2, h * k)
    paper = (1 - g2**h) / (1 - g2) * (1 - g1**k) / (1 - g1)
    assert hi == pytest.approx(54.53, abs=0.01) and paper == pytest.approx(143.4, abs=0.1)
    assert hi == pytest.approx(dual_discounted(np.ones(h * k), h, g1, g2))


def test_data_centric_support_pads_the_quantile_range():
    lo, hi = data_centric_support(np.linspace(-10, 0, 10001))
    assert lo == pytest.approx(-9.9 - 0.2 * 9.8) and hi == pytest.approx(-0.1 + 0.2 * 9.8)


def _chain_fixed_point(mode: str, g1: float, g2: float, n_states: int = 12, h: int = 16):
    """DEAS's tabular fixed point on a chain where every option 'walk k steps towards the goal,
    then stay' is in the data; labels and chunk returns come from the library itself."""
    lengths, success_last, dist0 = [], [], []
    for d, k in itertools.product(range(1, n_states + 1), range(h + 1)):
        reaches = k >= d
        lengths.append(d if reaches else h + 1)  # ends at success, or continues past the chunk
        success_last.append(reaches)
        dist0.append((d, k))
    r = _rollouts(lengths, success_last)
    dist = np.concatenate(
        [[max(d - min(step, k), 0) for step in range(n)] for (d, k), n in zip(dist0, lengths, strict=True)]
    ).astype(np.float32)
    r.state = dist[:, None]
    lab = label_rewards(r, mode)
    idx = _index(r, lab, h, g1, g2)
    first = torch.from_numpy(r.episode_starts)
    pos = {int(row): i for i, row in enumerate(idx.rows)}
    sel = [pos[int(s)] for s in first]
    ret, disc = idx.chunk_return[sel].double(), idx.discount[sel].double()
    nxt = torch.from_numpy(dist)[idx.next_rows[sel]].long()
    v = torch.zeros(n_states + 1, dtype=torch.float64)
    d_of = torch.tensor([d for d, _ in dist0])
    for _ in range(500):  # V(s) = max_o Q(s, o): the tau -> 1 limit of the expectile
        q = ret + disc * v[nxt]
        v_new = torch.full_like(v, -1e9).scatter_reduce(0, d_of, q, "amax")
        v_new[0] = 0.0
        v = v_new
    q = (ret + disc * v[nxt]).reshape(n_states, h + 1)
    go_straight = q[:, -1]
    ks = torch.arange(h + 1)
    stop_short = torch.stack(
        [q[d - 1, ks < d].max() if d > 1 else torch.tensor(-1e9) for d in range(1, n_states + 1)]
    )
    return go_straight, stop_short


def test_sparse_reward_with_dual_discount_prefers_not_finishing_and_cost_fixes_it():
    """The issue's own chain (5 of 12 states misranked) is not spelled out; this one offers every
    "walk k steps, then stay" option, and the sparse reward misranks every state 3 or more steps out."""
    go, short = _chain_fixed_point("success", 0.9, 0.99)
    misranked = int((short > go + 1e-9).sum())
    assert misranked == 10  # from 3 steps out, stopping short outranks walking straight to the goal
    for mode, g1, g2 in (("success-cost", 0.9, 0.99), ("success", 0.99, 0.99)):
        go, short = _chain_fixed_point(mode, g1, g2)
        assert (go > short + 1e-9).all(), mode


def test_empty_episodes_and_all_zero_rewards():
    r = _rollouts([3, 0, 2, 0], [True, False, True, False])
    lab = label_rewards(r)
    assert lab.terminal.tolist() == [True, False, True, False]
    assert lab.success.tolist() == [True, False, True, False]
    zeros = _rollouts([3, 2], [False, False], reward=np.zeros(5, np.float32), success=None)
    with pytest.raises(DeasError, match="every reward in 'next.reward' is 0"):
        label_rewards(zeros)
    assert label_rewards(zeros, "reward").reward.tolist() == [0] * 5


@pytest.mark.parametrize("support", ["universal", "data-centric"])
def test_support_covers_the_infinite_horizon_value_of_time_limited_failures(support):
    """Time-limited episodes bootstrap past their end, so a policy that never succeeds has the
    value -c1 / (1 - gamma2^H) whatever the episode length; the support must reach it."""
    from deas_vla.train import TrainConfig, prepare_data

    r = _rollouts([64] * 20, [False] * 20)
    h = 8
    data = prepare_data(TrainConfig(horizon=h, support=support, val_fraction=0.0), r)
    fixed_point = -(1 - 0.9**h) / (1 - 0.9) / (1 - 0.99**h)
    if support == "universal":  # exactly the bound of an unending episode
        assert data.support == pytest.approx((fixed_point, 0.0))
    else:  # the padded quantiles of tail-bootstrapped returns
        assert data.support[0] < fixed_point < data.support[1]
