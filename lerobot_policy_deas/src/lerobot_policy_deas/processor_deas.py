"""The guided policy's own pipelines: thin on purpose, because the base policy's run inside it.

Who normalises what (the contract tested in ``tests/test_lerobot_plugin.py``):

* LeRobot's loop (``lerobot-eval``, ``lerobot-record``, ...) calls this **preprocessor** on the
  raw observation (``observation.state``, ``observation.environment_state``, images in [0, 1],
  ``task``): it renames keys (``--rename_map``), adds a batch dimension to an unbatched
  observation and moves tensors to the policy's device. It does **not** normalise.
* ``DeasPolicy.select_action`` hands that raw observation to ``ValueGuidedSampler``, which
  passes it through the **base policy's own preprocessor** (loaded from the base folder: rename
  -> batch -> device -> normalise with the base's dataset statistics [-> tokenise]) exactly once
  before sampling, and each candidate chunk through the **base policy's own postprocessor**
  (unnormalise [-> relative-to-absolute] -> CPU) exactly once. So the base sees exactly what
  ``lerobot-eval --policy.path=<base>`` would feed it, and candidates are in the environment's
  action space.
* The **critic** reads the raw observation (``state_key`` columns and, for a column embedding,
  that column) and scores the unnormalised candidates: the same raw values it was trained on from
  the dataset. It normalises internally with statistics stored in its checkpoint.
* This **postprocessor** only moves the chosen action to the CPU: it is already unnormalised.

Both pipelines keep LeRobot's standard step names (``rename_observations_processor``,
``device_processor``), so the overrides ``lerobot-eval`` applies (device, rename map) work.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    RenameObservationsProcessorStep,
)
from lerobot.processor.factory import make_policy_processor_pipelines

from .configuration_deas import DeasConfig


def make_deas_pre_post_processors(
    config: DeasConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The guided policy's (pre, post) pipelines: rename -> batch -> device, and -> CPU.

    ``dataset_stats`` is accepted for LeRobot's factory signature and ignored: normalisation is the
    base policy's (its statistics live in its own processor files) and the critic's (in its
    checkpoint); see the module docstring for which side normalises what.
    """
    del dataset_stats
    return make_policy_processor_pipelines(
        input_steps=[
            RenameObservationsProcessorStep(rename_map={}),
            AddBatchDimensionProcessorStep(),
            DeviceProcessorStep(device=config.device or "cpu"),
        ],
        output_steps=[DeviceProcessorStep(device="cpu")],
    )
