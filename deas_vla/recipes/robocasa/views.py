"""What a policy reads and emits on RoboCasa's ``PandaOmron``: raw observations mapped to the
recipe's LeRobot keys and GR00T's (:func:`to_lerobot`, :func:`to_groot`), each policy's
:class:`PolicyView` (its observation under ``policy.*`` keys, its actions converted to the env's), and
:data:`RoboCasaPolicyAdapter`, the adapter through which every method sees env actions."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from deas_vla.errors import DeasError
from deas_vla.recipes.robosuite_env import IMAGE_PREFIX, STATE_KEY, TASK_KEY

ROBOT = "PandaOmron"
CAMERAS = ("robot0_agentview_left", "robot0_agentview_right", "robot0_eye_in_hand")
VIEWS = {
    "robot0_agentview_left": "left_view",
    "robot0_agentview_right": "right_view",
    "robot0_eye_in_hand": "wrist_view",
}
#: GR00T state names and the robosuite observation each comes from (RoboCasa's PandaOmronKeyConverter)
STATE_PARTS = (
    ("end_effector_position_relative", "robot0_base_to_eef_pos", 3),
    ("end_effector_rotation_relative", "robot0_base_to_eef_quat", 4),
    ("gripper_qpos", "robot0_gripper_qpos", 2),
    ("base_position", "robot0_base_pos", 3),
    ("base_rotation", "robot0_base_quat", 4),
)
#: every state part a RoboCasa / DEAS ``modality.json`` may name, and its robosuite observation
RAW_STATE = {
    **{name: (key, dim) for name, key, dim in STATE_PARTS},
    "end_effector_position_absolute": ("robot0_eef_pos", 3),
    "end_effector_rotation_absolute": ("robot0_eef_quat", 4),
    "gripper_qvel": ("robot0_gripper_qvel", 2),
    "joint_position": ("robot0_joint_pos", 7),
    "joint_position_cos": ("robot0_joint_pos_cos", 7),
    "joint_position_sin": ("robot0_joint_pos_sin", 7),
    "joint_velocity": ("robot0_joint_vel", 7),
}
#: GR00T action parts, in the order of the 12-dim PandaOmron env action
ACTION_PARTS = (
    ("end_effector_position", 3),
    ("end_effector_rotation", 3),
    ("gripper_close", 1),
    ("base_motion", 4),
    ("control_mode", 1),
)
ACTION_DIM = 12
#: env-action dims that are -1 / +1 switches: the gripper and the base mode
BINARY_DIMS = {"gripper_close": 6, "control_mode": 11}
#: what a policy reads sits under this prefix in the recipe's observations (never in datasets)
POLICY_PREFIX = "policy."
GROOT_LANGUAGE = "annotation.human.action.task_description"


# ---- observation mapping ------------------------------------------------------------------------------
def _image(raw: Mapping[str, np.ndarray], cam: str) -> np.ndarray:
    """An upright image: robosuite / MuJoCo store rows bottom first."""
    key = f"{cam}_image"
    if key not in raw:
        raise DeasError(f"RoboCasa observation has no {key!r} (camera {cam}); it has {sorted(raw)}")
    return np.ascontiguousarray(np.asarray(raw[key], dtype=np.uint8)[::-1])


def _raw(raw: Mapping[str, np.ndarray], key: str, dim: int | None = None) -> np.ndarray:
    if key not in raw:
        raise DeasError(f"RoboCasa observation lacks {key!r} (robot {ROBOT} expected); it has {sorted(raw)}")
    a = np.asarray(raw[key], dtype=np.float32).reshape(-1)
    if dim is not None and a.shape[0] != dim:
        raise DeasError(f"RoboCasa observation {key!r} has {a.shape[0]} values, expected {dim}")
    return a


def state_vector(raw: Mapping[str, np.ndarray], parts=STATE_PARTS) -> np.ndarray:
    missing = [key for _, key, _ in parts if key not in raw]
    if missing:
        raise DeasError(
            f"RoboCasa observation lacks {missing} (robot {ROBOT} expected); it has {sorted(raw)}"
        )
    return np.concatenate([_raw(raw, key) for _, key, _ in parts])


def to_groot(
    raw: Mapping[str, np.ndarray], task: str, cameras=CAMERAS, parts=STATE_PARTS, views=VIEWS
) -> dict[str, Any]:
    """A RoboCasa observation as GR00T N1.5's RoboCasa data config names it: ``(1, D)`` states,
    ``(1, H, W, 3)`` videos, the instruction."""
    out: dict[str, Any] = {f"state.{name}": _raw(raw, key)[None] for name, key, _ in parts}
    for cam in cameras:
        out[f"video.{views.get(cam, cam)}"] = _image(raw, cam)[None]
    out[GROOT_LANGUAGE] = [task]
    return out


def to_lerobot(
    raw: Mapping[str, np.ndarray], task: str, cameras=CAMERAS, parts=STATE_PARTS, views=VIEWS
) -> dict[str, Any]:
    """A RoboCasa observation under the recipe's LeRobot keys: ``observation.state``,
    ``observation.images.<view>``, ``task`` (what rollouts store and critics read)."""
    out: dict[str, Any] = {STATE_KEY: state_vector(raw, parts), TASK_KEY: task}
    for cam in cameras:
        out[IMAGE_PREFIX + views.get(cam, cam)] = _image(raw, cam)
    return out


def state_names(parts=STATE_PARTS) -> list[str]:
    return [f"{name}_{i}" for name, _, dim in parts for i in range(dim)]


def action_names() -> list[str]:
    return [f"{n}_{i}" for n, d in ACTION_PARTS for i in range(d)]


# ---- what a policy reads and emits ------------------------------------------------------------------
@dataclass(frozen=True)
class PolicyView:
    """How one policy sees the env: the observation it reads (:meth:`observation`, put under
    ``policy.*`` keys) and how its actions become the env's (:meth:`to_env`).

    ``kind``: ``gr00t`` (``state.<name>`` ``(1, d)`` arrays, ``video.<key>`` ``(1, H, W, 3)``),
    ``lerobot`` (``observation.state`` concatenated, images under their keys, ``task``) or ``env``
    (the recipe's own observation, env actions). ``nested``: a GR00T N1.6+ ``Gr00tPolicy`` (or a
    client of its server), which takes ``{"video": {k}, "state": {k}, "language": {k}}`` with
    unprefixed keys; the flat keys are stored and :func:`nest` regroups them when the policy reads
    them. ``action_slices``: for each env part in :data:`ACTION_PARTS` order, its ``(start, end)``
    in the policy's action vector. ``thresholds``: env dim -> the policy value below which that
    switch is ``-1``.
    """

    kind: str
    states: tuple[tuple[str, str, int], ...] = ()
    videos: tuple[tuple[str, str], ...] = ()
    language_key: str = TASK_KEY
    action_dim: int = ACTION_DIM
    action_slices: tuple[tuple[int, int], ...] = ()
    thresholds: tuple[tuple[int, float], ...] = ()
    source: str = ""
    nested: bool = False

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(cam for cam, _ in self.videos)

    def observation(
        self, raw: Mapping[str, np.ndarray], task: str, images: Mapping[str, np.ndarray] | None = None
    ) -> dict[str, Any]:
        """What the policy reads, under ``policy.*`` keys (empty for ``env``). ``images``: upright
        frames by camera already made (shared, not copied: episodes keep every observation)."""
        if self.kind == "env":
            return {}

        def image(cam: str) -> np.ndarray:
            return images[cam] if images is not None and cam in images else _image(raw, cam)

        out: dict[str, Any] = {}
        if self.kind == "gr00t":
            for name, key, dim in self.states:
                out[f"state.{name}"] = _raw(raw, key, dim)[None]
            for cam, key in self.videos:
                out[key] = image(cam)[None]
            out[self.language_key] = [task]
        else:
            out[STATE_KEY] = np.concatenate([_raw(raw, key, dim) for _, key, dim in self.states])
            for cam, key in self.videos:
                out[key] = image(cam)
            out[self.language_key] = task
        return {POLICY_PREFIX + k: v for k, v in out.items()}

    def to_env(self, chunks: Any) -> Any:
        """``(..., A_policy)`` actions (torch) -> ``(..., 12)`` env actions: parts reordered into
        :data:`ACTION_PARTS` order, the switches set to ``-1 / +1``. The one conversion point."""
        import torch

        if chunks.shape[-1] != self.action_dim:
            raise DeasError(
                f"the policy gave {chunks.shape[-1]}-dim actions, but its layout ({self.source}) has "
                f"{self.action_dim} dims"
            )
        if self.action_slices:
            chunks = torch.cat([chunks[..., s:e] for s, e in self.action_slices], dim=-1)
        out = chunks.clone()
        for dim, threshold in self.thresholds:
            out[..., dim] = torch.where(chunks[..., dim] < threshold, -1.0, 1.0).to(out.dtype)
        return out


ENV_VIEW = PolicyView(kind="env", source="the env's own action")


def _camera_for(name: str, where: str) -> str:
    by_view = {v: c for c, v in VIEWS.items()}
    if name in by_view:
        return by_view[name]
    if name in CAMERAS:
        return name
    raise DeasError(
        f"{where} names a camera view {name!r}; RoboCasa's are {list(CAMERAS)} (or {list(by_view)})"
    )


def _state_part(name: str, where: str, width: int | None = None) -> tuple[str, str, int]:
    if name not in RAW_STATE:
        raise DeasError(
            f"{where} names a state part {name!r} the recipe cannot read; known: {list(RAW_STATE)}"
        )
    key, dim = RAW_STATE[name]
    if width is not None and width != dim:
        raise DeasError(f"{where}: state part {name!r} has width {width}, but {key} has {dim} values")
    return name, key, dim


def _modality_keys(modality: Any, group: str) -> list[str]:
    if not modality or group not in modality:
        return []
    entry = modality[group]
    keys = getattr(entry, "modality_keys", None)
    if keys is None and isinstance(entry, Mapping):
        keys = entry.get("modality_keys")
    return list(keys or [])


def nest(obs: Mapping[str, Any], language_key: str) -> dict[str, Any]:
    """Flat ``video.<k>`` / ``state.<k>`` / instruction entries as GR00T N1.6's nested observation
    ``{"video": {k}, "state": {k}, "language": {language_key}}`` (what ``Gr00tSimPolicyWrapper`` does)."""
    out: dict[str, Any] = {"video": {}, "state": {}, "language": {}}
    for key, value in obs.items():
        group, _, name = str(key).partition(".")
        if group in ("video", "state") and name:
            out[group][name] = value
        elif key == language_key:
            out["language"][key] = value
    return out


def takes_nested(policy: Any, modality: Any) -> bool:
    """Whether a GR00T-style policy reads N1.6's nested observation: an N1.6+ ``Gr00tPolicy`` or a
    ``PolicyClient`` (its server wraps the policy in ``Gr00tSimPolicyWrapper`` only when started with
    ``--use-sim-policy-wrapper``; the default is the nested ``Gr00tPolicy``), not N1.5 and not the
    sim wrapper itself (both take flat ``video.<k>`` / ``state.<k>`` keys). ``modality``: its
    ``get_modality_config()``."""
    from deas_vla.adapters.gr00t import gr00t_api

    api = gr00t_api(policy, modality)
    return api != "N1.5" and "Gr00tSimPolicyWrapper" not in {c.__name__ for c in type(policy).__mro__}


def groot_view(policy: Any) -> PolicyView:
    """The view of a GR00T-style policy, from its modality config (GR00T N1.5's RoboCasa names
    without one). Its action parts are asked for in :data:`ACTION_PARTS` order (``action_keys=``);
    an N1.6+ policy that reads the nested form gets it (:func:`takes_nested`)."""
    get = getattr(policy, "get_modality_config", None)
    modality = get() if callable(get) else None
    nested = takes_nested(policy, modality)
    where = f"{type(policy).__name__}'s modality config"
    strip = lambda k, g: k[len(g) + 1 :] if k.startswith(g + ".") else k  # noqa: E731
    state_names_ = [strip(k, "state") for k in _modality_keys(modality, "state")]
    video_names = [strip(k, "video") for k in _modality_keys(modality, "video")]
    language = _modality_keys(modality, "language")
    states = tuple(_state_part(n, where) for n in state_names_) if state_names_ else tuple(STATE_PARTS)
    if video_names:
        videos = tuple((_camera_for(n, where), f"video.{n}") for n in video_names)
    else:
        videos = tuple((cam, f"video.{VIEWS[cam]}") for cam in CAMERAS)
    lang = language[0] if language else GROOT_LANGUAGE
    if not lang.startswith("annotation.") and not nested and all(
        k.startswith(g + ".") for g in ("state", "video") for k in _modality_keys(modality, g)
    ):
        lang = f"annotation.{lang}"  # N1.5 flat names carry their group; N1.6 takes its key as it is
    actions = [strip(k, "action") for k in _modality_keys(modality, "action")]
    if actions and sorted(actions) != sorted(n for n, _ in ACTION_PARTS):
        raise DeasError(
            f"{where} has action parts {actions}; RoboCasa's {ROBOT} GR00T parts are {[n for n, _ in ACTION_PARTS]}"
        )
    return PolicyView(
        kind="gr00t",
        states=states,
        videos=videos,
        language_key=lang,
        thresholds=tuple((d, 0.5) for d in BINARY_DIMS.values()),
        source=f"GR00T parts {[n for n, _ in ACTION_PARTS]}, switches in {{0, 1}}"
        + (", nested observations" if nested else ""),
        nested=nested,
    )


#: an action column's per-dim minima and maxima and where they were read
ActionRange = tuple[Sequence[float], Sequence[float], str]


def switch_threshold(
    name: str, start: int, declared: Any, action_range: ActionRange | None, where: str
) -> tuple[float, str]:
    """The policy value below which switch ``name`` (action column ``start``) is ``-1``, and where it
    came from: the midpoint of its ``range`` in ``modality.json``, else of the values the data holds
    (``action_range``: the action column's per-dim min / max). A switch constant in the data is
    ``-1 / +1`` when it is ``-1`` and ``0 / 1`` when it is ``0``; anything else is refused.

    RoboCasa 1.0's converted datasets keep the env's ``-1 / +1`` and their ``modality.json`` has no
    ``range``, so assuming ``(0, 1)`` would turn every output in ``(0, 0.5)`` into ``-1``.
    """
    if declared:
        try:
            lo, hi = (float(v) for v in declared)
        except (TypeError, ValueError) as exc:
            raise DeasError(f"{where}: action part {name!r} has range {declared!r}, expected [low, high]") from exc
        if not lo < hi:
            raise DeasError(f"{where}: action part {name!r} has range {list(declared)}, expected [low, high]")
        return (lo + hi) / 2, "modality.json range"
    if action_range is None:
        raise DeasError(
            f"{where}: action part {name!r} has no 'range' and no statistics of the data say which values its "
            "switch takes (RoboCasa 1.0's converted datasets keep the env's -1 / +1, other data use 0 / 1): keep "
            "the dataset's meta/stats.json beside its modality.json, or add \"range\": [low, high] to the part"
        )
    lows, highs, source = action_range
    if start >= min(len(lows), len(highs)):
        raise DeasError(
            f"{where}: action part {name!r} starts at column {start}, but {source} has {len(lows)} action dims"
        )
    lo, hi = float(lows[start]), float(highs[start])
    if lo < hi:
        return (lo + hi) / 2, f"the data's range [{lo:g}, {hi:g}] ({source})"
    if lo in (-1.0, 0.0):
        return (0.0 if lo == -1.0 else 0.5), f"constant {lo:g} in the data ({source})"
    raise DeasError(
        f"{where}: action part {name!r} is {lo:g} in every frame ({source}), which does not say whether its "
        "switch is -1 / +1 or 0 / 1: add \"range\": [low, high] to the part in modality.json"
    )



def lerobot_view(
    modality: Mapping[str, Any], where: str, action_range: ActionRange | None = None
) -> PolicyView:
    """The view of a LeRobot policy trained on a dataset whose ``meta/modality.json`` is ``modality``:
    ``observation.state`` and the actions in its column order, its image keys, its switches'
    thresholds (:func:`switch_threshold`; ``action_range``: the data's action min / max)."""
    try:
        state = sorted(
            ((n, int(p["start"]), int(p["end"])) for n, p in modality["state"].items()), key=lambda x: x[1]
        )
        action = {n: (int(p["start"]), int(p["end"]), p.get("range")) for n, p in modality["action"].items()}
        video = {
            n: (p or {}).get("original_key") or f"{IMAGE_PREFIX}{n}" for n, p in modality["video"].items()
        }
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise DeasError(
            f"{where}: expected 'state' and 'action' parts with 'start' / 'end' and a 'video' group ({exc})"
        ) from exc
    pos = 0
    states = []
    for name, start, end in state:
        if start != pos:
            raise DeasError(
                f"{where}: state parts leave a gap or overlap at column {pos} ({name} starts at {start})"
            )
        states.append(_state_part(name, where, end - start))
        pos = end
    want = dict(ACTION_PARTS)
    if sorted(action) != sorted(want):
        raise DeasError(
            f"{where}: action parts are {sorted(action)}; RoboCasa's {ROBOT} parts are {list(want)}"
        )
    slices, thresholds, said = [], [], []
    for name, width in ACTION_PARTS:
        start, end, rng = action[name]
        if end - start != width:
            raise DeasError(f"{where}: action part {name!r} has width {end - start}, expected {width}")
        slices.append((start, end))
        if name in BINARY_DIMS:
            threshold, why = switch_threshold(name, start, rng, action_range, where)
            thresholds.append((BINARY_DIMS[name], threshold))
            said.append(f"{name} < {threshold:g} is -1 ({why})")
    order = [n for n, _ in sorted(action.items(), key=lambda kv: kv[1][0])]
    return PolicyView(
        kind="lerobot",
        states=tuple(states),
        videos=tuple((_camera_for(n, where), key) for n, key in video.items()),
        language_key=TASK_KEY,
        action_dim=max(e for _, e, _ in action.values()),
        action_slices=tuple(slices),
        thresholds=tuple(thresholds),
        source=f"{where}: actions {order}; {'; '.join(said)}",
    )


def rollout_modality(cameras=CAMERAS) -> dict[str, Any]:
    """The ``meta/modality.json`` of the rollouts ``robocasa collect`` writes (env actions, switches in -1 / +1)."""
    state, pos = {}, 0
    for name, _, dim in STATE_PARTS:
        state[name] = {"original_key": STATE_KEY, "start": pos, "end": pos + dim}
        pos += dim
    action, pos = {}, 0
    for name, dim in ACTION_PARTS:
        action[name] = {"original_key": "action", "start": pos, "end": pos + dim}
        if name in BINARY_DIMS:
            action[name]["range"] = [-1, 1]
        pos += dim
    video = {VIEWS.get(c, c): {"original_key": IMAGE_PREFIX + VIEWS.get(c, c)} for c in cameras}
    return {
        "state": state,
        "action": action,
        "video": video,
        "annotation": {"human.task_description": {"original_key": TASK_KEY}},
    }


def _policy_obs(obs: Any, channels_first: bool = False) -> Any:
    """The ``policy.*`` entries of a recipe observation without their prefix (the whole
    observation when it has none: an ``env``-view policy reads the recipe's keys).
    ``channels_first``: ``observation.images.*`` ``(B, H, W, 3)`` uint8 become ``(B, 3, H, W)``
    float32 in ``[0, 1]``, what a LeRobot policy takes (as ``lerobot-eval`` feeds it)."""
    if not isinstance(obs, Mapping):
        return obs
    mine = {k[len(POLICY_PREFIX) :]: v for k, v in obs.items() if str(k).startswith(POLICY_PREFIX)}
    if not mine:
        return obs
    if channels_first:
        import torch

        for k, v in mine.items():
            if (
                k.startswith(IMAGE_PREFIX)
                and torch.is_tensor(v)
                and v.dtype == torch.uint8
                and v.shape[-1] == 3
            ):
                mine[k] = v.permute(*range(v.ndim - 3), v.ndim - 1, v.ndim - 3, v.ndim - 2).float() / 255.0
    return mine


def _plain(name: str) -> str:
    return name.split(".", 1)[1] if name.startswith("action.") else name


class _RoboCasaAdapter:
    """A policy's adapter seen in the recipe's vocabulary: it reads its ``policy.*`` observation,
    and every candidate it returns is already the env's action (:meth:`PolicyView.to_env`), so the
    base policy, DEAS, the H = 1 baseline and the rollouts all see one representation.

    The critic's state is the recipe's ``observation.state`` (what rollouts store), never the
    policy's own. A critic that records another action layout (``metadata["action_parts"]``) is
    refused: it was not trained on the env actions this recipe scores. (Built on
    :class:`~deas_vla.adapters.base.PolicyAdapter` as :data:`RoboCasaPolicyAdapter` when first
    used, so that importing this module does not import torch.)
    """

    def __init__(self, inner: Any, view: PolicyView) -> None:
        self.inner, self.view = inner, view
        self.action_dim = ACTION_DIM
        self.chunk_size = getattr(inner, "chunk_size", None)
        self.default_execute_steps = getattr(inner, "default_execute_steps", None)
        if view.kind == "gr00t":
            self.check_part_order()

    @property
    def name(self) -> str:
        return f"{self.inner.name} (RoboCasa, {self.view.kind} actions -> env)"

    def check_part_order(self) -> None:
        """The GR00T adapter concatenates parts in :data:`ACTION_PARTS` order (what ``to_env`` assumes)."""
        keys = [_plain(k) for k in (getattr(self.inner, "action_keys", None) or [])]
        want = [n for n, _ in ACTION_PARTS]
        if keys != want:
            raise DeasError(
                f"{self.inner.name} concatenates action parts as {keys}, but the RoboCasa env action is {want}"
            )

    def _convert(self, chunks: Any) -> Any:
        if self.view.kind == "gr00t":
            self.check_part_order()
        return self.view.to_env(chunks)

    def _obs(self, obs: Any) -> Any:
        mine = _policy_obs(obs, channels_first=self.view.kind == "lerobot")
        return nest(mine, self.view.language_key) if self.view.nested else mine

    def sample_chunks(self, obs: Any, n: int, generator: Any = None) -> Any:
        return self._convert(self.inner.sample_chunks(self._obs(obs), n, generator))

    def sample_and_embed(self, obs: Any, n: int, generator: Any = None) -> Any:
        chunks, emb = self.inner.sample_and_embed(self._obs(obs), n, generator)
        return self._convert(chunks), emb

    def embed(self, obs: Any) -> Any:
        return self.inner.embed(self._obs(obs))

    def embedding_fingerprint(self) -> dict[str, Any] | None:
        return self.inner.embedding_fingerprint()

    def bind_critic(self, config: Any) -> None:
        record = (getattr(config, "metadata", None) or {}).get("action_parts")
        if record is not None:
            names = [_plain(str(p[0])) for p in record]
            if names != [n for n, _ in ACTION_PARTS]:
                raise DeasError(
                    f"the critic was trained on actions in the order {names} (critic config metadata action_parts), "
                    f"but the RoboCasa recipe scores env actions {[n for n, _ in ACTION_PARTS]}: train it on "
                    "`deas-vla robocasa collect` rollouts"
                )

    def state(self, obs: Any, key: str) -> Any:
        return super().state(obs, key)  # type: ignore[misc]

    def observe(self, obs: Any) -> None:
        self.inner.observe(self._obs(obs))

    def reset(self) -> None:
        self.inner.reset()


_ADAPTER_CLASS: list[type] = []


def _adapter_class() -> type:
    if not _ADAPTER_CLASS:
        from deas_vla.adapters.base import PolicyAdapter

        _ADAPTER_CLASS.append(
            type(PolicyAdapter)(
                "RoboCasaPolicyAdapter", (_RoboCasaAdapter, PolicyAdapter), {"__module__": __name__}
            )
        )
    return _ADAPTER_CLASS[0]


def __getattr__(name: str) -> Any:
    if name == "RoboCasaPolicyAdapter":
        return _adapter_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
