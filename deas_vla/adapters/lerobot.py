"""Adapters for LeRobot (0.6) ``PreTrainedPolicy`` objects.

Observations are what LeRobot hands a policy before its preprocessor: a dict of ``(B, ...)``
tensors (``observation.state``, ``observation.image...``, ``observation.environment_state``) and,
for VLAs, ``"task"`` (a string per row). The adapter applies the policy's own preprocessor
(normalisation, batching, tokenisation, device), samples, and applies the postprocessor to every
candidate (unnormalisation, relative-to-absolute steps, CPU), so candidates are in the
environment's action space. Pass the pipelines from
``lerobot.policies.factory.make_pre_post_processors(policy.config, pretrained_path=<checkpoint>)``.

Per family (chosen by ``policy.name``):

* ``diffusion``: the observation encoder runs once, then the U-Net samples ``N`` trajectories from
  independent noise (the scheduler's per-step noise comes from the same generator). The U-Net's
  ``horizon`` steps start at the oldest of the ``n_obs_steps`` observations; the chunk is the
  ``horizon - n_obs_steps + 1`` of them from the current step on, not only the ``n_action_steps``
  LeRobot executes. The adapter keeps the ``n_obs_steps`` observation history itself.
* ``act``: ACT is deterministic at inference (LeRobot feeds the latent's prior mean, zeros). For
  ``use_vae=True`` the adapter draws each candidate's latent from the prior ``N(0, I)`` instead, so
  the ``N`` candidates differ; with ``use_vae=False`` there is no latent to draw and all candidates
  are the same (the sampler warns). The image backbone runs on the repeated batch.
* ``smolvla``, ``pi0``, ``pi05`` (flow matching): the VLM prefix (images, language and, for
  SmolVLA, the state) runs once per observation; its KV cache is repeated ``N`` times along the
  batch and the ``N`` denoising runs go in one batch. ``shared_prefix=False`` falls back to batch
  repetition with the same noise (for checking). Real-time chunking guidance is not applied.
* ``groot`` (GR00T N1.7, LeRobot's port): :mod:`deas_vla.adapters.lerobot_groot`, the backbone
  once, the action head on ``N`` repeated feature rows.
* ``gaussian_actor``, ``tdmpc``, ``vqbet``, ``multi_task_dit`` are refused (:data:`REFUSED` says why).
* any other policy: the raw observation is repeated ``N`` times, preprocessed, and
  ``predict_action_chunk`` runs once on the ``B * N`` rows, with torch's global RNG seeded from the
  sampler's generator (:class:`RepeatedObservationAdapter`).
"""

from __future__ import annotations

from abc import abstractmethod
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch

from deas_vla.adapters.base import PolicyAdapter, randn, repeat_batch, seeded_global_rng, weights_digest
from deas_vla.errors import DeasError, require
from deas_vla.pooling import masked_mean

ACTION = "action"
OBS_STATE = "observation.state"
OBS_ENV_STATE = "observation.environment_state"
OBS_IMAGES = "observation.images"
LANG_TOKENS = "observation.language.tokens"
LANG_MASK = "observation.language.attention_mask"
TASK = "task"


def _device_of(module: torch.nn.Module) -> torch.device:
    try:
        return next(module.parameters()).device
    except StopIteration:
        return torch.device("cpu")


class LeRobotAdapter(PolicyAdapter):
    """Any LeRobot policy through batch repetition (``predict_action_chunk`` on ``B * N`` rows)."""

    needs_task = False
    exact_image_size = False  # images are resized / cropped by the policy: only their channels are checked

    def __init__(
        self,
        policy: Any,
        preprocessor: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
        postprocessor: Callable[[torch.Tensor], torch.Tensor] | None = None,
        pretrained_path: str | None = None,
    ) -> None:
        self.policy = policy.eval()
        cfg = policy.config
        if preprocessor is None or postprocessor is None:
            path = pretrained_path or getattr(cfg, "pretrained_path", None)
            if not path:
                raise DeasError(
                    f"LeRobot policy {policy.name!r} needs its processors: pass preprocessor= and postprocessor= "
                    "(from lerobot.policies.factory.make_pre_post_processors(policy.config, pretrained_path=<checkpoint>)) "
                    "or pretrained_path=<checkpoint folder>"
                )
            factory = require("lerobot.policies.factory", "lerobot", "the LeRobot adapter")
            pre, post = factory.make_pre_post_processors(cfg, pretrained_path=str(path))
            preprocessor, postprocessor = preprocessor or pre, postprocessor or post
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        if ACTION not in cfg.output_features:
            raise DeasError(f"LeRobot policy {policy.name!r} has no {ACTION!r} output feature")
        self.action_dim = int(cfg.output_features[ACTION].shape[0])
        self.chunk_size = int(
            getattr(cfg, "chunk_size", None) or getattr(cfg, "horizon", None) or cfg.n_action_steps
        )
        self.default_execute_steps = int(getattr(cfg, "n_action_steps", None) or self.chunk_size)

    @property
    def device(self) -> torch.device:
        """Where the policy's weights are now (read on each call, so ``policy.to(...)`` later is followed)."""
        return _device_of(self.policy)

    @property
    def name(self) -> str:
        return f"LeRobot {self.policy.name} policy"

    # ---- observations ---------------------------------------------------------------------------
    def _required_keys(self) -> list[str]:
        """Keys the policy reads after preprocessing."""
        return [k for k in self.policy.config.input_features if ".empty_camera_" not in k]

    def _check_shapes(self, obs: Mapping[str, Any]) -> int | None:
        """Refuse observation arrays that do not fit ``policy.config.input_features``, before the preprocessor.

        Returns the batch size ``B`` (1 for one observation without a batch dim; ``None`` when no
        input feature is in ``obs``).

        A feature of shape ``S`` comes as ``S`` (one observation), ``(B, *S)`` or, for a policy with
        ``n_obs_steps > 1``, ``(B, n_obs_steps, *S)`` (its history); all keys agree on ``B`` and on
        carrying the history. Images ``(C, H, W)`` are checked on ``C`` only (channels first) unless
        ``exact_image_size``.
        """
        from deas_vla.conditioning import raw_input_features

        cfg = self.policy.config
        steps = int(getattr(cfg, "n_obs_steps", 1) or 1)
        leads: dict[str, tuple[int, ...]] = {}
        for key, feature in raw_input_features(cfg.input_features, self.preprocessor).items():
            value = obs.get(key)
            if not hasattr(value, "shape"):
                continue
            shape, want = tuple(int(d) for d in value.shape), tuple(int(d) for d in feature.shape)
            extra = len(shape) - len(want)
            tail = shape[max(extra, 0) :]
            image = key in cfg.image_features
            channels_only = image and not self.exact_image_size
            fits = tail[:1] == want[:1] if channels_only else tail == want
            dims = f"{want[0]}, H, W" if channels_only else ", ".join(map(str, want))
            form = f"(B, {dims})" + (f" or (B, {steps}, {dims})" if steps > 1 else "")
            form += ", channels first" if image else ""
            if not fits or not 0 <= extra <= (2 if steps > 1 else 1):
                raise DeasError(
                    f"observation {key!r} has shape {shape}, but {self.name} takes {form} "
                    f"(policy.config.input_features[{key!r}].shape = {want})"
                )
            if extra == 2 and shape[1] != steps:
                raise DeasError(
                    f"observation {key!r} has shape {shape}: a history of {shape[1]} steps, but {self.name} "
                    f"conditions on n_obs_steps = {steps}"
                )
            leads[key] = shape[:extra]
        batched = {k: lead for k, lead in leads.items() if lead}
        if len({lead[0] for lead in batched.values()}) > 1:
            rows = ", ".join(f"{k!r} {lead[0]}" for k, lead in batched.items())
            raise DeasError(f"observation keys disagree on the batch size (rows: {rows})")
        if len({len(lead) for lead in batched.values()}) > 1:
            with_history = sorted(k for k, lead in batched.items() if len(lead) == 2)
            raise DeasError(
                f"only some observation keys carry the n_obs_steps = {steps} history: {with_history} do, "
                f"{sorted(set(batched) - set(with_history))} do not"
            )
        if batched:
            return next(iter(batched.values()))[0]
        return 1 if leads else None

    def _check_task(self, task: Any, rows: int | None) -> None:
        """The instruction: a string per observation (one string for one observation)."""
        tasks = [task] if isinstance(task, str) else task
        if not isinstance(tasks, (list, tuple)) or not all(isinstance(t, str) for t in tasks):
            raise DeasError(
                f"observation {TASK!r} must hold one instruction string per observation, got {task!r}"
            )
        if rows is not None and len(tasks) != rows:
            raise DeasError(
                f"observation {TASK!r} holds {len(tasks)} instruction(s) for a batch of {rows}: give one per observation"
            )

    def _preprocess(self, obs: Any) -> tuple[dict[str, Any], int]:
        if not isinstance(obs, Mapping):
            raise DeasError(f"{self.name}: observation is a {type(obs).__name__}, expected a dict of tensors")
        if self.needs_task and TASK not in obs:
            raise DeasError(
                f"{self.name} needs the instruction under {TASK!r}; observation keys: {sorted(obs)}"
            )
        rows = self._check_shapes(obs)
        if self.needs_task:
            self._check_task(obs[TASK], rows)
        batch = self.preprocessor(dict(obs))
        missing = [k for k in self._required_keys() if k not in batch]
        if missing:
            raise DeasError(
                f"observation is missing {missing}, which {self.name} needs (keys after its preprocessor: "
                f"{sorted(k for k, v in batch.items() if torch.is_tensor(v))})"
            )
        ref = batch.get(OBS_STATE)
        if not torch.is_tensor(ref):
            ref = next(v for k, v in batch.items() if k in self._required_keys() and torch.is_tensor(v))
        return batch, int(ref.shape[0])

    def _postprocess(self, actions: torch.Tensor, b: int, n: int) -> torch.Tensor:
        """``(B * N, H, A)`` normalised -> ``(B, N, H, A)`` unnormalised, via the postprocessor on ``(B, N * H, A)``."""
        h, a = actions.shape[1], actions.shape[2]
        out = self.postprocessor(actions.reshape(b, n * h, a))
        return torch.as_tensor(out).reshape(b, n, h, a).float()

    # ---- sampling -------------------------------------------------------------------------------
    def _predict(self, batch: dict[str, Any], rows: int, generator: torch.Generator | None) -> torch.Tensor:
        """Normalised chunks ``(rows, H, A)`` for an already repeated batch (global RNG seeded from ``generator``)."""
        with seeded_global_rng(generator, self.device):
            return self.policy.predict_action_chunk(batch)

    @torch.no_grad()
    def sample_chunks(self, obs: Any, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        batch, b = self._preprocess(obs)
        return self._postprocess(self._predict(repeat_batch(batch, n, b), b * n, generator), b, n)

    def reset(self) -> None:
        self.policy.reset()

    def _batched(self, obs: Any) -> tuple[dict[str, Any], int]:
        """The raw observation with a batch dim on every input (one observation: ``B = 1``)."""
        if not isinstance(obs, Mapping):
            raise DeasError(f"{self.name}: observation is a {type(obs).__name__}, expected a dict of tensors")
        rows = self._check_shapes(obs)
        out = dict(obs)
        for key, feature in self.policy.config.input_features.items():
            value = out.get(key)
            if torch.is_tensor(value) and value.ndim == len(feature.shape):
                out[key] = value.unsqueeze(0)
        if isinstance(out.get(TASK), str):
            out[TASK] = [out[TASK]]
        return out, rows or 1


class RepeatedObservationAdapter(LeRobotAdapter):
    """Any other chunk policy: the raw observation repeated ``N`` times before its preprocessor.

    Repeating the preprocessed batch is wrong for processors whose outputs are not one row per
    observation (Qwen-VL ``pixel_values`` are flattened per patch), so the ``B * N`` rows go through
    the preprocessor, ``predict_action_chunk`` and the postprocessor as ``B * N`` observations.
    """

    @torch.no_grad()
    def sample_chunks(self, obs: Any, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        raw, b = self._batched(obs)
        batch, rows = self._preprocess(repeat_batch(raw, n, b))
        if rows != b * n:
            raise DeasError(f"{self.name}: the preprocessor made {rows} rows of {b} observations x {n}")
        actions = self._predict(batch, rows, generator)
        if not torch.is_tensor(actions) or actions.ndim != 3 or actions.shape[0] != rows:
            shape = tuple(actions.shape) if torch.is_tensor(actions) else type(actions).__name__
            raise DeasError(
                f"{self.name}: predict_action_chunk returned {shape} for {rows} rows, expected ({rows}, H, A)"
            )
        out = torch.as_tensor(self.postprocessor(actions)).float()
        return out.reshape(b, n, *out.shape[1:])


# Policy types the generic path cannot drive, with the reason (make_lerobot_adapter refuses them).
REFUSED = {
    "gaussian_actor": "it predicts one action per step (its predict_action_chunk raises NotImplementedError)",
    "tdmpc": (
        "it plans one step at a time with MPC from observation queues that only select_action fills, and "
        "predict_action_chunk returns (horizon, B, A), time first"
    ),
    "vqbet": (
        "predict_action_chunk reads an n_obs_steps observation history from queues that only select_action "
        "fills, one history per batch row"
    ),
    "multi_task_dit": (
        "predict_action_chunk reads an n_obs_steps observation history from queues that only select_action "
        "fills, one history per batch row"
    ),
}


class ACTAdapter(LeRobotAdapter):
    """ACT with each candidate's latent drawn from the prior ``N(0, I)`` (``use_vae=True``)."""

    def _predict(self, batch: dict[str, Any], rows: int, generator: torch.Generator | None) -> torch.Tensor:
        cfg = self.policy.config
        if not cfg.use_vae:
            return self.policy.predict_action_chunk(batch)
        latent = randn((rows, cfg.latent_dim), generator, self.device, torch.float32)

        def use_prior_latent(
            _module: torch.nn.Module, args: tuple[torch.Tensor, ...]
        ) -> tuple[torch.Tensor, ...]:
            return (latent.to(args[0].dtype),)

        handle = self.policy.model.encoder_latent_input_proj.register_forward_pre_hook(use_prior_latent)
        try:
            return self.policy.predict_action_chunk(batch)
        finally:
            handle.remove()


class DiffusionAdapter(LeRobotAdapter):
    """Diffusion Policy: encoder once, ``N`` independent full-horizon samples in one U-Net batch."""

    def __init__(self, policy: Any, **kwargs: Any) -> None:
        super().__init__(policy, **kwargs)
        cfg = policy.config
        self.n_obs_steps = int(cfg.n_obs_steps)
        self.chunk_size = int(cfg.horizon) - self.n_obs_steps + 1
        self.exact_image_size = cfg.crop_shape is None and cfg.resize_shape is None
        self._history: deque[dict[str, torch.Tensor]] = deque(maxlen=self.n_obs_steps)
        self._just_observed: Any = None

    def _frame(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        cfg = self.policy.config
        frame = {OBS_STATE: batch[OBS_STATE]}
        if cfg.image_features:
            frame[OBS_IMAGES] = torch.stack([batch[k] for k in cfg.image_features], dim=-4)
        if cfg.env_state_feature:
            frame[OBS_ENV_STATE] = batch[OBS_ENV_STATE]
        return frame

    def observe(self, obs: Any) -> None:
        batch, _ = self._preprocess(obs)
        self._history.append(self._frame(batch))
        self._just_observed = obs

    def reset(self) -> None:
        super().reset()
        self._history.clear()
        self._just_observed = None

    def _stacked(self, obs: Any) -> tuple[dict[str, torch.Tensor], int]:
        """The ``(B, n_obs_steps, ...)`` conditioning batch: history plus ``obs`` (first frame repeated)."""
        if self._just_observed is obs and self._history:
            frames = list(self._history)
        else:
            batch, _ = self._preprocess(obs)
            current = self._frame(batch)
            if current[OBS_STATE].ndim == 3:  # the observation already carries its n_obs_steps history
                return current, int(current[OBS_STATE].shape[0])
            frames = list(self._history)[len(self._history) - self.n_obs_steps + 1 :] + [current]
        self._just_observed = None
        b = int(frames[-1][OBS_STATE].shape[0])
        if any(f[OBS_STATE].shape[0] != b for f in frames):
            raise DeasError(
                f"{self.name}: the observation batch size changed from one step to the next; call reset()"
            )
        frames = [frames[0]] * (self.n_obs_steps - len(frames)) + frames
        return {k: torch.stack([f[k] for f in frames], dim=1) for k in frames[-1]}, b

    def _cond(self, obs: Any) -> tuple[torch.Tensor, int]:
        """The ``(B, global_cond_dim)`` conditioning (``_stacked`` gives exactly ``n_obs_steps`` frames)."""
        stacked, b = self._stacked(obs)
        return self.policy.diffusion._prepare_global_conditioning(stacked), b

    def _sample(
        self, obs: Any, n: int, generator: torch.Generator | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        model = self.policy.diffusion
        cond, b = self._cond(obs)
        dtype = next(model.parameters()).dtype
        noise = randn((b * n, self.policy.config.horizon, self.action_dim), generator, self.device, dtype)
        sample = model.conditional_sample(
            b * n, global_cond=cond.repeat_interleave(n, dim=0), generator=generator, noise=noise
        )
        return self._postprocess(sample[:, self.n_obs_steps - 1 :], b, n), cond.float()

    @torch.no_grad()
    def sample_chunks(self, obs: Any, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        return self._sample(obs, n, generator)[0]

    @torch.no_grad()
    def sample_and_embed(
        self, obs: Any, n: int, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self._sample(obs, n, generator)

    @torch.no_grad()
    def embed(self, obs: Any) -> torch.Tensor:
        """The policy's global conditioning (state, image features, environment state over the history)."""
        return self._cond(obs)[0].float()

    def embedding_fingerprint(self) -> dict[str, Any]:
        cfg = self.policy.config
        encoder = getattr(self.policy.diffusion, "rgb_encoder", None)
        dim = cfg.robot_state_feature.shape[0]
        if encoder is not None:
            first = encoder[0] if isinstance(encoder, torch.nn.ModuleList) else encoder
            dim += first.feature_dim * len(cfg.image_features)
        if cfg.env_state_feature:
            dim += cfg.env_state_feature.shape[0]
        return {
            "source": "policy",
            "policy": "diffusion",
            "dim": int(dim) * self.n_obs_steps,
            "features": "global_cond",
            "n_obs_steps": self.n_obs_steps,
            "inputs": sorted(cfg.input_features),
            "weights": weights_digest(encoder) if encoder is not None else "no-image-encoder",
        }


@dataclass
class _Prefix:
    """The VLM's pass over the prefix: last hidden states ``(B, L, D)``, pad mask ``(B, L)``, KV cache, state."""

    out: torch.Tensor
    pad: torch.Tensor
    cache: Any
    state: torch.Tensor | None


class SharedPrefixAdapter(LeRobotAdapter):
    """A policy whose backbone can run once for all ``N`` candidates (``shared_prefix``); the same pass
    gives the embedding, so :meth:`sample_and_embed` costs one backbone call."""

    def __init__(self, policy: Any, shared_prefix: bool = True, **kwargs: Any) -> None:
        super().__init__(policy, **kwargs)
        self.shared_prefix = shared_prefix

    @abstractmethod
    def _sample(
        self, obs: Any, n: int, generator: torch.Generator | None, want_embedding: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(B, N, H, A)`` candidates and, if ``want_embedding``, the ``(B, D)`` embedding."""

    @torch.no_grad()
    def sample_chunks(self, obs: Any, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        return self._sample(obs, n, generator, want_embedding=False)[0]

    @torch.no_grad()
    def sample_and_embed(
        self, obs: Any, n: int, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        chunks, embedding = self._sample(obs, n, generator, want_embedding=True)
        return chunks, embedding


class FlowMatchingVLAAdapter(SharedPrefixAdapter):
    """SmolVLA / pi0 / pi05: the VLM prefix once, its KV cache repeated for ``N`` denoising runs."""

    needs_task = True

    def __init__(self, policy: Any, shared_prefix: bool = True, **kwargs: Any) -> None:
        super().__init__(policy, shared_prefix=shared_prefix, **kwargs)
        if policy.name == "smolvla" and not policy.config.use_cache:
            self.shared_prefix = False  # SmolVLA without a cache recomputes the prefix at every step

    def _required_keys(self) -> list[str]:
        keys = [k for k in super()._required_keys() if k not in self.policy.config.image_features]
        return [*keys, LANG_TOKENS, LANG_MASK]

    def _noise(self, rows: int, generator: torch.Generator | None) -> torch.Tensor:
        cfg = self.policy.config
        return randn((rows, cfg.chunk_size, cfg.max_action_dim), generator, self.device, torch.float32)

    def _predict(self, batch: dict[str, Any], rows: int, generator: torch.Generator | None) -> torch.Tensor:
        return self.policy.predict_action_chunk(batch, noise=self._noise(rows, generator))

    def _preprocess(self, obs: Any) -> tuple[dict[str, Any], int]:
        batch, b = super()._preprocess(obs)
        cameras = list(self.policy.config.image_features)
        if cameras and not any(k in batch for k in cameras):
            raise DeasError(
                f"observation has none of the cameras {cameras} that {self.name} needs (at least one)"
            )
        return batch, b

    def _prefix(self, batch: dict[str, Any]) -> _Prefix:
        """Run the VLM once on the prefix (images, language and, for SmolVLA, the state)."""
        utils = require("lerobot.policies.common.vla_utils", "lerobot", "the LeRobot adapter")
        policy, model = self.policy, self.policy.model
        if policy.name == "smolvla":
            batch = policy._prepare_batch(batch)
            images, img_masks = policy.prepare_images(batch)
            state = policy.prepare_state(batch)
            embs, pad, att = model.embed_prefix(
                images, img_masks, batch[LANG_TOKENS], batch[LANG_MASK], state=state
            )
            (out, _), cache = model.vlm_with_expert.forward(
                attention_mask=utils.make_att_2d_masks(pad, att),
                position_ids=torch.cumsum(pad, dim=1) - 1,
                past_key_values=None,
                inputs_embeds=[embs, None],
                use_cache=True,
            )
            return _Prefix(out, pad, cache, None)
        images, img_masks = policy._preprocess_images(batch)
        state = policy.prepare_state(batch) if policy.name == "pi0" else None  # pi05 tokenises the state
        embs, pad, att = model.embed_prefix(images, img_masks, batch[LANG_TOKENS], batch[LANG_MASK])
        model.paligemma_with_expert.paligemma.model.language_model.config._attn_implementation = "eager"
        (out, _), cache = model.paligemma_with_expert.forward(
            attention_mask=utils.prepare_attention_masks_4d(utils.make_att_2d_masks(pad, att)),
            position_ids=torch.cumsum(pad, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=True,
        )
        return _Prefix(out, pad, cache, state)

    def _denoiser(self, prefix: _Prefix, n: int) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """The velocity field on ``B * N`` rows: the prefix's cache, pad masks and state repeated ``n`` times."""
        model = self.policy.model
        prefix.cache.batch_repeat_interleave(n)
        kwargs: dict[str, Any] = {
            "prefix_pad_masks": prefix.pad.repeat_interleave(n, dim=0),
            "past_key_values": prefix.cache,
        }
        if prefix.state is not None:
            kwargs["state"] = prefix.state.repeat_interleave(n, dim=0)
        return lambda x_t, t: model.denoise_step(x_t=x_t, timestep=t, **kwargs)

    def _num_steps(self) -> int:
        cfg = self.policy.config
        return int(cfg.num_steps if self.policy.name == "smolvla" else cfg.num_inference_steps)

    def _sample(
        self, obs: Any, n: int, generator: torch.Generator | None, want_embedding: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        if not self.shared_prefix:
            chunks = LeRobotAdapter.sample_chunks(self, obs, n, generator)
            return chunks, (self.embed(obs) if want_embedding else None)
        flow = require("lerobot.policies.common.flow_matching", "lerobot", "the LeRobot adapter")
        batch, b = self._preprocess(obs)
        prefix = self._prefix(batch)
        embedding = masked_mean(prefix.out, prefix.pad) if want_embedding else None
        x = flow.euler_integrate(self._denoiser(prefix, n), self._noise(b * n, generator), self._num_steps())
        actions = x[:, :, : self.action_dim]
        if self.policy.name == "smolvla" and self.policy.config.adapt_to_pi_aloha:
            actions = self.policy._pi_aloha_encode_actions(actions)
        return self._postprocess(actions, b, n), embedding

    @torch.no_grad()
    def embed(self, obs: Any) -> torch.Tensor:
        """Mean over valid prefix tokens of the VLM's last hidden states (after its final norm): ``(B, D)``."""
        batch, _ = self._preprocess(obs)
        prefix = self._prefix(batch)
        return masked_mean(prefix.out, prefix.pad)

    def embedding_fingerprint(self) -> dict[str, Any]:
        policy, model = self.policy, self.policy.model
        if policy.name == "smolvla":
            vlm = model.vlm_with_expert
            dim, modules = vlm.config.text_config.hidden_size, (vlm.vlm, model.state_proj)
            layers = vlm.num_vlm_layers
        else:
            lm = model.paligemma_with_expert.paligemma
            dim, modules = lm.config.text_config.hidden_size, (lm,)
            layers = lm.config.text_config.num_hidden_layers
        return {
            "source": "policy",
            "policy": policy.name,
            "dim": int(dim),
            "tokens": "prefix",
            "layer": "last",
            "vlm_layers": int(layers),
            "pooling": "mean",
            "weights": weights_digest(*modules),
        }


def make_lerobot_adapter(policy: Any, **kwargs: Any) -> LeRobotAdapter:
    """The adapter for ``policy.name``: diffusion, act, smolvla / pi0 / pi05, groot, a refusal
    (:data:`REFUSED`), or repetition of the raw observation."""
    name = getattr(policy, "name", None)
    if name == "diffusion":
        return DiffusionAdapter(policy, **kwargs)
    if name == "act":
        return ACTAdapter(policy, **kwargs)
    if name in ("smolvla", "pi0", "pi05"):
        return FlowMatchingVLAAdapter(policy, **kwargs)
    if name == "groot":
        from deas_vla.adapters.lerobot_groot import GrootAdapter

        return GrootAdapter(policy, **kwargs)
    if name in REFUSED:
        raise DeasError(f"LeRobot policy type {name!r} cannot be value-guided: {REFUSED[name]}")
    return RepeatedObservationAdapter(policy, **kwargs)
