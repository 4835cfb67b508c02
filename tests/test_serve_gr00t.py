"""``deas-vla serve --protocol gr00t``: real server processes on loopback, clients written as
Isaac-GR00T's own.

The clients follow Isaac-GR00T's source: N1.5 ``gr00t/eval/service.py`` (``BaseInferenceClient``: a
REQ socket, ``{"endpoint", "data", "api_token"}``; ``TorchSerializer`` = ``torch.save`` in the first
release, ``MsgSerializer`` = msgpack with ``__ndarray_class__`` / ``as_npy`` later,
``call_endpoint_with_args`` sending ``{"observations", "config"}`` in the latest), and N1.6 / N1.7
``gr00t/policy/server_client.py`` (``PolicyClient``: msgpack_numpy, send/receive timeouts,
``get_action`` sends ``{"observation", "options"}`` and returns ``tuple(response)``). Policies are the
GR00T double (``tests.fixtures.gr00t_double``) loaded in the server as ``module:factory``; the
upstream GR00T server is a thread speaking N1.6's ``PolicyServer`` protocol around that double.
Every loop is bounded and every socket has a timeout.
"""

from __future__ import annotations

import io
import os
import pickle
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

zmq = pytest.importorskip("zmq")
msgpack = pytest.importorskip("msgpack")
mnp = pytest.importorskip("msgpack_numpy")
pytest.importorskip("transformers")  # the GR00T double uses transformers' BatchFeature

import torch  # noqa: E402

from deas_vla import Critic, CriticConfig, ValueGuidedSampler  # noqa: E402
from tests.fixtures.gr00t_double import (  # noqa: E402
    ACTION_PARTS,
    STATE_PARTS,
    Gr00tN16Policy,
    gr00t_obs,
    make_gr00t_policy,
    msgpack_default,
    msgpack_hook,
    n16_obs,
)

ROOT = Path(__file__).resolve().parents[1]
A, S, H, N = sum(ACTION_PARTS.values()), sum(STATE_PARTS.values()), 4, 4
PARTS = {
    "action_parts": [[k, d] for k, d in ACTION_PARTS.items()],
    "state_parts": [[k, d] for k, d in STATE_PARTS.items()],
}
TIMEOUT_MS = 30_000


# ---- server processes ----------------------------------------------------------------------------------
class ServerProcess:
    """``deas-vla serve ...`` as a subprocess; ``port`` is read from its "serving ... :PORT" line."""

    def __init__(self, args: list[str], cwd: Path = ROOT) -> None:
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "deas_vla.serve", *args],  # skips building the other commands' parsers
            cwd=cwd,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.out: queue.Queue[str] = queue.Queue()
        self.err: list[str] = []
        threading.Thread(target=self._pump, args=(self.proc.stdout, self.out.put), daemon=True).start()
        threading.Thread(target=self._pump, args=(self.proc.stderr, self.err.append), daemon=True).start()

    @staticmethod
    def _pump(stream, sink) -> None:
        for line in stream:
            sink(line.rstrip("\n"))

    def ready(self, timeout: float = 120.0) -> int:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.out.get(timeout=0.2)
            except queue.Empty:
                if self.proc.poll() is not None:
                    time.sleep(0.2)
                    raise AssertionError(f"server exited {self.proc.returncode}: {self.err}") from None
                continue
            if line.startswith("serving"):
                self.port = int(line.rsplit(":", 1)[1])
                return self.port
        raise AssertionError(f"server not ready after {timeout} s: {self.err}")

    def finish(self, timeout: float = 60.0) -> tuple[int, str]:
        """Wait for the process to exit by itself: (exit code, stderr)."""
        code = self.proc.wait(timeout)
        time.sleep(0.1)
        return code, "\n".join(self.err)

    def line(self, prefix: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.out.get(timeout=0.05)
            except queue.Empty:
                continue
            if line.startswith(prefix):
                return line
        raise AssertionError(f"no line {prefix!r} within {timeout} s")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def write_critic(folder: Path, metadata: dict | None = None, action_dim: int = A) -> Path:
    torch.manual_seed(0)
    critic = Critic(
        CriticConfig(
            embedding_dim=0,
            state_dim=S,
            action_dim=action_dim,
            horizon=H,
            q_hidden=(16,),
            v_hidden=(16,),
            metadata=PARTS if metadata is None else metadata,
        )
    )
    critic.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def critic_dir(tmp_path_factory) -> Path:
    return write_critic(tmp_path_factory.mktemp("critic") / "critic")


def _serve(policy: str, critic_dir: Path, *extra: str) -> ServerProcess:
    return ServerProcess(
        [
            "--protocol",
            "gr00t",
            "--policy",
            policy,
            "--critic",
            str(critic_dir),
            "--n",
            str(N),
            "--port",
            "0",
            *extra,
        ]
    )


@pytest.fixture(scope="module")
def n15_server(critic_dir):
    server = _serve(
        "tests.fixtures.gr00t_double:make_gr00t_policy", critic_dir, "--seed", "0", "--token", "s3cret"
    )
    server.ready()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def n16_server(critic_dir):
    server = _serve("tests.fixtures.gr00t_double:Gr00tN16Policy", critic_dir)
    server.ready()
    yield server
    server.stop()


# ---- clients as Isaac-GR00T writes them ----------------------------------------------------------------
SERIALIZERS = {
    "msgpack": (
        lambda d: msgpack.packb(d, default=msgpack_default),
        lambda b: msgpack.unpackb(b, object_hook=msgpack_hook),
    ),
    "torch": (
        lambda d: (lambda buf: (torch.save(d, buf), buf.getvalue())[1])(io.BytesIO()),
        lambda b: torch.load(io.BytesIO(b), weights_only=False),  # what GR00T's TorchSerializer does
    ),
    "msgpack-numpy": (
        lambda d: mnp.packb(d),
        lambda b: mnp.unpackb(b, raw=False),
    ),
}


class Client:
    """GR00T's ``BaseInferenceClient`` / ``PolicyClient``: a REQ socket with timeouts."""

    def __init__(self, port: int, serializer: str = "msgpack", token: str | None = None) -> None:
        self.to_bytes, self.from_bytes = SERIALIZERS[serializer]
        self.token = token
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.REQ)
        self.socket.setsockopt(zmq.RCVTIMEO, TIMEOUT_MS)
        self.socket.setsockopt(zmq.SNDTIMEO, TIMEOUT_MS)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.connect(f"tcp://127.0.0.1:{port}")

    def send_raw(self, payload: bytes):
        self.socket.send(payload)
        return self.from_bytes(self.socket.recv())

    def call_endpoint(self, endpoint: str, data=None, requires_input: bool = True):
        request: dict = {"endpoint": endpoint}
        if requires_input:
            request["data"] = data
        if self.token:
            request["api_token"] = self.token
        response = self.send_raw(self.to_bytes(request))
        if isinstance(response, dict) and "error" in response:
            raise RuntimeError(f"Server error: {response['error']}")
        return response

    # N1.5 ExternalRobotInferenceClient / call_endpoint_with_args
    def get_action(self, observations):
        return self.call_endpoint("get_action", observations)

    def get_action_with_config(self, observations, config):
        return self.call_endpoint("get_action", {"observations": observations, "config": config})

    # N1.6 PolicyClient
    def get_action_n16(self, observation, options=None):
        return tuple(self.call_endpoint("get_action", {"observation": observation, "options": options}))

    def close(self) -> None:
        self.socket.close()
        self.context.term()


def _expected(policy, critic_dir: Path, obs, seed: int, n: int = N):
    """What the in-process sampler answers (and its choice) for ``obs`` under ``seed``."""
    sampler = ValueGuidedSampler(policy, Critic.from_pretrained(critic_dir), n=n, generator=seed)
    action = sampler.get_action(obs)
    return action, sampler.last_result


# ---- answers -------------------------------------------------------------------------------------------
def test_ping_and_modality_config_in_each_format(n15_server, n16_server):
    c15 = Client(n15_server.port, "msgpack", token="s3cret")
    assert c15.call_endpoint("ping", requires_input=False) == {"status": "ok", "message": "Server is running"}
    config = c15.call_endpoint("get_modality_config", requires_input=False)
    assert config["action"]["modality_keys"] == [f"action.{k}" for k in ACTION_PARTS]
    c15.close()
    c16 = Client(n16_server.port, "msgpack-numpy")
    raw = c16.call_endpoint("get_modality_config", requires_input=False)
    assert raw["state"] == {
        "__ModalityConfig__": True,
        "as_json": {"delta_indices": [0], "modality_keys": list(STATE_PARTS)},
    }
    c16.close()


def test_concurrent_clients_get_their_own_answers_in_order(n16_server, critic_dir):
    """K N1.6 PolicyClients at once, each with its own observations and seeds: every answer is the
    in-process sampler's for that observation and seed, in the order the client asked."""
    k, per_client = 3, 2
    answers: dict[int, list] = {}

    def client(i: int) -> None:
        c = Client(n16_server.port, "msgpack-numpy")
        answers[i] = [
            c.get_action_n16(n16_obs(2, seed=10 * i + j), {"seed": 100 * i + j}) for j in range(per_client)
        ]
        c.close()

    threads = [threading.Thread(target=client, args=(i,)) for i in range(k)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert sorted(answers) == list(range(k))
    policy = Gr00tN16Policy()
    for i in range(k):
        for j, (action, info) in enumerate(answers[i]):
            want, result = _expected(policy, critic_dir, n16_obs(2, seed=10 * i + j), 100 * i + j)
            assert sorted(action) == sorted(ACTION_PARTS)
            for key in ACTION_PARTS:
                assert action[key].dtype == np.float32 and action[key].shape == (2, H, ACTION_PARTS[key])
                np.testing.assert_allclose(action[key], want[key], rtol=1e-5, atol=1e-5)
            deas = info["deas"]
            assert deas["index"] == result.index.tolist() and deas["n"] == N
            np.testing.assert_allclose(deas["scores"], result.scores.numpy(), rtol=1e-5, atol=1e-5)
            spread = result.scores.amax(1) - result.scores.amin(1)
            np.testing.assert_allclose(deas["score_spread"], spread.numpy(), rtol=1e-4, atol=1e-5)


def test_n15_clients_msgpack_config_and_torch(n15_server, critic_dir):
    policy = make_gr00t_policy()
    c = Client(n15_server.port, "msgpack", token="s3cret")
    obs = gr00t_obs(2, seed=3)
    got = c.get_action_with_config(obs, {"n": 3, "seed": 7, "return_info": True})
    want, result = _expected(policy, critic_dir, gr00t_obs(2, seed=3), 7, n=3)
    assert got["info"]["deas"]["index"] == result.index.tolist() and got["info"]["deas"]["n"] == 3
    for key, value in want.items():
        np.testing.assert_allclose(got[key], value, rtol=1e-5, atol=1e-5)
    cv2 = pytest.importorskip("cv2")
    frames = gr00t_obs(None, seed=6)  # RobotInferenceClient(encode_video=True): JPEG per frame
    jpeg = {
        k: [cv2.imencode(".jpg", f)[1].tobytes() for f in v] if "video" in k else v for k, v in frames.items()
    }
    got = c.get_action_with_config(jpeg, {"seed": 2, "return_info": True})
    decoded = {
        k: np.stack([cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in v])
        if "video" in k
        else v
        for k, v in jpeg.items()
    }
    want, _ = _expected(policy, critic_dir, decoded, 2)
    np.testing.assert_allclose(got["action.eef_pos"], want["action.eef_pos"], rtol=1e-5, atol=1e-5)
    plain = c.get_action(gr00t_obs(None, seed=4))  # unbatched, no options: (T, d) per part, no info
    assert sorted(plain) == sorted(f"action.{k}" for k in ACTION_PARTS)
    assert plain["action.eef_pos"].shape == (H, 3)
    c.close()
    t = Client(n15_server.port, "torch", token="s3cret")  # the first N1.5 TorchSerializer client
    answer = t.get_action(gr00t_obs(1, seed=5))
    assert answer["action.base_motion"].shape == (1, H, 4)
    t.close()


# ---- bad requests ----------------------------------------------------------------------------------------
class _Exploit:
    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malformed_requests_get_an_error_and_the_server_keeps_serving(n15_server, n16_server, tmp_path):
    c = Client(n15_server.port, "msgpack", token="s3cret")
    obs = gr00t_obs(1, seed=1)
    nan = {**obs, "state.eef_pos": np.full((1, 1, 3), np.nan, np.float32)}
    wide = {**obs, "state.eef_pos": np.zeros((1, 1, 5), np.float32)}
    missing = {k: v for k, v in obs.items() if k != "state.eef_quat"}
    cases = {
        b"\xc1\xc1 not msgpack": "neither msgpack nor torch.save",
        c.to_bytes({"endpoint": "get_action", "data": nan, "api_token": "s3cret"}): "NaN",
        c.to_bytes({"endpoint": "get_action", "data": missing, "api_token": "s3cret"}): "state.eef_quat",
        c.to_bytes({"endpoint": "get_action", "data": wide, "api_token": "s3cret"}): "size of tensor a (5)",
        c.to_bytes({"endpoint": "nope", "api_token": "s3cret"}): "Unknown endpoint",
        c.to_bytes({"endpoint": "get_action", "data": obs, "api_token": "wrong"}): "Unauthorized",
        c.to_bytes({"endpoint": "get_action", "data": obs}): "Unauthorized",
        c.to_bytes(
            {
                "endpoint": "get_action",
                "data": {"observations": obs, "config": {"n": 10**6}},
                "api_token": "s3cret",
            }
        ): "'n'",
    }
    for payload, message in cases.items():
        answer = c.send_raw(payload)
        assert message in answer["error"], (message, answer)
    assert c.call_endpoint("ping", requires_input=False)["status"] == "ok"
    c.close()

    marker = tmp_path / "pwned"
    _Exploit.marker = marker
    evil = Client(n15_server.port, "torch", token="s3cret")
    answer = evil.send_raw(
        evil.to_bytes({"endpoint": "get_action", "data": {"x": _Exploit()}, "api_token": "s3cret"})
    )
    assert "weights-only" in answer["error"] and "msgpack" in answer["error"]
    assert not marker.exists()
    evil.close()

    c16 = Client(n16_server.port, "msgpack-numpy")
    for bad, message in [
        ({**n16_obs(1), "extra": np.array([_Exploit()], dtype=object)}, "kind 'O'"),
        ({"video": n16_obs(1)["video"], "state": n16_obs(1)["state"]}, "language"),
    ]:
        with pytest.raises(RuntimeError, match=message):
            c16.get_action_n16(bad)
    assert not marker.exists()
    assert len(c16.get_action_n16(n16_obs(1))) == 2
    c16.close()


def test_a_client_that_leaves_mid_request_does_not_wedge_the_server(n16_server):
    gone = Client(n16_server.port, "msgpack-numpy")
    gone.socket.send(
        gone.to_bytes({"endpoint": "get_action", "data": {"observation": n16_obs(2), "options": None}})
    )
    gone.close()  # before the answer
    c = Client(n16_server.port, "msgpack-numpy")
    action, info = c.get_action_n16(n16_obs(1, seed=9), {"seed": 1})
    assert action["eef_pos"].shape == (1, H, 3) and len(info["deas"]["index"]) == 1
    c.close()


# ---- lifecycle ------------------------------------------------------------------------------------------
def test_a_second_server_on_the_port_is_an_error_and_sigterm_stops_within_a_second(n16_server, critic_dir):
    """The last test on ``n16_server``: it ends it."""
    port = n16_server.port
    policy = "tests.fixtures.gr00t_double:Gr00tN16Policy"
    second = ServerProcess(
        ["--protocol", "gr00t", "--policy", policy, "--critic", str(critic_dir), "--port", str(port)]
    )
    code, err = second.finish(120)
    assert code == 2 and f"error: cannot listen on tcp://127.0.0.1:{port}" in err and "another server" in err
    assert err.count("error:") == 1 and "Traceback" not in err
    c = Client(port, "msgpack-numpy")
    assert c.call_endpoint("ping", requires_input=False)["status"] == "ok"  # the first one still serves
    c.close()
    start = time.monotonic()
    n16_server.proc.send_signal(signal.SIGTERM)
    stopped = n16_server.line("stopped", 5)
    elapsed = time.monotonic() - start
    context = zmq.Context()
    probe = context.socket(zmq.REP)
    probe.bind(f"tcp://127.0.0.1:{port}")  # the port is free again
    probe.close()
    context.term()
    assert elapsed < 1.0, elapsed
    assert stopped.startswith("stopped after") and n16_server.proc.wait(30) == 0


def test_serve_is_a_deas_vla_command():
    import importlib

    from deas_vla import cli

    names = [
        c.name
        for m in cli._MODULES
        if m.startswith("deas_vla.serve")
        for c in importlib.import_module(m).COMMANDS
    ]
    assert names == ["serve"]


def test_critic_that_does_not_fit_the_policy_is_one_error(tmp_path):
    wrong = {"action_parts": [["eef_pos", 3], ["gripper", 1]], "state_parts": PARTS["state_parts"]}
    critic = write_critic(tmp_path / "critic", wrong, action_dim=4)
    code, err = _serve("tests.fixtures.gr00t_double:make_gr00t_policy", critic).finish(120)
    assert code == 2 and err.count("error:") == 1 and "Traceback" not in err
    assert "critic" in err and "action" in err


# ---- in front of a GR00T server -------------------------------------------------------------------------
class UpstreamN16:
    """A thread speaking N1.6's ``PolicyServer`` protocol (REP socket, msgpack_numpy, ``{"error"}``
    answers) around the N1.6 double; records each request's endpoint and batch size."""

    def __init__(self, answer: bool = True) -> None:
        self.policy, self.answer = Gr00tN16Policy(), answer
        self.requests: list[tuple[str, int]] = []
        self.last_action = None
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.REP)
        self.port = self.socket.bind_to_random_port("tcp://127.0.0.1")
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        poller = zmq.Poller()
        poller.register(self.socket, zmq.POLLIN)
        while not self.stop.is_set():
            if not poller.poll(50):
                continue
            request = mnp.unpackb(self.socket.recv(), raw=False)
            if not self.answer:
                continue  # a server that hangs
            endpoint = request.get("endpoint", "get_action")
            try:
                if endpoint == "get_modality_config":
                    result = {
                        k: {
                            "__ModalityConfig__": True,
                            "as_json": {"delta_indices": v.delta_indices, "modality_keys": v.modality_keys},
                        }
                        for k, v in self.policy.get_modality_config().items()
                    }
                    self.requests.append((endpoint, 0))
                else:
                    obs = request["data"]["observation"]
                    self.requests.append((endpoint, len(obs["video"]["left_view"])))
                    result = list(self.policy.get_action(**request["data"]))
                    self.last_action = result[0]
            except Exception as exc:
                result = {"error": str(exc)}
            self.socket.send(mnp.packb(result))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.socket.close()
        self.context.term()


def test_in_front_of_a_gr00t_server_the_n_candidates_go_in_one_batched_request(critic_dir):
    upstream = UpstreamN16()
    server = _serve(f"127.0.0.1:{upstream.port}", critic_dir, "--upstream-timeout", "20")
    try:
        server.ready()
        c = Client(server.port, "msgpack-numpy")
        obs = n16_obs(2, seed=4)
        action, info = c.get_action_n16(obs)
        c.close()
    finally:
        server.stop()
        upstream.close()
    assert upstream.requests == [("get_modality_config", 0), ("get_action", 2 * N)]
    critic = Critic.from_pretrained(critic_dir)
    candidates = np.concatenate([upstream.last_action[k] for k in ACTION_PARTS], axis=-1).reshape(2, N, -1, A)
    state = np.concatenate([obs["state"][k][:, -1] for k in STATE_PARTS], axis=-1)
    scores = critic.score(torch.zeros(2, 0), torch.as_tensor(state), torch.as_tensor(candidates[:, :, :H]))
    index = scores.argmax(1)
    assert info["deas"]["index"] == index.tolist()
    chosen = candidates[np.arange(2), index.numpy()]
    np.testing.assert_allclose(action["eef_pos"], chosen[:, :H, :3], rtol=1e-6)
    np.testing.assert_allclose(action["control_mode"], chosen[:, :H, -1:], rtol=1e-6)


def test_an_upstream_that_does_not_answer_is_one_error_after_the_timeout(critic_dir):
    upstream = UpstreamN16(answer=False)
    start = time.monotonic()
    try:
        code, err = _serve(f"127.0.0.1:{upstream.port}", critic_dir, "--upstream-timeout", "0.5").finish()
    finally:
        upstream.close()
    assert code == 2 and err.count("error:") == 1 and "Traceback" not in err
    assert (
        f"the GR00T server at tcp://127.0.0.1:{upstream.port} did not answer 'get_modality_config' within 0.5 s"
        in err
    )
    assert time.monotonic() - start < 60


def test_serve_imports_nothing_heavy():
    code = (
        "import sys, argparse, deas_vla, deas_vla.serve.gr00t, deas_vla.serve.lerobot, deas_vla.serve.wire; "
        "from deas_vla.cli import add_config_arguments; from deas_vla.serve.command import ServeConfig; "
        "add_config_arguments(argparse.ArgumentParser(), ServeConfig); "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('zmq', 'grpc', 'lerobot', 'msgpack')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"


def test_pickle_is_never_used_on_gr00t_requests():
    """The wire module reads every format without pickle: a pickled payload is not a request."""
    from deas_vla.serve.wire import Limits, WireError, decode

    with pytest.raises(WireError, match="neither msgpack nor torch.save"):
        decode(pickle.dumps({"endpoint": "ping"}), Limits())
