"""The diffusion base policy of the demo: a small LeRobot ``DiffusionPolicy`` on robosuite observations.

It is trained, and fine-tuned, only through the library's :func:`deas_vla.finetune.finetune`:
:func:`write_policy_config` writes the LeRobot ``config.json`` of a fresh policy (DDIM 10 steps,
U-Net 32/64/128; inputs ``observation.state`` and either ``observation.environment_state`` or one
camera through LeRobot's own ResNet-18 backbone with random initial weights), and
:func:`train_policy` runs ``finetune`` from that config (the base policy, by plain BC) or from a
checkpoint (the fine-tuned methods, with critic weights). :class:`DiffusionChunkPolicy` loads a
saved checkpoint as ``f(obs, n) -> (n, H, A)`` for rollouts and base runs, reseeded per episode,
with :meth:`~DiffusionChunkPolicy.sample_batch` for many observations at once.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from deas_vla.errors import require
from deas_vla.recipes.robosuite_env import ENV_STATE_KEY, IMAGE_PREFIX, STATE_KEY, lerobot_policy_batch

TRAIN_INFO = "train_info.json"


#: the U-Net's widths: the demo's (and the benchmarks') small diffusion policy
DOWN_DIMS = (32, 64, 128)
#: the U-Net halves the time axis once per width, so the horizon must be a multiple of this
HORIZON_MULTIPLE = 2 ** len(DOWN_DIMS)


def tiny_diffusion_config(horizon: int = 16, lr: float = 1e-3, warmup: int = 50, **fields: Any) -> Any:
    """The small LeRobot ``DiffusionConfig`` of the demo and the benchmarks: DDIM 10 steps, U-Net
    :data:`DOWN_DIMS`, one observation step, the whole chunk of ``horizon`` executed. ``fields``
    are more ``DiffusionConfig`` fields (e.g. ``input_features``; left out, LeRobot takes the
    features from the dataset)."""
    cfg_mod = require(
        "lerobot.policies.diffusion.configuration_diffusion", "lerobot", "the diffusion base policy"
    )
    return cfg_mod.DiffusionConfig(
        n_obs_steps=1,
        horizon=horizon,
        n_action_steps=horizon,
        drop_n_last_frames=0,
        down_dims=DOWN_DIMS,
        diffusion_step_embed_dim=32,
        noise_scheduler_type="DDIM",
        num_train_timesteps=100,
        num_inference_steps=10,
        optimizer_lr=lr,
        scheduler_warmup_steps=warmup,
        device="cpu",
        **fields,
    )


def diffusion_config(
    state_dim: int,
    env_dim: int | None,
    action_dim: int,
    horizon: int,
    camera: str | None = None,
    camera_size: int = 84,
    lr: float = 1e-3,
    warmup: int = 50,
) -> Any:
    """The demo's :func:`tiny_diffusion_config` on ``observation.state`` plus the object poses
    (``env_dim``) or one camera (``camera``: ``observation.images.<camera>``, ``(3, S, S)``, LeRobot's
    ResNet-18 with group norm, random initial weights, random crop to 90%)."""
    types = require("lerobot.configs.types", "lerobot", "the diffusion base policy")
    ft, pf = types.FeatureType, types.PolicyFeature
    inputs = {STATE_KEY: pf(ft.STATE, (state_dim,))}
    vision: dict[str, Any] = {}
    if camera is not None:
        inputs[IMAGE_PREFIX + camera] = pf(ft.VISUAL, (3, camera_size, camera_size))
        crop = int(round(0.9 * camera_size))
        vision = dict(
            vision_backbone="resnet18",
            pretrained_backbone_weights=None,
            use_group_norm=True,
            crop_shape=(crop, crop),
            crop_is_random=True,
            spatial_softmax_num_keypoints=32,
        )
    else:
        inputs[ENV_STATE_KEY] = pf(ft.ENV, (int(env_dim or 0),))
    return tiny_diffusion_config(
        horizon,
        lr,
        warmup,
        input_features=inputs,
        output_features={"action": pf(ft.ACTION, (action_dim,))},
        **vision,
    )


def write_policy_config(folder: str | Path, **kwargs: Any) -> Path:
    """Save :func:`diffusion_config` ``(**kwargs)`` as ``<folder>/config.json`` (LeRobot's own
    format, with ``"type": "diffusion"``) for ``finetune(policy_config=...)``; returns the file."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    diffusion_config(**kwargs)._save_pretrained(folder)
    return folder / "config.json"


def train_policy(
    output: str | Path,
    datasets: Sequence[str | Path],
    steps: int,
    *,
    policy: str | Path | None = None,
    policy_config: str | Path | None = None,
    scores: Sequence[str | Path] = (),
    mode: str = "bc",
    lr: float | None = None,
    batch_size: int = 64,
    seed: int = 0,
    progress: bool = True,
    dataset_share: Sequence[float] = (),
) -> Path:
    """Train with :func:`deas_vla.finetune.finetune` (weights by sampling) from a checkpoint
    (``policy``) or a fresh config (``policy_config``) on the mixed ``datasets``; frames of a
    dataset without ``scores`` weigh 1; ``dataset_share``: each dataset's share of every batch
    (``finetune --dataset-share``; empty: in proportion to frames x weights). A finished folder (``train_info.json``) is returned as it
    is; an interrupted one resumes from its newest checkpoint. Returns the LeRobot checkpoint folder."""
    from deas_vla.finetune import CONFIG_FILE, WEIGHTS_FILE, FinetuneConfig, finetune

    out = Path(output)
    if (out / TRAIN_INFO).is_file():
        return out
    cfg = FinetuneConfig(
        dataset=[str(d) for d in datasets],
        policy=None if policy is None else str(policy),
        policy_config=None if policy_config is None else str(policy_config),
        scores=[str(s) for s in scores],
        mode=mode,
        dataset_share=[float(x) for x in dataset_share],
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        seed=seed,
        device="cpu",
        save_every=max(100, steps // 4),
        log_every=max(1, min(50, steps)),
        output=str(out),
        resume=(out / CONFIG_FILE).is_file(),
        progress=progress,
    )
    finetune(cfg)
    weights = json.loads((out / WEIGHTS_FILE).read_text())
    info = {
        "datasets": [str(d) for d in datasets],
        "scores": [str(s) for s in scores],
        "mode": mode,
        "steps": steps,
        "from": "config" if policy is None else str(policy),
        "batch_shares": [n.get("batch_share") for n in weights["datasets"] if "dataset" in n],
        "frames": weights["stats"]["frames"],
        "ess_fraction": weights["stats"].get("ess_fraction"),
        "zero_fraction": weights["stats"].get("zero_fraction"),
    }
    (out / TRAIN_INFO).write_text(json.dumps(info, indent=2))
    return out


def train_policy_lerobot(
    output: str | Path,
    datasets: Sequence[str | Path],
    steps: int,
    *,
    policy: str | Path,
    lr: float,
    batch_size: int = 64,
    seed: int = 0,
) -> Path:
    """Fine-tune the checkpoint ``policy`` with LeRobot's own ``lerobot-train`` (the anchor rows
    of the demo's table, ``filtered-bc-lerobot``): the ``datasets`` merged into one first (LeRobot's
    ``merge_datasets``, next to ``output``), then ``lerobot-train --policy.path=policy`` with the
    same steps, batch size, learning rate and seed as :func:`train_policy`, and LeRobot's own
    choices otherwise (normalisation statistics of the merged data, its sampler, the policy's
    scheduler preset). Its ``checkpoints/last/pretrained_model`` becomes ``output``; an
    interrupted run starts again (its log is kept next to ``output``). Returns ``output``."""
    import shutil
    import subprocess
    import sys

    from deas_vla.errors import DeasError
    from deas_vla.recipes.rollouts import merged_dataset

    out = Path(output)
    if (out / TRAIN_INFO).is_file():
        return out
    merged = merged_dataset(datasets, out.with_name(out.name + "_data"))
    work = out.with_name(out.name + "_lerobot_train")
    log = out.with_name(out.name + "_lerobot_train.log")
    if work.exists():
        shutil.rmtree(work)
    cmd = [
        sys.executable, "-m", "lerobot.scripts.lerobot_train",
        f"--policy.path={policy}", "--policy.device=cpu", f"--policy.optimizer_lr={lr}",
        "--policy.push_to_hub=false", f"--dataset.repo_id=local/{merged.name}", f"--dataset.root={merged}",
        f"--steps={steps}", f"--batch_size={batch_size}", "--num_workers=0", f"--save_freq={steps}",
        f"--log_freq={max(1, min(50, steps))}", "--wandb.enable=false", f"--output_dir={work}", f"--seed={seed}",
    ]  # fmt: skip
    with open(log, "w") as f:
        done = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, check=False)
    made = work / "checkpoints" / "last" / "pretrained_model"
    if done.returncode != 0 or not (made / "model.safetensors").is_file():
        tail = log.read_text(errors="replace").strip().splitlines()[-3:]
        raise DeasError(
            f"lerobot-train exited with {done.returncode} fine-tuning {policy} on {merged} "
            f"(log: {log}): {' / '.join(tail)}"
        )
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(made, tmp)
    info = {
        "datasets": [str(d) for d in datasets],
        "merged": str(merged),
        "trainer": "lerobot-train",
        "mode": "bc",
        "steps": steps,
        "from": str(policy),
        "frames": json.loads((merged / "meta" / "info.json").read_text())["total_frames"],
    }
    (tmp / TRAIN_INFO).write_text(json.dumps(info, indent=2))
    if out.exists():
        shutil.rmtree(out)
    tmp.replace(out)
    shutil.rmtree(work)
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
        """``(n, H, A)`` chunks for one observation (an env observation, or a LeRobot batch of one)."""
        batch = obs if _is_batched(obs) else lerobot_policy_batch(obs)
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
