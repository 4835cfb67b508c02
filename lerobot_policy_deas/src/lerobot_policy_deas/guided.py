"""``deas-vla guided``: a LeRobot checkpoint + a critic -> a guided folder LeRobot runs as is.

The folder is a LeRobot policy of type ``"deas"`` (the ``lerobot_policy_deas`` plugin in this
repository, which LeRobot's ``register_third_party_plugins()`` finds once installed), so every
LeRobot command that takes ``--policy.path`` runs the guided policy::

    deas-vla guided --policy outputs/train/.../pretrained_model --critic runs/critic --n 10 --output guided/
    lerobot-eval --policy.path=guided/ --env.type=pusht --eval.n_episodes=50 --eval.batch_size=10

It holds ``config.json`` (``"type": "deas"``, the sampling settings, where the base policy and
critic are and what they were: base type, action dim, critic horizon, embedding fingerprint),
``policy_preprocessor.json`` / ``policy_postprocessor.json`` (the guided policy's thin pipelines:
rename, batch, device; the base policy's own normalisation runs inside the sampler), and, by
default, copies of the base checkpoint (``base/``: every top-level file, processors included) and
of the critic (``critic/``: config, weights, card). ``--no-copy`` records their absolute paths
instead. The folder is written beside ``--output`` and loaded back with the plugin exactly as
``lerobot-eval`` will load it before it is moved into place, so a folder that exists is one that
loads; before that, the critic's state and embedding widths are checked against the base
policy's input features (:func:`~lerobot_policy_deas.modeling_deas.check_fit`), and the
temporary folders of killed runs are swept.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from deas_vla.config import Command, option
from deas_vla.errors import DeasError
from deas_vla.staging import written_whole

from . import modeling_deas as modeling
from .configuration_deas import DeasConfig
from .processor_deas import make_deas_pre_post_processors

CRITIC_FILES = ("config.json", "model.safetensors", "README.md")


@dataclass
class GuidedConfig:
    """Every knob of ``deas-vla guided``."""

    policy: str = option(
        "",
        help="LeRobot policy checkpoint folder (config.json, model.safetensors and its processor files)",
        required=True,
    )
    critic: str = option("", help="critic folder written by `deas-vla train-critic`", required=True)
    output: str = option("guided", help="guided policy folder to write (for lerobot-eval --policy.path=...)")
    n: int = option(10, help="candidate chunks per observation")
    selection: str = option("greedy", help="how to pick among the candidates", choices=("greedy", "softmax"))
    temperature: float = option(1.0, help="softmax temperature (> 0; used exactly as given)")
    execute_steps: int | None = option(
        None,
        help="actions of the chosen chunk to execute before deciding again (default: min(H, n_action_steps))",
    )
    seed: int | None = option(None, help="seed of the sampler's generator (default: torch's global RNG)")
    device: str | None = option(None, help="device recorded in config.json (default: the base policy's)")
    copy: bool = option(
        True, help="copy base policy and critic into the folder; --no-copy records their paths"
    )
    overwrite: bool = option(False, help="replace an existing --output folder")


def _copy_files(src: Path, dst: Path, names: tuple[str, ...] | None = None) -> None:
    """Copy the top-level files of ``src`` (or only ``names``, those present) into ``dst``."""
    dst.mkdir(parents=True)
    for p in sorted(src.iterdir()):
        if p.is_file() and (names is None or p.name in names):
            shutil.copy2(p, dst / p.name)


def write_guided(cfg: GuidedConfig) -> Path:
    """Write the guided folder ``cfg.output``; returns its path. Fails with one DeasError line."""
    base_dir, critic_dir, out = Path(cfg.policy).expanduser(), Path(cfg.critic).expanduser(), Path(cfg.output)
    if not base_dir.is_dir():
        raise DeasError(
            f"{base_dir}: --policy is not a folder (a LeRobot checkpoint holds config.json, model.safetensors)"
        )
    if out.resolve() in (base_dir.resolve(), critic_dir.resolve()):
        raise DeasError(f"{out}: --output must not be the --policy or --critic folder")
    if out.exists() and not (out.is_dir() and not any(out.iterdir())) and not cfg.overwrite:
        raise DeasError(f"{out}: already exists; pass --overwrite to replace it")
    where = "--policy"
    base_cfg = modeling.read_base_config(base_dir, where)
    critic = modeling.load_critic(critic_dir, "cpu", "--critic")
    device = cfg.device or str(base_cfg.device or "cpu")
    config = DeasConfig(
        n=cfg.n,
        selection=cfg.selection,
        temperature=cfg.temperature,
        execute_steps=cfg.execute_steps,
        seed=cfg.seed,
        device=device,
        input_features=dict(base_cfg.input_features),
        output_features=dict(base_cfg.output_features),
        base_policy_type=base_cfg.type,
        action_dim=modeling.base_action_dim(base_cfg),
        critic_horizon=critic.config.horizon,
        critic_embedding=modeling.critic_embedding(critic),
    )
    modeling.check_fit(config, base_cfg, critic, base_dir, critic_dir)

    with written_whole(out, "tmp", "the guided folder") as tmp:
        if cfg.copy:
            _copy_files(base_dir, tmp / modeling.BASE_DIR)
            _copy_files(critic_dir, tmp / modeling.CRITIC_DIR, CRITIC_FILES)
            config.base_policy_path, config.critic_path = modeling.BASE_DIR, modeling.CRITIC_DIR
        else:
            config.base_policy_path, config.critic_path = str(base_dir.resolve()), str(critic_dir.resolve())
        config._save_pretrained(tmp)
        pre, post = make_deas_pre_post_processors(config)
        pre.save_pretrained(tmp)
        post.save_pretrained(tmp)
        (tmp / "README.md").write_text(_card(config, out))
        # Load it back the way lerobot-eval will (same class, same checks) before it goes into place.
        try:
            modeling.DeasPolicy.from_pretrained(tmp)
        except DeasError as exc:  # name the user's folders, not the temporary copies
            raise DeasError(_user_paths(str(exc), tmp, base_dir, critic_dir, out)) from exc
    return out


def _user_paths(message: str, tmp: Path, base_dir: Path, critic_dir: Path, out: Path) -> str:
    """``message`` with the temporary folder's paths replaced by the folders the user named."""
    for inside, outside in (
        (tmp / modeling.BASE_DIR, base_dir),
        (tmp / modeling.CRITIC_DIR, critic_dir),
        (tmp, out),
    ):
        message = message.replace(str(inside), str(outside))
    return message


def _card(config, out: Path) -> str:
    return "\n".join(
        [
            "---",
            "library_name: lerobot",
            "tags: [robotics, deas, value-guided-sampling]",
            "---",
            "# DEAS-guided LeRobot policy",
            "",
            f"Base policy `{config.base_policy_type}` ({config.base_policy_path}), critic {config.critic_path} "
            f"(H = {config.critic_horizon}); best of n = {config.n} chunks, selection `{config.selection}`"
            + (f", temperature {config.temperature}" if config.selection == "softmax" else "")
            + ".",
            "",
            "Needs `lerobot` and the `lerobot_policy_deas` plugin installed; then:",
            "",
            f"    lerobot-eval --policy.path={out} --env.type=<env> --eval.n_episodes=50",
            "",
        ]
    )


# ---- CLI ----------------------------------------------------------------------------------------
def run(cfg: GuidedConfig) -> int:
    out = write_guided(cfg)
    print(
        f"guided policy written to {out}/ (type 'deas'); run it with: lerobot-eval --policy.path={out} --env.type=<env>"
    )
    return 0


# The command lives in the plugin (it needs the plugin's classes, and the plugin needs the core), so no
# import crosses from the core to the plugin: this distribution registers COMMANDS under the
# `deas_vla.commands` entry-point group (pyproject.toml), which deas_vla.cli reads.
COMMANDS = [
    Command(
        "guided",
        GuidedConfig,
        run,
        help="combine a LeRobot policy checkpoint and a critic into a guided LeRobot policy folder",
        description=__doc__,
    )
]
