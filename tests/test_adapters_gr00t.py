"""The GR00T adapter against a double written from Isaac-GR00T's public source (N1.5 and N1.6 / N1.7).

Isaac-GR00T itself is not installable here (see ``deas_vla.adapters.gr00t``);
``tests.fixtures.gr00t_double`` behaves like it where an adapter can go wrong: ``get_action``'s
batching test and in-place ``np.array`` conversion, transforms that pop keys and assert types, a
batch split that walks into lists, left-padded prompts, noise from the global RNG at the padded
action width, part-wise unapply with binary thresholds, serialising clients.
"""

from __future__ import annotations

import types

import numpy as np
import pytest

pytest.importorskip("transformers")  # the double uses transformers' BatchFeature, as GR00T does

import torch  # noqa: E402

from deas_vla import Critic, CriticConfig, DeasError, ValueGuidedSampler  # noqa: E402
from deas_vla.adapters.base import draw_seed  # noqa: E402
from deas_vla.adapters.factory import as_adapter  # noqa: E402
from deas_vla.adapters.gr00t import POOLING, Gr00tAdapter, is_gr00t_policy, model_device  # noqa: E402
from tests.fixtures.gr00t_double import (  # noqa: E402
    ACTION_PARTS,
    DATASET_ACTION_ORDER,
    LANGUAGE_KEY,
    STATE_PARTS,
    ExternalRobotInferenceClient,
    Gr00tN16Policy,
    Gr00tSimPolicyWrapper,
    Gr00tTransform,
    PolicyClient,
    RLConfig,
    RobotInferenceClient,
    gr00t_obs,
    make_gr00t_policy,
    n16_obs,
    tokenize,
)

POLICY_ORDER = [f"action.{k}" for k in ACTION_PARTS]  # the policy's action_concat_order
DATASET_PARTS = [[k, ACTION_PARTS[k]] for k in DATASET_ACTION_ORDER]  # meta/modality.json order
STATE_RECORD = [[k, d] for k, d in STATE_PARTS.items()]  # what a GR00T LeRobot dataset's critic records
A, S, H = sum(ACTION_PARTS.values()), sum(STATE_PARTS.values()), 8


@pytest.fixture(scope="module")
def policy():
    return make_gr00t_policy()


@pytest.fixture(scope="module")
def n16():
    return Gr00tN16Policy()


def make_critic(fingerprint=None, horizon=4, state_dim=S, action_dim=A, metadata=None):
    """A tiny critic; its metadata records the state parts (``state_parts``) unless ``metadata`` is given."""
    torch.manual_seed(0)
    cfg = CriticConfig(
        embedding_dim=fingerprint["dim"] if fingerprint else 0,
        state_dim=state_dim,
        action_dim=action_dim,
        horizon=horizon,
        q_hidden=(32,),
        v_hidden=(16,),
        embedding_fingerprint=fingerprint,
        metadata={"state_parts": STATE_RECORD} if metadata is None else metadata,
    )
    return Critic(cfg).eval()


def seeded(seed):
    """A generator and the global-RNG seed the adapter will draw from it first."""
    g = torch.Generator().manual_seed(seed)
    return g, draw_seed(torch.Generator().set_state(g.get_state()))


def repeated(obs, n):
    """Each row ``n`` times (``b0 b0 b1 b1``), instructions as the array GR00T itself makes of them."""
    return {
        k: np.repeat(v, n, 0) if isinstance(v, np.ndarray) else np.repeat(np.array(v), n, 0)
        for k, v in obs.items()
    }


def reference(policy, obs, n, seed, order=POLICY_ORDER):
    """GR00T's own ``get_action`` on the repeated observation: ``(B, n, H, A)``."""
    torch.manual_seed(seed)
    out = policy.get_action(repeated(obs, n))
    b = len(obs[LANGUAGE_KEY])
    return torch.from_numpy(np.concatenate([out[k] for k in order], axis=-1).reshape(b, n, H, -1))


class Count:
    """Counts calls of ``obj.name`` (and the rows of the first argument, when it has a batch)."""

    def __init__(self, monkeypatch, obj, name, rows=lambda *a: None):
        self.rows = []
        original = getattr(obj, name)

        def spy(*args, **kwargs):
            self.rows.append(rows(*args))
            return original(*args, **kwargs)

        monkeypatch.setattr(obj, name, spy)


# ---- the double is as unforgiving as GR00T ---------------------------------------------------------
def test_the_double_splits_a_list_instruction_into_letters_like_gr00t():
    transform = Gr00tTransform(max_state_dim=4)
    data = {
        "video": np.zeros((2, 1, 1, 8, 8, 3), np.uint8),
        "state": torch.zeros(2, 1, 3),
        LANGUAGE_KEY: ["pick the red cube", "open the drawer"],
    }
    ids = transform(data)["eagle_input_ids"]
    assert ids[0, -1].item() == tokenize("p")[0] and ids[1, -1].item() == tokenize("i")[0]
    data[LANGUAGE_KEY] = np.array(["pick the red cube", "open the drawer"])
    ids = transform(dict(data))["eagle_input_ids"]
    assert ids[0, -4:].tolist() == tokenize("pick the red cube")


def test_the_double_pops_keys_and_refuses_tensors(policy):
    obs = gr00t_obs(2)
    policy.get_action(obs)  # GR00T converts in place and its transforms pop what they read
    assert not any(k.startswith(("video.", "state.")) for k in obs) and isinstance(
        obs[LANGUAGE_KEY], np.ndarray
    )
    obs = gr00t_obs(2)
    obs["state.eef_pos"] = torch.from_numpy(obs["state.eef_pos"])
    obs[LANGUAGE_KEY] = np.array(obs[LANGUAGE_KEY])
    with pytest.raises(ValueError, match="Expected type"):  # what a path around get_action meets
        policy.apply_transforms(obs)


# ---- N1.5 fast path ----------------------------------------------------------------------------
def test_fast_path_runs_the_backbone_once_and_the_head_on_repeated_features(policy, monkeypatch):
    adapter = as_adapter(policy)
    assert isinstance(adapter, Gr00tAdapter) and adapter.fast and adapter.api == "N1.5"
    assert adapter.action_keys == POLICY_ORDER and adapter.chunk_size == H
    backbone = []
    hook = policy.model.backbone.register_forward_hook(
        lambda m, a, out: backbone.append(len(out["backbone_features"]))
    )
    head = Count(
        monkeypatch, policy.model.action_head, "get_action", lambda f, a: f["backbone_features"].shape[0]
    )
    chunks = adapter.sample_chunks(gr00t_obs(2), 5, torch.Generator().manual_seed(0))
    assert chunks.shape == (2, 5, H, A)
    hook.remove()
    assert backbone == [2] and head.rows == [10]
    assert chunks.std(dim=1).mean() > 1e-3


@pytest.mark.parametrize(
    "form",
    ["list", "tuple", "array", "bare string", "tensors", "unbatched list", "unbatched string"],
)
def test_fast_path_equals_gr00t_get_action_whatever_the_instruction_form(policy, form):
    obs = gr00t_obs(None if form.startswith("unbatched") else 2)
    texts = list(obs[LANGUAGE_KEY])
    if form == "tuple":
        obs[LANGUAGE_KEY] = tuple(texts)
    elif form == "array":
        obs[LANGUAGE_KEY] = np.array(texts)
    elif form in ("bare string", "unbatched string"):
        obs[LANGUAGE_KEY], texts = texts[0], [texts[0]] * len(texts)
    elif form == "tensors":
        obs = {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in obs.items()}
    g, seed = seeded(11)
    ours = Gr00tAdapter(policy).sample_chunks(obs, 3, g)
    plain = gr00t_obs(None if form.startswith("unbatched") else 2)
    batched = {
        k: (v[None] if form.startswith("unbatched") else v) for k, v in plain.items() if k != LANGUAGE_KEY
    }
    expected = reference(policy, {**batched, LANGUAGE_KEY: texts}, 3, seed)
    torch.testing.assert_close(ours, expected, atol=1e-5, rtol=1e-5)


def test_the_callers_observation_is_left_as_it_was(policy):
    for fast in (True, False):
        obs = gr00t_obs(2)
        before = {k: (type(v), np.array(v).copy()) for k, v in obs.items()}
        adapter = Gr00tAdapter(policy, fast=fast, state_keys=list(STATE_PARTS))
        adapter.sample_and_embed(obs, 2) if fast else adapter.sample_chunks(obs, 2)
        adapter.state(obs, "observation.state")
        assert set(obs) == set(before)
        for k, (kind, value) in before.items():
            assert type(obs[k]) is kind and np.array_equal(np.array(obs[k]), value)


def test_per_call_path_makes_one_batched_call_and_matches_the_fast_path(policy, monkeypatch):
    fast = Gr00tAdapter(policy)
    slow = Gr00tAdapter(policy, fast=False)
    assert not slow.fast
    calls = Count(monkeypatch, policy, "get_action", lambda obs: len(obs[LANGUAGE_KEY]))
    obs = gr00t_obs(2)
    chunks = slow.sample_chunks(obs, 3, torch.Generator().manual_seed(5))
    assert calls.rows == [6] and chunks.shape == (2, 3, H, A)
    torch.testing.assert_close(chunks, fast.sample_chunks(obs, 3, torch.Generator().manual_seed(5)))
    unbatched = slow.sample_chunks(gr00t_obs(None), 3, torch.Generator().manual_seed(5))
    assert unbatched.shape == (1, 3, H, A) and calls.rows[-1] == 3


def test_binary_parts_come_back_thresholded(policy):
    chunks = Gr00tAdapter(policy).sample_chunks(gr00t_obs(2), 4, torch.Generator().manual_seed(0))
    for col in (6, 11):  # gripper, control_mode
        assert set(chunks[..., col].unique().tolist()) <= {0.0, 1.0}


def test_instruction_counts_are_checked(policy):
    adapter = Gr00tAdapter(policy)
    obs = gr00t_obs(2)
    obs[LANGUAGE_KEY] = ["a", "b", "c"]
    with pytest.raises(DeasError, match=r"holds 3 instruction\(s\).*expected 2 \(one per batch row\)"):
        adapter.sample_chunks(obs, 2)
    obs = gr00t_obs(None)
    obs[LANGUAGE_KEY] = ["a", "b"]
    with pytest.raises(DeasError, match="expected 1 \\(the observation is unbatched\\)"):
        adapter.sample_chunks(obs, 2)


# ---- the policy embedding ----------------------------------------------------------------------
def test_embedding_of_a_mixed_length_batch_equals_the_per_row_embeddings(policy):
    adapter = Gr00tAdapter(policy)
    obs = gr00t_obs(3)  # instructions of 4, 3 and 2 words: left padding in a batch
    rows = [{k: v[i : i + 1] for k, v in obs.items()} for i in range(3)]
    per_row = torch.cat([adapter.embed(r) for r in rows])
    torch.testing.assert_close(adapter.embed(obs), per_row)
    # the double really is batch-dependent: the masked mean of the padded batch differs
    batch = adapter._prepare(obs)
    features, _, _ = adapter._backbone(batch.data)
    padded = adapter._pooled(features)[0]
    assert (padded[1:] - per_row[1:]).abs().amax() > 1e-2
    same = gr00t_obs(2, instructions=("open the drawer",))  # equal lengths: no padding, one backbone run
    torch.testing.assert_close(
        adapter.embed(same),
        torch.cat([adapter.embed({k: v[i : i + 1] for k, v in same.items()}) for i in range(2)]),
    )
    fp = adapter.embedding_fingerprint()
    assert fp["pooling"] == POOLING and fp["dim"] == 16 and fp["source"] == "policy"


def test_embedding_does_not_disturb_the_candidates(policy):
    adapter = Gr00tAdapter(policy)
    obs = gr00t_obs(2)
    chunks, emb = adapter.sample_and_embed(obs, 3, torch.Generator().manual_seed(2))
    torch.testing.assert_close(chunks, adapter.sample_chunks(obs, 3, torch.Generator().manual_seed(2)))
    torch.testing.assert_close(emb, adapter.embed(obs))


def test_sampler_get_action_and_state_on_unbatched_obs(policy):
    adapter = Gr00tAdapter(policy)
    sampler = ValueGuidedSampler(
        policy, make_critic(fingerprint=adapter.embedding_fingerprint()), n=4, generator=0
    )
    obs = gr00t_obs(None)
    action = sampler.get_action(obs)
    assert list(action) == POLICY_ORDER and action["action.eef_pos"].shape == (4, 3)
    chosen = sampler.last_result.chunk[0].numpy()
    np.testing.assert_allclose(np.concatenate([action[k] for k in POLICY_ORDER], -1), chosen, rtol=1e-6)
    expected_state = np.concatenate([obs[f"state.{k}"][-1] for k in STATE_PARTS])
    np.testing.assert_allclose(sampler.adapter.state(obs, "observation.state")[0].numpy(), expected_state)
    assert sampler.get_action(gr00t_obs(2))["action.base_motion"].shape == (2, 4, 4)


# ---- the critic's part order -------------------------------------------------------------------
def test_parts_are_reordered_into_the_critics_column_order_and_back(policy):
    critic = make_critic(metadata={"action_parts": DATASET_PARTS, "state_parts": STATE_RECORD})
    adapter = Gr00tAdapter(policy)
    adapter.bind_critic(critic.config)
    assert adapter.action_keys == DATASET_ACTION_ORDER and adapter.action_dim == A
    obs = gr00t_obs(1)
    ours = adapter.sample_chunks(obs, 2, torch.Generator().manual_seed(0))
    default = Gr00tAdapter(policy).sample_chunks(obs, 2, torch.Generator().manual_seed(0))
    starts = np.cumsum([0, *ACTION_PARTS.values()])
    columns = {k: list(range(starts[i], starts[i + 1])) for i, k in enumerate(ACTION_PARTS)}
    permutation = [c for k in DATASET_ACTION_ORDER for c in columns[k]]
    torch.testing.assert_close(ours, default[..., permutation])
    parts = adapter.split_actions(ours[:, 0], obs)
    for k in ACTION_PARTS:
        np.testing.assert_allclose(parts[f"action.{k}"], default[:, 0, :, columns[k]].numpy())
    sampler = ValueGuidedSampler(adapter, critic, n=3, generator=0)
    action = sampler.get_action(obs)
    scored = sampler.last_result.chunk[0]  # in the critic's order: base_motion first
    np.testing.assert_allclose(action["action.base_motion"][0], scored[:, 0:4].numpy())
    np.testing.assert_allclose(action["action.eef_pos"][0], scored[:, 5:8].numpy())


def test_critic_parts_that_are_not_the_policys_are_refused(policy):
    adapter = Gr00tAdapter(policy)
    renamed = [["gripper_close" if k == "gripper" else k, d] for k, d in DATASET_PARTS]
    with pytest.raises(
        DeasError, match=r"trained on action parts .*gripper_close.* but GR00T N1.5 Gr00tPolicy has"
    ):
        adapter.bind_critic(CriticConfig(0, S, A, metadata={"action_parts": renamed}))
    wider = [[k, d + (k == "eef_rot")] for k, d in DATASET_PARTS]
    adapter.bind_critic(CriticConfig(0, S, A + 1, metadata={"action_parts": wider}))
    with pytest.raises(DeasError, match=r"'action.eef_rot' of width 3 but the critic was trained on"):
        adapter.sample_chunks(gr00t_obs(1), 2)
    keyed = Gr00tAdapter(policy, action_keys=POLICY_ORDER)
    with pytest.raises(DeasError, match="disagree with the order the critic was trained on"):
        keyed.bind_critic(CriticConfig(0, S, A, metadata={"action_parts": DATASET_PARTS}))
    with pytest.raises(DeasError, match=r"expected \[\[name, width\], ...\]"):
        adapter.bind_critic(CriticConfig(0, S, A, metadata={"action_parts": ["eef_pos"]}))


def test_state_parts_follow_the_critics_record(policy):
    adapter = Gr00tAdapter(policy)
    adapter.bind_critic(
        CriticConfig(
            0, S, A, metadata={"state_parts": [["gripper_qpos", 2], ["eef_pos", 3], ["eef_quat", 4]]}
        )
    )
    obs = gr00t_obs(2)
    expected = np.concatenate([obs[f"state.{k}"][:, -1] for k in ("gripper_qpos", "eef_pos", "eef_quat")], -1)
    np.testing.assert_allclose(adapter.state(obs, "observation.state").numpy(), expected)


def test_a_state_order_nobody_recorded_is_refused_not_guessed(policy):
    """A critic trained on HDF5 data (or comma-joined keys) records no state_parts: the 9 state values
    of another order have the same width, so the modality config's order is never assumed."""
    sampler = ValueGuidedSampler(policy, make_critic(metadata={}), n=2, generator=0)
    with pytest.raises(DeasError, match=r"critic records no state_parts .* pass state_keys="):
        sampler.get_action(gr00t_obs(1))
    order = ["gripper_qpos", "eef_quat", "eef_pos"]
    keyed = ValueGuidedSampler(policy, make_critic(metadata={}), n=2, generator=0, state_keys=order)
    keyed.get_action(gr00t_obs(1))
    obs = gr00t_obs(1)
    expected = np.concatenate([obs[f"state.{k}"][:, -1] for k in order], -1)
    np.testing.assert_allclose(keyed.adapter.state(obs, "observation.state").numpy(), expected)


# ---- N1.5 remote -------------------------------------------------------------------------------
def test_remote_client_makes_one_request_per_decision(policy):
    client = RobotInferenceClient(policy, encode_video=False)
    adapter = as_adapter(client)
    assert isinstance(adapter, Gr00tAdapter) and not adapter.fast and adapter.chunk_size == H
    assert client.server.requests == ["get_modality_config"]
    obs = gr00t_obs(2)
    obs["state.eef_pos"] = torch.from_numpy(obs["state.eef_pos"])  # tensors cannot be sent as they are
    chunks = adapter.sample_chunks(obs, 3, torch.Generator().manual_seed(0))
    assert chunks.shape == (2, 3, H, A) and client.server.requests == ["get_modality_config", "get_action"]
    assert chunks.std(dim=1).mean() > 1e-3
    sampler = ValueGuidedSampler(client, make_critic(), n=4)
    action = sampler.get_action(gr00t_obs(None))
    assert action["action.eef_pos"].shape == (4, 3) and client.server.requests.count("get_action") == 2
    assert adapter.embedding_fingerprint() is None
    fp = Gr00tAdapter(policy).embedding_fingerprint()
    with pytest.raises(DeasError, match="has no backbone embedding"):
        ValueGuidedSampler(client, make_critic(fingerprint=fp))
    with pytest.raises(DeasError, match="no in-process N1.5 model"):
        Gr00tAdapter(client, fast=True)


def _row(obs, i):
    """Row ``i`` of a batched N1.5 observation as an unbatched one (``(T, ...)``, a one-item instruction list)."""
    return {k: v[i].copy() if isinstance(v, np.ndarray) else [v[i]] for k, v in obs.items()}


def test_jpeg_client_gets_one_unbatched_request_per_candidate(policy):
    cv2 = pytest.importorskip("cv2")
    client = RobotInferenceClient(policy)
    assert client.encode_video  # later N1.5's default (gr00t/eval/robot.py)
    with pytest.raises((AttributeError, cv2.error)):  # OpenCV cannot JPEG-encode the 4-D items of a batch
        client.get_action(gr00t_obs(2))
    adapter = as_adapter(client)
    assert adapter.per_candidate and not adapter.fast
    obs = gr00t_obs(2)
    before = {k: np.array(v).copy() for k, v in obs.items()}
    torch.manual_seed(5)
    chunks = adapter.sample_chunks(obs, 3)
    assert chunks.shape == (2, 3, H, A) and client.server.requests.count("get_action") == 6
    assert chunks.std(dim=1).mean() > 1e-3
    assert all(np.array_equal(np.array(obs[k]), v) for k, v in before.items())  # the client rewrites its dict
    torch.manual_seed(5)  # the server's own draws: requests row 0 x 3, then row 1
    for _ in range(3):
        client.get_action(_row(obs, 0))
    answer = client.get_action(_row(obs, 1))  # squeezed: (H, d), (H,) for the one-dim parts
    expected = np.concatenate([np.asarray(answer[k]).reshape(H, -1) for k in POLICY_ORDER], -1)
    torch.testing.assert_close(chunks[1, 0], torch.from_numpy(expected.astype(np.float32)))
    sampler = ValueGuidedSampler(client, make_critic(), n=2)
    assert sampler.get_action(gr00t_obs(None))["action.eef_pos"].shape == (4, 3)


def test_external_client_needs_the_part_order_from_somewhere(policy):
    client = ExternalRobotInferenceClient(policy)
    assert is_gr00t_policy(client)
    with pytest.raises(DeasError, match="order of its action parts is unknown: pass action_keys="):
        Gr00tAdapter(client).sample_chunks(gr00t_obs(1), 2)
    with pytest.raises(DeasError, match="order of .*state parts .* is unknown: the critic records no state_parts"):
        Gr00tAdapter(client).state(gr00t_obs(1), "observation.state")
    keyed = Gr00tAdapter(client, action_keys=POLICY_ORDER)
    assert keyed.sample_chunks(gr00t_obs(2), 3).shape == (2, 3, H, A) and client.server.requests == [
        "get_action"
    ]
    bound = Gr00tAdapter(client)
    bound.bind_critic(CriticConfig(0, S, A, metadata={"action_parts": DATASET_PARTS}))
    assert bound.sample_chunks(gr00t_obs(1), 2).shape == (1, 2, H, A)


# ---- refusals -----------------------------------------------------------------------------------
def test_the_official_deas_best_of_n_policy_is_refused():
    deas = make_gr00t_policy(deas_head=RLConfig(num_samples=4, critic_action_horizon=4))
    message = r"official DEAS best-of-N action head DeasBestOfNHead .*num_samples=4, critic_action_horizon=4"
    with pytest.raises(DeasError, match=message):
        as_adapter(deas)
    with pytest.raises(DeasError, match=message):
        ValueGuidedSampler(deas, make_critic(), n=4)


def test_bad_gr00t_inputs(policy):
    adapter = Gr00tAdapter(policy)
    obs = gr00t_obs(1)
    del obs["video.wrist_view"]
    with pytest.raises(DeasError, match=r"missing \['video.wrist_view'\]"):
        adapter.sample_chunks(obs, 2)
    with pytest.raises(DeasError, match="N1.6's nested"):
        adapter.sample_chunks(n16_obs(1), 2)
    obs = gr00t_obs(1)
    obs["timestamp"] = 0.5
    with pytest.raises(DeasError, match="observation 'timestamp' is float"):
        adapter.sample_chunks(obs, 2)
    with pytest.raises(DeasError, match=f"action dim {A} but the critic was trained on action dim {A + 1}"):
        ValueGuidedSampler(policy, make_critic(action_dim=A + 1)).sample(gr00t_obs(1))
    with pytest.raises(DeasError, match=f"chunks of {H} steps, shorter than the critic's horizon H = 16"):
        ValueGuidedSampler(policy, make_critic(horizon=16))


# ---- N1.6 / N1.7 --------------------------------------------------------------------------------
def test_n16_policy_one_batched_call_decoded_as_gr00t_does(n16, monkeypatch):
    adapter = as_adapter(n16)
    assert isinstance(adapter, Gr00tAdapter) and adapter.api == "N1.6+" and not adapter.fast
    assert adapter.chunk_size == H
    calls = Count(
        monkeypatch, n16, "get_action", lambda obs, options=None: len(obs["language"][n16.language_key])
    )
    obs = n16_obs(2)
    g, seed = seeded(4)
    ours = adapter.sample_chunks(obs, 3, g)
    assert calls.rows == [6] and ours.shape == (2, 3, H, A)
    rep = {
        m: {
            k: (np.repeat(v, 3, 0) if isinstance(v, np.ndarray) else [x for x in v for _ in range(3)])
            for k, v in d.items()
        }
        for m, d in obs.items()
    }
    torch.manual_seed(seed)
    action, _ = n16.get_action(rep)
    expected = np.concatenate([action[k] for k in ACTION_PARTS], -1).reshape(2, 3, H, A)
    torch.testing.assert_close(ours, torch.from_numpy(expected))
    assert ours.std(dim=1).mean() > 1e-3
    obs["language"][n16.language_key] = ["pick it", "place it"]  # [str] per row is made [[str]]
    obs["state"]["eef_pos"] = torch.from_numpy(obs["state"]["eef_pos"])
    assert adapter.sample_chunks(obs, 2).shape == (2, 2, H, A)
    sampler = ValueGuidedSampler(n16, make_critic(), n=3, generator=0)
    action = sampler.get_action(n16_obs(2))
    assert list(action) == list(ACTION_PARTS) and action["eef_pos"].shape == (2, 4, 3)
    state = n16_obs(2)["state"]
    expected_state = np.concatenate([state[k][:, -1] for k in STATE_PARTS], -1)
    np.testing.assert_allclose(sampler.adapter.state(n16_obs(2), "observation.state").numpy(), expected_state)


def test_n16_client_and_sim_wrapper(n16):
    client = PolicyClient(n16)
    adapter = as_adapter(client)
    assert adapter.api == "N1.6+"
    assert adapter.sample_chunks(n16_obs(2), 3).shape == (2, 3, H, A)
    assert client.server.requests == ["get_modality_config", "get_action"]
    wrapped = PolicyClient(Gr00tSimPolicyWrapper(n16))
    flat = gr00t_obs(2)
    flat[n16.language_key] = flat.pop(LANGUAGE_KEY)
    sampler = ValueGuidedSampler(wrapped, make_critic(), n=3, generator=0)
    action = sampler.get_action(flat)
    assert sorted(action) == sorted(POLICY_ORDER) and action["action.base_motion"].shape == (2, 4, 4)
    assert wrapped.server.requests == ["get_modality_config", "get_action"]


class _Stop(Exception):
    pass


def test_the_model_device_is_found_through_the_sim_wrapper(monkeypatch):
    import deas_vla.adapters.gr00t as gr00t_module

    n16 = Gr00tN16Policy()
    wrapped = Gr00tSimPolicyWrapper(n16)
    assert not hasattr(wrapped, "model")  # GR00T's PolicyWrapper keeps the policy, not the model
    flat = gr00t_obs(2)
    flat[n16.language_key] = flat.pop(LANGUAGE_KEY)
    adapter = Gr00tAdapter(wrapped)
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    torch.testing.assert_close(adapter.sample_chunks(flat, 3, g()), adapter.sample_chunks(flat, 3, g()))
    assert model_device(RobotInferenceClient(make_gr00t_policy(), encode_video=False)) == torch.device("cpu")
    assert model_device(types.SimpleNamespace(model=torch.nn.Linear(2, 2, device="meta"))).type == "meta"
    n16.model.to("meta")  # where a GPU would be: the wrapper's model is wrapper.policy.model
    assert model_device(wrapped) == model_device(n16) == torch.device("meta")
    seen = []

    def spy(generator, device=None):
        seen.append(torch.device(device))
        raise _Stop

    monkeypatch.setattr(gr00t_module, "seeded_global_rng", spy)
    with pytest.raises(_Stop):
        Gr00tAdapter(wrapped).sample_chunks(flat, 2, g())
    assert seen == [torch.device("meta")]  # the sampler's seed reaches the model's device RNG
