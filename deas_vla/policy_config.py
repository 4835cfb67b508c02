"""Reading a LeRobot policy ``config.json`` (a ``PreTrainedConfig``), with one clear error per problem.

Used by ``deas-vla finetune`` (``--policy`` / ``--policy-config``) and by the LeRobot plugin
(the base policy of a guided folder). LeRobot is imported only when a config is read.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from deas_vla.errors import DeasError, require

CONFIG_NAME = "config.json"


def read_policy_config(
    path: str | Path,
    source: str,
    role: str = "policy",
    refuse: Mapping[str, str] | None = None,
    wrap_parse_errors: bool = True,
) -> Any:
    """The LeRobot ``PreTrainedConfig`` saved in ``path`` (a ``config.json``, or a folder holding one).

    ``source`` says where the path came from (``"--policy"``, ``"base_policy_path in guided/config.json"``)
    and ``role`` what it is (``"policy"``, ``"base policy"``); both appear in the error messages.
    ``refuse`` maps a policy type to the reason it is not accepted here. Every failure (missing or
    cut-short file, no or unknown ``type``) is one :class:`DeasError` naming the file, and so is a
    field LeRobot's own parser rejects unless ``wrap_parse_errors`` is False (then LeRobot's
    exception is raised as it is, as code running inside LeRobot expects).
    """
    policies = require("lerobot.configs.policies", "lerobot", "reading a LeRobot policy config")
    require("lerobot.policies", "lerobot", "reading a LeRobot policy config")  # registers every type
    path = Path(path)
    file = path / CONFIG_NAME if path.is_dir() else path
    if not file.is_file():
        raise DeasError(f"{file}: not found (the {role} named by {source}: a LeRobot policy folder holds it)")
    try:
        data = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DeasError(f"{file}: not readable JSON ({exc})") from exc
    kind = data.get("type") if isinstance(data, dict) else None
    if not isinstance(kind, str):
        raise DeasError(f'{file}: not a LeRobot policy config (no "type" field, e.g. "diffusion" or "act")')
    if refuse and kind in refuse:
        raise DeasError(f"{file}: {refuse[kind]}")
    known = sorted(k for k in policies.PreTrainedConfig.get_known_choices() if k not in (refuse or {}))
    if kind not in known:
        raise DeasError(f"{file}: unknown {role} type {kind!r}; valid LeRobot policy types: {known}")
    if kind == "groot" and path.is_dir():  # GR00T loads its base model and tokenizer from elsewhere
        from deas_vla.adapters.lerobot_groot import check_groot_checkpoint

        check_groot_checkpoint(path)
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copyfile(file, Path(tmp) / CONFIG_NAME)  # LeRobot reads <folder>/config.json only
        try:
            return policies.PreTrainedConfig.from_pretrained(tmp)
        except Exception as exc:  # draccus' decoding errors and the config's own __post_init__ checks
            if not wrap_parse_errors:
                raise
            raise DeasError(
                f"{file}: not a valid LeRobot {kind!r} config ({type(exc).__name__}: {exc})"
            ) from exc
