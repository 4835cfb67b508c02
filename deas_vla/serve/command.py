"""``deas-vla serve``: the command (config + run); the servers are in the sibling modules.

    deas-vla serve --protocol lerobot --policy guided/ --port 8080
    python -m lerobot.async_inference.robot_client --server_address=127.0.0.1:8080 \\
        --policy_type=deas --pretrained_name_or_path=guided/ --robot.type=so100_follower ...

    deas-vla serve --protocol gr00t --policy 127.0.0.1:5555 --critic runs/critic --n 10 --port 5556

Both bind 127.0.0.1 unless ``--host`` says otherwise, and stop cleanly on SIGTERM or Ctrl-C.
"""

from __future__ import annotations

import ipaddress
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deas_vla.config import Command, option
from deas_vla.errors import DeasError


@dataclass
class ServeConfig:
    """Every knob of ``deas-vla serve``."""

    protocol: str = option("", help="which robots connect", choices=("lerobot", "gr00t"), required=True)
    policy: str | None = option(
        None,
        help="lerobot: the guided folder to load and serve (default: whatever each client names); gr00t: a GR00T "
        "server's host:port, a GR00T checkpoint folder (needs Isaac-GR00T) or module:factory",
    )
    critic: str | None = option(None, help="gr00t: critic folder written by `deas-vla train-critic`")
    host: str = option("127.0.0.1", help="address to listen on (0.0.0.0 exposes the server to the network)")
    port: int | None = option(
        None, help="port to listen on (default: 8080 lerobot, 5555 gr00t; 0: any free one)"
    )
    n: int | None = option(
        None, help="candidate chunks per observation (default: the guided folder's; gr00t: 10)"
    )
    selection: str | None = option(
        None, help="how to pick among the candidates (default: greedy)", choices=("greedy", "softmax")
    )
    temperature: float | None = option(None, help="softmax temperature (> 0)")
    seed: int | None = option(None, help="seed of the sampler's generator (requests may bring their own)")
    execute_steps: int | None = option(
        None, help="gr00t: steps of the chosen chunk in each answer (default: min(H, the policy's own))"
    )
    action_keys: tuple[str, ...] = option(
        (), help="gr00t: action parts in the critic's order (default: its record)"
    )
    state_keys: tuple[str, ...] = option(
        (), help="gr00t: state parts in the critic's order (default: its record)"
    )
    token: str | None = option(None, help="gr00t: shared API token every request must carry (api_token)")
    upstream_token: str | None = option(None, help="gr00t: API token for the upstream GR00T server")
    upstream_timeout: float = option(15.0, help="gr00t: seconds to wait for the upstream GR00T server")
    embodiment_tag: str | None = option(None, help="gr00t: embodiment tag of a GR00T checkpoint folder")
    data_config: str | None = option(None, help="gr00t: N1.5 data config name of a GR00T checkpoint folder")
    device: str = option("cpu", help="device the policy and critic run on")
    fps: int = option(30, help="lerobot: the robot's control rate (LeRobot PolicyServerConfig.fps)")
    inference_latency: float | None = option(None, help="lerobot: target seconds per answer (default: 1/fps)")
    obs_queue_timeout: float = option(2.0, help="lerobot: seconds GetActions waits for an observation")
    max_request_mb: float = option(64.0, help="largest request accepted, in MiB")
    max_array_mb: float = option(32.0, help="gr00t: largest array in a request, in MiB")
    max_rows: int = option(64, help="gr00t: most observation rows (batch) in one request")
    max_n: int = option(64, help="gr00t: most candidates a request may ask for")


def _check(cfg: ServeConfig) -> None:
    if cfg.port is not None and not 0 <= cfg.port <= 65535:
        raise DeasError(f"--port {cfg.port} is not a port (0..65535)")
    if cfg.n is not None and not 1 <= cfg.n <= cfg.max_n:
        raise DeasError(f"--n {cfg.n}: expected an integer in [1, --max-n {cfg.max_n}]")
    if cfg.temperature is not None and cfg.temperature <= 0:
        raise DeasError(f"--temperature {cfg.temperature}: must be > 0")
    if cfg.max_request_mb <= 0 or cfg.max_array_mb <= 0 or cfg.max_rows < 1 or cfg.upstream_timeout <= 0:
        raise DeasError("--max-request-mb, --max-array-mb, --max-rows and --upstream-timeout must be > 0")
    if cfg.protocol == "lerobot":
        given = [f"--{k.replace('_', '-')}" for k in ("critic", "token", "execute_steps") if getattr(cfg, k)]
        if given:
            raise DeasError(
                f"{given} are for --protocol gr00t (a guided folder holds its critic; LeRobot's protocol has no token)"
            )
    elif not cfg.policy or not cfg.critic:
        raise DeasError(
            "--protocol gr00t needs --policy (server address, checkpoint or module:factory) and --critic"
        )


def _warn_exposed(cfg: ServeConfig) -> None:
    try:
        loopback = ipaddress.ip_address(cfg.host).is_loopback
    except ValueError:
        loopback = cfg.host == "localhost"
    if not loopback:
        print(
            f"warning: listening on {cfg.host}, reachable from other machines"
            + ("" if cfg.token else " with no --token"),
            file=sys.stderr,
        )


def _log(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def serve_gr00t(cfg: ServeConfig, stop: threading.Event) -> int:
    from deas_vla.serve.gr00t import bind
    from deas_vla.serve.wire import Limits

    limits = Limits(
        max_request_bytes=int(cfg.max_request_mb * 2**20),
        max_array_bytes=int(cfg.max_array_mb * 2**20),
        max_rows=cfg.max_rows,
        max_n=cfg.max_n,
    )
    ctx, sock, port = bind(
        cfg.host, 5555 if cfg.port is None else cfg.port, limits
    )  # a taken port fails first
    try:
        requests = _serve_gr00t(cfg, stop, limits, sock, port)
    finally:
        sock.close()
        ctx.term()  # returns once the listening socket is gone
    print(f"stopped after {requests} request(s)", flush=True)
    return 0


def _serve_gr00t(cfg: ServeConfig, stop: threading.Event, limits: Any, sock: Any, port: int) -> int:
    """Load, serve on ``sock`` until ``stop``; returns the number of requests answered."""
    from deas_vla.critic import Critic
    from deas_vla.sampler import ValueGuidedSampler
    from deas_vla.serve.gr00t import Gr00tService, connect_upstream, is_address, load_policy, serve_forever

    critic_dir = Path(cfg.critic).expanduser()
    if not critic_dir.is_dir():
        raise DeasError(f"{critic_dir}: --critic is not a folder (written by `deas-vla train-critic`)")
    critic = Critic.from_pretrained(critic_dir, device=cfg.device)
    upstream = None
    if is_address(cfg.policy):
        policy = upstream = connect_upstream(cfg.policy, cfg.upstream_timeout, cfg.upstream_token, limits)
    else:
        policy = load_policy(cfg.policy, cfg.embodiment_tag, cfg.data_config, cfg.device)
    keys = {k: list(v) for k, v in (("action_keys", cfg.action_keys), ("state_keys", cfg.state_keys)) if v}
    try:
        sampler = ValueGuidedSampler(
            policy,
            critic,
            n=cfg.n or 10,
            selection=cfg.selection or "greedy",
            temperature=1.0 if cfg.temperature is None else cfg.temperature,
            execute_steps=cfg.execute_steps,
            generator=cfg.seed,
            **keys,
        )
    except DeasError as exc:
        raise DeasError(f"{critic_dir / 'config.json'}: does not fit --policy {cfg.policy}: {exc}") from exc
    service = Gr00tService(sampler, token=cfg.token, limits=limits, log=_log)
    _warn_exposed(cfg)
    print(
        f"serving GR00T {service.api} ({sampler.adapter.name}, best of n = {sampler.n}) on tcp://{cfg.host}:{port}",
        flush=True,
    )
    try:
        serve_forever(service, sock, stop)
    finally:
        if upstream is not None:
            upstream.close()
    return service.requests


def run(cfg: ServeConfig) -> int:
    _check(cfg)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    if cfg.protocol == "gr00t":
        return serve_gr00t(cfg, stop)
    from deas_vla.serve.lerobot import serve_lerobot

    overrides = {
        k: getattr(cfg, k) for k in ("n", "selection", "temperature", "seed") if getattr(cfg, k) is not None
    }
    _warn_exposed(cfg)
    code = serve_lerobot(
        cfg.host,
        8080 if cfg.port is None else cfg.port,
        stop,
        cfg.policy,
        overrides,
        cfg.device,
        cfg.fps,
        cfg.inference_latency,
        cfg.obs_queue_timeout,
        int(cfg.max_request_mb * 2**20),
        on_ready=lambda line: print(line, flush=True),
    )
    print("stopped", flush=True)
    return code


COMMANDS = [
    Command(
        "serve",
        ServeConfig,
        run,
        help="serve the guided policy over LeRobot async inference (gRPC) or GR00T's policy server (ZeroMQ)",
        description=__doc__,
    )
]
