"""Value-guided sampling: draw ``N`` candidate chunks from a policy, score them with the critic, act.

``ValueGuidedSampler(policy, critic, n=10)`` wraps a LeRobot ``PreTrainedPolicy``, a GR00T-style
policy, a callable ``f(obs, n) -> (N, H, A)`` or a :class:`~deas_vla.adapters.base.PolicyAdapter`.
For each observation it draws ``n`` chunks, scores their first ``H`` steps (the critic's horizon)
with ``Q = min over heads of E[Z]`` and picks one:

* ``selection="greedy"``: the argmax of Q;
* ``selection="softmax"``: a sample from ``softmax(Q / temperature)`` with exactly the temperature
  given (DEAS's official code silently used 1.0).

The critic sees the embedding it was trained on: ``critic.config.embedding_fingerprint`` says where
it came from (a dataset column, the policy's own backbone, or an encoder passed as ``encoder=``),
and any mismatch is refused with both fingerprints in the message.

Control loops: ``select_action(obs)`` / ``reset()`` behave like a LeRobot policy's (a queue of
``execute_steps`` actions of the chosen chunk, a new decision when it runs out);
``get_action(obs)`` answers like a GR00T policy (``{"action.<part>": (T, d)}``). LeRobot policies
are wrapped with their own pre/post processors, so a LeRobot loop calls ``select_action`` on the
raw observation and uses the result as the environment action (no separate postprocessor).
"""

from __future__ import annotations

import math
import warnings
from collections import deque
from dataclasses import dataclass
from typing import Any

import torch

from deas_vla.adapters.base import PolicyAdapter, as_float_tensor, as_integer, check_chunks
from deas_vla.adapters.factory import as_adapter
from deas_vla.critic import Critic
from deas_vla.errors import DeasError
from deas_vla.fingerprint import canonical, check_fingerprint

SELECTIONS = ("greedy", "softmax")
# Candidates per observation: each is a policy forward pass and a (H, A) chunk held in memory.
MAX_CANDIDATES = 1 << 16


@dataclass
class SampleResult:
    """One decision for a batch of ``B`` observations.

    ``chunk`` ``(B, H, A)``: the chosen chunks (first ``H`` steps, the critic's horizon);
    ``candidates`` ``(B, N, H, A)``: every candidate, as scored; ``scores`` ``(B, N)``: their Q;
    ``index`` ``(B,)`` long: the chosen candidate of each observation.
    """

    chunk: torch.Tensor
    candidates: torch.Tensor
    scores: torch.Tensor
    index: torch.Tensor


def _fingerprint_of(encoder: Any) -> Any:
    fp = getattr(encoder, "fingerprint", None)
    return fp() if callable(fp) else fp


def _temperature(value: Any) -> float:
    """``value`` as a float when it is a real number (Python, numpy or one-element torch), else a DeasError."""
    if not isinstance(value, (str, bytes, bool)) and str(getattr(value, "dtype", "")) not in (
        "bool",
        "torch.bool",
    ):
        try:
            return float(value)
        except (TypeError, ValueError, RuntimeError):
            pass
    raise DeasError(f"temperature must be a real number (> 0 for softmax selection), got {value!r}")


def _seeded(generator: Any) -> torch.Generator | None:
    """A ``torch.Generator`` from a generator, an integer seed (Python or numpy) or ``None``."""
    if generator is None or isinstance(generator, torch.Generator):
        return generator
    seed = as_integer(generator)
    if seed is None:
        raise DeasError(
            f"generator must be a torch.Generator, an integer seed or None, got {type(generator).__name__} {generator!r}"
        )
    if not -(2**63) <= seed < 2**64:
        raise DeasError(f"generator seed {seed} is outside torch's seed range [-2**63, 2**64)")
    return torch.Generator().manual_seed(seed)


def check_critic_tensors(critic: Critic) -> None:
    """A DeasError unless every weight and buffer of ``critic`` is float32 and holds data (not on the
    ``meta`` device): the critic computes in float32 whatever the policy's precision."""
    tensors = [*critic.parameters(), *critic.buffers()]
    if any(t.is_meta for t in tensors):
        raise DeasError(
            "the critic's weights are on the meta device (no data): load it with "
            "Critic.from_pretrained(folder, device=...)"
        )
    dtypes = sorted({str(t.dtype) for t in tensors if t.is_floating_point()} - {"torch.float32"})
    if dtypes:
        raise DeasError(
            f"the critic's weights are {', '.join(dtypes)}, but it computes in float32 (its inputs are cast to "
            "float32): pass critic.float(), and keep the policy in its own precision"
        )


class ValueGuidedSampler:
    """Best-of-``n`` (or softmax-of-``n``) action chunks under a DEAS critic.

    Args:
        policy: a LeRobot ``PreTrainedPolicy``, a GR00T-style policy, a callable or an adapter.
        critic: the trained :class:`~deas_vla.critic.Critic`.
        n: candidates per observation (>= 1).
        selection: ``"greedy"`` or ``"softmax"``.
        temperature: softmax temperature (> 0; used as given).
        execute_steps: actions of the chosen chunk that ``select_action`` / ``get_action`` execute
            before deciding again; default ``min(H, policy's own n_action_steps)``; at most ``H``.
        generator: a ``torch.Generator`` or an int seed; candidates and choices are reproducible
            from it. ``None`` uses torch's global RNG.
        encoder: the embedding encoder the critic was trained with, when its fingerprint's source is
            neither ``"column"`` nor ``"policy"`` (an object with ``.fingerprint`` and
            ``.encode_observation(obs) -> (B, D)``).
        **adapter_kwargs: passed to :func:`~deas_vla.adapters.factory.as_adapter` (LeRobot:
            ``preprocessor=``, ``postprocessor=``; GR00T: ``action_keys=``, ``state_keys=``).
    """

    def __init__(
        self,
        policy: Any,
        critic: Critic,
        n: int = 10,
        selection: str = "greedy",
        temperature: float = 1.0,
        execute_steps: int | None = None,
        generator: torch.Generator | int | None = None,
        encoder: Any = None,
        **adapter_kwargs: Any,
    ) -> None:
        count = as_integer(n)
        if count is None or count < 1:
            raise DeasError(f"n must be an integer >= 1 (candidates per observation), got {n!r}")
        if count > MAX_CANDIDATES:
            raise DeasError(
                f"n = {count} candidates per observation is more than {MAX_CANDIDATES}: each one is a policy "
                "sample held in memory with the others; use a smaller n"
            )
        if not isinstance(selection, str) or selection not in SELECTIONS:
            raise DeasError(f"selection must be one of {list(SELECTIONS)}, got {selection!r}")
        temperature = _temperature(temperature)
        if selection == "softmax" and not (0 < temperature < math.inf):
            raise DeasError(f"softmax selection needs a finite temperature > 0, got {temperature}")
        if not isinstance(critic, Critic):
            raise DeasError(f"critic must be a deas_vla.Critic, got {type(critic).__name__}")
        check_critic_tensors(critic)
        self.critic = critic.eval()
        self.adapter: PolicyAdapter = as_adapter(policy, **adapter_kwargs)
        self.adapter.bind_critic(critic.config)
        self.n, self.selection, self.temperature = count, selection, temperature
        self.horizon = critic.config.horizon
        self._check_policy_shape(self.adapter.action_dim, self.adapter.chunk_size)
        own = self.adapter.default_execute_steps
        default_steps = min(self.horizon, own) if own else self.horizon
        steps = default_steps if execute_steps is None else as_integer(execute_steps)
        if steps is None or not (1 <= steps <= self.horizon):
            raise DeasError(
                f"execute_steps must be an integer in [1, {self.horizon}] (the critic's horizon H), got {execute_steps!r}"
            )
        self.execute_steps = steps
        self.generator: torch.Generator | None = _seeded(generator)
        self._embedding_mode, self._embedding_arg = self._resolve_embedding(encoder)
        self._queue: deque[torch.Tensor] = deque()
        self._warned_identical = False
        self.last_result: SampleResult | None = None

    # ---- checks -------------------------------------------------------------------------------
    def _check_policy_shape(self, action_dim: int | None, chunk_size: int | None) -> None:
        cfg = self.critic.config
        if action_dim is not None and action_dim != cfg.action_dim:
            raise DeasError(
                f"{self.adapter.name} has action dim {action_dim} but the critic was trained on action dim "
                f"{cfg.action_dim}"
            )
        if chunk_size is not None and chunk_size < cfg.horizon:
            raise DeasError(
                f"{self.adapter.name} gives chunks of {chunk_size} steps, shorter than the critic's horizon H = "
                f"{cfg.horizon}: retrain the critic with horizon <= {chunk_size}"
            )

    def _resolve_embedding(self, encoder: Any) -> tuple[str, Any]:
        cfg = self.critic.config
        fp = cfg.embedding_fingerprint
        if cfg.embedding_dim == 0:
            if encoder is not None:
                raise DeasError(
                    "the critic takes no embedding (embedding_dim = 0), so encoder= would be ignored"
                )
            return "none", None
        if fp is None:
            raise DeasError(
                f"the critic reads a {cfg.embedding_dim}-dim embedding but its config records no "
                "embedding_fingerprint, so the sampler cannot check what to feed it; set "
                "critic.config.embedding_fingerprint (e.g. {'source': 'column', 'key': <column>, 'dim': "
                f"{cfg.embedding_dim}}})"
            )
        if fp.get("dim") != cfg.embedding_dim:
            raise DeasError(
                f"critic config is inconsistent: embedding_dim = {cfg.embedding_dim} but its fingerprint says {canonical(fp)}"
            )
        if encoder is not None:
            efp = _fingerprint_of(encoder)
            check_fingerprint(
                fp,
                efp,
                f"embedding mismatch: the critic was trained on {canonical(fp)} but the encoder given produces "
                f"{canonical(efp)}",
            )
            if not callable(getattr(encoder, "encode_observation", None)):
                raise DeasError(f"encoder {type(encoder).__name__} has no encode_observation(obs) method")
            return "encoder", encoder
        source = fp.get("source")
        if source == "column":
            key = fp.get("key")
            if not key:
                raise DeasError(f"critic fingerprint {canonical(fp)} has source 'column' but names no 'key'")
            return "column", key
        if source == "policy":
            afp = self.adapter.embedding_fingerprint()
            if afp is None:
                raise DeasError(
                    f"embedding mismatch: the critic was trained on the policy embedding {canonical(fp)} but "
                    f"{self.adapter.name} has no backbone embedding"
                )
            check_fingerprint(
                fp,
                afp,
                f"embedding mismatch: the critic was trained on {canonical(fp)} but {self.adapter.name} produces "
                f"{canonical(afp)}",
            )
            return "policy", None
        # a state encoder, or an HF encoder whose weights are on this machine: rebuild it from the record
        from deas_vla.embeddings.factory import encoder_from_fingerprint

        try:
            return "encoder", encoder_from_fingerprint(fp)
        except (DeasError, KeyError) as exc:
            raise DeasError(
                f"the critic was trained on the embedding {canonical(fp)}, which could not be rebuilt here ({exc}); "
                "pass encoder= with that fingerprint"
            ) from exc

    # ---- one decision -------------------------------------------------------------------------
    def _rows(self, x: torch.Tensor, batch: int, dim: int, what: str) -> torch.Tensor:
        """Check a critic input is ``(batch, dim)`` (one row per observation) and finite."""
        if x.ndim != 2 or x.shape[1] != dim:
            raise DeasError(f"{what} has shape {tuple(x.shape)}, the critic expects ({batch}, {dim})")
        if x.shape[0] != batch:
            raise DeasError(
                f"{what} has shape {tuple(x.shape)}: {x.shape[0]} observation(s), but {self.adapter.name} returned "
                f"candidates for {batch}; the critic expects ({batch}, {dim})"
            )
        bad = (~torch.isfinite(x)).any(dim=1)
        if bad.any():
            raise DeasError(f"{what} holds NaN or inf (observation {int(bad.nonzero()[0, 0])} of the batch)")
        return x

    def _embedding(self, obs: Any, batch: int) -> torch.Tensor:
        """The critic's embedding input ``(B, D)``, from an observation column or the encoder."""
        mode, arg = self._embedding_mode, self._embedding_arg
        if mode == "column":
            if not hasattr(obs, "keys") or arg not in obs:
                have = sorted(map(str, obs)) if hasattr(obs, "keys") else type(obs).__name__
                raise DeasError(
                    f"observation has no key {arg!r}, the embedding column the critic was trained on; it has {have}"
                )
            what = f"embedding column {arg!r}"
            emb = as_float_tensor(obs[arg], what)
            emb = emb.reshape(1, -1) if emb.ndim <= 1 else emb.flatten(1)
        else:  # encoder
            what = f"the embedding from {type(arg).__name__}.encode_observation"
            emb = as_float_tensor(arg.encode_observation(obs), what)
        return self._rows(emb, batch, self.critic.config.embedding_dim, what)

    def _state(self, obs: Any, batch: int) -> torch.Tensor:
        """The critic's state input ``(B, P)`` read by the adapter under the critic's ``state_key``."""
        cfg = self.critic.config
        if cfg.state_dim == 0:
            return torch.zeros(batch, 0)
        return self._rows(
            self.adapter.state(obs, cfg.state_key), batch, cfg.state_dim, f"state {cfg.state_key!r}"
        )

    def _select(self, scores: torch.Tensor) -> torch.Tensor:
        if self.selection == "greedy":
            return scores.argmax(dim=1)
        device = self.generator.device if self.generator is not None else scores.device
        probs = torch.softmax(scores.to(device, torch.float64) / self.temperature, dim=1)
        return torch.multinomial(probs, 1, generator=self.generator).squeeze(1)

    @torch.no_grad()
    def sample(self, obs: Any) -> SampleResult:
        """Draw ``n`` candidates for each observation of the batch, score them and choose."""
        name = self.adapter.name
        if self._embedding_mode == "policy":
            chunks, emb = self.adapter.sample_and_embed(obs, self.n, self.generator)
        else:
            chunks, emb = self.adapter.sample_chunks(obs, self.n, self.generator), None
        chunks = check_chunks(chunks, self.n, name)
        self._check_policy_shape(int(chunks.shape[3]), int(chunks.shape[2]))
        b = int(chunks.shape[0])
        candidates = chunks[:, :, : self.horizon].float()
        bad = (~torch.isfinite(candidates)).flatten(2).any(dim=2).nonzero()
        if len(bad):
            raise DeasError(
                f"{name} returned a candidate holding NaN or inf (observation {int(bad[0, 0])}, candidate "
                f"{int(bad[0, 1])}) in its first H = {self.horizon} steps"
            )
        if emb is not None:
            emb = self._rows(emb.float(), b, self.critic.config.embedding_dim, f"{name} embedding")
        elif self._embedding_mode != "none":
            emb = self._embedding(obs, b)
        else:
            emb = torch.zeros(b, 0)
        state = self._state(obs, b)
        check_critic_tensors(self.critic)  # cast after the sampler was built
        if self.n > 1 and not self._warned_identical:
            spread = (candidates - candidates[:, :1]).abs().amax()
            if spread <= 1e-6 * max(1.0, float(candidates.abs().amax())):
                self._warned_identical = True
                warnings.warn(
                    f"{name} returned identical candidates for all n = {self.n}: value guidance is a "
                    "no-op (is the policy deterministic at inference?)",
                    RuntimeWarning,
                    stacklevel=2,
                )
        scores = self.critic.score(emb, state, candidates).float()
        if not torch.isfinite(scores).all():
            raise DeasError(
                "the critic scored finite inputs as NaN or inf: are its weights finite? "
                "(reload it with Critic.from_pretrained, which checks them)"
            )
        index = self._select(scores).to(candidates.device)
        chunk = candidates[torch.arange(b, device=candidates.device), index]
        return SampleResult(chunk=chunk, candidates=candidates, scores=scores, index=index)

    # ---- control-loop interfaces ----------------------------------------------------------------
    @torch.no_grad()
    def select_action(self, obs: Any) -> torch.Tensor:
        """The next action ``(B, A)``, LeRobot-style: decide when the queue is empty, then pop."""
        self.adapter.observe(obs)
        if not self._queue:
            self.last_result = self.sample(obs)
            self._queue.extend(self.last_result.chunk[:, : self.execute_steps].transpose(0, 1))
        return self._queue.popleft()

    @torch.no_grad()
    def get_action(self, obs: Any) -> dict[str, Any]:
        """GR00T-style: a fresh decision, ``execute_steps`` actions split into ``{"action.<part>": ...}``."""
        to_parts = getattr(self.adapter, "split_actions", None)
        if to_parts is None:
            raise DeasError(
                f"get_action is for GR00T-style policies; {self.adapter.name} is driven with select_action"
            )
        self.adapter.observe(obs)
        self.last_result = self.sample(obs)
        return to_parts(self.last_result.chunk[:, : self.execute_steps], obs)

    def reset(self) -> None:
        """Start a new episode: drop queued actions and the adapter's observation history."""
        self._queue.clear()
        self.adapter.reset()
