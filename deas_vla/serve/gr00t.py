"""A server speaking Isaac-GR00T's policy-server protocol that answers with the best-of-N chunk.

Protocol (read from Isaac-GR00T: N1.5 ``gr00t/eval/service.py`` + ``gr00t/eval/robot.py``, N1.6 /
N1.7 ``gr00t/policy/server_client.py``): one ZeroMQ request/reply socket; each request is
``{"endpoint": name, "data": ..., "api_token": ...}`` (endpoint default ``"get_action"``) in one of
the wire formats of :mod:`deas_vla.serve.wire`; an answer ``{"error": text}`` is an error (the
clients raise ``RuntimeError("Server error: ...")``), a wrong token gets ``"Unauthorized: Invalid API
token"``. Endpoints:

* ``ping`` -> ``{"status": "ok", "message": "Server is running"}``;
* ``get_modality_config`` -> the policy's modality configs;
* ``get_action``, told apart by ``data``:

  - N1.5 ``ExternalRobotInferenceClient`` / ``RobotInferenceClient``: ``data`` is the observation
    (flat ``video.<k>`` / ``state.<k>`` / ``annotation.<...>``), the answer ``{"action.<k>": (B?, T, d)}``;
  - later N1.5 clients (``call_endpoint_with_args``): ``data = {"observations": obs, "config": cfg}``
    (video may come JPEG-encoded frame by frame, ``encode_video=True``), the same answer;
  - N1.6 / N1.7 ``PolicyClient``: ``data = {"observation": obs, "options": opts}``, the answer the
    list ``[action, info]``;
* ``reset`` -> ``{}``; ``kill`` is refused (stop the server with SIGTERM or Ctrl-C).

Per-request options ride where the protocol has a slot (N1.6 ``options``, later N1.5 ``config``):
``n``, ``selection``, ``temperature``, ``seed`` (a seed makes that answer reproducible whatever
other clients send) and, for N1.5, ``return_info`` (adds an ``"info"`` entry to the action dict).
N1.6 answers always carry ``info["deas"]``: the chosen index, every candidate's score and the score
spread (max - min) per row, ``n``, ``selection``, ``temperature``.

The policy is an in-process GR00T-style object (``--policy module:factory`` or a GR00T checkpoint
folder with Isaac-GR00T installed) or a GR00T server (``--policy host:port``): then the ``N``
candidates of every row come from one batched ``get_action`` request to it, and an upstream that
does not answer within ``--upstream-timeout`` is one error, never a hang. Requests are served one
at a time in arrival order (GR00T's sampling draws from torch's global RNG).
"""

from __future__ import annotations

import copy
import hmac
import importlib
import math
import re
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from deas_vla.errors import DeasError
from deas_vla.serve.wire import ZIP_MAGIC, Limits, ModalityConfig, WireError, decode, encode

API_FORMAT = {"N1.5": "msgpack", "N1.6+": "msgpack-numpy"}
UNAUTHORIZED = "Unauthorized: Invalid API token"
_ADDRESS = re.compile(r"^(?:tcp://)?(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-]+):(\d{1,5})$")


# ---- observations -----------------------------------------------------------------------------------
def _decode_jpeg_frames(frames: list, key: str, limits: Limits) -> np.ndarray:
    try:
        import cv2
    except ImportError as exc:
        raise DeasError(
            f"observation {key!r} holds JPEG frames (encode_video=True) but opencv is not installed here; "
            "create the client with encode_video=False"
        ) from exc
    if len(frames) > limits.max_rows:
        raise WireError(f"observation {key!r}: {len(frames)} JPEG frames, more than {limits.max_rows}")
    out = []
    for frame in frames:
        image = (
            cv2.imdecode(np.frombuffer(frame, np.uint8), cv2.IMREAD_COLOR)
            if isinstance(frame, bytes)
            else frame
        )
        if image is None:
            raise WireError(f"observation {key!r}: a frame that is not a JPEG image")
        out.append(np.asarray(image))
    return np.stack(out)


def check_observation(obs: Any, limits: Limits, where: str = "observation") -> dict:
    """``obs`` with its arrays checked: numeric or string dtypes, finite floats, at most ``max_rows``
    rows; JPEG frame lists (N1.5 ``encode_video=True``) decoded. Nested dicts (N1.6) are walked."""
    if not isinstance(obs, Mapping):
        raise WireError(f"{where} is a {type(obs).__name__}, expected a dict of arrays")
    out: dict[str, Any] = {}
    for key, value in obs.items():
        what = f"{where}[{key!r}]"
        if isinstance(value, Mapping):
            out[key] = check_observation(value, limits, what)
            continue
        if (
            "video" in str(key)
            and isinstance(value, list)
            and value
            and all(isinstance(v, bytes) for v in value)
        ):
            value = _decode_jpeg_frames(value, str(key), limits)
        if isinstance(value, np.ndarray):
            if value.dtype.kind == "O" and not all(isinstance(v, str) for v in value.flat):
                raise WireError(f"{what} is an object array holding non-strings")
            if value.dtype.kind == "f" and not np.isfinite(value).all():
                raise WireError(f"{what} holds NaN or inf")
            if value.ndim > limits.max_ndim:
                raise WireError(f"{what} has {value.ndim} dims, more than {limits.max_ndim}")
            if value.ndim >= 3 and value.shape[0] > limits.max_rows:
                raise WireError(f"{what} has {value.shape[0]} rows, more than the limit of {limits.max_rows}")
        elif isinstance(value, float) and not math.isfinite(value):
            raise WireError(f"{what} is {value}")
        out[key] = value
    return out


# ---- options ----------------------------------------------------------------------------------------
@dataclass
class Options:
    n: int | None = None
    selection: str | None = None
    temperature: float | None = None
    seed: int | None = None
    return_info: bool = False


def parse_options(raw: Any, limits: Limits, where: str) -> Options:
    """The sampling options of one request (unknown keys are left to the policy)."""
    if raw is None:
        return Options()
    if not isinstance(raw, Mapping):
        raise WireError(f"{where} is a {type(raw).__name__}, expected a dict")
    opts = Options(return_info=bool(raw.get("return_info", False)))
    if raw.get("n") is not None:
        n = raw["n"]
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= int(n) <= limits.max_n:
            raise WireError(f"{where}['n'] is {n!r}, expected an integer in [1, {limits.max_n}]")
        opts.n = int(n)
    if raw.get("selection") is not None:
        from deas_vla.sampler import SELECTIONS

        if raw["selection"] not in SELECTIONS:
            raise WireError(
                f"{where}['selection'] is {raw['selection']!r}, expected one of {list(SELECTIONS)}"
            )
        opts.selection = str(raw["selection"])
    if raw.get("temperature") is not None:
        t = raw["temperature"]
        if isinstance(t, bool) or not isinstance(t, (int, float, np.number)) or not (0 < float(t) < math.inf):
            raise WireError(f"{where}['temperature'] is {t!r}, expected a finite number > 0")
        opts.temperature = float(t)
    if raw.get("seed") is not None:
        s = raw["seed"]
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or not 0 <= int(s) < 2**63:
            raise WireError(f"{where}['seed'] is {s!r}, expected an integer in [0, 2**63)")
        opts.seed = int(s)
    return opts


# ---- the service ------------------------------------------------------------------------------------
class Gr00tService:
    """Answers GR00T requests (bytes in, bytes out) with ``sampler``'s best-of-N chunk.

    Args:
        sampler: a :class:`~deas_vla.sampler.ValueGuidedSampler` around a GR00T-style policy.
        token: the shared API token every request must carry (``None``: none required).
        limits: request limits.
        log: where one line per decision goes (``None``: nowhere).
    """

    def __init__(
        self, sampler: Any, token: str | None = None, limits: Limits = Limits(), log: Callable | None = None
    ) -> None:
        self.sampler, self.token, self.limits, self.log = sampler, token, limits, log
        self.api: str = sampler.adapter.api
        self.policy = sampler.adapter.policy
        self.requests = 0

    def handle(self, raw: bytes) -> bytes:
        """One request's bytes -> the reply's bytes (errors become ``{"error": ...}`` replies)."""
        self.requests += 1
        fmt = "torch" if raw[:4] == ZIP_MAGIC else API_FORMAT[self.api]
        try:
            request, got = decode(raw, self.limits)
            fmt = got or fmt
            result = self._dispatch(request)
        except DeasError as exc:
            result = {"error": str(exc)}
        except Exception as exc:  # the policy's own assertion or error: answered, the server keeps serving
            result = {"error": f"{type(exc).__name__}: {exc}"}
        try:
            return encode(result, fmt)
        except Exception as exc:
            return encode({"error": f"the answer could not be serialised ({type(exc).__name__}: {exc})"}, fmt)

    def _dispatch(self, request: Any) -> Any:
        if not isinstance(request, Mapping):
            raise WireError(f"request is a {type(request).__name__}, expected a dict with an 'endpoint'")
        if self.token is not None:
            given = request.get("api_token")
            if not isinstance(given, str) or not hmac.compare_digest(given.encode(), self.token.encode()):
                return {"error": UNAUTHORIZED}
        endpoint = request.get("endpoint", "get_action")
        if endpoint == "ping":
            return {"status": "ok", "message": "Server is running"}
        if endpoint == "get_modality_config":
            getter = getattr(self.policy, "get_modality_config", None)
            return getter() if callable(getter) else {}
        if endpoint == "reset":
            self.sampler.reset()
            return {}
        if endpoint == "kill":
            raise WireError("the kill endpoint is disabled on this server; stop it with SIGTERM (Ctrl-C)")
        if endpoint != "get_action":
            raise WireError(
                f"Unknown endpoint: {endpoint!r} (this server has ping, get_modality_config, get_action, reset)"
            )
        return self._get_action(request.get("data"))

    def _get_action(self, data: Any) -> Any:
        if not isinstance(data, Mapping):
            raise WireError(f"get_action data is a {type(data).__name__}, expected a dict")
        if isinstance(data.get("observation"), Mapping):
            form, obs, raw_opts, where = "N1.6", data["observation"], data.get("options"), "options"
        elif isinstance(data.get("observations"), Mapping):
            form, obs, raw_opts, where = "N1.5-args", data["observations"], data.get("config"), "config"
        else:
            form, obs, raw_opts, where = "N1.5", data, None, "options"
        opts = parse_options(raw_opts, self.limits, where)
        obs = check_observation(obs, self.limits)
        sampler = self._sampler(opts)
        start = time.perf_counter()
        action = sampler.get_action(obs)
        result = sampler.last_result
        scores = result.scores.double()
        info = {
            "index": result.index.tolist(),
            "scores": scores.tolist(),
            "score_spread": (scores.amax(1) - scores.amin(1)).tolist(),
            "n": sampler.n,
            "selection": sampler.selection,
            "temperature": sampler.temperature,
        }
        if self.log is not None:
            self.log(
                f"get_action ({form}): rows {len(info['index'])}, n {sampler.n}, chosen {info['index']}, "
                f"spread {[round(s, 4) for s in info['score_spread']]}, {1e3 * (time.perf_counter() - start):.1f} ms"
            )
        action = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in action.items()}
        if form == "N1.6":
            return [action, {"deas": info}]
        if opts.return_info:
            action["info"] = {"deas": info}
        return action

    def _sampler(self, opts: Options) -> Any:
        if opts.n is None and opts.selection is None and opts.temperature is None and opts.seed is None:
            return self.sampler
        sampler = copy.copy(self.sampler)
        sampler.n = opts.n or sampler.n
        sampler.selection = opts.selection or sampler.selection
        sampler.temperature = opts.temperature if opts.temperature is not None else sampler.temperature
        if opts.seed is not None:
            sampler.generator = torch.Generator().manual_seed(opts.seed)
        return sampler


# ---- the socket loop --------------------------------------------------------------------------------
def _zmq():
    from deas_vla.errors import require

    return require("zmq", "serve", "deas-vla serve --protocol gr00t")


def bind(host: str, port: int, limits: Limits) -> tuple[Any, Any, int]:
    """A ROUTER socket (what a REP socket is, with the envelope in view) listening on ``host:port``
    (``port`` 0: any free one); returns ``(context, socket, port)``."""
    zmq = _zmq()
    ctx = zmq.Context()
    sock = ctx.socket(zmq.ROUTER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.MAXMSGSIZE, limits.max_request_bytes)
    address = f"tcp://{host}:{port}" if port else f"tcp://{host}:*"
    try:
        sock.bind(address)
    except zmq.ZMQError as exc:
        sock.close()
        ctx.term()
        hint = f" (another server is on port {port}?)" if exc.errno == zmq.EADDRINUSE else ""
        raise DeasError(f"cannot listen on tcp://{host}:{port}: {exc.strerror}{hint}") from exc
    bound = int(sock.getsockopt_string(zmq.LAST_ENDPOINT).rsplit(":", 1)[1])
    return ctx, sock, bound


def serve_forever(service: Gr00tService, sock: Any, stop: threading.Event, poll_ms: int = 100) -> None:
    """Answer requests until ``stop`` is set (checked every ``poll_ms``). A request's envelope is
    ``[peer, b"", payload]`` (a REQ client); anything else is dropped. A peer that went away before
    its answer is simply not answered (ROUTER drops messages to unknown peers)."""
    zmq = _zmq()
    poller = zmq.Poller()
    poller.register(sock, zmq.POLLIN)
    while not stop.is_set():
        if not poller.poll(poll_ms):
            continue
        frames = sock.recv_multipart()
        if len(frames) < 3 or frames[1] != b"":
            continue
        reply = (
            service.handle(frames[2])
            if len(frames) == 3
            else encode({"error": "a request is one message frame"}, API_FORMAT[service.api])
        )
        sock.send_multipart([frames[0], b"", reply])


# ---- upstream GR00T servers -------------------------------------------------------------------------
class _Upstream:
    """One REQ socket to a GR00T server, as GR00T's own clients open it, with send/receive timeouts."""

    def __init__(self, address: str, timeout_s: float, token: str | None, limits: Limits) -> None:
        self.address, self.timeout_s, self.token, self.limits = address, timeout_s, token, limits
        self.fmt = "msgpack"
        self._ctx = _zmq().Context()
        self._connect()

    def _connect(self) -> None:
        zmq = _zmq()
        self._sock = self._ctx.socket(zmq.REQ)
        for opt in (zmq.RCVTIMEO, zmq.SNDTIMEO):
            self._sock.setsockopt(opt, int(self.timeout_s * 1000))
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.connect(self.address)

    def call(self, endpoint: str, data: Any = None) -> tuple[Any, str | None]:
        zmq = _zmq()
        request: dict[str, Any] = {"endpoint": endpoint}
        if data is not None:
            request["data"] = data
        if self.token:
            request["api_token"] = self.token
        try:
            self._sock.send(encode(request, self.fmt))
            raw = self._sock.recv()
        except zmq.Again as exc:
            self._sock.close()
            self._connect()  # a REQ socket that missed its answer cannot send again
            raise DeasError(
                f"the GR00T server at {self.address} did not answer {endpoint!r} within {self.timeout_s:g} s "
                "(--upstream-timeout)"
            ) from exc
        if raw == b"ERROR":
            raise DeasError(f"the GR00T server at {self.address} answered {endpoint!r} with ERROR")
        reply_limits = Limits(self.limits.max_request_bytes * 4, self.limits.max_array_bytes * 4, 8)
        value, fmt = decode(raw, reply_limits)
        if isinstance(value, Mapping) and "error" in value:
            raise DeasError(f"the GR00T server at {self.address} answered {endpoint!r}: {value['error']}")
        return value, fmt

    modality: dict[str, ModalityConfig] | None = None

    def get_modality_config(self) -> dict[str, ModalityConfig]:
        """The upstream's modality configs (asked once, when connecting)."""
        if self.modality is None:
            value, _ = self.call("get_modality_config")
            if not isinstance(value, Mapping):
                raise DeasError(
                    f"the GR00T server at {self.address} answered get_modality_config with {value!r:.100}"
                )
            self.modality = dict(value)
        return dict(self.modality)

    def close(self) -> None:
        self._sock.close()
        self._ctx.term()


class UpstreamN15(_Upstream):
    """An N1.5 GR00T server: ``get_action(observations) -> {"action.<k>": ...}`` (plain, or the
    later ``{"observations", "config"}`` form, picked by the server's own complaint)."""

    args_form = False

    def get_action(self, observations: dict[str, Any]) -> dict[str, Any]:
        if self.args_form:
            return self.call("get_action", {"observations": observations, "config": None})[0]
        try:
            return self.call("get_action", observations)[0]
        except DeasError as exc:
            if "Missing required argument: observations" not in str(exc):
                raise
            self.args_form = True
            return self.call("get_action", {"observations": observations, "config": None})[0]


class UpstreamN16(_Upstream):
    """An N1.6 / N1.7 GR00T ``PolicyServer``: ``get_action(observation, options) -> (action, info)``."""

    def get_action(self, observation: dict[str, Any], options: dict[str, Any] | None = None) -> tuple:
        value, _ = self.call("get_action", {"observation": observation, "options": options})
        if not isinstance(value, (list, tuple)) or len(value) != 2:
            raise DeasError(
                f"the GR00T server at {self.address} answered get_action with {type(value).__name__}, expected [action, info]"
            )
        return tuple(value)

    def reset(self, options: dict[str, Any] | None = None) -> Any:
        return self.call("reset", {"options": options})[0]


def connect_upstream(address: str, timeout_s: float, token: str | None, limits: Limits) -> _Upstream:
    """A client for the GR00T server at ``address``, its API read from how it sends its modality config."""
    match = _ADDRESS.match(address)
    if not match:
        raise DeasError(f"--policy {address!r} is not a host:port address")
    url = f"tcp://{match.group(1)}:{match.group(2)}"
    probe = _Upstream(url, timeout_s, token, limits)
    try:
        config, fmt = probe.call("get_modality_config")
    finally:
        probe.close()
    values = list(config.values()) if isinstance(config, Mapping) else []
    if not values or not all(isinstance(v, ModalityConfig) for v in values):
        raise DeasError(f"the GR00T server at {url} answered get_modality_config with {config!r:.200}")
    cls = UpstreamN16 if fmt == "msgpack-numpy" else UpstreamN15
    client = cls(url, timeout_s, token, limits)
    client.fmt = "msgpack-numpy" if cls is UpstreamN16 else "msgpack"
    client.modality = dict(config)
    return client


# ---- where the policy comes from --------------------------------------------------------------------
def is_address(spec: str) -> bool:
    return bool(_ADDRESS.match(spec)) and not Path(spec).exists()


def load_policy(spec: str, embodiment_tag: str | None, data_config: str | None, device: str) -> Any:
    """``module:factory`` (called with no arguments) or a GR00T checkpoint folder (needs Isaac-GR00T)."""
    path = Path(spec).expanduser()
    if path.is_dir():
        return _load_checkpoint(path, embodiment_tag, data_config, device)
    module, sep, name = spec.partition(":")
    if not sep or not module or not name or "/" in module:
        raise DeasError(f"--policy {spec!r} is neither a folder, a host:port address nor module:factory")
    sys.path.insert(0, str(Path.cwd()))
    try:
        factory = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise DeasError(f"--policy {spec!r}: cannot import {name} from {module} ({exc})") from exc
    finally:
        sys.path.pop(0)
    return factory()


def _load_checkpoint(path: Path, embodiment_tag: str | None, data_config: str | None, device: str) -> Any:
    if not embodiment_tag:
        raise DeasError(f"--policy {path} is a GR00T checkpoint: --embodiment-tag is needed to load it")
    try:
        from gr00t.data.embodiment_tags import EmbodimentTag
        from gr00t.policy.gr00t_policy import Gr00tPolicy  # N1.6 / N1.7
    except ImportError:
        pass
    else:
        return Gr00tPolicy(embodiment_tag=EmbodimentTag(embodiment_tag), model_path=str(path), device=device)
    try:
        from gr00t.experiment.data_config import DATA_CONFIG_MAP
        from gr00t.model.policy import Gr00tPolicy as N15Policy
    except ImportError as exc:
        raise DeasError(
            f"--policy {path} is a GR00T checkpoint, but Isaac-GR00T is not installed here ({exc}); install it, "
            "or run GR00T's own server and pass its host:port as --policy"
        ) from exc
    if data_config not in DATA_CONFIG_MAP:
        raise DeasError(
            f"--data-config {data_config!r}: an N1.5 checkpoint needs one of {sorted(DATA_CONFIG_MAP)}"
        )
    cfg = DATA_CONFIG_MAP[data_config]
    return N15Policy(
        model_path=str(path),
        embodiment_tag=embodiment_tag,
        modality_config=cfg.modality_config(),
        modality_transform=cfg.transform(),
        device=device,
    )
