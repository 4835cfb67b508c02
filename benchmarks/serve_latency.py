"""Latency and throughput of ``deas-vla serve --protocol gr00t`` against the same policy unguided.

Three servers, each a real process on loopback, answer the same N1.5 ``get_action`` requests
(msgpack, one unbatched observation per request, as a robot sends them):

* ``plain``: the policy behind a minimal GR00T-style REP server (msgpack in, ``policy.get_action``,
  msgpack out): what Isaac-GR00T's own server does, no critic;
* ``deas n=1``: ``deas-vla serve`` with one candidate (the serving path and one critic score);
* ``deas n=N``: ``deas-vla serve`` with best of ``--n`` (default 10).

For 1 and 4 concurrent clients (each its own REQ socket, ``--requests`` requests after 2 warm-up
ones) it prints p50 / p99 latency per request and requests per second, and the ratios against
``plain``. The policy is the GR00T N1.5 double of the tests (``tests/fixtures/gr00t_double.py``,
tiny, random weights), so the numbers show the server's and the sampler's cost around a cheap
policy; with a real GR00T the policy call dominates. The critic has DEAS's sizes (Q 4 x 512,
V 4 x 256, 101 atoms).

Servers run one at a time with one torch thread each (``OMP_NUM_THREADS=1``).

Run: ``python benchmarks/serve_latency.py [--requests 20] [--n 10]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

POLICY = "tests.fixtures.gr00t_double:make_gr00t_policy"


def plain_server(port_file: str) -> None:
    """GR00T's server loop around the policy (the unguided baseline), in this process."""
    import msgpack
    import zmq

    from deas_vla.serve.gr00t import load_policy
    from tests.fixtures.gr00t_double import msgpack_default, msgpack_hook

    policy = load_policy(POLICY, None, None, "cpu")
    context = zmq.Context()
    sock = context.socket(zmq.REP)
    port = sock.bind_to_random_port("tcp://127.0.0.1")
    Path(port_file).write_text(str(port))
    while True:
        request = msgpack.unpackb(sock.recv(), object_hook=msgpack_hook)
        if request.get("endpoint") == "kill":
            sock.send(msgpack.packb({}))
            break
        try:
            result = policy.get_action(request["data"])
        except Exception as exc:
            result = {"error": str(exc)}
        sock.send(msgpack.packb(result, default=msgpack_default))
    sock.close()
    context.term()


def _start(args: list[str], port_file: Path | None = None) -> tuple[subprocess.Popen, int]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    if port_file is None:
        for line in proc.stdout:
            if line.startswith("serving"):
                return proc, int(line.rsplit(":", 1)[1])
        raise SystemExit(f"server exited: {args}")
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and not (port_file.exists() and port_file.read_text()):
        time.sleep(0.1)
    return proc, int(port_file.read_text())


def _client_run(port: int, requests: int, seed: int, out: list[float]) -> None:
    import msgpack
    import zmq

    from tests.fixtures.gr00t_double import gr00t_obs, msgpack_default, msgpack_hook

    context = zmq.Context()
    sock = context.socket(zmq.REQ)
    sock.setsockopt(zmq.RCVTIMEO, 120_000)
    sock.connect(f"tcp://127.0.0.1:{port}")
    for i in range(requests + 2):
        payload = msgpack.packb(
            {"endpoint": "get_action", "data": gr00t_obs(None, seed=seed + i)}, default=msgpack_default
        )
        start = time.perf_counter()
        sock.send(payload)
        answer = msgpack.unpackb(sock.recv(), object_hook=msgpack_hook)
        if "error" in answer:
            raise SystemExit(f"server error: {answer['error']}")
        if i >= 2:
            out.append(time.perf_counter() - start)
    sock.close()
    context.term()


def measure(port: int, clients: int, requests: int) -> dict[str, float]:
    latencies: list[list[float]] = [[] for _ in range(clients)]
    threads = [
        threading.Thread(target=_client_run, args=(port, requests, 1000 * c, latencies[c]))
        for c in range(clients)
    ]
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    flat = sorted(x for per in latencies for x in per)
    return {
        "p50": 1e3 * statistics.median(flat),
        "p99": 1e3 * flat[min(len(flat) - 1, int(0.99 * len(flat)))],
        "rps": len(flat) / wall,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--requests", type=int, default=20, help="timed requests per client")
    parser.add_argument("--n", type=int, default=10, help="candidates of the guided server")
    parser.add_argument("--plain-server", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.plain_server:
        plain_server(args.plain_server)
        return

    import torch

    from deas_vla import Critic, CriticConfig
    from tests.fixtures.gr00t_double import ACTION_PARTS, STATE_PARTS

    with tempfile.TemporaryDirectory() as tmp:
        torch.manual_seed(0)
        metadata = {
            "action_parts": [[k, d] for k, d in ACTION_PARTS.items()],
            "state_parts": [[k, d] for k, d in STATE_PARTS.items()],
        }
        Critic(
            CriticConfig(embedding_dim=0, state_dim=9, action_dim=12, horizon=8, metadata=metadata)
        ).save_pretrained(Path(tmp) / "critic")
        serve = [sys.executable, "-m", "deas_vla.serve", "--protocol", "gr00t", "--policy", POLICY]
        serve += ["--critic", str(Path(tmp) / "critic"), "--port", "0", "--seed", "0"]
        port_file = Path(tmp) / "plain.port"
        starts = {
            "plain": lambda: _start([sys.executable, __file__, "--plain-server", str(port_file)], port_file),
            "deas n=1": lambda: _start(serve + ["--n", "1"]),
            f"deas n={args.n}": lambda: _start(serve + ["--n", str(args.n)]),
        }
        rows = {}
        for name, start in starts.items():  # one server at a time, so they do not compete for the CPUs
            proc, port = start()
            try:
                for k in (1, 4):
                    rows[(name, k)] = measure(port, k, args.requests)
            finally:
                if name == "plain":
                    _kill_plain(port)
                else:
                    proc.terminate()
                proc.wait(60)
    print(
        f"{'server':<12} {'clients':>7} {'p50 ms':>8} {'p99 ms':>8} {'req/s':>7} {'p50 / plain':>12} {'req/s / plain':>14}"
    )
    for (name, k), r in rows.items():
        base = rows[("plain", k)]
        print(
            f"{name:<12} {k:>7} {r['p50']:>8.1f} {r['p99']:>8.1f} {r['rps']:>7.1f} "
            f"{r['p50'] / base['p50']:>12.2f} {r['rps'] / base['rps']:>14.2f}"
        )
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"torch {torch.__version__}, {os.cpu_count()} CPUs (load average {load:.1f} at the end), "
        f"{args.requests} timed requests per client"
    )


def _kill_plain(port: int) -> None:
    import msgpack
    import zmq

    context = zmq.Context()
    sock = context.socket(zmq.REQ)
    sock.setsockopt(zmq.RCVTIMEO, 10_000)
    sock.connect(f"tcp://127.0.0.1:{port}")
    sock.send(msgpack.packb({"endpoint": "kill"}))
    sock.recv()
    sock.close()
    context.term()


if __name__ == "__main__":
    main()
