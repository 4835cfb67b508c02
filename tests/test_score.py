"""`deas-vla score`: weight formulas, the scores file, LeRobot's own RA-BC reader, and the chain's advantages."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from deas_vla import DeasError
from deas_vla.weights import (
    advantage_filtered_weights,
    advantage_positive,
    awr_weights,
    bc_weights,
    default_beta,
    effective_sample_size,
    filtered_weights,
)
from tests.fixtures.datasets import write_robomimic_hdf5

pytestmark = pytest.mark.usefixtures("one_torch_thread")
H = 4


# ---- the weight functions -----------------------------------------------------------------------------
def test_awr_formula_on_a_known_advantage_vector():
    a = np.array([-2.0, -1.0, 0.0, 1.0, 2.0, 10.0])
    w = awr_weights(a, beta=1.0, max_weight=20.0)
    raw = np.minimum(np.exp(a), 20.0)  # exp(10) is capped at 20
    assert w == pytest.approx(raw / raw.mean())
    assert w.mean() == pytest.approx(1.0)
    # default beta = std(A)
    assert default_beta(a) == pytest.approx(a.std())
    raw = np.minimum(np.exp(a / a.std()), 20.0)
    assert awr_weights(a) == pytest.approx(raw / raw.mean())
    # a huge advantage does not overflow
    assert np.isfinite(awr_weights(np.array([0.0, 1e6]), beta=1e-3)).all()


def test_advantage_filtered_bc_and_filtered_weights():
    a = np.arange(10, dtype=np.float64)  # distinct: exactly ceil(0.3 * 10) = 3 positives
    assert advantage_positive(a, 0.3).tolist() == [False] * 7 + [True] * 3
    assert advantage_filtered_weights(a, 1.0).tolist() == [1.0] * 10
    assert advantage_positive(a, 0.01).sum() == 1  # at least one frame
    assert bc_weights(4).tolist() == [1.0] * 4
    assert filtered_weights(np.array([True, False, True])).tolist() == [1.0, 0.0, 1.0]
    assert effective_sample_size(np.ones(8)) == pytest.approx(8)
    assert effective_sample_size(np.array([1.0, 0, 0, 0])) == pytest.approx(1)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: awr_weights(np.array([0.0, np.nan])), "non-finite"),
        (lambda: awr_weights(np.array([0.0, np.inf]), beta=1.0), "non-finite"),
        (lambda: awr_weights(np.array([0.0, 1.0]), beta=0.0), "--beta must be > 0"),
        (lambda: awr_weights(np.array([0.0, 1.0]), beta=-1.0), "--beta must be > 0"),
        (lambda: advantage_positive(np.array([0.0, 1.0]), 0.0), r"--positive-fraction must be in \(0, 1\]"),
        (lambda: advantage_positive(np.array([0.0, 1.0]), 1.5), r"--positive-fraction must be in \(0, 1\]"),
        (lambda: filtered_weights(None), "needs per-episode success labels"),
        (lambda: filtered_weights(np.array([False, False])), "every weight is 0"),
    ],
)
def test_weight_functions_refuse_bad_input(call, message):
    with pytest.raises(DeasError, match=message):
        call()


# ---- the closed-form chain ------------------------------------------------------------------------------
def chain_demos(n_states: int = 8, reps: int = 3) -> dict[int, dict]:
    """A chain: the state is (distance to the goal, first frame?). From every distance an episode
    either walks straight to the goal (action 1 moves one step) or first stays put for one chunk
    (action 0) and then walks; success (terminal) when the distance reaches 0."""
    demos, i = {}, 0
    for d in range(1, n_states + 1):
        for option in ("walk", "stay"):
            for _ in range(reps):
                dist, states, actions, t = d, [], [], 0
                while dist > 0:
                    a = 0.0 if (option == "stay" and t < H) else 1.0
                    states.append([dist, 1.0 if t == 0 else 0.0])
                    actions.append([a])
                    dist -= int(a)
                    t += 1
                rewards = np.zeros(len(actions))
                rewards[-1] = 1.0
                dones = np.zeros(len(actions), dtype=np.int64)
                dones[-1] = 1
                demos[i] = {
                    "obs": {"chain": np.array(states)},
                    "actions": np.array(actions),
                    "rewards": rewards,
                    "dones": dones,
                    "lang": "walk to the goal",
                }
                i += 1
    return demos


def _expectile(x: np.ndarray, tau: float) -> float:
    lo, hi = float(x.min()), float(x.max())
    for _ in range(100):  # tau * sum (x - v)_+ = (1 - tau) * sum (v - x)_+
        v = (lo + hi) / 2
        if tau * np.clip(x - v, 0, None).sum() > (1 - tau) * np.clip(v - x, 0, None).sum():
            lo = v
        else:
            hi = v
    return (lo + hi) / 2


def true_advantages(rollouts, tau: float = 0.7, g1: float = 0.9, g2: float = 0.99) -> np.ndarray:
    """Q - V of every frame's recorded chunk at DEAS's tabular fixed point (expectile V over the data's chunks)."""
    from deas_vla.data.chunks import ChunkIndex
    from deas_vla.data.rewards import label_rewards

    lab = label_rewards(rollouts)
    t = torch.from_numpy
    idx = ChunkIndex(
        t(np.zeros((rollouts.num_frames, 0), np.float32)),
        t(rollouts.state),
        t(rollouts.action),
        lab.reward,
        rollouts.episode_starts,
        rollouts.episode_lengths,
        lab.terminal,
        np.arange(rollouts.num_episodes),
        H,
        g1,
        g2,
    )
    assert len(idx) == rollouts.num_frames  # every episode is terminal: every frame starts a chunk
    keys = [tuple(s) for s in rollouts.state]
    states = sorted(set(keys))
    sid = np.array([states.index(k) for k in keys])
    rows, nxt = idx.rows.numpy(), idx.next_rows.numpy()
    ret, disc = idx.chunk_return.numpy().astype(np.float64), idx.discount.numpy().astype(np.float64)
    v = np.zeros(len(states))
    for _ in range(200):
        q = ret + disc * v[sid[nxt]]
        v = np.array([_expectile(q[sid[rows] == s], tau) for s in range(len(states))])
    q = ret + disc * v[sid[nxt]]
    adv = np.empty(rollouts.num_frames)
    adv[rows] = q - v[sid[rows]]
    return adv


def test_score_advantage_signs_match_the_true_q_minus_v_on_the_chain(tmp_path):
    from deas_vla.data.load import load_rollouts
    from deas_vla.score import ScoreConfig, read_scores, score_dataset
    from deas_vla.train import TrainConfig, train_critic

    data = write_robomimic_hdf5(tmp_path / "chain.hdf5", chain_demos())
    train_critic(
        TrainConfig(
            dataset=str(data),
            state_key="chain",
            output=str(tmp_path / "critic"),
            horizon=H,
            steps=600,
            batch_size=64,
            lr=1e-3,
            q_hidden=(64, 64),
            v_hidden=(64, 64),
            val_fraction=0.0,
            eval_every=10**6,
            save_every=10**6,
            progress=False,
        )
    )
    path = score_dataset(
        ScoreConfig(
            dataset=str(data), critic=str(tmp_path / "critic"), output=str(tmp_path / "s"), progress=False
        )
    )
    s = read_scores(path)
    r = load_rollouts(data, state_key="chain")
    true = true_advantages(r)
    # every state where the data branches (each distance's first frame: walk on, or stay a chunk)
    starts = r.episode_starts
    assert len(starts) == 8 * 2 * 3
    assert (np.abs(true[starts]) > 0.5).all()
    assert np.array_equal(np.sign(s.columns["advantage"][starts]), np.sign(true[starts]))
    # walking on is advantage-positive at every distance, staying never
    walk = r.action[starts, 0] == 1.0
    assert (s.columns["advantage"][starts][walk] > 0).all() and (
        s.columns["advantage"][starts][~walk] < 0
    ).all()
    assert s.columns["q"] == pytest.approx(s.columns["v"] + s.columns["advantage"])
    assert s.columns["success"].all()  # every chain episode succeeds


# ---- the scores file on a LeRobot dataset ------------------------------------------------------------------
@pytest.fixture(scope="module")
def scored(tmp_path_factory, lerobot_v3_dataset):
    """A tiny critic on the lerobot-written dataset, and its scores in both formats."""
    from deas_vla.score import ScoreConfig, score_dataset
    from deas_vla.train import TrainConfig, train_critic

    root, episodes = lerobot_v3_dataset
    tmp = tmp_path_factory.mktemp("scored")
    train_critic(
        TrainConfig(
            dataset=str(root),
            output=str(tmp / "critic"),
            horizon=3,
            steps=20,
            batch_size=16,
            q_hidden=(16,),
            v_hidden=(16,),
            num_bins=11,
            val_fraction=0.0,
            eval_every=10**6,
            progress=False,
        )
    )
    cfg = ScoreConfig(
        dataset=str(root),
        critic=str(tmp / "critic"),
        output=str(tmp / "scores"),
        format="lerobot-rabc",
        progress=False,
    )
    return root, episodes, tmp, cfg, score_dataset(cfg)


def test_scores_file_columns_keys_and_fingerprints(scored):
    from deas_vla.critic import Critic
    from deas_vla.score import read_scores

    root, episodes, tmp, cfg, path = scored
    s = read_scores(path.parent)
    n = sum(len(e["action"]) for e in episodes)
    assert s.num_frames == n
    c = s.columns
    assert c["index"].tolist() == list(range(n))
    assert c["episode_index"].tolist() == [i for i, e in enumerate(episodes) for _ in e["action"]]
    assert c["frame_index"].tolist() == [t for e in episodes for t in range(len(e["action"]))]
    for col in (
        "q",
        "v",
        "advantage",
        "weight_awr",
        "weight_bc",
        "weight_filtered",
        "weight_advantage_filtered",
    ):
        assert np.isfinite(c[col]).all(), col
    assert c["advantage"] == pytest.approx(c["q"] - c["v"], abs=1e-6)
    success = np.array([e["episode_success"] for e in episodes for _ in e["action"]])
    assert c["success"].tolist() == success.tolist()
    assert c["weight_filtered"].tolist() == success.astype(float).tolist()
    assert c["weight_awr"].mean() == pytest.approx(1.0)
    assert c["advantage_positive"].sum() == math.ceil(0.3 * n)
    assert (c["weight_advantage_filtered"] == c["advantage_positive"]).all()
    # q is the critic's min-over-heads Q of the recorded chunk, padded by repeating the last action
    critic = Critic.from_pretrained(tmp / "critic")
    e0 = episodes[0]
    t = len(e0["action"]) - 2
    chunk = np.stack([e0["action"][min(t + k, len(e0["action"]) - 1)] for k in range(3)])
    q = critic.score(None, torch.from_numpy(e0["state"][t : t + 1]), torch.from_numpy(chunk)[None, None])
    assert float(q) == pytest.approx(c["q"][t], rel=1e-5)
    assert s.meta["dataset"]["num_frames"] == n and s.meta["critic"]["weights_hash"]
    assert (path.parent / "score_config.json").is_file() and (path.parent / "scores.json").is_file()


def test_rabc_file_read_by_lerobots_own_rabcweights(scored):
    from lerobot.rewards.sarm.rabc import RABCWeights

    from deas_vla.score import read_scores

    root, episodes, tmp, cfg, path = scored
    s = read_scores(path)
    v = s.columns["v"]
    progress = (v - v.min()) / (v.max() - v.min())
    chunk = 3
    rabc = RABCWeights(path.parent / "sarm_progress.parquet", chunk_size=chunk, device=torch.device("cpu"))
    # lerobot's weights from our file equal RA-BC's formula on the critic's value gain
    ends = {}
    for i, e in zip(s.columns["index"], s.columns["episode_index"], strict=True):
        ends[int(e)] = max(ends.get(int(e), -1), int(i))
    delta = np.array(
        [
            progress[min(i + chunk, ends[int(e)])] - progress[i]
            for i, e in zip(s.columns["index"], s.columns["episode_index"], strict=True)
        ]
    )
    assert rabc.delta_mean == pytest.approx(max(delta.mean(), 0.0), abs=1e-6)
    assert rabc.delta_std == pytest.approx(max(delta.std(), 1e-6), rel=1e-5)
    weights, stats = rabc.compute_batch_weights({"index": torch.arange(len(v))})
    lower = rabc.delta_mean - 2 * rabc.delta_std
    soft = np.clip((delta - lower) / (4 * rabc.delta_std + 1e-6), 0, 1)
    raw = np.where(delta > 0.01, 1.0, np.where(delta >= 0, soft, 0.0))
    assert stats["num_zero_weight"] == int((raw == 0).sum())
    assert weights.numpy() == pytest.approx(raw * len(raw) / (raw.sum() + 1e-6), rel=1e-4)


def test_score_cli_and_bad_flags(scored, capsys):
    from deas_vla.cli import main

    root, episodes, tmp, cfg, path = scored
    base = ["score", "--dataset", str(root), "--critic", str(tmp / "critic"), "--no-progress"]
    assert main([*base, "--output", str(tmp / "cli")]) == 0
    assert (tmp / "cli" / "scores.parquet").is_file()
    for flags, message in (
        (["--beta", "0"], "--beta must be > 0"),
        (["--beta", "-2"], "--beta must be > 0"),
        (["--positive-fraction", "0"], "--positive-fraction must be in (0, 1]"),
        (["--positive-fraction", "1.2"], "--positive-fraction must be in (0, 1]"),
    ):
        capsys.readouterr()
        assert main([*base, "--output", str(tmp / "bad"), *flags]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert not (tmp / "bad").exists()  # nothing half-written


def test_an_embedding_the_critic_was_not_trained_on_is_refused(scored):
    from deas_vla.score import ScoreConfig, score_dataset

    root, episodes, tmp, cfg, path = scored
    bad = ScoreConfig(
        dataset=str(root),
        critic=str(tmp / "critic"),
        output=str(tmp / "e"),
        embedding_key="observation.state",
    )
    with pytest.raises(DeasError, match="takes no embedding"):
        score_dataset(bad)


# ---- the output folder and what each file belongs to (issue 31, cases 1-3) ------------------------------
def _rewrite_column(root, column: str, change) -> None:
    """Rewrite ``column`` of every data parquet file of a LeRobot v3 folder with ``change(values)``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    for f in sorted((root / "data").rglob("*.parquet")):
        t = pq.read_table(f)
        values = change(t.column(column).to_pylist())
        i = t.column_names.index(column)
        pq.write_table(t.set_column(i, t.schema.field(i), pa.array(values, type=t.schema.field(i).type)), f)


def test_output_inside_a_dataset_is_refused(scored, capsys):
    import shutil

    from deas_vla.cli import main
    from deas_vla.data.load import load_rollouts

    root, episodes, tmp, cfg, path = scored
    copy = tmp / "inside"
    shutil.copytree(root, copy)
    chunk = next((copy / "data").iterdir())
    for output in (chunk, copy, copy / "meta" / "scores"):
        capsys.readouterr()
        args = ["score", "--dataset", str(copy), "--critic", str(tmp / "critic"), "--output", str(output)]
        assert main([*args, "--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "lies inside the dataset" in err[0] and str(copy) in err[0], err
    assert not (chunk / "scores.parquet").exists() and not (copy / "meta" / "scores").exists()
    assert load_rollouts(copy).num_frames == sum(len(e["action"]) for e in episodes)  # still readable


def test_rescoring_replaces_the_folder_and_every_file_names_its_critic_and_dataset(scored):
    import dataclasses

    import pyarrow.parquet as pq

    from deas_vla.fingerprint import file_digest
    from deas_vla.score import RABC_FILE, read_scores, score_dataset

    root, episodes, tmp, cfg, path = scored
    out = tmp / "rescored"
    first = score_dataset(dataclasses.replace(cfg, output=str(out)))
    assert (out / RABC_FILE).is_file()
    rabc_meta = json_meta(out / RABC_FILE)
    assert rabc_meta["critic"] == read_scores(first).meta["critic"]
    assert rabc_meta["dataset"] == read_scores(first).meta["dataset"]
    # the same folder again without --format lerobot-rabc: the old progress file goes with the old run
    score_dataset(dataclasses.replace(cfg, output=str(out), format="deas"))
    assert sorted(p.name for p in out.iterdir()) == ["score_config.json", "scores.json", "scores.parquet"]
    files = __import__("json").loads((out / "scores.json").read_text())["files"]
    assert files == {"scores.parquet": file_digest(out / "scores.parquet")}
    assert not list(tmp.glob(".rescored.score-*"))  # no temporary folder left
    # a scores.parquet from another run dropped beside another run's scores.json is refused
    other = tmp / "other"
    score_dataset(dataclasses.replace(cfg, output=str(other), beta=0.5))
    (out / "scores.parquet").write_bytes((other / "scores.parquet").read_bytes())
    with pytest.raises(DeasError, match="mixes two `deas-vla score` runs"):
        read_scores(out)
    assert pq.read_table(other / "scores.parquet").num_rows == read_scores(other).num_frames
    # a folder holding files score did not write is refused, untouched
    (other / "notes.txt").write_text("mine")
    with pytest.raises(DeasError, match=r"holds files `deas-vla score` did not write \(notes.txt\)"):
        score_dataset(dataclasses.replace(cfg, output=str(other)))
    assert (other / "notes.txt").read_text() == "mine"


def json_meta(parquet) -> dict:
    import json

    import pyarrow.parquet as pq

    from deas_vla.score import METADATA_KEY

    return json.loads(pq.read_schema(parquet).metadata[METADATA_KEY])


def test_scores_of_a_relabelled_or_reobserved_dataset_do_not_match(scored):
    import json
    import shutil

    from deas_vla.score import read_scores, scores_mismatch

    root, episodes, tmp, cfg, path = scored
    s = read_scores(path)
    index = s.columns["index"]
    same = tmp / "same"
    shutil.copytree(root, same)
    assert scores_mismatch(s, same, index) is None
    relabelled = tmp / "relabelled"
    shutil.copytree(root, relabelled)
    _rewrite_column(relabelled, "next.success", lambda v: [not x for x in v])
    assert "the success labels differ" in scores_mismatch(s, relabelled, index)
    shifted = tmp / "shifted"
    shutil.copytree(root, shifted)
    _rewrite_column(shifted, "observation.state", lambda v: [[x + 0.5 for x in row] for row in v])
    assert "the state values differ" in scores_mismatch(s, shifted, index)
    rewarded = tmp / "rewarded"
    shutil.copytree(root, rewarded)
    _rewrite_column(rewarded, "next.reward", lambda v: [2.0 * x + 1.0 for x in v])
    assert "the rewards differ" in scores_mismatch(s, rewarded, index)
    # a version-1 scores file (fingerprint of index and actions only) is refused with the command to redo it
    old = tmp / "old"
    shutil.copytree(path.parent, old)
    meta = read_scores(old).meta
    meta["version"] = 1
    meta["dataset"] = {k: meta["dataset"][k] for k in ("source", "num_frames", "index_hash", "action_hash")}
    from deas_vla.score import _write_parquet

    columns = dict(read_scores(old).columns)
    _write_parquet(columns, old / "scores.parquet", meta)
    (old / "scores.json").write_text(json.dumps(meta))
    with pytest.raises(DeasError, match=r"older deas-vla \(scores version 1\).*deas-vla score --dataset"):
        scores_mismatch(read_scores(old), same, index)


def test_a_failed_write_leaves_no_output_folder(scored, tmp_path):
    import resource
    import subprocess
    import sys

    root, episodes, tmp, cfg, path = scored
    out = tmp_path / "limited" / "scores"
    code = (
        "import sys; from deas_vla.cli import main; "
        f"sys.exit(main(['score', '--dataset', {str(root)!r}, '--critic', {str(tmp / 'critic')!r}, "
        f"'--output', {str(out)!r}, '--no-progress']))"
    )

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))

    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, preexec_fn=limit, timeout=300
    )
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr[-2000:]
    assert lines[0].startswith(f"error: --output {out}: cannot write the scores (File too large)"), lines
    assert not out.exists() and list(out.parent.iterdir()) == []


def test_finetune_refuses_scores_of_a_relabelled_copy(scored):
    """Case 3 end to end: the scores match the dataset they were written for, and a copy whose
    ``next.success`` was relabelled since is refused by finetune's weighting, naming what changed."""
    import shutil

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from deas_vla.finetune import FinetuneConfig
    from deas_vla.finetune.frame_weights import dataset_weights

    root, episodes, tmp, cfg, path = scored
    weights, _ = dataset_weights(
        FinetuneConfig(dataset=[str(root)], scores=[str(path.parent)]), [LeRobotDataset("deas/any", root=root)]
    )
    assert len(weights[0]) == sum(len(e["action"]) for e in episodes)
    copy = tmp / "relabelled_for_finetune"
    shutil.copytree(root, copy)
    _rewrite_column(copy, "next.success", lambda v: [not x for x in v])
    with pytest.raises(DeasError, match=r"no longer matches --dataset .*: the success labels differ"):
        dataset_weights(
            FinetuneConfig(dataset=[str(copy)], scores=[str(path.parent)]),
            [LeRobotDataset("deas/any", root=copy)],
        )
