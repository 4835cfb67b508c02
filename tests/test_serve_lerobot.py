"""``deas-vla serve --protocol lerobot``: LeRobot's own async-inference server, real processes.

The client does what lerobot 0.6.1's ``async_inference/robot_client.py`` does, minus the robot
(``make_robot_from_config`` needs hardware): a gRPC channel with ``grpc_channel_options``, the
``AsyncInferenceStub``, ``Ready``, ``SendPolicyInstructions`` with a pickled ``RemotePolicyConfig``
(``lerobot_features`` from ``hw_to_dataset_features`` of a robot's ``observation_features``, as
``map_robot_keys_to_lerobot_features`` builds them), ``SendObservations`` with a pickled
``TimedObservation`` sent by ``send_bytes_in_chunks``, and ``GetActions``, whose pickled
``list[TimedAction]`` it loads as the real client does. The guided folder is written by the
plugin's ``write_guided`` (what ``deas-vla guided`` runs) from a random-weight Diffusion policy (one camera + joint state) and a critic
on the joint state.
"""

from __future__ import annotations

import pickle
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("lerobot")
grpc = pytest.importorskip("grpc")
pytest.importorskip(
    "lerobot_policy_deas", reason="the plugin is not installed (pip install -e ./lerobot_policy_deas)"
)

from deas_vla.critic import Critic, CriticConfig  # noqa: E402
from tests.test_serve_gr00t import ServerProcess  # noqa: E402

pytestmark = [pytest.mark.lerobot]

JOINTS = ("shoulder.pos", "elbow.pos", "gripper.pos")
CAMERA, IMAGE = "front", 64
H, ACTIONS = 8, 6
ROBOT_FEATURES = {**{j: float for j in JOINTS}, CAMERA: (40, 48, 3)}


def _write_base(folder: Path) -> Path:
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    from tests.fixtures.tiny_models import dataset_stats, tiny_diffusion_config

    inputs = {"observation.state": (3,), f"observation.images.{CAMERA}": (3, IMAGE, IMAGE)}
    cfg = tiny_diffusion_config(
        inputs,
        3,
        crop_shape=None,
        spatial_softmax_num_keypoints=8,
        num_inference_steps=3,
        noise_scheduler_type="DDIM",
    )
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=dataset_stats(inputs, 3))
    policy.save_pretrained(folder)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    return folder


def _write_critic(folder: Path, action_dim: int = 3) -> Path:
    torch.manual_seed(1)
    Critic(
        CriticConfig(
            embedding_dim=0, state_dim=3, action_dim=action_dim, horizon=H, q_hidden=(16,), v_hidden=(16,)
        )
    ).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("serve_lerobot")
    base, critic = _write_base(root / "base"), _write_critic(root / "critic")
    from lerobot_policy_deas.guided import GuidedConfig, write_guided  # what `deas-vla guided` runs

    guided = write_guided(
        GuidedConfig(policy=str(base), critic=str(critic), n=4, seed=3, output=str(root / "guided"))
    )
    return {"root": root, "guided": guided, "base": base}


@pytest.fixture(scope="module")
def server(built):
    proc = ServerProcess(
        ["--protocol", "lerobot", "--policy", str(built["guided"]), "--port", "0"], cwd=built["root"]
    )
    proc.ready(180)
    yield proc
    proc.stop()


def _features() -> dict:
    from lerobot.utils.constants import OBS_STR
    from lerobot.utils.feature_utils import hw_to_dataset_features

    return hw_to_dataset_features(ROBOT_FEATURES, OBS_STR, use_video=False)


def _raw_observation(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    obs = {j: float(v) for j, v in zip(JOINTS, rng.normal(size=3), strict=True)}
    obs[CAMERA] = rng.integers(0, 256, ROBOT_FEATURES[CAMERA], dtype=np.uint8)
    obs["task"] = "pick the cube"
    return obs


class RobotClientLike:
    """RobotClient's protocol calls, in its order, on a channel built as it builds it."""

    def __init__(self, port: int) -> None:
        from lerobot.transport import services_pb2_grpc
        from lerobot.transport.utils import grpc_channel_options

        self.channel = grpc.insecure_channel(
            f"127.0.0.1:{port}", grpc_channel_options(initial_backoff="0.0333s")
        )
        self.stub = services_pb2_grpc.AsyncInferenceStub(self.channel)

    def start(self, policy_type: str, path: Path | str) -> None:
        from lerobot.async_inference.helpers import RemotePolicyConfig
        from lerobot.transport import services_pb2

        self.stub.Ready(services_pb2.Empty(), timeout=30)
        spec = RemotePolicyConfig(policy_type, str(path), _features(), ACTIONS, "cpu")
        self.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(spec)), timeout=120)

    def actions(self, raw: dict, timestep: int) -> list:
        from lerobot.async_inference.helpers import TimedObservation
        from lerobot.transport import services_pb2
        from lerobot.transport.utils import send_bytes_in_chunks

        obs = TimedObservation(timestamp=time.time(), timestep=timestep, observation=raw, must_go=True)
        self.stub.SendObservations(
            send_bytes_in_chunks(pickle.dumps(obs), services_pb2.Observation), timeout=30
        )
        reply = self.stub.GetActions(services_pb2.Empty(), timeout=60)
        return pickle.loads(reply.data) if reply.data else []

    def close(self) -> None:
        self.channel.close()


def _in_process(guided: Path, raw: dict) -> torch.Tensor:
    """The chunk LeRobot's server pipeline gives in this process: same folder, same seed."""
    from lerobot.async_inference.helpers import raw_observation_to_observation
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_deas import DeasPolicy

    policy = DeasPolicy.from_pretrained(guided)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(guided))
    obs = raw_observation_to_observation(raw, _features(), policy.config.image_features)
    with torch.no_grad():
        chunk = policy.predict_action_chunk(pre(obs))[:, :ACTIONS]
    return torch.stack([post(chunk[:, i]) for i in range(chunk.shape[1])], dim=1).squeeze(0)


def test_deas_is_admitted_in_lerobots_own_list(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # LeRobot's PolicyServer opens ./logs/ when its module is imported
    from lerobot.async_inference import constants, policy_server

    from deas_vla.serve.lerobot import admit_deas

    assert admit_deas() is constants.SUPPORTED_POLICIES is policy_server.SUPPORTED_POLICIES
    assert "deas" in policy_server.SUPPORTED_POLICIES and "act" in policy_server.SUPPORTED_POLICIES
    from lerobot.policies import get_policy_class

    assert get_policy_class("deas").__name__ == "DeasPolicy"


def test_robot_client_gets_the_guided_chunk(server, built):
    client = RobotClientLike(server.port)
    client.start("deas", built["guided"])
    raw = _raw_observation(0)
    timed = client.actions(dict(raw), timestep=5)
    client.close()
    assert [a.get_timestep() for a in timed] == list(range(5, 5 + ACTIONS))
    got = torch.stack([a.get_action() for a in timed])
    torch.testing.assert_close(got, _in_process(built["guided"], raw), rtol=1e-5, atol=1e-5)
    assert any("deas: chose" in line for line in server.err)


def test_code_in_a_request_is_refused_and_the_server_keeps_serving(server, built, tmp_path):
    from lerobot.transport import services_pb2

    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            import os

            return (os.system, (f"touch {marker}",))

    client = RobotClientLike(server.port)
    client.stub.Ready(services_pb2.Empty(), timeout=30)
    with pytest.raises(grpc.RpcError) as info:
        client.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(Exploit())), timeout=30)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "posix.system" in info.value.details()
    assert not marker.exists()
    with pytest.raises(grpc.RpcError, match="serves only the guided policy"):
        client.start("diffusion", built["base"])
    client.start("deas", built["guided"])
    assert len(client.actions(_raw_observation(1), timestep=0)) == ACTIONS
    client.close()


def test_port_in_use_and_sigterm(server, built):
    second = ServerProcess(["--protocol", "lerobot", "--port", str(server.port)], cwd=built["root"])
    code, err = second.finish(120)
    assert code == 2 and err.count("error:") == 1 and f"cannot listen on 127.0.0.1:{server.port}" in err
    start = time.monotonic()
    server.proc.send_signal(signal.SIGTERM)
    server.line("stopped", 5)
    assert time.monotonic() - start < 1.0
    assert server.proc.wait(30) == 0


def test_a_critic_that_does_not_fit_the_guided_policy_is_one_error(built, tmp_path):
    guided = Path(shutil.copytree(built["guided"], tmp_path / "guided"))
    shutil.rmtree(guided / "critic")
    _write_critic(guided / "critic", action_dim=2)
    code, err = ServerProcess(
        ["--protocol", "lerobot", "--policy", str(guided), "--port", "0"], cwd=tmp_path
    ).finish(180)
    assert code == 2 and err.count("error:") == 1 and "Traceback" not in err
    assert str(guided / "critic" / "config.json") in err and "action dim 2" in err
