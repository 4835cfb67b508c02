"""Adapter for Isaac-GR00T policies: N1.5 (``gr00t/model/policy.py``) and N1.6 / N1.7 (``gr00t/policy/``).

Supported, by API (told apart by ``get_action``'s signature: N1.6+ takes ``options``):

* **N1.5** ``Gr00tPolicy`` in process, ``RobotInferenceClient`` and ``ExternalRobotInferenceClient``
  (no ``get_modality_config``): ``get_action(obs) -> {"action.<part>": (B, H, d)}`` on flat
  observations ``video.<k>`` ``(B, T, H, W, C)`` uint8, ``state.<k>`` ``(B, T, d)``, ``annotation.<...>``
  (one instruction per row), the batch axis optional.
* **N1.6 / N1.7** ``Gr00tPolicy``, ``Gr00tSimPolicyWrapper`` and ``PolicyClient``:
  ``get_action(observation, options=None) -> (action, info)`` on the nested
  ``{"video": {k: (B, T, H, W, C)}, "state": {k: (B, T, d)}, "language": {k: [[str]]}}`` (actions
  ``{k: (B, H, d)}``, decoded by the policy's own ``processor.decode_action``), or the sim
  wrapper's flat form (``video.<k>``, ``state.<k>``, a list of instructions; ``action.<k>``).

Observations are normalised the way N1.5's ``get_action`` does before its transforms, on every
path: tensors become numpy arrays, lists become arrays, an unbatched observation (a ``state`` array
with fewer than 3 dims) gets a batch axis of one, and every value is a fresh object, so nothing the
policy pops or converts in place touches the caller's dict. Instructions are one per row: a bare
``str`` is that instruction for every row; a list / tuple / string array must have one per row.
N1.5 gets them as a numpy string array (its transforms split batches with a tree map that walks
into lists, so a list would reach the model as one letter per row), N1.6 as ``[[str], ...]``
(nested) or ``[str, ...]`` (sim wrapper), as each asserts.

Paths:

* fast (an in-process N1.5 ``Gr00tPolicy``: ``apply_transforms``, ``model.prepare_input``,
  ``model.backbone``, ``model.action_head.get_action``): the transforms and the backbone run once
  per observation, the backbone outputs and action inputs are repeated ``N`` times along the batch
  into fresh containers (the head's ``process_backbone_output`` rewrites ``backbone_features`` in
  the one it gets), one ``action_head.get_action`` call draws all ``B * N`` chunks, and
  ``policy._get_unnormalized_action`` decodes them. The head draws ``torch.randn`` inside, so it runs
  with torch's global RNG seeded from the sampler's generator.
* one batched call (remote clients, N1.6 / N1.7, ``fast=False``): one ``get_action`` with every row
  of the observation repeated ``N`` times (``b0 b0 .. b1 b1 ..``): one request per decision to a
  server, whose randomness is its own (candidates from a server are not reproducible from the
  sampler's seed). In process, the global RNG is seeded on the model's device (``policy.model``, or
  ``policy.policy.model`` behind N1.6's ``Gr00tSimPolicyWrapper``): N1.6 draws its noise there.
* one request per candidate (an N1.5 ``RobotInferenceClient(encode_video=True)``, later N1.5's
  default): the client JPEG-encodes each item along a video's first axis, so it can only send an
  unbatched ``(T, H, W, C)`` video; each row goes alone, ``N`` times (``B * N`` requests per
  decision), as that client's own control loop sends it.

Refused: the official DEAS best-of-N policy (csmile-1006/DEAS-Isaac-GR00T: an action head with an
``rl_config``), which draws its own candidates, keeps its own critic's best and returns fewer steps.

Part order: actions are concatenated in the order the critic was trained on, which
:meth:`Gr00tAdapter.bind_critic` reads from ``critic.config.metadata["action_parts"]`` (``[[name,
width], ...]``, the dataset's ``meta/modality.json`` column order; ``state_parts`` likewise for the
state); without it, in ``action_keys`` / the modality config's ``action`` keys (the policy's own
``action_concat_order``). :meth:`Gr00tAdapter.split_actions` splits by name, so the policy gets
its parts back whatever the order. A critic whose parts are not the policy's (names or widths) is
refused naming both. With neither a modality config nor keys nor a critic record (an
``ExternalRobotInferenceClient``), the action order is unknown and refused: pass ``action_keys=``.
The critic's state is ``obs[critic.config.state_key]`` (or its comma-joined keys) when present,
else the last step of the state parts concatenated in the order of ``state_keys=`` or the critic's
``state_parts``; with neither (a critic trained on HDF5 data or on comma-joined keys records no
``state_parts``) the order is unknown and refused, never guessed from the modality config: a 16-dim
RoboCasa state in another order has the same width.

Embedding (fast path only): the backbone features after the head's own ``vlln`` +
``vl_self_attention``, averaged over valid tokens. GR00T left-pads prompts to the longest in a batch
and runs ``vl_self_attention`` without a mask (and its language model sees shifted positions), so
in a batch of mixed prompt lengths a row's features depend on its neighbours; rows are therefore
pooled from a backbone run on rows of their own token count only, which is what the row gives in a
batch of one (as at inference). The official DEAS code instead feeds its critic the unmasked mean
over all tokens of the padded batch through a learned MLP (tanh, 64 dims).

What was run: Isaac-GR00T is not installable here (it pins torch 2.5.1, transformers 4.51.3, Python
3.10), so nothing here has met the real policies, backbone, head or servers. Their interface and
behaviour were read from the public source and the tests run this adapter against a double written
from it (``tests/fixtures/gr00t_double.py``).
"""

from __future__ import annotations

import copy
import inspect
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from deas_vla.adapters.base import PolicyAdapter, seeded_global_rng, weights_digest
from deas_vla.errors import DeasError
from deas_vla.pooling import masked_mean

#: class names (anywhere in the MRO) that mark an Isaac-GR00T policy or client
GR00T_CLASSES = frozenset(
    {
        "Gr00tPolicy",
        "BasePolicy",
        "RobotInferenceClient",
        "ExternalRobotInferenceClient",
        "BaseInferenceClient",
        "PolicyClient",
        "PolicyWrapper",
        "Gr00tSimPolicyWrapper",
    }
)
#: how the fast path pools (recorded in the embedding fingerprint)
POOLING = (
    "mean over valid tokens, each row encoded only with rows of its own token count (no cross-row padding)"
)


def is_gr00t_policy(policy: Any) -> bool:
    """An Isaac-GR00T policy or client: ``get_action`` plus ``get_modality_config`` or a GR00T class."""
    if not callable(getattr(policy, "get_action", None)):
        return False
    names = {cls.__name__ for cls in type(policy).__mro__}
    return callable(getattr(policy, "get_modality_config", None)) or bool(names & GR00T_CLASSES)


def _takes_options(policy: Any) -> bool:
    """N1.6+'s ``get_action(observation, options=None)`` (N1.5 takes ``observations`` [, ``config``])."""
    try:
        return "options" in inspect.signature(policy.get_action).parameters
    except (TypeError, ValueError):
        return False


def _api(policy: Any, modality: Mapping[str, list[str] | None]) -> str:
    """``"N1.5"`` or ``"N1.6+"``: N1.5's modality keys carry their group (``state.eef_pos``), N1.6+'s
    do not; without a modality config, N1.6+'s ``get_action`` takes ``options``."""
    keys = [(g, k) for g in ("video", "state", "action") for k in modality[g] or ()]
    if keys:
        return "N1.5" if all(k.startswith(g + ".") for g, k in keys) else "N1.6+"
    return "N1.6+" if _takes_options(policy) else "N1.5"


def _has_fast_path(policy: Any) -> bool:
    model = getattr(policy, "model", None)
    head = getattr(model, "action_head", None)
    return (
        callable(getattr(policy, "apply_transforms", None))
        and callable(getattr(policy, "_get_unnormalized_action", None))
        and callable(getattr(model, "prepare_input", None))
        and callable(getattr(model, "backbone", None))
        and callable(getattr(head, "get_action", None))
        and callable(getattr(head, "process_backbone_output", None))
    )


def _repeat_rows(container: Any, n: int, rows: int) -> Any:
    """A shallow copy of a ``BatchFeature`` / dict with every ``(rows, ...)`` tensor repeated ``n`` times per row."""
    out = copy.copy(container)
    for key, value in container.items():
        if torch.is_tensor(value) and value.ndim >= 1 and value.shape[0] == rows:
            out[key] = value.repeat_interleave(n, dim=0)
    return out


def _strip(name: str, group: str) -> str:
    """``"action.eef_pos"`` -> ``"eef_pos"`` (names are compared without their modality prefix)."""
    return name[len(group) + 1 :] if name.startswith(group + ".") else name


def _is_text(value: Any) -> bool:
    """A ``str``, or a list / tuple / array of ``str`` (or of one-item lists of ``str``)."""
    if isinstance(value, str):
        return True
    if isinstance(value, np.ndarray):
        return value.dtype.kind in "US" or (
            value.dtype.kind == "O" and value.size > 0 and all(isinstance(v, str) for v in value.flat)
        )
    if isinstance(value, (list, tuple)) and value:
        return all(
            isinstance(v, str) or (isinstance(v, (list, tuple)) and v and _is_text(list(v))) for v in value
        )
    return False


def _texts(value: Any, rows: int, batched: bool, what: str) -> list[str]:
    """One instruction per row: ``rows`` strings from a ``str``, list / tuple, ``[[str]]`` or string array."""
    if isinstance(value, str):
        return [value] * rows
    items = (
        np.asarray(value, dtype=object).reshape(-1).tolist() if isinstance(value, np.ndarray) else list(value)
    )
    flat = [v[0] if isinstance(v, (list, tuple)) and len(v) == 1 else v for v in items]
    if not all(isinstance(v, str) for v in flat) or len(flat) != rows:
        form = f"{rows} (one per batch row)" if batched else "1 (the observation is unbatched)"
        raise DeasError(f"{what} holds {len(items)} instruction(s) {value!r}, expected {form}")
    return [str(v) for v in flat]


def _array(value: Any, what: str) -> np.ndarray:
    """``value`` as a numpy array (tensors to CPU, bfloat16 to float32; lists via ``np.asarray``)."""
    if torch.is_tensor(value):
        t = value.detach().cpu()
        return (t.float() if t.dtype in (torch.bfloat16, torch.float16) else t).numpy()
    try:
        a = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise DeasError(f"{what} is a {type(value).__name__} that is not an array ({exc})") from exc
    if a.dtype == object or a.ndim == 0:
        raise DeasError(
            f"{what} is {type(value).__name__} {value!r}: GR00T splits every observation value along the batch "
            "axis, so it must be an array (or an instruction string)"
        )
    return a


def _repeat(x: Any, n: int) -> Any:
    """Every row ``n`` times in a row (``b0 b0 b1 b1``), through dicts; fresh objects throughout."""
    if isinstance(x, Mapping):
        return {k: _repeat(v, n) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return np.repeat(x, n, axis=0)
    return [item for item in x for _ in range(n)]


def _select(x: Any, rows: list[int]) -> Any:
    """The given rows, through dicts."""
    if isinstance(x, Mapping):
        return {k: _select(v, rows) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return x[rows]
    return [x[i] for i in rows]


@dataclass
class _Batch:
    """An observation made batched and GR00T-typed: ``data`` (fresh, the caller's layout), its row
    count, whether the caller's observation had a batch axis, and whether it is N1.6's nested form."""

    data: dict[str, Any]
    rows: int
    batched: bool
    nested: bool


def _parts(record: Any, what: str) -> list[tuple[str, int]]:
    """A critic's ``[[name, width], ...]`` record as ``(name, width)`` pairs."""
    try:
        parts = [(str(name), int(width)) for name, width in record]
    except (TypeError, ValueError) as exc:
        raise DeasError(
            f"critic config metadata {what} is {record!r}, expected [[name, width], ...]"
        ) from exc
    if not parts or any(w < 1 for _, w in parts):
        raise DeasError(f"critic config metadata {what} is {record!r}, expected [[name, width >= 1], ...]")
    return parts


class Gr00tAdapter(PolicyAdapter):
    """An Isaac-GR00T policy or client (module docstring).

    Args:
        policy: an N1.5 ``Gr00tPolicy`` / ``RobotInferenceClient`` / ``ExternalRobotInferenceClient``
            or an N1.6 / N1.7 ``Gr00tPolicy`` / ``Gr00tSimPolicyWrapper`` / ``PolicyClient``.
        action_keys, state_keys: the order of the parts the critic reads (with or without the
            ``action.`` / ``state.`` prefix); default: the critic's record (:meth:`bind_critic`), else
            (actions only) the modality config's keys.
        fast: ``None`` picks the fast path when the policy has it; ``False`` makes one batched
            ``get_action`` call instead.
    """

    def __init__(
        self,
        policy: Any,
        action_keys: Sequence[str] | None = None,
        state_keys: Sequence[str] | None = None,
        fast: bool | None = None,
    ) -> None:
        self.policy = policy
        get_config = getattr(policy, "get_modality_config", None)
        modality = get_config() if callable(get_config) else None
        self._modality = {g: self._keys(modality, g) for g in ("video", "state", "action", "language")}
        self.api = _api(policy, self._modality)
        head = getattr(getattr(policy, "model", None), "action_head", None)
        rl = getattr(head, "rl_config", None)
        if rl is not None:
            raise DeasError(
                f"{type(policy).__name__} runs the official DEAS best-of-N action head {type(head).__name__} "
                f"(action_head.rl_config: num_samples={getattr(rl, 'num_samples', '?')}, critic_action_horizon="
                f"{getattr(rl, 'critic_action_horizon', '?')}): it draws its own candidates, keeps the best by its "
                "own critic and returns only that chunk, so there is nothing left to choose from; load the base "
                "GR00T checkpoint (FlowmatchingActionHead) for ValueGuidedSampler"
            )
        self.per_candidate = bool(getattr(policy, "encode_video", False))
        available = self.api == "N1.5" and _has_fast_path(policy)
        if fast and not available:
            raise DeasError(
                f"{type(policy).__name__} ({self.api}) has no in-process N1.5 model (policy.model.backbone / "
                "action_head and policy.apply_transforms): use fast=False (one batched get_action call)"
            )
        self.fast = available if fast is None else bool(fast)
        self._user_action_keys = list(action_keys) if action_keys else None
        self.action_keys: list[str] | None = self._user_action_keys or self._modality["action"]
        self.state_keys: list[str] | None = list(state_keys) if state_keys else None
        self._action_widths: dict[str, int] | None = None
        self._state_widths: dict[str, int] | None = None
        self._part_keys: list[str] | None = None
        self._part_dims: list[int] | None = None
        self.action_dim: int | None = None
        self.chunk_size: int | None = None
        if self.fast:
            self.chunk_size = getattr(policy.model.action_head, "action_horizon", None)
        elif modality and "action" in modality:
            steps = getattr(modality["action"], "delta_indices", None)
            self.chunk_size = len(steps) if steps else None

    @property
    def name(self) -> str:
        return f"GR00T {self.api} {type(self.policy).__name__}"

    @staticmethod
    def _keys(modality: Mapping[str, Any] | None, group: str) -> list[str] | None:
        if not modality or group not in modality:
            return None
        keys = getattr(modality[group], "modality_keys", None)
        if keys is None and isinstance(modality[group], Mapping):
            keys = modality[group].get("modality_keys")
        return list(keys) if keys else None

    # ---- the critic's part order ----------------------------------------------------------------
    def bind_critic(self, config: Any) -> None:
        """Concatenate parts in the order ``config.metadata`` records (``action_parts`` /
        ``state_parts``: ``[[name, width], ...]``), refusing parts that are not the policy's."""
        metadata = getattr(config, "metadata", None) or {}
        for group in ("action", "state"):
            record = metadata.get(f"{group}_parts")
            if record is None:
                continue
            parts = _parts(record, f"{group}_parts")
            names = [n for n, _ in parts]
            given = self._user_action_keys if group == "action" else None
            if given is not None and [_strip(k, group) for k in given] != [_strip(n, group) for n in names]:
                raise DeasError(
                    f"action_keys={given} disagree with the order the critic was trained on, {parts} "
                    "(critic config metadata action_parts): drop action_keys="
                )
            own = self._modality[group]
            if own is not None and sorted(_strip(k, group) for k in own) != sorted(
                _strip(n, group) for n in names
            ):
                raise DeasError(
                    f"the critic was trained on {group} parts {parts} (in that order) but {self.name} has {group} "
                    f"parts {own} (in its modality config's order)"
                )
            widths = {_strip(n, group): w for n, w in parts}
            if group == "action":
                self.action_keys, self._action_widths = names, widths
                self.action_dim = sum(widths.values())
            else:
                self.state_keys, self._state_widths = names, widths

    def _order(self, group: str, have: Sequence[str]) -> list[str]:
        """The keys of ``have`` in the stated ``group`` order (names matched without their prefix)."""
        order = self.action_keys if group == "action" else self.state_keys
        if order is None:
            raise DeasError(self._unknown_order(group) + f" (it has {sorted(have)})")
        by_name = {_strip(k, group): k for k in have}
        missing = [k for k in order if _strip(k, group) not in by_name]
        if missing:
            raise DeasError(
                f"{self.name} gave no {group} part(s) {missing} (wanted in the order {order}); it gave {sorted(have)}"
            )
        return [by_name[_strip(k, group)] for k in order]

    def _unknown_order(self, group: str) -> str:
        if group == "state":
            return (
                f"the order of {self.name}'s state parts in the critic's state is unknown: the critic records no "
                "state_parts (critic config metadata; a critic trained on HDF5 data or on comma-joined keys has "
                "none) and no state_keys= was given, and parts of other orders can have the same width; pass "
                "state_keys= in the order the critic's state was concatenated"
            )
        return (
            f"{self.name} has no modality config, so the order of its {group} parts is unknown: pass "
            f"{group}_keys= in the order the critic was trained on"
        )

    def _check_width(self, group: str, key: str, width: int) -> None:
        widths = self._action_widths if group == "action" else self._state_widths
        if widths is not None and widths[_strip(key, group)] != width:
            raise DeasError(
                f"{self.name} gives {group} part {key!r} of width {width} but the critic was trained on "
                f"{[[k, w] for k, w in widths.items()]} (critic config metadata {group}_parts)"
            )

    # ---- observations ---------------------------------------------------------------------------
    def _prepare(self, obs: Any) -> _Batch:
        """``obs`` as the policy takes it: batched, numpy, fresh, one instruction per row."""
        if not isinstance(obs, Mapping):
            raise DeasError(f"{self.name}: observation is a {type(obs).__name__}, expected a dict of arrays")
        nested = isinstance(obs.get("state"), Mapping) or isinstance(obs.get("video"), Mapping)
        if nested and self.api == "N1.5":
            raise DeasError(
                f"{self.name} takes flat 'video.<k>' / 'state.<k>' observations; this one is N1.6's nested "
                f"{{'video': ..., 'state': ..., 'language': ...}} form"
            )
        self._check_required(obs, nested)
        if nested:
            states = {f"observation['state'][{k!r}]": v for k, v in obs["state"].items()}
        else:
            states = {f"observation {k!r}": v for k, v in obs.items() if k.startswith("state.")}
        if not states:
            raise DeasError(f"{self.name}: observation has no state arrays; it has {sorted(map(str, obs))}")
        arrays = {what: _array(v, what) for what, v in states.items()}
        batched = all(a.ndim >= 3 for a in arrays.values())  # GR00T's test: state is (B, T, D)
        rows = int(next(iter(arrays.values())).shape[0]) if batched else 1

        def convert(value: Any, what: str, language: bool) -> Any:
            if language or _is_text(value):
                texts = _texts(value, rows, batched, what)
                if nested:
                    return [[t] for t in texts]
                return np.array(texts) if self.api == "N1.5" else texts
            a = _array(value, what)
            a = a if batched else a[None]
            if a.shape[0] != rows:
                raise DeasError(f"{what} has shape {a.shape}, expected {rows} row(s) like the state arrays")
            return a

        data: dict[str, Any] = {}
        for key, value in obs.items():
            if nested and isinstance(value, Mapping):
                data[key] = {
                    k: convert(v, f"observation[{key!r}][{k!r}]", key == "language") for k, v in value.items()
                }
            else:
                language = key.startswith("annotation.") or key in (self._modality["language"] or ())
                data[key] = convert(value, f"observation {key!r}", language)
        return _Batch(data, rows, batched, nested)

    def _check_required(self, obs: Mapping[str, Any], nested: bool) -> None:
        missing = []
        for group in ("video", "state", "language"):
            for key in self._modality[group] or ():
                if nested:
                    if key not in (obs.get(group) or {}):
                        missing.append(f"{group}.{key}")
                elif group == "language" or key.startswith(group + "."):
                    if key not in obs:
                        missing.append(key)
                elif f"{group}.{key}" not in obs:
                    missing.append(f"{group}.{key}")
        if missing:
            have = {k: sorted(v) if isinstance(v, Mapping) else "..." for k, v in obs.items()}
            raise DeasError(f"observation is missing {missing}, which {self.name} needs; it has {have}")

    def state(self, obs: Any, key: str) -> torch.Tensor:
        """``obs[key]`` when present, else the last step of the state parts in the stated order: ``(B, P)``."""
        keys = [k.strip() for k in key.split(",") if k.strip()]
        if isinstance(obs, Mapping) and keys and all(k in obs for k in keys):
            return super().state(obs, key)
        batch = self._prepare(obs)
        states = (
            batch.data["state"]
            if batch.nested
            else {k: v for k, v in batch.data.items() if k.startswith("state.")}
        )
        parts = []
        for k in self._order("state", list(states)):
            a = states[k]
            if a.ndim != 3:
                raise DeasError(f"observation state part {k!r} has shape {a.shape}, expected (B, T, d)")
            self._check_width("state", k, int(a.shape[-1]))
            parts.append(torch.as_tensor(a[:, -1], dtype=torch.float32))
        return torch.cat(parts, dim=-1)

    # ---- actions --------------------------------------------------------------------------------
    def _concat(self, answer: Any, rows: int) -> torch.Tensor:
        """``{part: (rows, H, d)}`` -> ``(rows, H, sum d)`` in the stated order."""
        if not isinstance(answer, Mapping):
            raise DeasError(
                f"{self.name} returned a {type(answer).__name__}, expected a dict of action parts"
            )
        keys = self._order("action", [k for k in answer if k != "info"])
        arrays = []
        for key in keys:
            a = _array(answer[key], f"{self.name}'s action {key!r}").astype(np.float32)
            if a.ndim == 2:  # a one-dimensional part squeezed to (rows, H)
                a = a[..., None]
            if a.ndim != 3 or a.shape[0] != rows:
                raise DeasError(f"{self.name} returned {key!r} of shape {a.shape}, expected ({rows}, H, d)")
            self._check_width("action", key, int(a.shape[-1]))
            arrays.append(a)
        self._part_keys, self._part_dims = keys, [int(a.shape[-1]) for a in arrays]
        self.action_dim = sum(self._part_dims)
        return torch.from_numpy(np.concatenate(arrays, axis=-1))

    def split_actions(self, chunk: torch.Tensor, obs: Any) -> dict[str, np.ndarray]:
        """``(B, T, A)`` -> ``{part: (B, T, d)}`` under the policy's own keys (``(T, d)`` for an unbatched ``obs``)."""
        if self._part_keys is None or self._part_dims is None:
            raise DeasError(f"{self.name}: no actions sampled yet, so the part sizes are unknown")
        batched = self._prepare(obs).batched
        a = chunk.detach().float().cpu().numpy()
        out, start = {}, 0
        for key, d in zip(self._part_keys, self._part_dims, strict=True):
            part = a[..., start : start + d]
            out[key] = part if batched else part[0]
            start += d
        return out

    # ---- sampling -------------------------------------------------------------------------------
    def _device(self) -> torch.device:
        """Where the in-process model runs (``cpu`` for a remote client): :func:`model_device`."""
        return model_device(self.policy)

    def _autocast(self, device: torch.device) -> Any:
        return torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=device.type == "cuda")

    def _backbone(self, data: dict[str, Any]) -> tuple[Any, Any, int]:
        """Transforms (on a shallow copy: they pop keys), ``prepare_input`` and the backbone."""
        model = self.policy.model
        backbone_inputs, action_inputs = model.prepare_input(self.policy.apply_transforms(dict(data)))
        features = model.backbone(backbone_inputs)
        return features, action_inputs, int(features["backbone_features"].shape[0])

    def _pooled(self, features: Any) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Mean over valid tokens after ``vlln`` + ``vl_self_attention`` ``(B, D)``, and the mask."""
        processed = self.policy.model.action_head.process_backbone_output(copy.copy(features))
        mask = features.get("backbone_attention_mask") if hasattr(features, "get") else None
        return masked_mean(processed["backbone_features"], mask), mask

    def _embedding(self, data: dict[str, Any], features: Any) -> torch.Tensor:
        """Each row pooled from a backbone run on the rows of its own token count (no cross-row padding)."""
        pooled, mask = self._pooled(features)
        if mask is None or bool(mask.all()):
            return pooled
        lengths = mask.sum(dim=1)
        for length in lengths.unique().tolist():
            rows = (lengths == length).nonzero().flatten().tolist()
            pooled[rows] = self._pooled(self._backbone(_select(data, rows))[0])[0].to(pooled)
        return pooled

    def _sample(
        self, obs: Any, n: int, generator: torch.Generator | None, want_embedding: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        if self.action_keys is None:
            raise DeasError(self._unknown_order("action"))
        batch = self._prepare(obs)
        b, device = batch.rows, self._device()
        if self.per_candidate:
            chunks = self._concat(self._one_request_per_candidate(batch, n), b * n)
            return chunks.reshape(b, n, *chunks.shape[1:]), (self.embed(obs) if want_embedding else None)
        if not self.fast:
            with seeded_global_rng(generator, device):
                if self.api == "N1.5":
                    answer = self.policy.get_action(_repeat(batch.data, n))
                else:
                    answer = self.policy.get_action(_repeat(batch.data, n), None)
            if self.api != "N1.5":
                if not isinstance(answer, (tuple, list)) or len(answer) != 2:
                    raise DeasError(
                        f"{self.name}.get_action returned a {type(answer).__name__}, expected (action, info)"
                    )
                answer = answer[0]
            chunks = self._concat(answer, b * n)
            return chunks.reshape(b, n, *chunks.shape[1:]), (self.embed(obs) if want_embedding else None)
        with torch.inference_mode(), self._autocast(device):
            features, action_inputs, rows = self._backbone(batch.data)
            embedding = self._embedding(batch.data, features) if want_embedding else None
            with seeded_global_rng(generator, device):
                out = self.policy.model.action_head.get_action(
                    _repeat_rows(features, n, rows), _repeat_rows(action_inputs, n, rows)
                )
            normalized_action = out["action_pred"].float()
        chunks = self._concat(self.policy._get_unnormalized_action(normalized_action), rows * n)
        chunks = chunks.reshape(b, n, *chunks.shape[1:])
        return chunks, (embedding.float().cpu() if embedding is not None else None)

    def _one_request_per_candidate(self, batch: _Batch, n: int) -> dict[str, np.ndarray]:
        """``n`` unbatched requests per row (``b0 b0 .. b1 b1 ..``), answers stacked: ``{part: (B * n, H, d)}``."""
        answers = []
        for row in range(batch.rows):
            one = {
                k: list(v[row : row + 1]) if k.startswith("annotation.") or v.dtype.kind in "US" else v[row]
                for k, v in batch.data.items()
            }
            for _ in range(n):
                answer = self.policy.get_action({k: copy.copy(v) for k, v in one.items()})
                if not isinstance(answer, Mapping):
                    raise DeasError(
                        f"{self.name} returned a {type(answer).__name__}, expected a dict of action parts"
                    )
                answers.append(answer)
        out = {}
        for key in answers[0]:
            parts = [_array(a[key], f"{self.name}'s action {key!r}") for a in answers]
            # GR00T squeezes an unbatched answer: (H, d), and (H,) for a one-dimensional part
            steps = self.chunk_size or (parts[0].shape[0] if parts[0].ndim else 1)
            out[key] = np.stack([p.reshape(steps, -1) for p in parts])
        return out

    def sample_chunks(self, obs: Any, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        return self._sample(obs, n, generator, want_embedding=False)[0]

    def sample_and_embed(
        self, obs: Any, n: int, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self._sample(obs, n, generator, want_embedding=True)

    def embed(self, obs: Any) -> torch.Tensor:
        """Backbone features after the head's ``vlln`` + ``vl_self_attention``, pooled per row: ``(B, D)``.

        A row's embedding does not depend on the other rows of its batch (module docstring).
        """
        if not self.fast:
            return super().embed(obs)
        batch = self._prepare(obs)
        with torch.inference_mode(), self._autocast(self._device()):
            features, _, _ = self._backbone(batch.data)
            return self._embedding(batch.data, features).float().cpu()

    def embedding_fingerprint(self) -> dict[str, Any] | None:
        if not self.fast:
            return None
        model = self.policy.model
        head = model.action_head
        vlln = getattr(head, "vlln", None)
        if isinstance(vlln, torch.nn.LayerNorm):
            dim = int(vlln.normalized_shape[-1])
        else:
            dim = int(getattr(getattr(head, "config", None), "backbone_embedding_dim", 0))
        modules = [
            m for m in (model.backbone, vlln, getattr(head, "vl_self_attention", None)) if m is not None
        ]
        return {
            "source": "policy",
            "policy": "gr00t",
            "dim": dim,
            "layer": "action_head.vl_self_attention",
            "pooling": POOLING,
            "weights": weights_digest(*modules),
        }


def gr00t_api(policy: Any, modality: Mapping[str, Any] | None) -> str:
    """``"N1.5"`` or ``"N1.6+"`` for a GR00T policy whose ``get_modality_config()`` is ``modality``."""
    return _api(policy, {g: Gr00tAdapter._keys(modality, g) for g in ("video", "state", "action")})


def inner_model(policy: Any) -> Any:
    """The in-process model behind ``policy``: ``policy.model`` (N1.5 / N1.6 ``Gr00tPolicy``), else
    through wrappers' ``.policy`` (N1.6 ``Gr00tSimPolicyWrapper`` keeps it at ``policy.policy.model``);
    ``None`` for a remote client."""
    seen: set[int] = set()
    while policy is not None and id(policy) not in seen:
        seen.add(id(policy))
        model = getattr(policy, "model", None)
        if model is not None:
            return model
        policy = getattr(policy, "policy", None)
    return None


def model_device(policy: Any) -> torch.device:
    """The device of :func:`inner_model`: its ``device`` (GR00T's models report their first
    parameter's), else its first parameter's or buffer's; ``cpu`` when there is no model."""
    model = inner_model(policy)
    if model is None:
        return torch.device("cpu")
    try:
        device = getattr(model, "device", None)
    except StopIteration:  # GR00T's ``device`` property on a model without parameters
        device = None
    if isinstance(device, (torch.device, str)):
        return torch.device(device)
    if isinstance(model, torch.nn.Module):
        for tensor in (*model.parameters(), *model.buffers()):
            return tensor.device
    return torch.device("cpu")


def make_gr00t_adapter(policy: Any, **kwargs: Any) -> Gr00tAdapter:
    """The GR00T adapter (fast path for an in-process N1.5 ``Gr00tPolicy``)."""
    return Gr00tAdapter(policy, **kwargs)
