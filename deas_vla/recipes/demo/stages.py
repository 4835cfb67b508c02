"""The training stages of ``deas-vla demo``, each reused when a rerun finds it done: the diffusion
base policy (scripted BC demos -> ``finetune`` from a fresh config), the critics (``train-critic``,
the QC trainer), ``score``, ``embed --encoder policy:<checkpoint>`` and the fine-tuned policies.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from functools import partial
from pathlib import Path
from typing import Any

from deas_vla.errors import DeasError
from deas_vla.recipes.demo.config import CRITIC_STAGES, FINETUNED, DemoConfig
from deas_vla.recipes.robosuite_env import ENV_STATE_KEY, RobosuiteEnv


def critic_done(path: Path) -> bool:
    return (path / "model.safetensors").is_file() and (path / "eval.json").is_file()


def critic_train_config(
    cfg: DemoConfig, dataset: Path, out: Path, horizon: int, embeddings: Path | None = None
) -> Any:
    """The ``train-critic`` settings every demo critic shares (on the object poses, or on the
    policy-feature cache ``embeddings``)."""
    from deas_vla.train import TrainConfig

    widths = (cfg.critic_width,) * cfg.critic_depth
    return TrainConfig(
        dataset=str(dataset),
        output=str(out),
        embedding_key=None if embeddings is not None else ENV_STATE_KEY,
        embeddings=None if embeddings is None else str(embeddings),
        horizon=horizon,
        steps=cfg.critic_steps,
        batch_size=cfg.batch_size,
        expectile=cfg.expectile,
        q_hidden=widths,
        v_hidden=widths,
        seed=cfg.critic_training_seed,
        save_every=max(250, cfg.critic_steps // 4),
        eval_every=cfg.critic_steps,
        resume=(out / "train_config.json").is_file(),
        progress=cfg.progress,
    )


def train_stage_critic(
    cfg: DemoConfig,
    dataset: Path,
    name: str,
    policy: Any = None,
    out: Path | None = None,
    embeddings: Path | None = None,
) -> Path:
    """Train (or resume, or reuse) the critic ``name`` (``deas``, ``h1`` or ``qc``) on ``dataset``;
    QC samples its bootstrap chunks from ``policy`` (the actor's chunk form)."""
    from deas_vla.train import train_critic

    out = out or cfg.run_dir / CRITIC_STAGES[name]
    if critic_done(out):
        return out
    if name == "qc":
        from deas_vla.recipes.qc import sampler_for, train_qc_critic

        tc = dataclasses.replace(critic_train_config(cfg, dataset, out, cfg.horizon), resume=False)
        sampler = sampler_for(policy, seed=cfg.critic_training_seed)
        return train_qc_critic(tc, sampler, cfg.qc_samples, policy_name=cfg.policy)
    horizon = cfg.horizon if name == "deas" else 1
    return train_critic(critic_train_config(cfg, dataset, out, horizon, embeddings))


def score_stage(cfg: DemoConfig, dataset: Path, critic: Path, out: Path) -> Path:
    """``deas-vla score`` of ``dataset`` by ``critic`` into ``out`` (reused when done)."""
    from deas_vla.score import SCORES_FILE, ScoreConfig, score_dataset

    if not (out / SCORES_FILE).is_file():
        score_dataset(ScoreConfig(dataset=str(dataset), critic=str(critic), output=str(out), progress=False))
    return out


def embed_stage(cfg: DemoConfig, dataset: Path, policy_dir: Path, out: Path) -> Path:
    """The base policy's frozen features of every frame of ``dataset``, as ``deas-vla embed
    --encoder policy:<policy_dir>`` writes them (resumed / reused)."""
    from deas_vla.embeddings.cache import write_embedding_cache
    from deas_vla.embeddings.factory import encoder_from_spec

    encoder = encoder_from_spec(f"policy:{policy_dir}", dataset=str(dataset), device="cpu")
    return write_embedding_cache(
        dataset, encoder, out, batch_size=64, resume=out.exists(), progress=cfg.progress
    )


def check_offscreen_gl() -> None:
    """Refuse ``--observation pixels`` with one line when no offscreen OpenGL context can be made."""
    backend = os.environ.get("MUJOCO_GL")
    if backend not in ("egl", "osmesa"):
        raise DeasError(
            f"--observation pixels renders camera images headless: set MUJOCO_GL=egl (or osmesa), "
            f"currently MUJOCO_GL={backend!r}"
        )
    try:
        import mujoco

        ctx = mujoco.GLContext(64, 64)
        ctx.make_current()
        ctx.free()
    except Exception as exc:  # mujoco raises bare errors when the EGL / OSMesa library is missing
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DeasError(
            f"--observation pixels: MUJOCO_GL={backend} cannot create an offscreen OpenGL context ({first}); "
            "install EGL (libegl1, a GPU driver or Mesa's software EGL) or use MUJOCO_GL=osmesa with libosmesa6"
        ) from exc


def collect_stage(
    cfg: DemoConfig, env: RobosuiteEnv, runner: Any, out: Path, episodes: int, **kw: Any
) -> Any:
    """``collect`` of ``episodes`` by ``runner`` into ``out`` (resumed / reused), in ``--workers``
    processes or Ray actors, each sent ``runner`` pickled; ``kw`` goes to ``collect``."""
    from deas_vla.recipes.parallel import episode_source
    from deas_vla.recipes.rollouts import collect

    source = episode_source(cfg, partial(RobosuiteEnv, env.config), runner, cfg.workers, cfg.threads)
    return collect(env, runner, out, episodes, progress=cfg.progress, episode_source=source, **kw)


def collect_base(cfg: DemoConfig, env: RobosuiteEnv, timer: Any, info: dict[str, Any]) -> None:
    """The diffusion base policy: scripted BC rollouts -> their successful episodes (the BC demos)
    -> ``finetune`` from a fresh config (mode bc)."""
    from deas_vla.recipes.demo.diffusion import TRAIN_INFO, train_policy, write_policy_config
    from deas_vla.recipes.rollouts import ChunkPolicyRunner, successful_episodes
    from deas_vla.recipes.scripted import ScriptedPolicy

    run = cfg.run_dir
    t0 = time.perf_counter()
    runner = ChunkPolicyRunner(ScriptedPolicy(cfg.task, seed=cfg.seed))
    res = collect_stage(
        cfg,
        env,
        runner,
        run / "bc_rollouts",
        cfg.bc_episodes,
        split="bc",
        policy_name="scripted",
        desc="collect BC rollouts (scripted)",
    )
    reused = res.resumed_from >= cfg.bc_episodes
    _, kept = successful_episodes(run / "bc_rollouts", run / "bc_demos")
    info.update(demos_success_rate=res.success_rate, demos=kept, bc_rollouts=cfg.bc_episodes)
    timer.done("collect BC demos", t0, reused=reused)
    t0 = time.perf_counter()
    out = run / "diffusion_policy"
    reused = (out / TRAIN_INFO).is_file()
    feats = env.features()
    config = write_policy_config(
        run / "diffusion_config",
        state_dim=feats["observation.state"]["shape"][0],
        env_dim=None if cfg.pixels else feats[ENV_STATE_KEY]["shape"][0],
        action_dim=env.action_dim,
        horizon=cfg.horizon,
        camera=cfg.camera if cfg.pixels else None,
        camera_size=cfg.camera_size,
    )
    train_policy(
        out,
        [run / "bc_demos"],
        cfg.bc_steps,
        policy_config=config,
        mode="bc",
        batch_size=cfg.bc_batch_size,
        seed=cfg.seed,
        progress=cfg.progress,
    )
    info.update(json.loads((out / TRAIN_INFO).read_text()))
    timer.done("train diffusion policy (BC, finetune from a fresh config)", t0, reused=reused)


def finetune_stages(cfg: DemoConfig, timer: Any) -> dict[str, dict[str, Any]]:
    """``bc-all``, ``filtered-bc`` and ``awr`` as the chosen methods need them (each ``finetune``
    from the base checkpoint, on the BC demos + rollouts); returns their ``train_info``."""
    from deas_vla.recipes.demo.diffusion import TRAIN_INFO, train_policy
    from deas_vla.recipes.rollouts import any_success, successful_episodes

    run = cfg.run_dir
    base, demos, data = run / "diffusion_policy", run / "bc_demos", run / "rollouts"
    infos: dict[str, dict[str, Any]] = {}
    for name in cfg.policies_needed():
        if name not in FINETUNED:
            continue
        out = run / FINETUNED[name]
        t0 = time.perf_counter()
        reused = (out / TRAIN_INFO).is_file()
        common = dict(policy=base, lr=cfg.finetune_lr, seed=cfg.seed, progress=cfg.progress)
        if name == "bc-all":
            train_policy(out, [demos, data], cfg.finetune_steps, mode="bc", **common)
        elif name == "filtered-bc":
            # no successful rollout at all: Filtered BC is BC on the demos alone
            sets = [demos] + (
                [successful_episodes(data, run / "rollouts_success")[0]] if any_success(data) else []
            )
            train_policy(out, sets, cfg.finetune_steps, mode="bc", **common)
        else:
            scores = score_stage(cfg, data, run / CRITIC_STAGES["deas"], run / "scores")
            train_policy(out, [demos, data], cfg.finetune_steps, scores=[scores], mode="awr", **common)
        infos[name] = json.loads((out / TRAIN_INFO).read_text())
        timer.done(f"fine-tune {name}", t0, reused=reused)
    return infos
