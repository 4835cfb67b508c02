"""The dataset flags every command shares: which folder or file, and which key feeds each role.

Commands that read rollouts (``inspect``, ``train-critic``, ``score``, ...) inherit their config
from :class:`DatasetOptions`, so ``--dataset`` and the key flags are defined once.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deas_vla.config import option
from deas_vla.data.episodes import Rollouts
from deas_vla.data.load import (
    DEFAULT_ACTION_KEY,
    DEFAULT_DONE_KEY,
    DEFAULT_REWARD_KEY,
    DEFAULT_STATE_KEY,
    DEFAULT_SUCCESS_KEY,
    load_rollouts,
)


@dataclass
class DatasetOptions:
    """A rollout dataset and the key of each role (see :func:`deas_vla.data.load.load_rollouts`)."""

    dataset: str = option(
        "", help="rollout dataset: LeRobot v3.0 / v2.1 folder or robomimic/RoboCasa HDF5 file", required=True
    )
    action_key: str = option(
        DEFAULT_ACTION_KEY, help="action key(s), comma-separated; modality parts like action.eef_pos work too"
    )
    state_key: str = option(
        DEFAULT_STATE_KEY,
        help='robot state key(s), comma-separated, e.g. "state.eef_pos,state.gripper_qpos"; "" for none',
    )
    embedding_key: str | None = option(
        None, help="dataset column used as the embedding (e.g. observation.environment_state)"
    )
    reward_key: str = option(DEFAULT_REWARD_KEY, help="per-frame reward key")
    success_key: str = option(DEFAULT_SUCCESS_KEY, help="per-frame success key")
    done_key: str = option(DEFAULT_DONE_KEY, help="per-frame done key")
    extra_key: list[str] = option([], help="another per-frame key to read (repeatable)")

    def load(self, extra: tuple[str, ...] = ()) -> Rollouts:
        """Read ``dataset`` with these keys (plus ``extra`` keys) into :class:`Rollouts`."""
        return load_rollouts(
            self.dataset,
            action_key=self.action_key,
            state_key=self.state_key,
            embedding_key=self.embedding_key,
            reward_key=self.reward_key,
            success_key=self.success_key,
            done_key=self.done_key,
            extra_keys=(*self.extra_key, *extra),
        )

    def modality_parts(self, group: str) -> list[list[Any]] | None:
        """``[[name, width], ...]``: the GR00T modality parts of the ``"action"`` or ``"state"`` column, in column order.

        Read from ``meta/modality.json`` when ``action_key`` / ``state_key`` is a single column that
        the group's parts tile exactly (RoboCasa 1.0 / GR00T datasets); ``None`` otherwise. Recorded
        in the critic so a policy that concatenates the parts in another order can be reordered.
        """
        key = self.action_key if group == "action" else self.state_key
        default = "action" if group == "action" else "observation.state"
        path = Path(self.dataset) / "meta" / "modality.json"
        if not key or not path.is_file() or "," in key:
            return None
        try:
            parts = json.loads(path.read_text()).get(group, {})
            spans = sorted(
                (int(v["start"]), int(v["end"]), name)
                for name, v in parts.items()
                if v.get("original_key", default) == key
            )
        except (OSError, ValueError, TypeError, KeyError, AttributeError):
            return None  # the reader reports a damaged modality.json where it matters
        if not spans or spans[0][0] != 0 or any(a[1] != b[0] for a, b in zip(spans, spans[1:], strict=False)):
            return None
        return [[name, end - start] for start, end, name in spans]
