"""The settings of ``deas-vla finetune`` (:class:`FinetuneConfig`), and which a ``--resume`` may change."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from deas_vla.config import option
from deas_vla.errors import DeasError, require_device
from deas_vla.weights import MODES

#: modes that change what the policy takes, not only how its frames are weighted (:mod:`deas_vla.conditioning`)
INPUT_MODES = ("advantage-conditioned",)
FINETUNE_MODES = (*MODES, *INPUT_MODES)

WEIGHTINGS = ("sample", "loss")
DEVICES = ("cpu", "cuda")
CONFIG_FILE = "finetune_config.json"
WEIGHTS_FILE = "weights.json"
# (the frame cache never changes what a batch holds, so its settings may change on --resume too)
RESUMABLE_CHANGES = {
    "steps",
    "resume",
    "progress",
    "save_every",
    "log_every",
    "output",
    "num_workers",
    "cache_frames",
    "camera_cache_mb",
}
# fields holding paths: compared resolved on --resume
PATH_FIELDS = ("policy", "policy_config", "dataset", "scores", "critic")


@dataclass
class FinetuneConfig:
    """Every knob of ``deas-vla finetune`` (stable Python API: ``finetune(FinetuneConfig(...))``)."""

    dataset: list[str] = option(
        [], help="LeRobot dataset folder (repeatable: experts and rollouts are mixed)", required=True
    )
    policy: str | None = option(None, help="LeRobot policy checkpoint folder to fine-tune")
    policy_config: str | None = option(
        None, help='LeRobot policy config.json (with "type") to train a fresh policy from scratch instead'
    )
    scores: list[str] = option([], help="scores folder from `deas-vla score` (repeatable), one per dataset")
    critic: str | None = option(None, help="refuse scores that this critic folder did not write")
    mode: str = option(
        "awr",
        help="weights of scored frames, or advantage-conditioned (every frame, its advantage label as an input)",
        choices=FINETUNE_MODES,
    )
    expert_weight: float = option(1.0, help="weight of every frame of a dataset without scores")
    dataset_share: list[float] = option(
        [],
        help="share of each batch drawn from each --dataset, one per --dataset in its order (repeatable; "
        "normalised to sum 1; default: in proportion to each dataset's frames x weights)",
    )
    weighting: str = option(
        "sample", help="weights act by sampling frames, or in the loss (reduction='none')", choices=WEIGHTINGS
    )
    beta: float | None = option(
        None, help="recompute AWR weights with this temperature (default: the scores')"
    )
    max_weight: float | None = option(None, help="recompute AWR weights with this cap (default: the scores')")
    positive_fraction: float | None = option(
        None,
        help="recompute advantage-filtered weights with this fraction in (0, 1] (default: the scores'); "
        "advantage-conditioned: the share of scored frames labelled positive, in (0, 1) (default 0.3)",
    )
    steps: int = option(2000, help="gradient steps")
    batch_size: int = option(32, help="batch size per process")
    lr: float | None = option(None, help="learning rate (default: the policy's optimiser preset)")
    scheduler: bool = option(True, help="use the policy's learning-rate scheduler preset")
    seed: int = option(0, help="random seed (batches, noise, fresh weights)")
    num_workers: int = option(0, help="DataLoader worker processes")
    cache_frames: bool = option(
        True,
        help="keep decoded frames in memory, each read once (camera images as uint8, up to "
        "--camera-cache-mb; each DataLoader worker keeps its own)",
    )
    camera_cache_mb: int = option(
        2048, help="memory for decoded camera images of --cache-frames, in MiB (0: decode every time)"
    )
    device: str | None = option(None, help="cpu or cuda (default: what accelerate picks)")
    save_every: int = option(500, help="checkpoint every N steps")
    log_every: int = option(50, help="scalars every N steps")
    output: str = option("runs/finetuned", help="output folder (policy, checkpoints, logs)")
    resume: bool = option(False, help="continue from the newest checkpoint in --output")
    progress: bool = option(True, help="show a progress bar")

    def validate(self) -> None:
        """Refuse out-of-range settings with the flag's name."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise DeasError(f"--{f.name.replace('_', '-')} must be a finite number, got {value}")
        if not self.dataset:
            raise DeasError("--dataset is required (a LeRobot dataset folder; repeat it to mix several)")
        if (self.policy is None) == (self.policy_config is None):
            raise DeasError(
                "pass exactly one of --policy (a checkpoint to fine-tune) or --policy-config (from scratch)"
            )
        if self.beta is not None and not self.beta > 0:
            raise DeasError(f"--beta must be > 0, got {self.beta}")
        if self.max_weight is not None and not self.max_weight > 0:
            raise DeasError(f"--max-weight must be > 0, got {self.max_weight}")
        from deas_vla.conditioning import check_config

        check_config(self)  # (before the (0, 1] check: advantage-conditioned labels need (0, 1))
        if self.positive_fraction is not None and not 0 < self.positive_fraction <= 1:
            raise DeasError(f"--positive-fraction must be in (0, 1], got {self.positive_fraction}")
        if self.dataset_share:
            if len(self.dataset_share) != len(self.dataset):
                raise DeasError(
                    f"--dataset-share: {len(self.dataset_share)} value(s) for {len(self.dataset)} --dataset(s); "
                    "give one share per --dataset, in the same order"
                )
            bad = [x for x in self.dataset_share if not (math.isfinite(x) and x >= 0)]
            if bad or not sum(self.dataset_share) > 0:
                raise DeasError(
                    f"--dataset-share must be finite numbers >= 0 with a positive sum, got {self.dataset_share}"
                )
        if self.expert_weight < 0:
            raise DeasError(f"--expert-weight must be >= 0, got {self.expert_weight}")
        if self.mode not in FINETUNE_MODES:
            raise DeasError(f"--mode must be one of {list(FINETUNE_MODES)}, got {self.mode!r}")
        if self.weighting not in WEIGHTINGS:
            raise DeasError(f"--weighting must be one of {list(WEIGHTINGS)}, got {self.weighting!r}")
        for flag, value, low in (
            ("--steps", self.steps, 1),
            ("--batch-size", self.batch_size, 1),
            ("--save-every", self.save_every, 1),
            ("--log-every", self.log_every, 1),
            ("--num-workers", self.num_workers, 0),
            ("--camera-cache-mb", self.camera_cache_mb, 0),
        ):
            if value < low:
                raise DeasError(f"{flag} must be >= {low}, got {value}")
        if self.lr is not None and not 0 < self.lr <= 1:
            raise DeasError(f"--lr must be in (0, 1], got {self.lr}")
        if self.device is not None and self.device not in DEVICES:
            raise DeasError(f"--device must be one of {list(DEVICES)}, got {self.device!r}")
        if self.device is not None:
            require_device(self.device, "--device")
