"""The settings of ``deas-vla demo``: :class:`DemoConfig` (the whole CLI), its ``--quick`` / full
presets and the methods of each setting; every flag is checked by :meth:`DemoConfig.resolved`
before any stage runs.

The stages and what each one's output depends on are the records of :mod:`deas_vla.recipes.demo.stages`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deas_vla.config import option
from deas_vla.errors import DeasError
from deas_vla.recipes.demo.diffusion import HORIZON_MULTIPLE
from deas_vla.recipes.demo.rounds import ROUND_METHODS
from deas_vla.recipes.demo.stages import CRITIC_ENCODERS, CRITICS, STAGES, finetuned_policies, stage_settings
from deas_vla.recipes.methods import ACTOR, ALIASES, METHODS, Method, select_methods
from deas_vla.recipes.parallel import ExecutorOptions
from deas_vla.recipes.robosuite_env import TASKS, EnvConfig

POLICIES = ("scripted", "diffusion")
OBSERVATIONS = ("state", "pixels")
ROUND_MODES = ("awr", "filtered")
#: the default ``--methods`` per setting (``scripted`` has no fine-tuned policies: its RL methods
#: run over the base policy; ``pixels`` critics are trained on frozen features, ``--critic-encoder``)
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


#: ``--quick``: minutes on 2 CPU cores
QUICK: dict[str, Any] = {
    "episodes": 100,
    "eval_episodes": 40,
    "bc_episodes": 40,
    "bc_steps": 3000,
    "finetune_steps": 2000,
    "critic_steps": 1000,
    "critic_width": 256,
    "critic_depth": 3,
    "camera_size": 84,
    "bc_batch_size": 64,
}
#: the full setting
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
#: per setting (``scripted``, ``diffusion``, ``pixels``), on top of :data:`QUICK` / :data:`FULL`;
#: every value was chosen on dev seeds (``--eval-split dev``), as docs/presets.md records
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
        help=f"methods to evaluate, comma-separated, from: {', '.join(m for m in METHODS if m not in ROUND_METHODS)} "
        "(base is always evaluated; default: every method of the setting)",
    )
    observation: str = option(
        "state",
        help="what the policy and critics see: state (object poses) or pixels (one camera + proprioception, "
        "--policy diffusion; the critics on frozen features, see --critic-encoder)",
    )
    critic_encoder: str = option(
        "policy",
        help="the frozen features the critics of --observation pixels read: policy (the base policy's own, "
        "embed --encoder policy:<checkpoint>) or efficientnet-lite0 (ImageNet EfficientNet-Lite0 features of "
        "the camera; its embedding and critic folders end in _efficientnet_lite0)",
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
    finetune_demo_share: float | None = option(
        None,
        help="share of each fine-tuning batch drawn from the BC demos, in (0, 1) (finetune --dataset-share; "
        "default: in proportion to frames, so the demos are 9%% of bc-all's and awr's batches in the quick setting)",
    )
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
        if self.critic_encoder not in CRITIC_ENCODERS:
            raise DeasError(
                f"unknown --critic-encoder {self.critic_encoder!r}; valid: {', '.join(CRITIC_ENCODERS)}"
            )
        if self.critic_encoder != "policy" and not pixels:
            raise DeasError(
                f"--critic-encoder {self.critic_encoder} needs --observation pixels (the critics of "
                f"--observation {self.observation} read the object poses)"
            )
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
        round_only = [n for n in given if n in ROUND_METHODS]
        if round_only:
            raise DeasError(
                f"--methods {','.join(round_only)}: evaluated by --rounds only; valid: "
                + ", ".join(m for m in METHODS if m not in ROUND_METHODS)
            )
        setting = "pixels" if pixels else self.policy
        chosen = select_methods(given or DEFAULT_METHODS[setting])
        names = tuple(m.name for m in chosen)
        tuned = [m.name for m in chosen if m.policy in finetuned_policies()]
        if self.policy == "scripted" and tuned:
            raise DeasError(f"--methods {','.join(tuned)}: fine-tuned methods need --policy diffusion")
        if pixels:
            bad = [m.name for m in chosen if m.name in tuned or m.critic == "qc"]
            if bad:
                valid = [
                    m.name
                    for m in METHODS.values()
                    if m.policy not in finetuned_policies() and m.critic != "qc" and m.name not in ROUND_METHODS
                ]
                raise DeasError(
                    f"--methods {','.join(bad)}: not in the pixel setting (its critics are trained on frozen "
                    f"features of the rollouts); valid: {', '.join(valid)}"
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
            "batch_size",
            "horizon",
            "critic_width",
            "critic_depth",
            "bc_batch_size",
            "camera_size",
        ):
            if getattr(out, name) < 1:
                raise DeasError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(out, name)}")
        for name in ("seed", "critic_seed"):
            if getattr(out, name) is not None and getattr(out, name) < 0:
                raise DeasError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(out, name)}")
        if out.max_steps is not None and out.max_steps <= out.horizon:
            raise DeasError(
                f"--max-steps must be > --horizon ({out.horizon}): the critics learn from chunks of H actions "
                f"followed by a next state, got {out.max_steps}"
            )
        if not 0 < out.temperature < math.inf:
            raise DeasError(f"--temperature must be a finite number > 0, got {out.temperature}")
        if out.policy == "diffusion" and out.horizon % HORIZON_MULTIPLE:
            raise DeasError(
                f"--horizon {out.horizon}: the diffusion base policy's U-Net needs a multiple of {HORIZON_MULTIPLE}"
            )
        if not 0 < out.expectile < 1:
            raise DeasError(f"--expectile must be in (0, 1), got {out.expectile}")
        if not 0 < out.finetune_lr <= 1:
            raise DeasError(f"--finetune-lr must be in (0, 1], got {out.finetune_lr}")
        if out.finetune_demo_share is not None and not 0 < out.finetune_demo_share < 1:
            raise DeasError(f"--finetune-demo-share must be in (0, 1), got {out.finetune_demo_share}")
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
        """The policies the chosen methods run (``base`` first, then the fine-tuned ones in stage order)."""
        used = {self.actor_name() if m.policy == ACTOR else m.policy for m in self.method_entries()}
        return ["base"] + [p for p in finetuned_policies() if p in used]

    def critics_needed(self) -> list[str]:
        """The critic kinds the chosen methods, the fine-tunes' data (``awr``'s scores) and the rounds
        use, in :data:`~deas_vla.recipes.demo.stages.CRITICS` order."""
        used = {m.critic for m in self.method_entries()}
        policies = self.policies_needed()
        used |= {c for stage in STAGES if stage.policy in policies for c in stage.uses}
        if self.rounds > 1:
            used.add("deas")
        return [c for c in CRITICS if c in used]

    @property
    def critic_training_seed(self) -> int:
        """The critics' training seed: ``--critic-seed``, else ``--seed``."""
        return self.seed if self.critic_seed is None else self.critic_seed

    def stage_settings(self, needed_only: bool = False) -> dict[str, dict[str, Any]]:
        """Every stage folder (``needed_only``: of the stages these settings run) -> what its output
        depends on (:data:`~deas_vla.recipes.demo.stages.STAGES`)."""
        return stage_settings(self, needed_only)


def _alias(name: str) -> str:
    return ALIASES.get(name.strip(), name.strip())
