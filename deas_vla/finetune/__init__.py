"""``deas-vla finetune``: weighted behaviour cloning of any LeRobot policy, from a checkpoint or from scratch.

:func:`finetune` trains a LeRobot ``PreTrainedPolicy`` with its own ``forward`` loss on batches
built the way ``lerobot-train`` builds them: ``LeRobotDataset`` with the policy's
``delta_timestamps`` (so pad masks such as ``action_is_pad`` come from LeRobot), the policy's own
pre/post processors, its optimiser and scheduler presets and gradient clipping, and the last
``drop_n_last_frames`` of every episode left out as LeRobot's ``EpisodeAwareSampler`` does.

* Starting point: ``policy`` (a checkpoint folder: ``config.json`` + ``model.safetensors`` + its
  processors, normalisation stats included) or ``policy_config`` (a LeRobot policy
  ``config.json`` with its ``type``, e.g. a saved ``DiffusionConfig``): a fresh policy with random
  weights whose features and normalisation stats come from the datasets.
* Data: several ``dataset`` folders are mixed (experts + rollouts). Each ``scores`` folder (from
  ``deas-vla score``) is matched to the dataset it was written for (same frames, index and
  actions; anything else is refused naming both); frames of a dataset without scores take
  ``expert_weight``.
* Weights (``mode``, see :mod:`deas_vla.weights`) act by weighted sampling of frames
  (``weighting="sample"``, any policy: a frame of weight 0 is never drawn) or, for policies whose
  ``forward`` takes ``reduction="none"`` (SmolVLA, pi0, pi05), in the loss (``weighting="loss"``:
  uniform frames, ``sum(w l) / sum(w)`` as ``lerobot-train`` weights RA-BC).
* Runs through accelerate (``accelerate launch -m deas_vla.cli finetune ...``), shows tqdm, logs
  TensorBoard scalars (loss, lr, grad norm, weight statistics, effective sample size), writes
  atomic safetensors checkpoints; ``resume`` continues from the newest one and ends with the
  same weights as a run never stopped (bit-identical on CPU: batches are a pure function of
  ``(seed, step)``, and the model, optimiser, scheduler and torch RNG states are restored).

The output folder holds the policy as LeRobot saves it (``config.json``, ``model.safetensors``,
``policy_preprocessor.json`` / ``policy_postprocessor.json`` and their stats), so
``PreTrainedPolicy.from_pretrained(out)`` + ``make_pre_post_processors(cfg,
pretrained_path=out)``, ``lerobot-eval --policy.path=out`` and ``ValueGuidedSampler`` load it as is;
plus ``finetune_config.json``, ``weights.json``, ``metrics.jsonl``, ``tensorboard/`` and
``checkpoints/``.

Modules: :mod:`~deas_vla.finetune.config` (:class:`FinetuneConfig`),
:mod:`~deas_vla.finetune.policy` (the policy, its processors, optimiser and scheduler),
:mod:`~deas_vla.finetune.data` (datasets, the frame cache, batches by weight),
:mod:`~deas_vla.finetune.frame_weights` (every frame's weight and the sampling CDF),
:mod:`~deas_vla.finetune.loop` (:func:`finetune` around :func:`update_step`).
"""

from __future__ import annotations

from deas_vla.config import Command
from deas_vla.finetune.config import CONFIG_FILE, WEIGHTINGS, WEIGHTS_FILE, FinetuneConfig
from deas_vla.finetune.data import FrameSource, StepBatches, step_batch
from deas_vla.finetune.frame_weights import FrameWeights, frame_weights
from deas_vla.finetune.loop import finetune, run, update_step
from deas_vla.finetune.policy import build_policy, supports_loss_weights
from deas_vla.score import COMMANDS as SCORE_COMMANDS

__all__ = [
    "COMMANDS",
    "CONFIG_FILE",
    "WEIGHTINGS",
    "WEIGHTS_FILE",
    "FinetuneConfig",
    "FrameSource",
    "FrameWeights",
    "StepBatches",
    "build_policy",
    "finetune",
    "frame_weights",
    "run",
    "step_batch",
    "supports_loss_weights",
    "update_step",
]


# `deas-vla score` and `deas-vla finetune`, registered together by deas_vla.cli
COMMANDS = [
    *SCORE_COMMANDS,
    Command(
        "finetune",
        FinetuneConfig,
        run,
        help="weighted behaviour cloning of a LeRobot policy (critic advantages, filtered BC, from scratch)",
        description=__doc__,
    ),
]
