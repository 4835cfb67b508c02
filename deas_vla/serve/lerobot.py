"""LeRobot's async-inference ``PolicyServer`` (gRPC) serving the guided policy type ``deas``.

Read from lerobot 0.6.1 (``lerobot/async_inference/``): ``robot_client.py`` calls ``Ready``, then
``SendPolicyInstructions`` (a pickled ``RemotePolicyConfig``: policy type, checkpoint path, the
robot's ``lerobot_features``, actions per chunk, device, rename map), then streams pickled
``TimedObservation`` s (``SendObservations``, in 2 MB chunks) and polls ``GetActions``, which answers
a pickled ``list[TimedAction]``. ``policy_server.py`` refuses a type missing from the hard-coded
``constants.SUPPORTED_POLICIES`` and never calls ``register_third_party_plugins()``; it
``pickle.loads`` every request as it comes.

Here the server is LeRobot's own ``PolicyServer`` class, subclassed only where requests are read:

* ``deas`` is appended to that same ``SUPPORTED_POLICIES`` list object after importing the
  ``lerobot_policy_deas`` plugin, so ``get_policy_class("deas")`` and the rest of LeRobot's path
  work as for its own types; ``robot_client --policy_type=deas`` runs unchanged;
* request bytes are loaded with :func:`safe_loads`, an unpickler that builds only the classes the
  protocol carries (LeRobot's ``RemotePolicyConfig``, ``TimedObservation``, ``PolicyFeature``,
  numpy arrays and scalars, tensors) and refuses every other global, so a request cannot run code;
* ``--policy guided/`` loads the guided folder at start (a critic that does not fit its base policy
  is one error before anything listens) and pins the server to it: a client naming another
  checkpoint is refused;
* the gRPC server binds one address without ``SO_REUSEPORT`` (gRPC's default would let a second
  server share the port silently) and caps a message at ``--max-request-mb``.

Each guided decision is logged with the chosen candidate and the score spread (LeRobot's answer has
no field for them).
"""

from __future__ import annotations

import io
import logging
import pickle  # nosec: only through the restricted Unpickler below
import threading
from pathlib import Path
from typing import Any

from deas_vla.errors import DeasError

logger = logging.getLogger("deas_vla.serve.lerobot")

_NUMPY = {
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
}
_LEROBOT = {
    ("lerobot.async_inference.helpers", "RemotePolicyConfig"),
    ("lerobot.async_inference.helpers", "TimedObservation"),
    ("lerobot.configs.types", "PolicyFeature"),
    ("lerobot.configs.types", "FeatureType"),
    ("lerobot.configs.types", "NormalizationMode"),
}
_TORCH = {
    ("torch._utils", "_rebuild_tensor_v2"),
    ("torch._tensor", "_rebuild_from_type_v2"),
    ("torch", "Tensor"),
    ("torch", "Size"),
}
_BUILTINS = {
    ("builtins", "complex"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("collections", "OrderedDict"),
}


def _storage_from_bytes(data: bytes) -> Any:
    """``torch.storage._load_from_bytes`` (which is ``torch.load(weights_only=False)``), weights-only."""
    import torch

    return torch.load(io.BytesIO(data), weights_only=True)


class _Unpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _NUMPY | _LEROBOT | _TORCH | _BUILTINS or (
            module in ("numpy.dtypes", "numpy") and name.endswith("DType")
        ):
            return super().find_class(module, name)
        if (module, name) == ("torch.storage", "_load_from_bytes"):
            return _storage_from_bytes
        if module == "torch":
            import torch

            value = getattr(torch, name, None)
            if isinstance(value, torch.dtype):
                return value
        raise pickle.UnpicklingError(f"global {module}.{name} is not allowed in a request")


def safe_loads(data: bytes, expect: type, what: str) -> Any:
    """Unpickle ``data`` building only the protocol's own classes; it must be an ``expect``."""
    try:
        value = _Unpickler(io.BytesIO(data)).load()
    except Exception as exc:  # UnpicklingError, EOFError, ValueError, ... from a malformed request
        raise DeasError(f"{what}: refused ({type(exc).__name__}: {exc})") from exc
    if not isinstance(value, expect):
        raise DeasError(f"{what}: expected a {expect.__name__}, got {type(value).__name__}")
    return value


def admit_deas() -> list[str]:
    """Import the plugin and add ``deas`` to LeRobot's own ``SUPPORTED_POLICIES`` list (in place)."""
    from deas_vla.errors import require

    require("lerobot", "lerobot", "deas-vla serve --protocol lerobot")
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.utils.import_utils import register_third_party_plugins

    # LeRobot's own plugin discovery registers 'deas' (the core never imports the plugin by name)
    if "deas" not in PreTrainedConfig.get_known_choices():
        register_third_party_plugins()
    if "deas" not in PreTrainedConfig.get_known_choices():
        raise DeasError(
            "deas-vla serve --protocol lerobot needs the lerobot_policy_deas plugin: pip install -e "
            "./lerobot_policy_deas (from the deas-vla repository; `make setup` installs it)"
        )
    from lerobot.async_inference import constants

    if "deas" not in constants.SUPPORTED_POLICIES:
        constants.SUPPORTED_POLICIES.append("deas")
    return constants.SUPPORTED_POLICIES


def load_guided(folder: str, overrides: dict[str, Any], device: str) -> Any:
    """The guided policy of ``folder`` (``DeasPolicy``) with sampling ``overrides`` applied."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    admit_deas()
    DeasConfig, DeasPolicy = PreTrainedConfig.get_choice_class("deas"), get_policy_class("deas")
    root = Path(folder).expanduser()
    if not (root / "config.json").is_file():
        raise DeasError(
            f"{root / 'config.json'}: not found (--policy is a guided folder from `deas-vla guided`)"
        )
    config = PreTrainedConfig.from_pretrained(root)
    if not isinstance(config, DeasConfig):
        raise DeasError(
            f"{root / 'config.json'}: policy type {config.type!r}; --policy must be a guided folder (type 'deas')"
        )
    for key, value in overrides.items():
        setattr(config, key, value)
    config.device = device
    config.__post_init__()  # re-check the overridden sampling settings
    return DeasPolicy.from_pretrained(root, config=config)


def make_server_class() -> type:
    """LeRobot's ``PolicyServer`` with safe request loading, pinning and decision logging."""
    from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
    from lerobot.async_inference.policy_server import PolicyServer
    from lerobot.policies import get_policy_class, make_pre_post_processors
    from lerobot.transport import services_pb2

    supported = admit_deas()

    class DeasPolicyServer(PolicyServer):
        def __init__(
            self, config: Any, pinned: Any = None, pinned_path: Path | None = None, max_bytes: int = 0
        ):
            super().__init__(config)
            self.pinned, self.pinned_path, self.max_bytes = pinned, pinned_path, max_bytes

        def SendPolicyInstructions(self, request: Any, context: Any) -> Any:  # noqa: N802
            import grpc

            if not self.running:
                return services_pb2.Empty()
            try:
                spec = safe_loads(request.data, RemotePolicyConfig, "SendPolicyInstructions")
                if spec.policy_type not in supported:
                    raise DeasError(f"policy type {spec.policy_type!r} not supported; supported: {supported}")
                policy = self._policy_for(spec)
            except DeasError as exc:
                self.logger.error(str(exc))
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
            self.device, self.policy_type = spec.device, spec.policy_type
            self.lerobot_features, self.actions_per_chunk = spec.lerobot_features, spec.actions_per_chunk
            self.policy = policy.to(self.device)
            override = {"device": self.device}
            self.preprocessor, self.postprocessor = make_pre_post_processors(
                self.policy.config,
                pretrained_path=str(self.pinned_path or spec.pretrained_name_or_path),
                preprocessor_overrides={
                    "device_processor": override,
                    "rename_observations_processor": {"rename_map": spec.rename_map},
                },
                postprocessor_overrides={"device_processor": override},
            )
            self.logger.info(
                f"serving {spec.policy_type} from {self.pinned_path or spec.pretrained_name_or_path}"
            )
            return services_pb2.Empty()

        def _policy_for(self, spec: Any) -> Any:
            if self.pinned is None:
                return get_policy_class(spec.policy_type).from_pretrained(spec.pretrained_name_or_path)
            asked = Path(str(spec.pretrained_name_or_path)).expanduser().resolve()
            if asked != self.pinned_path or spec.policy_type != "deas":
                raise DeasError(
                    f"this server serves only the guided policy {self.pinned_path} (type 'deas'); the client asked "
                    f"for {spec.policy_type!r} at {spec.pretrained_name_or_path}"
                )
            return self.pinned

        def SendObservations(self, request_iterator: Any, context: Any) -> Any:  # noqa: N802
            import grpc

            try:
                obs = safe_loads(self._receive(request_iterator), TimedObservation, "SendObservations")
            except DeasError as exc:
                self.logger.error(str(exc))
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
            self._enqueue_observation(obs)
            return services_pb2.Empty()

        def _receive(self, iterator: Any) -> bytes:
            """LeRobot's chunked transfer (BEGIN / MIDDLE / END), capped at ``max_bytes``."""
            buffer = bytearray()
            for item in iterator:
                if item.transfer_state == services_pb2.TransferState.TRANSFER_BEGIN:
                    buffer.clear()
                buffer.extend(item.data)
                if self.max_bytes and len(buffer) > self.max_bytes:
                    raise DeasError(f"SendObservations: observation over the limit of {self.max_bytes} bytes")
                if item.transfer_state == services_pb2.TransferState.TRANSFER_END:
                    return bytes(buffer)
            raise DeasError("SendObservations: the stream ended before TRANSFER_END")

        def _get_action_chunk(self, observation: dict) -> Any:
            sampler = getattr(self.policy, "sampler", None)
            if sampler is None:
                return super()._get_action_chunk(observation)
            result = sampler.sample(observation)
            scores = result.scores.double()
            self.logger.info(
                f"deas: chose {result.index.tolist()} of n = {sampler.n}, score spread "
                f"{(scores.amax(1) - scores.amin(1)).tolist()}"
            )
            return result.chunk[:, : self.actions_per_chunk, :]

    return DeasPolicyServer


def serve_lerobot(
    host: str,
    port: int,
    stop: threading.Event,
    guided: str | None,
    overrides: dict[str, Any],
    device: str,
    fps: int,
    inference_latency: float | None,
    obs_queue_timeout: float,
    max_request_bytes: int,
    on_ready: Any = print,
) -> int:
    """Run the server until ``stop`` is set; returns 0."""
    from deas_vla.errors import require

    require("grpc", "lerobot", "deas-vla serve --protocol lerobot (grpcio, lerobot[async])")
    from concurrent import futures

    import grpc

    options = [
        ("grpc.so_reuseport", 0),
        ("grpc.max_receive_message_length", max_request_bytes),
        ("grpc.max_send_message_length", max_request_bytes),
    ]
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4), options=options)
    try:  # the port first: a taken one fails before LeRobot and the policy load
        bound = server.add_insecure_port(f"{host}:{port}")
    except RuntimeError as exc:
        bound, error = 0, exc
    else:
        error = None
    if not bound:
        raise DeasError(
            f"cannot listen on {host}:{port}: the port is in use or the address is not this host's "
            f"({error or 'bind failed'})"
        )
    servicer = None
    try:
        server_class = make_server_class()
        from lerobot.async_inference.configs import PolicyServerConfig
        from lerobot.transport import services_pb2_grpc

        pinned = pinned_path = None
        if guided:
            pinned = load_guided(guided, overrides, device)
            pinned_path = Path(guided).expanduser().resolve()
        elif overrides:
            raise DeasError(f"{sorted(overrides)} need --policy (the guided folder to apply them to)")
        config = PolicyServerConfig(
            host=host,
            port=bound,
            fps=fps,
            inference_latency=1 / fps if inference_latency is None else inference_latency,
            obs_queue_timeout=obs_queue_timeout,
        )
        servicer = server_class(config, pinned=pinned, pinned_path=pinned_path, max_bytes=max_request_bytes)
        services_pb2_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
        server.start()
        on_ready(f"serving LeRobot async inference (policy types {supported_line(guided)}) on {host}:{bound}")
        while not stop.wait(0.1):
            pass
    finally:
        if servicer is not None:
            servicer.stop()
        server.stop(grace=0.3).wait(1.0)
    return 0


def supported_line(guided: str | None) -> str:
    from lerobot.async_inference.constants import SUPPORTED_POLICIES

    return f"deas only, {guided}" if guided else ", ".join(SUPPORTED_POLICIES)
