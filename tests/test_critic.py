import json

import pytest
import torch

from deas_vla import Critic, CriticConfig, DeasError


def _critic(**kw) -> Critic:
    torch.manual_seed(0)
    cfg = dict(
        embedding_dim=6,
        state_dim=3,
        action_dim=2,
        horizon=4,
        q_hidden=(32, 32),
        v_hidden=(16,),
        v_min=-5,
        v_max=1,
    )
    return Critic(CriticConfig(**{**cfg, **kw}))


def test_score_is_min_over_heads_of_expected_value():
    c = _critic(num_q=3)
    e, p, a = torch.randn(5, 6), torch.randn(5, 3), torch.randn(5, 7, 4, 2)
    s = c.score(e, p, a)
    assert s.shape == (5, 7)
    per_head = c.hl.to_value(c.q_logits(e, p, a))  # (E, B, N)
    assert per_head.shape == (3, 5, 7)
    assert torch.allclose(s, per_head.min(0).values)
    assert not torch.allclose(per_head[0], per_head[1])  # heads are independent


def test_shared_first_layer_equals_scoring_each_candidate_alone():
    c = _critic()
    e, p, a = torch.randn(4, 6), torch.randn(4, 3), torch.randn(4, 5, 4, 2)
    together = c.score(e, p, a)
    alone = torch.stack([c.score(e, p, a[:, i : i + 1])[:, 0] for i in range(5)], 1)
    assert torch.allclose(together, alone, atol=1e-5)


def test_normalisation_is_applied_and_saved(tmp_path):
    c = _critic()
    e, p, a = torch.randn(3, 6), torch.randn(3, 3), torch.randn(3, 2, 4, 2)
    before = c.score(e, p, a)
    c.set_normalization("action", torch.tensor([1.0, -2.0]), torch.tensor([3.0, 0.5]))
    after = c.score(e, p, a)
    assert not torch.allclose(before, after)
    c.save_pretrained(tmp_path)
    assert {f.name for f in tmp_path.iterdir()} == {"config.json", "model.safetensors", "README.md"}
    loaded = Critic.from_pretrained(tmp_path)
    assert torch.allclose(loaded.score(e, p, a), after)
    assert torch.allclose(loaded.value(e, p), c.value(e, p))
    assert json.loads((tmp_path / "config.json").read_text())["q_hidden"] == [32, 32]


def test_zero_dim_embedding_and_state_only_critic():
    c = _critic(embedding_dim=0)
    assert c.score(None, torch.randn(2, 3), torch.randn(2, 3, 4, 2)).shape == (2, 3)
    assert c.value(torch.zeros(2, 0), torch.randn(2, 3)).shape == (2,)


def test_shape_errors_name_the_expected_shape():
    c = _critic()
    with pytest.raises(DeasError, match=r"chunks of shape \(B, N, 4, 2\)"):
        c.score(torch.randn(2, 6), torch.randn(2, 3), torch.randn(2, 3, 5, 2))
    with pytest.raises(DeasError, match=r"embedding of shape \(B, 6\)"):
        c.score(torch.randn(2, 5), torch.randn(2, 3), torch.randn(2, 3, 4, 2))


def test_from_pretrained_errors_name_the_file(tmp_path):
    with pytest.raises(DeasError, match="config.json"):
        Critic.from_pretrained(tmp_path)
    _critic().save_pretrained(tmp_path)
    (tmp_path / "model.safetensors").write_bytes(b"\x00" * 10)
    with pytest.raises(DeasError, match="model.safetensors"):
        Critic.from_pretrained(tmp_path)
    other = tmp_path / "other"
    _critic(q_hidden=(8,)).save_pretrained(other)
    cfg = json.loads((other / "config.json").read_text())
    cfg["q_hidden"] = [32, 32]
    (other / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(DeasError, match="does not match"):
        Critic.from_pretrained(other)


def test_invalid_config_is_rejected():
    with pytest.raises(DeasError, match="action_dim"):
        CriticConfig(embedding_dim=1, state_dim=1, action_dim=0)


def test_batch_size_disagreement_is_a_clear_error():
    c = _critic()
    with pytest.raises(DeasError, match="disagree on the batch size"):
        c.score(torch.randn(2, 6), torch.randn(4, 3), torch.randn(4, 3, 4, 2))
    with pytest.raises(DeasError, match="disagree on the batch size"):
        c.score(torch.randn(4, 6), torch.randn(4, 3), torch.randn(5, 3, 4, 2))
    state_free = _critic(embedding_dim=0, state_dim=0)
    assert state_free.score(None, None, torch.randn(3, 2, 4, 2)).shape == (3, 2)


def test_constant_training_column_does_not_amplify_inference_noise():
    c = _critic()
    c.set_normalization("state", torch.tensor([0.0, 5.0, 1.0]), torch.tensor([1.0, 0.0, 1e-7]))
    assert c.state_std.tolist() == [1.0, 1.0, 1.0]


def test_unexpected_tensors_in_the_weights_file_are_named(tmp_path):
    from safetensors.torch import load_file, save_file

    _critic().save_pretrained(tmp_path)
    state = load_file(str(tmp_path / "model.safetensors"))
    state["stray.weight"] = torch.zeros(1)
    save_file(state, str(tmp_path / "model.safetensors"))
    with pytest.raises(DeasError, match=r"unexpected \['stray.weight'\]"):
        Critic.from_pretrained(tmp_path)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without a GPU")
def test_cuda_without_a_gpu_is_named_as_the_device_not_as_a_damaged_file(tmp_path):
    _critic().save_pretrained(tmp_path)
    with pytest.raises(DeasError, match="device cuda: torch sees no CUDA GPU") as info:
        Critic.from_pretrained(tmp_path, device="cuda")
    assert "safetensors" not in str(info.value)
    assert Critic.from_pretrained(tmp_path, device="cpu").config.horizon == 4
