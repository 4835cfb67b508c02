"""``deas-vla demo``: the whole loop on a real robosuite task, on a laptop CPU.

rollouts of an imperfect base chunk policy -> LeRobot v3.0 dataset -> the critics the chosen
methods need (DEAS H = 16, an H = 1 critic, a QC critic) -> the fine-tuned policies they need ->
evaluation on fresh seeds of every method of ``--methods`` (entries of
:data:`deas_vla.recipes.evaluate.METHODS`) -> table, ``report.md`` and plots.

Base policies: ``scripted`` (the noisy reach-grasp-lift program of
:mod:`deas_vla.recipes.scripted`) or ``diffusion``: a LeRobot ``DiffusionPolicy``
(:mod:`deas_vla.recipes.diffusion`) trained from a fresh config with the library's ``finetune``
(mode ``bc``) on the BC demos, i.e. the *successful* episodes of scripted rollouts made on their
own seeds, then rolled out itself to make the critics' data, as a fine-tuned VLA would be. With
``diffusion`` the paper's VLA protocol follows: the rollouts are scored by the DEAS critic
(``deas-vla score``) and the base policy is fine-tuned (``deas-vla finetune``) into ``bc-all``
(demos + all rollouts: the RL methods' actor), ``filtered-bc`` (demos + successful rollouts) and
``awr`` (demos + rollouts weighted by the critic's advantages). ``--observation pixels``: the
diffusion policy sees one camera + proprioception, and the critics are trained on its frozen
features (``deas-vla embed --encoder policy:<checkpoint>``). ``--rounds K``: each later round
collects with the previous round's best 1x-cost policy guided by its critic, retrains the critic
on all rollouts so far, fine-tunes on the guided rollouts and evaluates (:mod:`deas_vla.recipes.rounds`).

Every stage writes into ``<output>/<task>-<policy>[-pixels][-quick]/`` and is skipped (or resumed)
when a rerun finds it done (:mod:`deas_vla.recipes.stages`), so an interrupted demo picks up where
it stopped. Seeds: collection, BC demos, dev and evaluation use disjoint fixed ranges
(:func:`deas_vla.recipes.robosuite_env.seeds`). Evaluation runs in worker processes
(:mod:`deas_vla.recipes.parallel`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from deas_vla.config import Command, command_line, option
from deas_vla.errors import DeasError
from deas_vla.recipes.evaluate import ACTOR, METHODS, Method, select_methods
from deas_vla.recipes.parallel import ExecutorOptions
from deas_vla.recipes.robosuite_env import ENV_STATE_KEY, TASKS, EnvConfig, RobosuiteEnv, seeds

POLICIES = ("scripted", "diffusion")
OBSERVATIONS = ("state", "pixels")
ROUND_MODES = ("awr", "filtered")
#: the default ``--methods`` per setting (``scripted`` has no fine-tuned policies: its RL methods
#: run over the base policy; ``pixels`` critics are trained on the base policy's own features)
DEFAULT_METHODS = {
    "scripted": ("base", "deas", "deas-softmax", "iql-h1", "qc"),
    "diffusion": (
        "base",
        "filtered-bc",
        "bc-all",
        "awr",
        "iql-h1",
        "qc",
        "deas",
        "deas-softmax",
        "deas-base",
    ),
    "pixels": ("base", "deas-base", "iql-h1"),
}
#: fine-tuned policy name -> its stage folder
FINETUNED = {"filtered-bc": "policy_filtered_bc", "bc-all": "policy_bc_all", "awr": "policy_awr"}
#: critic name (a method's ``critic``) -> its stage folder in the run
CRITIC_STAGES = {"deas": "critic_h16", "h1": "critic_h1", "qc": "critic_qc"}
CRITIC_LABELS = {"deas": "DEAS critic", "h1": "H=1 critic", "qc": "QC critic"}
#: methods that only exist for a fine-tuned diffusion policy on state
NEEDS_FINETUNING = ("filtered-bc", "bc-all", "awr")
ROUND_ONLY = ("finetuned", "finetuned-deas")


@dataclass
class DemoConfig(ExecutorOptions):
    """Settings of one demo run; ``None`` fields take the ``--quick`` or full preset."""

    task: str = option("Lift", help="robosuite task", choices=TASKS)
    policy: str = option("scripted", help="base chunk policy", choices=POLICIES)
    quick: bool = option(False, help="small settings: minutes on 2 CPU cores")
    output: str = option("runs/demo", help="output folder")
    methods: tuple[str, ...] = option(
        (),
        help=f"methods to evaluate, comma-separated, from: {', '.join(m for m in METHODS if m not in ROUND_ONLY)} "
        "(base is always evaluated; default: every method of the setting)",
    )
    observation: str = option(
        "state",
        help="what the policy and critics see: state (object poses) or pixels (one camera + proprioception, "
        "--policy diffusion; the critics on the policy's frozen features)",
    )
    rounds: int = option(
        1, help="rounds of collect -> critic -> fine-tune -> evaluate (K > 1: --policy diffusion, state)"
    )
    round_mode: str = option(
        "awr",
        help="how rounds >= 2 distil the guided rollouts into the policy: awr (critic weights) or filtered "
        "(successful guided rollouts)",
    )
    episodes: int | None = option(None, help="rollouts for the critic (quick 100, full 300)")
    eval_episodes: int | None = option(None, help="evaluation episodes per method (quick 40, full 150)")
    bc_episodes: int | None = option(None, help="scripted rollouts for diffusion BC (quick 40, full 150)")
    bc_steps: int | None = option(None, help="diffusion BC gradient steps (quick 3000, full 4000)")
    finetune_steps: int | None = option(None, help="fine-tuning gradient steps (quick 500, full 2000)")
    finetune_lr: float = option(3e-4, help="fine-tuning learning rate (the base trains at 1e-3)")
    critic_steps: int | None = option(None, help="critic gradient steps (quick 1000, full 3000)")
    critic_width: int | None = option(None, help="critic MLP width (quick and full 256)")
    critic_depth: int | None = option(None, help="critic MLP depth (quick and full 3)")
    batch_size: int = option(256, help="critic batch size")
    horizon: int = option(16, help="action chunk length H of the DEAS and QC critics")
    n: int = option(10, help="candidates per decision")
    qc_samples: int = option(8, help="policy chunks per next state for the QC critic's target")
    temperature: float = option(1.0, help="softmax temperature")
    max_steps: int | None = option(None, help="episode time limit (default: per task)")
    camera: str = option("agentview", help="robosuite camera of --observation pixels")
    camera_size: int | None = option(
        None, help="camera image size in pixels (>= 32) of --observation pixels (quick 64, full 84)"
    )
    bc_batch_size: int | None = option(None, help="diffusion BC batch size (64; quick pixels 32)")
    threads: int = option(1, help="torch CPU threads per process")
    workers: int = option(2, help="evaluation processes")
    seed: int = option(0, help="training seed")
    eval_split: str = option(
        "eval",
        help="seeds to evaluate on: eval (the reported ones) or dev (for choosing settings)",
        choices=("eval", "dev"),
    )
    progress: bool = option(True, help="progress bars")

    def resolved(self) -> DemoConfig:
        """A copy with every ``None`` filled from the preset (``--quick``: minutes on 2 cores) and
        ``methods`` in table order; every bad setting is refused with one message."""
        if self.task not in TASKS:
            raise DeasError(f"unknown task {self.task!r}; valid tasks: {', '.join(TASKS)}")
        if self.policy not in POLICIES:
            raise DeasError(f"unknown base policy {self.policy!r}; valid: {', '.join(POLICIES)}")
        if self.observation not in OBSERVATIONS:
            raise DeasError(f"unknown --observation {self.observation!r}; valid: {', '.join(OBSERVATIONS)}")
        pixels = self.observation == "pixels"
        if pixels and self.policy != "diffusion":
            raise DeasError(
                "--observation pixels needs --policy diffusion (the scripted policy reads the object poses)"
            )
        if self.rounds < 1:
            raise DeasError(f"--rounds must be >= 1, got {self.rounds}")
        if self.rounds > 1 and (self.policy != "diffusion" or pixels):
            raise DeasError(
                f"--rounds {self.rounds} needs --policy diffusion --observation state (a round fine-tunes the policy)"
            )
        if self.round_mode not in ROUND_MODES:
            raise DeasError(f"--round-mode must be one of {', '.join(ROUND_MODES)}, got {self.round_mode!r}")
        given = [_alias(n) for n in self.methods if n.strip()]
        round_only = [n for n in given if n in ROUND_ONLY]
        if round_only:
            raise DeasError(
                f"--methods {','.join(round_only)}: evaluated by --rounds only; valid: "
                + ", ".join(m for m in METHODS if m not in ROUND_ONLY)
            )
        setting = "pixels" if pixels else self.policy
        chosen = select_methods(given or DEFAULT_METHODS[setting])
        names = tuple(m.name for m in chosen)
        if self.policy == "scripted" and any(n in NEEDS_FINETUNING for n in names):
            bad = [n for n in names if n in NEEDS_FINETUNING]
            raise DeasError(f"--methods {','.join(bad)}: fine-tuned methods need --policy diffusion")
        if pixels:
            bad = [n for n in names if n in NEEDS_FINETUNING or n == "qc"]
            if bad:
                raise DeasError(
                    f"--methods {','.join(bad)}: not in the pixel setting (its critics are trained on the base "
                    "policy's own features); valid: base, deas-base, deas, deas-softmax, iql-h1"
                )
        quick = {
            "episodes": 100,
            "eval_episodes": 40,
            "bc_episodes": 40,
            "bc_steps": 3000,
            "finetune_steps": 500,
            "critic_steps": 1000,
            "critic_width": 256,
            "critic_depth": 3,
        }
        full = {
            "episodes": 300,
            "eval_episodes": 150,
            "bc_episodes": 150,
            "bc_steps": 4000,
            "finetune_steps": 2000,
            "critic_steps": 3000,
            "critic_width": 256,
            "critic_depth": 3,
        }
        if pixels:  # LeRobot's ResNet-18 on CPU: ~0.25 s per BC step at 64 px, batch 32
            quick |= {
                "episodes": 60,
                "eval_episodes": 30,
                "bc_steps": 1500,
                "camera_size": 64,
                "bc_batch_size": 32,
            }
            full |= {"bc_steps": 6000, "camera_size": 84, "bc_batch_size": 64}
        else:
            quick |= {"camera_size": 84, "bc_batch_size": 64}
            full |= {"camera_size": 84, "bc_batch_size": 64}
        preset = quick if self.quick else full
        out = dataclasses.replace(
            self, methods=names, **{k: v for k, v in preset.items() if getattr(self, k) is None}
        )
        if out.eval_split not in ("eval", "dev"):
            raise DeasError(f"--eval-split must be 'eval' or 'dev', got {out.eval_split!r}")
        for name in (
            "episodes",
            "eval_episodes",
            "bc_episodes",
            "bc_steps",
            "finetune_steps",
            "critic_steps",
            "n",
            "qc_samples",
            "threads",
            "workers",
        ):
            if getattr(out, name) < 1:
                raise DeasError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(out, name)}")
        if not 0 < out.finetune_lr <= 1:
            raise DeasError(f"--finetune-lr must be in (0, 1], got {out.finetune_lr}")
        if pixels and out.camera_size < 32:
            raise DeasError(
                f"--camera-size must be >= 32 (lerobot's video encoder needs it), got {out.camera_size}"
            )
        return out

    @property
    def pixels(self) -> bool:
        return self.observation == "pixels"

    @property
    def fine_tunes(self) -> bool:
        """Whether the RL methods' actor is a fine-tuned policy (``bc-all``): diffusion on state."""
        return self.policy == "diffusion" and not self.pixels

    @property
    def run_dir(self) -> Path:
        """``<output>/<task>-<policy>[-pixels][-quick]``: a quick run never replaces a full run's stages."""
        return Path(self.output) / (
            f"{self.task}-{self.policy}{'-pixels' if self.pixels else ''}{'-quick' if self.quick else ''}"
        )

    def env_config(self) -> EnvConfig:
        cams = (self.camera,) if self.pixels else ()
        return EnvConfig(task=self.task, max_steps=self.max_steps, cameras=cams, camera_size=self.camera_size)

    def method_entries(self) -> list[Method]:
        return select_methods(self.methods)

    def actor_name(self) -> str:
        return "bc-all" if self.fine_tunes else "base"

    def policies_needed(self) -> list[str]:
        """The policies the chosen methods run (``base`` first, then the fine-tuned ones)."""
        used = {self.actor_name() if m.policy == ACTOR else m.policy for m in self.method_entries()}
        if self.rounds > 1:
            used |= {"bc-all", "awr", "filtered-bc"} & set(self.methods)
        return ["base"] + [p for p in FINETUNED if p in used]

    def critics_needed(self) -> list[str]:
        """The critics the chosen methods (and the fine-tunes: ``awr``, rounds) use, in :data:`CRITIC_STAGES` order."""
        used = {m.critic for m in self.method_entries()}
        if "awr" in self.policies_needed() or self.rounds > 1:
            used.add("deas")
        return [c for c in CRITIC_STAGES if c in used]

    def stage_settings(self) -> dict[str, dict[str, Any]]:
        """What each stage's output depends on (each includes the stages before it)."""
        env = {
            "task": self.task,
            "max_steps": self.max_steps,
            "policy": self.policy,
            "seed": self.seed,
            "observation": self.observation,
        }
        if self.pixels:
            env |= {"camera": self.camera, "camera_size": self.camera_size}
        demos = env | {"bc_episodes": self.bc_episodes}
        bc = {**demos, "bc_steps": self.bc_steps, "horizon": self.horizon, "trainer": "finetune"}
        if self.bc_batch_size != 64:  # (runs made before this option keep their stages)
            bc["bc_batch_size"] = self.bc_batch_size
        rollouts = {**(bc if self.policy == "diffusion" else env), "episodes": self.episodes}
        critic = {
            **rollouts,
            "critic_steps": self.critic_steps,
            "critic_width": self.critic_width,
            "critic_depth": self.critic_depth,
            "batch_size": self.batch_size,
        }
        h16 = critic | {"horizon": self.horizon}
        ft = {"finetune_steps": self.finetune_steps, "finetune_lr": self.finetune_lr}
        actor = rollouts | ft if self.fine_tunes else {}
        return {
            "bc_rollouts": demos,
            "bc_demos": demos,
            "diffusion_config": bc,
            "diffusion_policy": bc,
            "rollouts": rollouts,
            "rollouts_success": rollouts,
            "embeddings": rollouts,
            "critic_h16": h16,
            "critic_h1": critic | {"horizon": 1},
            "scores": h16,
            "policy_bc_all": rollouts | ft,
            "policy_filtered_bc": rollouts | ft,
            "policy_awr": h16 | ft,
            "critic_qc": critic | {"horizon": self.horizon, "qc_samples": self.qc_samples, "actor": actor},
        }


def _alias(name: str) -> str:
    from deas_vla.recipes.evaluate import ALIASES

    return ALIASES.get(name.strip(), name.strip())


# ---- policies and critics, built in every evaluation process -------------------------------------
@dataclass
class BenchSpec:
    """What an evaluation process builds: the env, the policies (name -> ``scripted`` or a LeRobot
    checkpoint folder), the critics (name -> folder), the methods, and whether V is traced."""

    env: EnvConfig
    task: str
    seed: int
    policies: dict[str, str]
    critics: dict[str, str]
    methods: tuple[str, ...]
    n: int
    temperature: float
    trace: bool = True
    extra: dict[str, Any] = field(default_factory=dict)


def policy_handle(source: str, task: str, seed: int) -> Any:
    """A :class:`~deas_vla.recipes.evaluate.PolicyHandle` of ``scripted`` or a diffusion checkpoint folder."""
    from deas_vla.recipes.evaluate import PolicyHandle

    if source == "scripted":
        from deas_vla.recipes.scripted import ScriptedPolicy

        return PolicyHandle(chunk=ScriptedPolicy(task, seed=seed))
    from deas_vla.recipes.diffusion import DiffusionChunkPolicy
    from deas_vla.recipes.robosuite_env import lerobot_policy_batch

    policy = DiffusionChunkPolicy(source)
    return PolicyHandle(
        chunk=policy,
        sampler_policy=policy.policy,
        adapter_kwargs={"preprocessor": policy.preprocessor, "postprocessor": policy.postprocessor},
        batch=lerobot_policy_batch,
    )


def policy_sources(cfg: DemoConfig) -> dict[str, str]:
    """Name -> source of every policy the chosen methods run, the actor under :data:`ACTOR`."""
    run = cfg.run_dir
    out = {"base": "scripted" if cfg.policy == "scripted" else str(run / "diffusion_policy")}
    for name in cfg.policies_needed():
        if name in FINETUNED:
            out[name] = str(run / FINETUNED[name])
    if cfg.fine_tunes:
        out[ACTOR] = out["bc-all"]
    return out


def base_policy(cfg: DemoConfig) -> Any:
    """The base policy as a :class:`~deas_vla.recipes.evaluate.PolicyHandle`, from ``cfg.run_dir``."""
    return policy_handle(policy_sources(cfg)["base"], cfg.task, cfg.seed)


def build_workbench(spec: BenchSpec) -> Any:
    """The env and one runner per method of ``spec`` (run in each evaluation process); V is traced
    with the DEAS critic when ``spec.trace``."""
    from deas_vla import Critic
    from deas_vla.recipes.evaluate import MethodInputs, build_runners
    from deas_vla.recipes.parallel import Workbench

    env = RobosuiteEnv(spec.env)
    critics = {name: Critic.from_pretrained(path) for name, path in spec.critics.items()}
    handles: dict[str, Any] = {}
    loaded: dict[str, Any] = {}
    for name, source in spec.policies.items():
        if source not in loaded:
            loaded[source] = policy_handle(source, spec.task, spec.seed)
        handles[name] = loaded[source]
    base = handles["base"]

    def encoder_for(critic: Any) -> Any:
        fp = critic.config.embedding_fingerprint or {}
        if fp.get("source") != "policy":
            return None
        from deas_vla.embeddings.policy import PolicyEncoder

        return PolicyEncoder(base.sampler_policy, **base.adapter_kwargs)

    inputs = MethodInputs(
        policies=handles, critics=critics, n=spec.n, temperature=spec.temperature, encoder_for=encoder_for
    )
    runners = build_runners(select_methods(spec.methods, reference=spec.methods[0]), inputs)
    trace = critics.get("deas") if spec.trace else None
    return Workbench(env, runners, trace_critic=trace, embedding_key=ENV_STATE_KEY)


# ---- stages ---------------------------------------------------------------------------------------
def _critic_done(path: Path) -> bool:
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
        q_hidden=widths,
        v_hidden=widths,
        seed=cfg.seed,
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
    if _critic_done(out):
        return out
    if name == "qc":
        from deas_vla.recipes.qc import sampler_for, train_qc_critic

        tc = dataclasses.replace(critic_train_config(cfg, dataset, out, cfg.horizon), resume=False)
        return train_qc_critic(tc, sampler_for(policy, seed=cfg.seed), cfg.qc_samples, policy_name=cfg.policy)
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


def _collect_base(cfg: DemoConfig, env: RobosuiteEnv, timer: Any, info: dict[str, Any]) -> None:
    """The diffusion base policy: scripted BC rollouts -> their successful episodes (the BC demos)
    -> ``finetune`` from a fresh config (mode bc)."""
    from deas_vla.recipes.diffusion import TRAIN_INFO, train_policy, write_policy_config
    from deas_vla.recipes.rollouts import ChunkPolicyRunner, collect, successful_episodes
    from deas_vla.recipes.scripted import ScriptedPolicy

    run = cfg.run_dir
    t0 = time.perf_counter()
    res = collect(
        env,
        ChunkPolicyRunner(ScriptedPolicy(cfg.task, seed=cfg.seed)),
        run / "bc_rollouts",
        cfg.bc_episodes,
        split="bc",
        policy_name="scripted",
        progress=cfg.progress,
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


def _finetune_stages(cfg: DemoConfig, timer: Any) -> dict[str, dict[str, Any]]:
    """``bc-all``, ``filtered-bc`` and ``awr`` as the chosen methods need them (each ``finetune``
    from the base checkpoint, on the BC demos + rollouts); returns their ``train_info``."""
    from deas_vla.recipes.diffusion import TRAIN_INFO, train_policy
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


# ---- orchestration --------------------------------------------------------------------------------
def run_demo(cfg: DemoConfig) -> dict[str, Any]:
    """Run every stage of the demo; returns the report paths, the table and the timings."""
    from functools import partial

    import torch

    from deas_vla.recipes.parallel import episode_source, evaluate_all
    from deas_vla.recipes.report import format_table, write_report
    from deas_vla.recipes.rollouts import ChunkPolicyRunner, collect
    from deas_vla.recipes.stages import StageTimer, prepare_stages

    command = demo_command(cfg)
    cfg = cfg.resolved()
    if cfg.pixels:
        check_offscreen_gl()
    methods = cfg.method_entries()
    torch.set_num_threads(cfg.threads)
    run = cfg.run_dir
    prepare_stages(run, cfg.stage_settings())
    (run / "demo_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
    timer = StageTimer(run, say=print if cfg.progress else (lambda *a, **k: None))
    env = RobosuiteEnv(cfg.env_config())

    bc_info: dict[str, Any] = {}
    if cfg.policy == "diffusion":
        _collect_base(cfg, env, timer, bc_info)
    policy = base_policy(cfg).chunk

    t0 = time.perf_counter()
    data = run / "rollouts"
    runner = ChunkPolicyRunner(policy)
    col = collect(
        env,
        runner,
        data,
        cfg.episodes,
        split="collect",
        policy_name=cfg.policy,
        progress=cfg.progress,
        desc=f"collect rollouts ({cfg.policy})",
        episode_source=episode_source(
            cfg, partial(RobosuiteEnv, env.config), runner, cfg.workers, cfg.threads
        ),
    )
    timer.done("collect rollouts", t0, reused=col.resumed_from >= cfg.episodes)

    embeddings = None
    if cfg.pixels:
        t0 = time.perf_counter()
        reused = (run / "embeddings" / "meta.json").is_file()
        embeddings = embed_stage(cfg, data, run / "diffusion_policy", run / "embeddings")
        timer.done("embed rollouts (policy features)", t0, reused=reused)

    stage_names = {
        "deas": f"train DEAS critic (H={cfg.horizon})",
        "h1": "train H=1 critic",
        "qc": "train QC critic",
    }
    for name in [c for c in cfg.critics_needed() if c != "qc"]:
        t0 = time.perf_counter()
        reused = _critic_done(run / CRITIC_STAGES[name])
        train_stage_critic(cfg, data, name, embeddings=embeddings)
        timer.done(stage_names[name], t0, reused)
    ft_info = _finetune_stages(cfg, timer) if cfg.fine_tunes else {}
    if "qc" in cfg.critics_needed():
        t0 = time.perf_counter()
        reused = _critic_done(run / CRITIC_STAGES["qc"])
        actor = (
            policy_handle(policy_sources(cfg)[ACTOR], cfg.task, cfg.seed).chunk if cfg.fine_tunes else policy
        )
        train_stage_critic(cfg, data, "qc", actor)
        timer.done(stage_names["qc"], t0, reused)

    eval_seeds = seeds(cfg.eval_split, cfg.eval_episodes, cfg.task)
    t0 = time.perf_counter()
    results, traces, trace_success = evaluate_all(
        build_workbench,
        bench_spec(cfg),
        methods,
        eval_seeds,
        cfg.n,
        workers=cfg.workers,
        threads=cfg.threads,
        progress=cfg.progress,
        executor=cfg,
    )
    timer.done("evaluate", t0)

    rounds_out: dict[str, Any] = {}
    if cfg.rounds > 1:
        from deas_vla.recipes.rounds import run_rounds

        rounds_out = run_rounds(cfg, env, timer, results, eval_seeds)

    heldout = {
        name: json.loads((run / CRITIC_STAGES[name] / "eval.json").read_text())
        for name in cfg.critics_needed()
    }
    timings = timer.total()
    critic_input = (
        f"the base policy's frozen features (policy:{run / 'diffusion_policy'}, global conditioning)"
        if cfg.pixels
        else "the object poses (observation.environment_state)"
    )
    critic_lines = {
        "deas": f"DEAS H={cfg.horizon} on {critic_input}, gamma1=0.9, gamma2=0.99, expectile 0.7, per-step cost "
        f"reward, {cfg.critic_steps} steps x batch {cfg.batch_size}, MLP {cfg.critic_depth}x{cfg.critic_width}",
        "h1": "H=1 critic: the same trainer with H=1",
        "qc": f"QC critic: the same network, data and steps, its target bootstrapping from the max over "
        f"{cfg.qc_samples} {cfg.actor_name()}-policy chunks at s_(t+H) of the target Q (recipes/qc.py)",
    }
    observed = (
        f"camera {cfg.camera} {cfg.camera_size}x{cfg.camera_size} px + proprioception"
        if cfg.pixels
        else "proprioception + object poses"
    )
    meta = {
        "title": f"deas-vla demo: {cfg.task}, {cfg.policy} base policy"
        + (", pixels" if cfg.pixels else "")
        + (" (quick)" if cfg.quick else ""),
        "command": f"`{command}`",
        "environment": f"robosuite {cfg.task} (Panda, OSC pose, 20 Hz), time limit {env.time_limit} steps; "
        f"the policy sees {observed}",
        "data": f"{cfg.episodes} rollouts of the base policy on collection seeds, success rate "
        f"{col.success_rate:.1%}",
        "critic": "; ".join(critic_lines[c] for c in cfg.critics_needed()) or "none",
        "methods": "; ".join(f"{m.name} ({m.cost(cfg.n)}x): {m.description}" for m in methods),
        "selection": f"N={cfg.n} candidates per decision; softmax temperature {cfg.temperature}; whole chunk "
        f"executed; the RL methods' actor: {cfg.actor_name()}",
        "evaluation": f"{cfg.eval_episodes} episodes per method on {cfg.eval_split} seeds {eval_seeds[0]}..{eval_seeds[-1]} "
        "(disjoint from collection, BC and dev seeds; the same seeds for every method)",
        "wall time": ", ".join(f"{k} {v}" for k, v in timings.items()),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch threads {cfg.threads}, "
        f"{cfg.workers} evaluation processes",
    }
    if bc_info:
        meta["diffusion base policy"] = (
            "LeRobot DiffusionPolicy (DDIM 10 steps, U-Net 32/64/128"
            + (", ResNet-18 from random weights, group norm" if cfg.pixels else "")
            + f") trained from a fresh config by `finetune` (mode bc) for {bc_info['steps']} steps on the BC demos: "
            f"the {bc_info['demos']} successful episodes ({bc_info['frames']} frames) of {cfg.bc_episodes} scripted "
            f"rollouts on BC seeds"
        )
    if ft_info:
        meta["fine-tuned policies"] = "; ".join(
            f"{name}: `finetune` from the base checkpoint, {i['steps']} steps at lr {cfg.finetune_lr}, mode {i['mode']}, "
            f"{i['frames']} frames (BC demos + {'successful ' if name == 'filtered-bc' else ''}rollouts), "
            f"weights ESS {100 * (i['ess_fraction'] or 0):.0f}%"
            for name, i in ft_info.items()
        )
    notes = _diagnostic_notes(results, heldout)
    paths = write_report(run, results, meta, traces, trace_success, notes)
    table = format_table(results, title=meta["title"])
    out = {"paths": paths, "table": table, "timings": timings, "results": results, "run_dir": run}
    if rounds_out:
        report = paths["report"]
        report.write_text(report.read_text() + "\n" + rounds_out["markdown"])
        out["rounds"] = rounds_out
        out["paths"].update(rounds_out["paths"])
        out["table"] = table + "\n\n" + rounds_out["table"]
    return out


def bench_spec(cfg: DemoConfig, methods: tuple[str, ...] | None = None, **over: Any) -> BenchSpec:
    """The :class:`BenchSpec` of the chosen methods of ``cfg`` (``over`` replaces fields)."""
    spec = BenchSpec(
        env=cfg.env_config(),
        task=cfg.task,
        seed=cfg.seed,
        policies=policy_sources(cfg),
        critics={name: str(cfg.run_dir / CRITIC_STAGES[name]) for name in cfg.critics_needed()},
        methods=tuple(methods or cfg.methods),
        n=cfg.n,
        temperature=cfg.temperature,
        trace=not cfg.pixels,
    )
    return dataclasses.replace(spec, **over)


def demo_command(cfg: DemoConfig) -> str:
    """The ``deas-vla demo`` command line that reproduces ``cfg`` (task, policy and output always,
    then every setting that differs from its default)."""
    return command_line("demo", dataclasses.replace(cfg, progress=True), always=("task", "policy", "output"))


def _diagnostic_notes(results: list, heldout: dict[str, dict[str, Any]]) -> list[str]:
    notes = []
    for name, ev in heldout.items():
        if "v_start_auroc" in ev:
            cal = ev.get("q_calibration", {})
            notes.append(
                f"{CRITIC_LABELS[name]} on held-out collection episodes: V(s_0) AUROC {ev['v_start_auroc']:.3f}, "
                f"Q-vs-return Pearson {cal.get('pearson', float('nan')):.3f}, MAE {cal.get('mae', float('nan')):.2f} "
                f"(support [{ev['support'][0]:.1f}, {ev['support'][1]:.1f}])"
            )
    for r in results:
        if r.score_spread is not None:
            notes.append(
                f"{r.name}: per decision, the N candidates' scores spread (max - min) {r.score_spread:.2f} on "
                f"average; the candidates' actions differ by a std of {r.diversity:.3f} (mean over steps and dims)"
            )
    return notes


# ---- CLI ----------------------------------------------------------------------------------------
def run(cfg: DemoConfig) -> int:
    cfg.resolved()  # refuse bad settings before any work
    out = run_demo(cfg)
    print()
    print(out["table"])
    print()
    for key in ("report", "success_plot", "value_plot", "results"):
        if key in out["paths"]:
            print(f"{key}: {out['paths'][key]}")
    return 0


COMMANDS = [
    Command(
        "demo",
        DemoConfig,
        run,
        help="the whole loop on a robosuite task: rollouts -> critics -> guided sampling -> report",
        description=__doc__.split("\n\n")[0],
    )
]
