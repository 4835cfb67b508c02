"""The diffusion base policy of the demo: a small LeRobot ``DiffusionPolicy`` on robosuite state.

:func:`train_diffusion_bc` behaviour-clones it on the successful episodes of a rollout dataset
(DDIM 10 steps, U-Net 32/64/128, inputs ``observation.state`` and
``observation.environment_state``); :class:`DiffusionChunkPolicy` loads the saved checkpoint as
``f(obs, n) -> (n, H, A)`` for rollouts and base runs, reseeded per episode, with
:meth:`~DiffusionChunkPolicy.sample_batch` for many observations at once.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from deas_vla.errors import DeasError, require
from deas_vla.recipes.robosuite_env import ENV_STATE_KEY, STATE_KEY, as_policy_batch


def _diffusion_config(state_dim: int, env_dim: int, action_dim: int, horizon: int) -> Any:
    cfg_mod = require(
        "lerobot.policies.diffusion.configuration_diffusion", "lerobot", "the diffusion base policy"
    )
    types = require("lerobot.configs.types", "lerobot", "the diffusion base policy")
    ft, pf = types.FeatureType, types.PolicyFeature
    return cfg_mod.DiffusionConfig(
        input_features={STATE_KEY: pf(ft.STATE, (state_dim,)), ENV_STATE_KEY: pf(ft.ENV, (env_dim,))},
        output_features={"action": pf(ft.ACTION, (action_dim,))},
        n_obs_steps=1,
        horizon=horizon,
        n_action_steps=horizon,
        drop_n_last_frames=0,
        down_dims=(32, 64, 128),
        diffusion_step_embed_dim=32,
        noise_scheduler_type="DDIM",
        num_train_timesteps=100,
        num_inference_steps=10,
        optimizer_lr=1e-3,
        device="cpu",
    )


def _chunk_targets(action: np.ndarray, starts: np.ndarray, lengths: np.ndarray, horizon: int):
    """Rows of every frame of the given episodes and their ``(T, H, A)`` action chunks, padded by
    repeating the episode's last action, with the ``(T, H)`` pad mask."""
    rows, chunks, pads = [], [], []
    for s, n in zip(starts, lengths, strict=True):
        idx = np.arange(n)[:, None] + np.arange(horizon)[None, :]
        pads.append(idx >= n)
        chunks.append(action[s + np.minimum(idx, n - 1)])
        rows.append(s + np.arange(n))
    return np.concatenate(rows), np.concatenate(chunks), np.concatenate(pads)


def train_diffusion_bc(
    dataset: str | Path,
    output: str | Path,
    steps: int,
    horizon: int = 16,
    batch_size: int = 64,
    seed: int = 0,
    progress: bool = True,
) -> Path:
    """Behaviour-clone a small LeRobot ``DiffusionPolicy`` on the successful episodes of ``dataset``.

    Saves the policy and its pre/post processors at ``output`` (LeRobot's ``save_pretrained``:
    config.json + model.safetensors + processor files) and returns that folder.
    """
    import torch
    from tqdm.auto import tqdm

    from deas_vla.data.load import load_rollouts

    factory = require("lerobot.policies.factory", "lerobot", "the diffusion base policy")
    modeling = require(
        "lerobot.policies.diffusion.modeling_diffusion", "lerobot", "the diffusion base policy"
    )
    r = load_rollouts(dataset, embedding_key=ENV_STATE_KEY)
    ep_success = np.logical_or.reduceat(r.success, r.episode_starts) if r.success is not None else None
    if ep_success is None or not ep_success.any():
        raise DeasError(f"{dataset}: no successful episode to behaviour-clone (next.success never true)")
    keep = np.flatnonzero(ep_success)
    rows, chunks, pads = _chunk_targets(r.action, r.episode_starts[keep], r.episode_lengths[keep], horizon)
    state, env_state = r.state[rows], r.embedding[rows]
    cfg = _diffusion_config(r.state_dim, r.embedding.shape[1], r.action_dim, horizon)

    def stats(x: np.ndarray) -> dict[str, np.ndarray]:
        x = x.reshape(-1, x.shape[-1]).astype(np.float32)
        return {"mean": x.mean(0), "std": x.std(0) + 1e-6, "min": x.min(0), "max": x.max(0)}

    dataset_stats = {STATE_KEY: stats(state), ENV_STATE_KEY: stats(env_state), "action": stats(chunks)}
    torch.manual_seed(seed)
    policy = modeling.DiffusionPolicy(cfg)
    pre, post = factory.make_pre_post_processors(cfg, dataset_stats=dataset_stats)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.optimizer_lr, weight_decay=cfg.optimizer_weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps)
    gen = np.random.default_rng(seed)
    tensors = {
        STATE_KEY: torch.from_numpy(state[:, None].astype(np.float32)),
        ENV_STATE_KEY: torch.from_numpy(env_state[:, None].astype(np.float32)),
        "action": torch.from_numpy(chunks.astype(np.float32)),
        "action_is_pad": torch.from_numpy(pads),
    }
    policy.train()
    bar = tqdm(range(steps), desc="train diffusion (BC)", disable=not progress, leave=False)
    for _ in bar:
        pick = torch.from_numpy(gen.integers(0, len(rows), batch_size))
        batch = pre({k: v[pick] for k, v in tensors.items()})
        loss, _ = policy.forward(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        bar.set_postfix(loss=f"{loss.item():.3f}")
    bar.close()
    policy.eval()
    out = Path(output)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    (out / "bc_info.json").write_text(
        json.dumps(
            {"dataset": str(dataset), "episodes": int(len(keep)), "frames": int(len(rows)), "steps": steps}
        )
    )
    return out


class DiffusionChunkPolicy:
    """A trained LeRobot diffusion policy as ``f(obs, n) -> (n, H, A)`` for rollouts and the base runs.

    Sampling goes through the same adapter the sampler builds for it, with a per-episode generator.
    """

    def __init__(self, path: str | Path) -> None:
        import torch

        from deas_vla.adapters.lerobot import make_lerobot_adapter

        factory = require("lerobot.policies.factory", "lerobot", "the diffusion base policy")
        modeling = require(
            "lerobot.policies.diffusion.modeling_diffusion", "lerobot", "the diffusion base policy"
        )
        self.policy = modeling.DiffusionPolicy.from_pretrained(str(path)).eval()
        self.preprocessor, self.postprocessor = factory.make_pre_post_processors(
            self.policy.config, pretrained_path=str(path)
        )
        self.adapter = make_lerobot_adapter(
            self.policy, preprocessor=self.preprocessor, postprocessor=self.postprocessor
        )
        self.generator = torch.Generator().manual_seed(0)

    def reseed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))
        self.adapter.reset()

    def __call__(self, obs: dict[str, Any], n: int = 1, generator: Any = None) -> np.ndarray:
        batch = obs if _is_batched(obs) else as_policy_batch(obs)
        chunks = self.adapter.sample_chunks(batch, n, generator or self.generator)
        return chunks[0].numpy()

    def sample_batch(self, obs: dict[str, np.ndarray], n: int, generator: Any = None) -> np.ndarray:
        """``(B, n, H, A)`` chunks for ``B`` observations ``{key: (B, D)}`` in one batched call."""
        import torch

        batch = {k: torch.as_tensor(np.asarray(v, dtype=np.float32)) for k, v in obs.items()}
        self.adapter.reset()
        return self.adapter.sample_chunks(batch, n, generator or self.generator).numpy()


def _is_batched(obs: dict[str, Any]) -> bool:
    x = obs.get(STATE_KEY)
    return hasattr(x, "ndim") and x.ndim == 2 and not isinstance(x, np.ndarray)
