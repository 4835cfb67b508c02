"""Policies driven per episode for evaluation: ``reset(seed)`` then ``runner(obs) -> (K, A)`` actions.

- :class:`BaseRunner`: a chunk policy alone, one chunk per decision;
- :class:`SamplerRunner`: :class:`deas_vla.sampler.ValueGuidedSampler` (best-of-N / softmax-of-N
  over a chunk critic), driven LeRobot-style through ``select_action``;
- :class:`FirstActionRunner`: the IQL-style baseline, candidates scored by an ``H = 1`` critic on
  their first action only.

Each runner records, per decision, the spread of its candidates' scores and how much the
candidates differ (``decisions``), for the report's notes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from deas_vla.errors import DeasError
from deas_vla.recipes.robosuite_env import as_policy_batch


class BaseRunner:
    """The base chunk policy ``f(obs, n)``: one candidate per decision, the whole chunk executed."""

    def __init__(self, policy: Callable[..., Any], execute_steps: int | None = None) -> None:
        self.policy, self.execute_steps = policy, execute_steps
        self.decisions: list[dict[str, float]] = []

    def reset(self, seed: int) -> None:
        _reseed(self.policy, seed)

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        chunk = _to_numpy(self.policy(obs, 1))[0]
        return chunk[: self.execute_steps] if self.execute_steps else chunk


class SamplerRunner:
    """Drives a :class:`~deas_vla.sampler.ValueGuidedSampler` LeRobot-style (``select_action``).

    ``policy`` is the same base policy (reseeded per episode); ``postprocess`` maps the sampler's
    actions to the env's (e.g. GR00T's gripper convention), ``batch`` makes the sampler's input from
    an env observation. Records, per decision, the spread of the candidates' scores.
    """

    def __init__(
        self,
        sampler: Any,
        policy: Callable[..., Any],
        postprocess: Callable[[np.ndarray], np.ndarray] | None = None,
        batch: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    ) -> None:
        self.sampler, self.policy, self.postprocess = sampler, policy, postprocess
        self.batch = batch or as_policy_batch
        self.decisions: list[dict[str, float]] = []
        self._last = None

    def reset(self, seed: int) -> None:
        import torch

        _reseed(self.policy, seed)
        self.sampler.reset()
        if self.sampler.generator is None:
            self.sampler.generator = torch.Generator()
        self.sampler.generator.manual_seed(int(seed))

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        action = self.sampler.select_action(self.batch(obs))
        res = self.sampler.last_result
        if res is not None and res is not self._last:
            self._last = res
            s = res.scores[0].double()
            cand = res.candidates[0].double()  # (N, H, A)
            self.decisions.append(
                {"spread": float(s.max() - s.min()), "diversity": float(cand.std(0).mean())}
            )
        action = _to_numpy(action).reshape(1, -1)
        return self.postprocess(action) if self.postprocess is not None else action


class FirstActionRunner:
    """The IQL-style baseline: score ``n`` candidates by ``Q(s, a_t)`` of their first action with
    an ``H = 1`` critic, execute the whole best chunk.

    The embedding comes from the observation column the critic was trained on, or from
    ``encoder.encode_observation`` (an encoder from :mod:`deas_vla.embeddings`) of ``batch(obs)``
    (default :func:`~deas_vla.recipes.robosuite_env.as_policy_batch`).
    """

    def __init__(
        self,
        policy: Callable[..., Any],
        critic: Any,
        n: int,
        execute_steps: int | None = None,
        encoder: Any = None,
        batch: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    ) -> None:
        if critic.config.horizon != 1:
            raise DeasError(
                f"the IQL-style baseline needs a critic trained with horizon 1, got {critic.config.horizon}"
            )
        self.policy, self.critic, self.n, self.execute_steps = policy, critic.eval(), n, execute_steps
        self.encoder = encoder
        self.batch = batch or as_policy_batch
        self.decisions: list[dict[str, float]] = []
        fp = critic.config.embedding_fingerprint or {}
        if critic.config.embedding_dim and encoder is None and fp.get("source") != "column":
            raise DeasError(
                f"the IQL-style baseline needs encoder= for a critic trained on the embedding {fp}"
            )
        self.embedding_key = fp.get("key")

    def reset(self, seed: int) -> None:
        _reseed(self.policy, seed)

    def _embedding(self, obs: dict[str, Any]) -> Any:
        import torch

        if not self.critic.config.embedding_dim:
            return torch.zeros(1, 0)
        if self.encoder is not None:
            return torch.as_tensor(self.encoder.encode_observation(self.batch(obs))).float().reshape(1, -1)
        return torch.as_tensor(np.asarray(obs[self.embedding_key], dtype=np.float32)).reshape(1, -1)

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        import torch

        cands = torch.as_tensor(_to_numpy(self.policy(obs, self.n))).float()
        prop = torch.as_tensor(np.asarray(obs[self.critic.config.state_key], dtype=np.float32)).reshape(1, -1)
        scores = self.critic.score(self._embedding(obs), prop, cands[None, :, :1])[0].double()
        best = int(scores.argmax())
        self.decisions.append(
            {"spread": float(scores.max() - scores.min()), "diversity": float(cands.double().std(0).mean())}
        )
        chunk = cands[best].numpy()
        return chunk[: self.execute_steps] if self.execute_steps else chunk


def _reseed(policy: Any, seed: int) -> None:
    fn = getattr(policy, "reseed", None)
    if callable(fn):
        fn(int(seed))


def _to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float32)
