"""Advantage conditioning (RECAP, pi0.6): the policy is told whether a frame's DEAS advantage is positive.

Training labels every frame ``l_t = 1[A_t >= q]`` with ``q`` the ``1 - p`` quantile of the scored
frames' advantages (``p`` = ``--positive-fraction``, the share labelled positive; frames of a
dataset without scores, the demos, are positive) and trains the policy by BC on *all* frames with
``l_t`` as an input; at inference the policy is conditioned on ``positive``. The label goes in:

* ``task`` (language-conditioned policies: their preprocessor tokenizes the task text): the text
  becomes ``"<task> Advantage: positive"`` (or ``"... Advantage: negative"``);
* ``state`` (every other policy with ``observation.state``): the state gets one more entry, +1
  positive and -1 not, appended after normalisation. The policy is rebuilt with the wider state
  and loaded with the base's weights; the columns of its first layers that read the new entry
  (found by feeding the label as +1 and as -1 and seeing which inputs change) start at zero, so
  before training its outputs are exactly the base's.

The label travels in a batch as :data:`LABEL_KEY` (``(B,)``, 1.0 positive / 0.0 not), which the
:class:`~deas_vla.conditioning_step.AdvantageConditionStep` saved in the policy's own preprocessor
consumes; without it (inference) the step applies its ``inference_label``. So
``make_pre_post_processors(cfg, pretrained_path=folder)``, ``lerobot-eval`` and a guided folder
built on the checkpoint all condition on ``positive`` with no extra code; the step records its
route in ``policy_preprocessor.json``, which :func:`read_condition` reads back.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deas_vla.errors import DeasError

LABEL_KEY = "observation.advantage_label"
STATE_KEY = "observation.state"
ROUTES = ("task", "state")
LABELS = ("positive", "negative")
STEP_CLASS = "deas_vla.conditioning_step.AdvantageConditionStep"
PREPROCESSOR_FILE = "policy_preprocessor.json"


def label_text(task: str, positive: bool) -> str:
    """The task text carrying the label: ``"<task> Advantage: positive|negative"``."""
    return f"{task.rstrip()} Advantage: {'positive' if positive else 'negative'}"


def check_positive_fraction(fraction: float, flag: str = "--positive-fraction") -> float:
    """The label's share of positive frames must be in (0, 1) (0 or 1 would give one label only)."""
    if not (isinstance(fraction, int | float) and np.isfinite(fraction) and 0 < fraction < 1):
        raise DeasError(
            f"{flag} must be in (0, 1) for --mode advantage-conditioned (the share of frames labelled "
            f"positive), got {fraction}"
        )
    return float(fraction)


def advantage_labels(advantage: np.ndarray, positive_fraction: float, what: str = "advantage") -> np.ndarray:
    """``(T,)`` float 1.0 / 0.0: ``l_t = 1[A_t >= q]``, ``q`` the ``1 - p`` quantile of ``A`` (top ``p``)."""
    from deas_vla.weights import advantage_positive

    check_positive_fraction(positive_fraction)
    return advantage_positive(advantage, positive_fraction, what).astype(np.float64)


def find_route(pre: Any, policy_cfg: Any, where: str) -> str:
    """``task`` when the preprocessor tokenizes the task text, else ``state`` when the policy takes
    ``observation.state``; neither is one :class:`DeasError` naming ``where``."""
    if any(type(s).__name__ == "TokenizerProcessorStep" for s in getattr(pre, "steps", [])):
        return "task"
    if STATE_KEY in (getattr(policy_cfg, "input_features", None) or {}):
        return "state"
    raise DeasError(
        f"--mode advantage-conditioned: the {getattr(policy_cfg, 'type', '?')!r} policy of {where} takes "
        f"neither a task text (no tokenizer in its preprocessor) nor {STATE_KEY!r}, so the advantage "
        "label has no way in"
    )


def read_condition(folder: str | Path) -> dict[str, Any] | None:
    """The advantage conditioning saved in a checkpoint's preprocessor (its step's config), or ``None``."""
    file = Path(folder) / PREPROCESSOR_FILE
    if not file.is_file():
        return None
    try:
        steps = json.loads(file.read_text()).get("steps", [])
    except (OSError, json.JSONDecodeError) as exc:
        raise DeasError(f"{file}: cannot read JSON ({exc})") from exc
    for s in steps:
        if isinstance(s, dict) and s.get("class") == STEP_CLASS:
            return dict(s.get("config") or {})
    return None


def raw_input_features(features: dict[str, Any], source: str | Path | Any) -> dict[str, Any]:
    """The policy's input features as a raw observation holds them. ``source``: its checkpoint folder
    or its preprocessor. With the ``state`` route, ``observation.state`` has one entry less than the
    policy's config says (the preprocessor appends the label)."""
    if isinstance(source, str | Path):
        route = (read_condition(source) or {}).get("route")
    else:
        steps = [s for s in getattr(source, "steps", []) if type(s).__name__ == "AdvantageConditionStep"]
        route = steps[0].route if steps else None
    ft = features.get(STATE_KEY)
    if route != "state" or ft is None:
        return features
    return {**features, STATE_KEY: type(ft)(type=ft.type, shape=(int(ft.shape[0]) - 1, *ft.shape[1:]))}


def check_condition(folder: str | Path, asked: str | None) -> dict[str, Any] | None:
    """Refuse a conditioning request that does not fit the checkpoint in ``folder``.

    ``asked``: ``"positive"`` / ``"negative"`` (conditioning wanted) or ``None`` (the policy as it
    was trained). A label asked of a policy trained without conditioning, or a conditioned policy
    run with ``asked=None`` by a caller that requires it explicit, is one :class:`DeasError`.
    Returns the saved conditioning (or ``None``)."""
    saved = read_condition(folder)
    if asked is not None and asked not in LABELS:
        raise DeasError(f"--condition must be one of {list(LABELS)}, got {asked!r}")
    if asked is not None and saved is None:
        raise DeasError(
            f"{Path(folder) / PREPROCESSOR_FILE}: conditioning on {asked!r} was asked for, but this policy was "
            "trained without advantage conditioning (fine-tune it with --mode advantage-conditioned)"
        )
    if asked is None and saved is not None:
        raise DeasError(
            f"{Path(folder) / PREPROCESSOR_FILE}: this policy was trained with advantage conditioning "
            f"(route {saved.get('route')!r}); say which label to condition on (--condition positive)"
        )
    return saved


def insert_step(pre: Any, route: str, inference_label: str = "positive") -> Any:
    """``pre`` with an :class:`~deas_vla.conditioning_step.AdvantageConditionStep`: before the task
    text is read (``task``) or after normalisation (``state``). Returns ``pre`` (changed in place)."""
    from deas_vla.conditioning_step import AdvantageConditionStep

    if any(isinstance(s, AdvantageConditionStep) for s in pre.steps):
        raise DeasError("the policy's preprocessor already conditions on the advantage label")
    step = AdvantageConditionStep(route=route, inference_label=inference_label)
    steps = list(pre.steps)
    if route == "task":
        names = [type(s).__name__ for s in steps]
        # before the first step that reads the task text: SmolVLA's / pi0's newline steps, pi05's prompt
        # builder, the tokenizer
        at = next(i for i, n in enumerate(names) if "NewLine" in n or "Tokenizer" in n)
    else:
        at = len(steps)
        for i, s in enumerate(steps):
            if type(s).__name__ == "NormalizerProcessorStep":
                at = i + 1
    pre.steps = [*steps[:at], step, *steps[at:]]
    return pre


def widened_policy(base: Any, pre: Any, probe: dict[str, Any], seed: int = 0) -> Any:
    """A copy of ``base`` whose ``observation.state`` has one more entry (the label), with the
    base's weights and zeros in the columns of its first layers that read the label.

    ``pre``: the preprocessor with the ``state`` step (:func:`insert_step`); ``probe``: one raw
    training batch (observation, action and pad keys, as the policy's ``forward`` takes it). The
    label's columns are found by running ``forward`` on ``probe`` with the label +1 and -1 under
    the same noise and comparing the inputs of every layer whose weight grew. Raises
    :class:`DeasError` when a grown layer is not a Linear or Conv layer, when the changed inputs
    do not match the growth, or when the widened policy's loss differs from the base's."""
    import copy

    import torch

    cfg = copy.deepcopy(base.config)
    ft = cfg.input_features[STATE_KEY]
    cfg.input_features[STATE_KEY] = type(ft)(type=ft.type, shape=(int(ft.shape[0]) + 1, *ft.shape[1:]))
    if hasattr(cfg, "pretrained_backbone_weights"):
        cfg.pretrained_backbone_weights = None  # every weight comes from the base: nothing to download
    torch.manual_seed(seed)
    wide = type(base)(cfg)
    wide.to(next(base.parameters()).device)
    have = base.state_dict()
    grown = {k: v for k, v in wide.state_dict().items() if k in have and v.shape != have[k].shape}
    missing = sorted(set(wide.state_dict()) ^ set(have))
    if missing:
        raise DeasError(
            f"widening {STATE_KEY}: the rebuilt {cfg.type!r} policy has other parameters ({missing[:3]})"
        )
    modules = {}
    for name in grown:
        owner, _, leaf = name.rpartition(".")
        module = wide.get_submodule(owner)
        if leaf != "weight" or not isinstance(module, torch.nn.Linear | torch.nn.Conv1d | torch.nn.Conv2d):
            raise DeasError(
                f"widening {STATE_KEY}: {name} ({type(module).__name__}) grew from {list(have[name].shape)} to "
                f"{list(grown[name].shape)}; only Linear / Conv input layers can take the label"
            )
        modules[owner] = module
    seen: dict[str, list[torch.Tensor]] = {k: [] for k in modules}
    hooks = [
        m.register_forward_pre_hook(lambda mod, args, key=key: seen[key].append(args[0].detach().clone()))
        for key, m in modules.items()
    ]
    was_training = wide.training
    wide.train()  # (a training forward reaches every input layer, e.g. ACT's VAE encoder; the state is reloaded below)
    try:
        with torch.no_grad():
            for value in (1.0, 0.0):
                batch = dict(probe)
                batch[LABEL_KEY] = torch.full((_batch_size(probe),), value)
                torch.manual_seed(seed)
                wide.forward(pre(batch))
    finally:
        for h in hooks:
            h.remove()
    state = {k: v for k, v in have.items()}
    for key, module in modules.items():
        name = f"{key}.weight"
        if len(seen[key]) != 2:
            raise DeasError(
                f"widening {STATE_KEY}: {key} ran {len(seen[key])} times in one forward (expected once)"
            )
        dim = -1 if isinstance(module, torch.nn.Linear) else 1
        pos, neg = (x.movedim(dim, -1).reshape(-1, x.shape[dim]) for x in seen[key])
        changed = (pos - neg).abs().amax(0) > 0
        grow = grown[name].shape[1] - have[name].shape[1]
        if int(changed.sum()) != grow or grown[name].shape[0] != have[name].shape[0]:
            raise DeasError(
                f"widening {STATE_KEY}: {key} grew by {grow} input(s) but {int(changed.sum())} of its inputs "
                "follow the label; cannot tell which columns read it"
            )
        w = torch.zeros_like(grown[name])
        w[:, ~changed] = have[name]
        state[name] = w  # the label's columns are zero: the base's outputs exactly
    wide.load_state_dict(state)
    wide.train(was_training)
    return wide


def _batch_size(batch: dict[str, Any]) -> int:
    import torch

    return next(int(v.shape[0]) for v in batch.values() if torch.is_tensor(v))


MODE = "advantage-conditioned"


def check_config(cfg: Any) -> None:
    """A fine-tune's conditioning settings, refused before anything is written: a ``--policy`` already
    trained with advantage conditioning (any mode); for ``--mode advantage-conditioned``, scores to
    label by and a positive fraction in (0, 1)."""
    if cfg.policy is not None and read_condition(cfg.policy) is not None:
        raise DeasError(
            f"--policy {cfg.policy}: already trained with advantage conditioning (its preprocessor adds the "
            "label); fine-tune the policy it was made from instead"
        )
    if cfg.mode != MODE:
        return
    if cfg.positive_fraction is not None:
        check_positive_fraction(cfg.positive_fraction)
    if not cfg.scores:
        raise DeasError(
            f"--mode {MODE} needs --scores (the advantages that label the frames; `deas-vla score`)"
        )


def sampling_config(cfg: Any) -> Any:
    """The config whose weights draw the frames: ``bc`` (every frame) for ``--mode advantage-conditioned``."""
    import dataclasses

    return dataclasses.replace(cfg, mode="bc") if cfg.mode == MODE else cfg


@dataclass
class ConditionedPolicy:
    """What ``deas-vla finetune --mode advantage-conditioned`` trains: the policy (widened for the
    ``state`` route), its preprocessor with the label step, and every frame's label.

    ``labels (N,)`` float32, 1.0 positive / 0.0 not, rows in the order of the mixed datasets."""

    policy: Any
    pre: Any
    labels: Any
    route: str
    positive_fraction: float

    def label(self, batch: dict[str, Any], rows: Any) -> dict[str, Any]:
        """``batch`` with its frames' labels under :data:`LABEL_KEY` (``rows (B,)``: their rows)."""
        batch[LABEL_KEY] = self.labels[rows]
        return batch

    def stats(self, drawable: np.ndarray) -> dict[str, float]:
        """The share of positive frames among the drawable ones, for ``weights.json``."""
        lab = self.labels.numpy()[drawable]
        return {
            "route": self.route,
            "positive_fraction": self.positive_fraction,
            "positive_share": float(lab.mean()),
        }


def condition_policy(
    cfg: Any, policy: Any, pre: Any, datasets: list[Any], drop_last: int
) -> ConditionedPolicy | None:
    """For ``cfg.mode == "advantage-conditioned"``: label every frame (scored frames by their advantage's
    quantile, unscored datasets positive), put the label step in ``pre`` and widen the policy's state
    if that is its way in; ``None`` for every other mode. Refuses a run without ``--scores``, a
    fraction outside (0, 1), a policy already conditioned, or one the label cannot reach."""
    import dataclasses

    import torch
    from torch.utils.data import default_collate

    from deas_vla.finetune.frame_weights import frame_weights
    from deas_vla.weights import DEFAULT_POSITIVE_FRACTION

    if cfg.mode != MODE:
        return None
    fraction = check_positive_fraction(
        DEFAULT_POSITIVE_FRACTION if cfg.positive_fraction is None else cfg.positive_fraction
    )
    check_config(cfg)
    where = cfg.policy or cfg.policy_config
    route = find_route(pre, policy.config, str(where))
    positive = (
        frame_weights(
            dataclasses.replace(
                cfg, mode="advantage-filtered", positive_fraction=fraction, expert_weight=1.0
            ),
            datasets,
            drop_last,
        ).weights
        > 0
    )
    insert_step(pre, route)
    if route == "state":
        first = datasets[0]
        probe = default_collate([first[i] for i in range(min(4, len(first)))])
        policy = widened_policy(policy, pre, probe, seed=cfg.seed)
    return ConditionedPolicy(policy, pre, torch.from_numpy(positive.astype(np.float32)), route, fraction)
