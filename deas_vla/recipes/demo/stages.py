"""The stages of ``deas-vla demo`` as data: one :class:`Stage` record per stage, in run order
(:data:`STAGES`), and one :class:`CriticKind` per critic the methods can ask for (:data:`CRITICS`).

A stage record says which folder of the run it writes, the label its wall time is reported under,
what its output depends on (the stage cache, :mod:`deas_vla.recipes.stage_cache`, redoes it when
that changes), when the chosen settings need it, how to tell it was finished before, and the
function that makes it (reusing or resuming what is there). The demo runs the needed records in
order (:func:`run_stages`); the report reads what they return.

Adding a fine-tuned policy is one :func:`finetune_stage` record here (plus its method in
:data:`deas_vla.recipes.methods.METHODS`, whose ``policy`` is the record's ``policy``); adding a
critic kind is one :class:`CriticKind` in :data:`CRITICS` (a method's ``critic`` names it).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deas_vla.errors import DeasError
from deas_vla.recipes.robosuite_env import ENV_STATE_KEY, RobosuiteEnv
from deas_vla.recipes.stage_cache import StageTimer, read_json

if TYPE_CHECKING:
    from deas_vla.recipes.demo.config import DemoConfig

Settings = Callable[["DemoConfig"], dict[str, Any]]

#: what the pixel critics read (``--critic-encoder``) -> the suffix of the embedding and critic
#: folders: ``policy``, the base policy's own frozen features (``embed --encoder policy:<checkpoint>``,
#: the folders every run has used); ``efficientnet-lite0``, frozen ImageNet EfficientNet-Lite0
#: features of the camera (:mod:`deas_vla.embeddings.efficientnet`)
CRITIC_ENCODERS: dict[str, str] = {"policy": "", "efficientnet-lite0": "_efficientnet_lite0"}


# ---- what each stage's output depends on (each includes the stages before it) --------------------
def env_settings(c: DemoConfig) -> dict[str, Any]:
    env = {"task": c.task, "max_steps": c.max_steps, "policy": c.policy, "seed": c.seed, "observation": c.observation}
    return env | ({"camera": c.camera, "camera_size": c.camera_size} if c.pixels else {})


def demo_settings(c: DemoConfig) -> dict[str, Any]:
    return env_settings(c) | {"bc_episodes": c.bc_episodes}


def bc_settings(c: DemoConfig) -> dict[str, Any]:
    bc = demo_settings(c) | {"bc_steps": c.bc_steps, "horizon": c.horizon, "trainer": "finetune"}
    # recorded only when it differs from 64, so a record without the key means 64
    return bc | ({"bc_batch_size": c.bc_batch_size} if c.bc_batch_size != 64 else {})


def rollout_settings(c: DemoConfig) -> dict[str, Any]:
    return (bc_settings(c) if c.policy == "diffusion" else env_settings(c)) | {"episodes": c.episodes}


def encoder_settings(c: DemoConfig) -> dict[str, Any]:
    """The critics' features, recorded only when they are not the base policy's own, so a record
    without the key means ``policy``."""
    return {"critic_encoder": c.critic_encoder} if c.pixels and c.critic_encoder != "policy" else {}


def encoder_suffix(c: DemoConfig) -> str:
    """The suffix of the embedding and critic folders of ``--critic-encoder`` (``""`` for ``policy``)."""
    return CRITIC_ENCODERS[c.critic_encoder] if c.pixels else ""


def embedding_settings(c: DemoConfig) -> dict[str, Any]:
    return rollout_settings(c) | encoder_settings(c)


def critic_settings(c: DemoConfig) -> dict[str, Any]:
    # the critic seed is recorded only when it is not --seed, so a record without it means --seed
    seed = {"critic_seed": c.critic_seed} if c.critic_seed not in (None, c.seed) else {}
    return embedding_settings(c) | seed | {
        "critic_steps": c.critic_steps,
        "critic_width": c.critic_width,
        "critic_depth": c.critic_depth,
        "batch_size": c.batch_size,
    }


def finetune_settings(c: DemoConfig) -> dict[str, Any]:
    share = {} if c.finetune_demo_share is None else {"finetune_demo_share": c.finetune_demo_share}
    return {"finetune_steps": c.finetune_steps, "finetune_lr": c.finetune_lr} | share


# ---- the records ------------------------------------------------------------------------------------
@dataclass
class DemoRun:
    """What the stages of one run share: its settings, the env, and what each stage returned (by
    folder), which the report reads."""

    cfg: DemoConfig
    env: RobosuiteEnv
    made: dict[str, Any] = field(default_factory=dict)

    @property
    def dir(self) -> Path:
        return self.cfg.run_dir

    @property
    def embeddings(self) -> Path | None:
        """The feature cache the critics read (``--observation pixels``), else ``None``."""
        return self.dir / embeddings_folder(self.cfg) if self.cfg.pixels else None


def embeddings_folder(c: DemoConfig) -> str:
    """``embeddings`` (the base policy's features) or ``embeddings_<encoder>`` (``--critic-encoder``)."""
    return "embeddings" + encoder_suffix(c)


def _embed_label(c: DemoConfig) -> str:
    features = "EfficientNet-Lite0 features" if encoder_suffix(c) else "policy features"
    return f"embed rollouts ({features})"


def _format(name: str | Callable[[DemoConfig], str], cfg: DemoConfig) -> str:
    return name(cfg) if callable(name) else name.format(**vars(cfg))


@dataclass(frozen=True)
class Stage:
    """One stage of the demo.

    ``folder`` and ``label`` are formatted with the settings (``"policy_{policy}"``), or functions
    of them; ``run`` makes (or resumes, or reuses) ``<run>/<folder>`` and returns what the report
    reads of it; ``done(run, folder)`` says it was finished before this run (its earlier wall time
    is kept); ``extra``: the other folders it writes, each with what it depends on; ``policy``: the
    policy it makes (a method's ``policy``); ``uses``: the critic kinds it reads.
    """

    folder: str | Callable[[DemoConfig], str]
    label: str | Callable[[DemoConfig], str]
    settings: Settings
    run: Callable[[DemoRun], Any]
    needed: Callable[[DemoConfig], bool]
    done: Callable[[DemoRun, Path], bool]
    extra: tuple[tuple[str, Settings], ...] = ()
    policy: str | None = None
    uses: tuple[str, ...] = ()

    def folder_in(self, cfg: DemoConfig) -> str:
        return _format(self.folder, cfg)

    def label_in(self, cfg: DemoConfig) -> str:
        return _format(self.label, cfg)

    def outputs(self, cfg: DemoConfig) -> dict[str, dict[str, Any]]:
        """Every folder this stage writes -> what it depends on."""
        return {self.folder_in(cfg): self.settings(cfg), **{name: s(cfg) for name, s in self.extra}}


@dataclass(frozen=True)
class CriticKind:
    """One critic the methods can ask for: ``name`` is a method's ``critic``; ``label`` names it in
    the report; ``chunk``: it scores whole chunks of ``--horizon`` actions (else one action, H = 1);
    ``target``: ``v`` (DEAS's detached V, :func:`deas_vla.train.train_critic`) or ``qc`` (the max over
    the actor's chunks at s_(t+H), :mod:`deas_vla.recipes.qc`); ``folder`` and ``stage`` (its stage's
    label) are formatted with the settings and ``h``, its horizon; the folder ends in the
    ``--critic-encoder`` suffix (:data:`CRITIC_ENCODERS`)."""

    name: str
    label: str
    chunk: bool
    target: str
    folder: str
    stage: str

    def horizon(self, cfg: DemoConfig) -> int:
        return cfg.horizon if self.chunk else 1

    def folder_in(self, cfg: DemoConfig) -> str:
        return self.folder.format(h=self.horizon(cfg)) + encoder_suffix(cfg)

    def stage_in(self, cfg: DemoConfig) -> str:
        on = " on EfficientNet-Lite0 features" if encoder_suffix(cfg) else ""
        return self.stage.format(h=self.horizon(cfg)) + on

    def settings(self, cfg: DemoConfig) -> dict[str, Any]:
        if self.target == "qc":  # no expectile: QC's target does not use V
            actor = rollout_settings(cfg) | finetune_settings(cfg) if cfg.fine_tunes else {}
            return critic_settings(cfg) | {"horizon": cfg.horizon, "qc_samples": cfg.qc_samples, "actor": actor}
        return critic_settings(cfg) | {"expectile": cfg.expectile, "horizon": self.horizon(cfg)}


CRITICS: dict[str, CriticKind] = {
    k.name: k
    for k in (
        CriticKind("deas", "DEAS critic", True, "v", "critic_h{h}", "train DEAS critic (H={h})"),
        CriticKind("h1", "H=1 critic", False, "v", "critic_h{h}", "train H=1 critic"),
        CriticKind("qc", "QC critic", True, "qc", "critic_qc", "train QC critic"),
    )
}


def critic_dir(cfg: DemoConfig, name: str) -> Path:
    """The folder of the critic kind ``name`` in the run."""
    return cfg.run_dir / CRITICS[name].folder_in(cfg)


# ---- done checks ------------------------------------------------------------------------------------
def critic_done(path: Path) -> bool:
    return (path / "model.safetensors").is_file() and (path / "eval.json").is_file()


def _trained(run: DemoRun, path: Path) -> bool:
    from deas_vla.recipes.demo.diffusion import TRAIN_INFO

    return (path / TRAIN_INFO).is_file()


def _collected(count: Callable[[DemoConfig], int]) -> Callable[[DemoRun, Path], bool]:
    def done(run: DemoRun, path: Path) -> bool:
        from deas_vla.recipes.rollouts import collected_episodes

        return collected_episodes(path) >= count(run.cfg)

    return done


# ---- what the stages do -----------------------------------------------------------------------------
def critic_train_config(
    cfg: DemoConfig, dataset: Path, out: Path, horizon: int, embeddings: Path | None = None
) -> Any:
    """The ``train-critic`` settings every demo critic shares (on the object poses, or on the
    feature cache ``embeddings``)."""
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
    """Train (or resume, or reuse) the critic kind ``name`` on ``dataset``; a ``qc`` critic
    samples its bootstrap chunks from ``policy`` (the actor's chunk form)."""
    from deas_vla.train import train_critic

    kind = CRITICS[name]
    out = out or critic_dir(cfg, name)
    if critic_done(out):
        _check_stored_critic(out)
        return out
    if kind.target == "qc":
        return _train_qc(critic_train_config(cfg, dataset, out, kind.horizon(cfg)), cfg, policy)
    return train_critic(critic_train_config(cfg, dataset, out, kind.horizon(cfg), embeddings))


def _train_qc(tc: Any, cfg: DemoConfig, policy: Any) -> Path:
    """The QC critic: the actor's chunk table at every frame training needs (reused when made with
    the same settings), then ``train-critic`` bootstrapping from the best of those chunks."""
    from deas_vla.recipes.qc import sampler_for, write_policy_chunks
    from deas_vla.train import train_critic

    table = write_policy_chunks(
        tc,
        sampler_for(policy, seed=cfg.critic_training_seed),
        cfg.qc_samples,
        Path(tc.output) / "policy_chunks.safetensors",
        policy_name=cfg.policy,
    )
    return train_critic(dataclasses.replace(tc, bootstrap="policy-max", policy_chunks=str(table)))


def _check_stored_critic(folder: Path) -> None:
    """Refuse a critic an earlier run left that no longer loads (a file cut short), before any
    stage or evaluation process uses it."""
    from deas_vla.critic import Critic

    try:
        Critic.from_pretrained(folder)
    except DeasError as exc:
        raise DeasError(f"{exc} (a critic an earlier run trained: delete {folder} to train it again)") from None


def _train_critic(name: str, run: DemoRun) -> Path:
    cfg = run.cfg
    policy = None
    if CRITICS[name].target == "qc":
        from deas_vla.recipes.demo.workbench import policy_handle, policy_sources
        from deas_vla.recipes.methods import ACTOR

        actor = policy_sources(cfg)[ACTOR if cfg.fine_tunes else "base"]
        policy = policy_handle(actor, cfg.task, cfg.seed).chunk
    return train_stage_critic(cfg, run.dir / "rollouts", name, policy, embeddings=run.embeddings)


def score_stage(cfg: DemoConfig, dataset: Path, critic: Path, out: Path) -> Path:
    """``deas-vla score`` of ``dataset`` by ``critic`` into ``out`` (reused when done)."""
    from deas_vla.score import SCORES_FILE, ScoreConfig, score_dataset

    if not (out / SCORES_FILE).is_file():
        score_dataset(ScoreConfig(dataset=str(dataset), critic=str(critic), output=str(out), progress=False))
    return out


def embed_spec(cfg: DemoConfig) -> str:
    """The ``deas-vla embed --encoder`` spec of the features the pixel critics read."""
    return f"policy:{cfg.run_dir / 'diffusion_policy'}" if cfg.critic_encoder == "policy" else cfg.critic_encoder


def _embed(run: DemoRun) -> Path:
    """The frozen features of every rollout frame (the base policy's, or ``--critic-encoder``'s),
    as ``deas-vla embed --encoder <spec>`` writes them (resumed / reused)."""
    from deas_vla.embeddings.cache import write_embedding_cache
    from deas_vla.embeddings.factory import encoder_from_spec

    data, out = run.dir / "rollouts", run.dir / embeddings_folder(run.cfg)
    encoder = encoder_from_spec(embed_spec(run.cfg), dataset=str(data), device="cpu")
    return write_embedding_cache(data, encoder, out, batch_size=64, resume=out.exists(), progress=run.cfg.progress)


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


def _collect_bc(run: DemoRun) -> dict[str, Any]:
    """The BC demos: scripted rollouts on BC seeds, then their successful episodes."""
    from deas_vla.recipes.rollouts import ChunkPolicyRunner, successful_episodes
    from deas_vla.recipes.scripted import ScriptedPolicy

    cfg = run.cfg
    runner = ChunkPolicyRunner(ScriptedPolicy(cfg.task, seed=cfg.seed))
    res = collect_stage(
        cfg,
        run.env,
        runner,
        run.dir / "bc_rollouts",
        cfg.bc_episodes,
        split="bc",
        policy_name="scripted",
        desc="collect BC rollouts (scripted)",
    )
    _, kept = successful_episodes(run.dir / "bc_rollouts", run.dir / "bc_demos")
    return {"demos_success_rate": res.success_rate, "demos": kept, "bc_rollouts": cfg.bc_episodes}


def _train_base(run: DemoRun) -> dict[str, Any]:
    """The diffusion base policy: ``finetune`` from a fresh config (mode bc) on the BC demos."""
    from deas_vla.recipes.demo.diffusion import train_policy, write_policy_config

    cfg, env = run.cfg, run.env
    out = run.dir / "diffusion_policy"
    feats = env.features()
    config = write_policy_config(
        run.dir / "diffusion_config",
        state_dim=feats["observation.state"]["shape"][0],
        env_dim=None if cfg.pixels else feats[ENV_STATE_KEY]["shape"][0],
        action_dim=env.action_dim,
        horizon=cfg.horizon,
        camera=cfg.camera if cfg.pixels else None,
        camera_size=cfg.camera_size,
    )
    train_policy(
        out,
        [run.dir / "bc_demos"],
        cfg.bc_steps,
        policy_config=config,
        mode="bc",
        batch_size=cfg.bc_batch_size,
        seed=cfg.seed,
        progress=cfg.progress,
    )
    return _train_info(out)


def _collect(run: DemoRun) -> Any:
    from deas_vla.recipes.demo.workbench import SourceRunner, policy_sources

    cfg = run.cfg
    runner = SourceRunner(policy_sources(cfg)["base"], cfg.task, cfg.seed)
    return collect_stage(
        cfg,
        run.env,
        runner,
        run.dir / "rollouts",
        cfg.episodes,
        split="collect",
        policy_name=cfg.policy,
        desc=f"collect rollouts ({cfg.policy})",
    )


def _train_info(folder: Path) -> dict[str, Any]:
    from deas_vla.recipes.demo.diffusion import TRAIN_INFO

    return read_json(
        folder / TRAIN_INFO, "the record of a finished training", f"delete {folder} to train it again"
    )


# ---- fine-tuned policies: what each one trains on ---------------------------------------------------
def demos_and_rollouts(run: DemoRun) -> dict[str, Any]:
    """``finetune`` data: the BC demos + every rollout."""
    return {"datasets": [run.dir / "bc_demos", run.dir / "rollouts"]}


def demos_only(run: DemoRun) -> dict[str, Any]:
    """``finetune`` data of ``bc-demos``: the BC demos alone, the base's own training data."""
    return {"datasets": [run.dir / "bc_demos"]}


def demos_and_successes(run: DemoRun) -> dict[str, Any]:
    """``finetune`` data: the BC demos + the successful rollouts (the demos alone where none succeeded)."""
    from deas_vla.recipes.rollouts import any_success, successful_episodes

    data = run.dir / "rollouts"
    sets = [run.dir / "bc_demos"]
    if any_success(data):
        sets.append(successful_episodes(data, run.dir / "rollouts_success")[0])
    return {"datasets": sets}


def demos_and_deas_weighted_rollouts(run: DemoRun) -> dict[str, Any]:
    """``finetune`` data: the BC demos (weight 1) + the rollouts scored by the DEAS critic."""
    data = run.dir / "rollouts"
    scores = score_stage(run.cfg, data, critic_dir(run.cfg, "deas"), run.dir / "scores")
    return {"datasets": [run.dir / "bc_demos", data], "scores": [scores]}


def demos_and_guided_successes(run: DemoRun) -> dict[str, Any]:
    """``finetune`` data of ``distill``: the BC demos + the successful episodes of one collection of
    ``--episodes`` by the base policy guided by the DEAS critic (best-of-``--n``, greedy), on the
    collection seeds after the rollouts' (those of ``--rounds 2``'s collection)."""
    from deas_vla.recipes.demo.workbench import SourceRunner, policy_sources
    from deas_vla.recipes.robosuite_env import seeds
    from deas_vla.recipes.rollouts import any_success, successful_episodes

    cfg = run.cfg
    critic = str(critic_dir(cfg, "deas"))
    runner = SourceRunner(policy_sources(cfg)["base"], cfg.task, cfg.seed, critic=critic, n=cfg.n)
    guided = run.dir / "guided_rollouts"
    collect_stage(
        cfg,
        run.env,
        runner,
        guided,
        cfg.episodes,
        policy_name="base-deas-guided",
        desc="collect guided rollouts (base + DEAS best-of-N)",
        episode_seeds=seeds("collect", 2 * cfg.episodes, cfg.task)[cfg.episodes :],
    )
    sets = [run.dir / "bc_demos"]
    if any_success(guided):
        sets.append(successful_episodes(guided, run.dir / "guided_success")[0])
    return {"datasets": sets}


def _guided_settings(c: DemoConfig) -> dict[str, Any]:
    return CRITICS["deas"].settings(c) | {"n": c.n}


def _finetune(data: Callable[[DemoRun], dict[str, Any]], mode: str, folder: str, run: DemoRun) -> dict[str, Any]:
    from deas_vla.recipes.demo.diffusion import train_policy

    cfg = run.cfg
    out = run.dir / folder
    inputs = data(run)
    share = cfg.finetune_demo_share
    train_policy(
        out,
        mode=mode,
        steps=cfg.finetune_steps,
        policy=run.dir / "diffusion_policy",
        lr=cfg.finetune_lr,
        seed=cfg.seed,
        progress=cfg.progress,
        # the demos come first; a share only matters when something is mixed with them
        dataset_share=(share, 1 - share) if share is not None and len(inputs["datasets"]) == 2 else (),
        **inputs,
    )
    return _train_info(out)


def _lerobot_train(data: Callable[[DemoRun], dict[str, Any]], mode: str, folder: str, run: DemoRun) -> dict[str, Any]:
    from deas_vla.recipes.demo.diffusion import train_policy_lerobot

    cfg = run.cfg
    out = run.dir / folder
    train_policy_lerobot(
        out, steps=cfg.finetune_steps, policy=run.dir / "diffusion_policy", lr=cfg.finetune_lr, seed=cfg.seed, **data(run)
    )
    return _train_info(out)


#: who runs a fine-tune stage: the library's ``finetune``, or LeRobot's ``lerobot-train`` (BC only)
TRAINERS = {"deas-vla": _finetune, "lerobot-train": _lerobot_train}


def finetune_stage(
    policy: str,
    data: Callable[[DemoRun], dict[str, Any]],
    mode: str = "bc",
    critic: str | None = None,
    extra: Sequence[tuple[str, Settings]] = (),
    more: Settings | None = None,
    trainer: str = "deas-vla",
    after: Settings = rollout_settings,
) -> Stage:
    """The stage of the fine-tuned policy ``policy``: ``finetune`` (``mode``) from the base
    checkpoint on ``data(run)`` (``datasets``, ``scores``: the arguments of
    :func:`~deas_vla.recipes.demo.diffusion.train_policy`); ``critic``: the critic kind its data
    depends on; ``extra``: the folders ``data`` writes, with what they depend on; ``more``: further
    settings its data depends on; ``trainer``: a key of :data:`TRAINERS`; ``after``: the settings of
    the stage its data comes from when ``critic`` is not given (the rollouts', or the base's for data
    without rollouts)."""
    if trainer == "lerobot-train" and mode != "bc":
        raise ValueError(f"stage {policy}: lerobot-train runs BC only, not mode {mode!r}")
    folder = "policy_" + policy.replace("-", "_")

    def settings(c: DemoConfig) -> dict[str, Any]:
        base = CRITICS[critic].settings(c) if critic else after(c)
        by = {} if trainer == "deas-vla" else {"trainer": trainer}
        return base | finetune_settings(c) | (more(c) if more else {}) | by

    return Stage(
        folder=folder,
        label=f"fine-tune {policy}" + ("" if trainer == "deas-vla" else f" ({trainer})"),
        settings=settings,
        run=partial(TRAINERS[trainer], data, mode, folder),
        needed=lambda c: policy in c.policies_needed(),
        done=_trained,
        extra=tuple(extra),
        policy=policy,
        uses=(critic,) if critic else (),
    )


def deas_weighted_stage(mode: str) -> Stage:
    """The stage of the policy fine-tuned by ``finetune --mode <mode>`` on the BC demos + the
    rollouts scored by the DEAS critic (the policy is named after the mode)."""
    extra = (("scores", CRITICS["deas"].settings),)
    return finetune_stage(mode, demos_and_deas_weighted_rollouts, mode=mode, critic="deas", extra=extra)


def critic_stage(name: str) -> Stage:
    """The stage that trains the critic kind ``name`` on the rollouts."""
    kind = CRITICS[name]
    return Stage(
        folder=kind.folder_in,
        label=kind.stage_in,
        settings=kind.settings,
        run=partial(_train_critic, name),
        needed=lambda c: name in c.critics_needed(),
        done=lambda run, path: critic_done(path),
    )


def _diffusion(c: DemoConfig) -> bool:
    return c.policy == "diffusion"


#: Every stage, in run order (the QC critic after the fine-tunes: it bootstraps from the actor).
STAGES: tuple[Stage, ...] = (
    Stage(
        "bc_rollouts",
        "collect BC demos",
        demo_settings,
        _collect_bc,
        needed=_diffusion,
        done=_collected(lambda c: c.bc_episodes),
        extra=(("bc_demos", demo_settings),),
    ),
    Stage(
        "diffusion_policy",
        "train diffusion policy (BC, finetune from a fresh config)",
        bc_settings,
        _train_base,
        needed=_diffusion,
        done=_trained,
        extra=(("diffusion_config", bc_settings),),
    ),
    Stage(
        "rollouts",
        "collect rollouts",
        rollout_settings,
        _collect,
        needed=lambda c: True,
        done=_collected(lambda c: c.episodes),
    ),
    Stage(
        embeddings_folder,
        _embed_label,
        embedding_settings,
        _embed,
        needed=lambda c: c.pixels,
        done=lambda run, path: (path / "meta.json").is_file(),
    ),
    critic_stage("deas"),
    critic_stage("h1"),
    finetune_stage("filtered-bc", demos_and_successes, extra=(("rollouts_success", rollout_settings),)),
    finetune_stage(
        "filtered-bc-lerobot",
        demos_and_successes,
        trainer="lerobot-train",
        extra=(("rollouts_success", rollout_settings),),
    ),
    finetune_stage("bc-demos", demos_only, after=bc_settings),
    finetune_stage("bc-all", demos_and_rollouts),
    deas_weighted_stage("awr"),
    deas_weighted_stage("advantage-filtered"),
    deas_weighted_stage("advantage-conditioned"),
    finetune_stage(
        "distill",
        demos_and_guided_successes,
        critic="deas",
        extra=(("guided_rollouts", _guided_settings), ("guided_success", _guided_settings)),
        more=_guided_settings,
    ),
    critic_stage("qc"),
)


def finetuned_policies() -> dict[str, str]:
    """Policy name -> folder of every fine-tuned policy a stage makes, in stage order."""
    return {s.policy: s.folder for s in STAGES if s.policy is not None}


def stage_settings(cfg: DemoConfig, needed_only: bool = False) -> dict[str, dict[str, Any]]:
    """Every folder any stage writes (``needed_only``: only the stages ``cfg`` runs) -> what it
    depends on (each includes the stages before it)."""
    out: dict[str, dict[str, Any]] = {}
    for stage in STAGES:
        if not needed_only or stage.needed(cfg):
            out.update(stage.outputs(cfg))
    return out


def renamed_folders(cfg: DemoConfig) -> dict[str, str]:
    """Stage folder -> another name a run folder may hold the same stage under: the DEAS critic's
    folder follows ``--horizon`` (``critic_h8``), and a run folder may hold it as ``critic_h16``
    at any horizon (:func:`~deas_vla.recipes.stage_cache.prepare_stages` moves it to the
    horizon's name when its recorded settings match)."""
    deas, before = CRITICS["deas"].folder_in(cfg), "critic_h16" + encoder_suffix(cfg)
    return {deas: before} if deas != before else {}


def run_stages(run: DemoRun, timer: StageTimer) -> None:
    """Run every stage the settings need, in order, each timed (a stage finished before is timed
    as reused); what each returns is kept in ``run.made`` by folder."""
    cfg = run.cfg
    for stage in STAGES:
        if not stage.needed(cfg):
            continue
        folder = stage.folder_in(cfg)
        with timer.stage(stage.label_in(cfg), reused=stage.done(run, run.dir / folder)):
            run.made[folder] = stage.run(run)
