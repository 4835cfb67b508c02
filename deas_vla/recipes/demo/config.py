"""The settings of ``deas-vla demo``: :class:`DemoConfig` (the whole CLI), its ``--quick`` / full
presets, the methods of each setting and the stage folders of a run.

``DemoConfig.stage_settings`` says what each stage's output depends on, so a rerun with other
settings redoes exactly the stages they change (:mod:`deas_vla.recipes.stage_cache`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deas_vla.config import option
from deas_vla.errors import DeasError
from deas_vla.recipes.methods import ACTOR, ALIASES, METHODS, Method, select_methods
from deas_vla.recipes.parallel import ExecutorOptions
from deas_vla.recipes.robosuite_env import TASKS, EnvConfig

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


#: ``--quick``: minutes on 2 CPU cores
QUICK: dict[str, Any] = {
    "episodes": 100,
    "eval_episodes": 40,
    "bc_episodes": 40,
    "bc_steps": 3000,
    # fine-tuning runs only for the diffusion base on state; on dev seeds, round 2's policy fine-tuned
    # on the guided successes alone went from 30.0% (500 steps) to 50.0% (2000) against a 25.0% base
    "finetune_steps": 2000,
    "critic_steps": 1000,
    "critic_width": 256,
    "critic_depth": 3,
    "camera_size": 84,
    "bc_batch_size": 64,
}
#: the full setting (the issue's targets are stated for it)
FULL: dict[str, Any] = {
    "episodes": 300,
    "eval_episodes": 150,
    "bc_episodes": 150,
    "bc_steps": 4000,
    "finetune_steps": 2000,
    "critic_steps": 3000,
    "critic_width": 256,
    "critic_depth": 3,
    "camera_size": 84,
    "bc_batch_size": 64,
}
#: per setting (``scripted``, ``diffusion``, ``pixels``), on top of them. Quick scripted: 200
#: rollouts and 150 evaluation episodes (chosen on dev seeds: with 100 rollouts and 40 episodes the
#: table could not carry its claim); quick diffusion: 300 rollouts of a base cloned from 100 BC
#: rollouts (on dev seeds, 100 rollouts gave a critic below chance, held-out AUROC 0.14, and no gain;
#: 300 gave AUROC 0.66 and best-of-N over the base 70.0% vs 25.0%); quick pixels: the diffusion
#: quick run's data (100 BC rollouts, 300 rollouts) at 64 px, batch 32, 4000 BC steps (0.48 s a step
#: on two threads with finetune's frame cache), 150 evaluation episodes (with 40 BC rollouts and 1500
#: steps the base succeeded in 0 of 15 rollouts; over 40 evaluation episodes deas-base's +15.0 points
#: had p 0.109, over 150 its +24.0 had p < 0.001)
QUICK_BY_SETTING: dict[str, dict[str, Any]] = {
    "scripted": {"episodes": 200, "eval_episodes": 150},
    "diffusion": {"episodes": 300, "bc_episodes": 100},
    "pixels": {
        "episodes": 300,
        "eval_episodes": 150,
        "bc_episodes": 100,
        "bc_steps": 4000,
        "camera_size": 64,
        "bc_batch_size": 32,
    },
}
#: Full diffusion: 1000 critic steps, chosen on dev seeds 3000000..3000149 (``--eval-split dev``):
#: over the same 300 rollouts and bc-all actor, deas 66.0% with 1000 critic steps against 46.0% with
#: 3000 (p < 0.001); at 3000 the DEAS critic ranked held-out episodes below chance (AUROC 0.434).
FULL_BY_SETTING: dict[str, dict[str, Any]] = {
    "scripted": {},
    "diffusion": {"critic_steps": 1000},
    "pixels": {"bc_steps": 6000, "camera_size": 84, "bc_batch_size": 64},
}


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
    episodes: int | None = option(
        None, help="rollouts for the critic (quick: scripted 200, diffusion and pixels 300; full 300)"
    )
    eval_episodes: int | None = option(
        None, help="evaluation episodes per method (quick: scripted 150, diffusion 40, pixels 150; full 150)"
    )
    bc_episodes: int | None = option(
        None, help="scripted rollouts for diffusion BC (quick: 100; full 150)"
    )
    bc_steps: int | None = option(None, help="diffusion BC gradient steps (quick 3000, quick pixels 4000, full 4000; full pixels 6000)")
    finetune_steps: int | None = option(None, help="fine-tuning gradient steps (quick and full 2000)")
    finetune_lr: float = option(3e-4, help="fine-tuning learning rate (the base trains at 1e-3)")
    critic_steps: int | None = option(None, help="critic gradient steps (quick 1000, full 3000, full diffusion 1000)")
    critic_width: int | None = option(None, help="critic MLP width (quick and full 256)")
    critic_depth: int | None = option(None, help="critic MLP depth (quick and full 3)")
    batch_size: int = option(256, help="critic batch size")
    expectile: float = option(
        0.9,
        help="IQL expectile tau of the DEAS and H=1 critics' V (0.9, chosen on dev seeds; the paper uses 0.7 "
        "for VLAs, 0.9-0.95 on OGBench)",
    )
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
    threads: int = option(
        1, help="torch CPU threads per process (a local worker pool's processes get at most CPUs / --workers each)"
    )
    workers: int = option(2, help="collection and evaluation processes (or Ray actors with --executor ray)")
    seed: int = option(0, help="training seed")
    critic_seed: int | None = option(
        None,
        help="training seed of the DEAS, H=1 and QC critics (default: --seed); another value retrains the "
        "critics (and what they score) on the same rollouts, base and actor: run it on a copy of the run "
        "folder to compare critic seeds",
    )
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
        preset = (QUICK if self.quick else FULL) | (QUICK_BY_SETTING if self.quick else FULL_BY_SETTING)[
            setting
        ]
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
        if not 0 < out.expectile < 1:
            raise DeasError(f"--expectile must be in (0, 1), got {out.expectile}")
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

    @property
    def critic_training_seed(self) -> int:
        """The critics' training seed: ``--critic-seed``, else ``--seed``."""
        return self.seed if self.critic_seed is None else self.critic_seed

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
            **({"critic_seed": self.critic_seed} if self.critic_seed not in (None, self.seed) else {}),
            "critic_steps": self.critic_steps,
            "critic_width": self.critic_width,
            "critic_depth": self.critic_depth,
            "batch_size": self.batch_size,
        }
        v_critic = critic | {"expectile": self.expectile}  # the QC critic has no expectile
        h16 = v_critic | {"horizon": self.horizon}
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
            "critic_h1": v_critic | {"horizon": 1},
            "scores": h16,
            "policy_bc_all": rollouts | ft,
            "policy_filtered_bc": rollouts | ft,
            "policy_awr": h16 | ft,
            "critic_qc": critic | {"horizon": self.horizon, "qc_samples": self.qc_samples, "actor": actor},
        }


def _alias(name: str) -> str:
    return ALIASES.get(name.strip(), name.strip())
