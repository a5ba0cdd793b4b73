"""``cfvla-policy-server``: LeRobot's async-inference server serves a cfvla checkpoint to LeRobot's gRPC client.

The server runs as a subprocess (the installed entry point) on localhost; the client side is LeRobot's own:
the gRPC stub and messages, ``RemotePolicyConfig``, ``TimedObservation`` and ``send_bytes_in_chunks``, called in
the order ``RobotClient`` calls them (``start``, ``send_observation``, ``receive_actions``), since the client
class itself needs a physical robot. Both ends are stopped by the test.
"""

import pickle
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import tiny_config, tiny_stats
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_cfvla import CFVLAPolicy, make_cfvla_pre_post_processors

grpc = pytest.importorskip("grpc")

MOTORS = ["shoulder.pos", "elbow.pos"]
CAMERA = "front"
IMAGE_KEY = f"observation.images.{CAMERA}"
ACTIONS_PER_CHUNK = 5


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A tiny lite checkpoint with robot-style features, saved with its processors as lerobot-train saves it."""
    inputs = {
        IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
        "observation.state": PolicyFeature(FeatureType.STATE, (len(MOTORS),)),
    }
    # The release recipe samples deterministically (zero coarse input, coarse mean): actions can be compared.
    config = tiny_config(input_features=inputs, recipe="release")
    torch.manual_seed(0)
    policy = CFVLAPolicy(config)
    policy.update()  # one "trained" step, so sampling is allowed
    out = tmp_path_factory.mktemp("server") / "pretrained_model"
    policy.save_pretrained(out)
    pre, post = make_cfvla_pre_post_processors(config, tiny_stats())
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def lerobot_features() -> dict:
    return {
        "observation.state": {"dtype": "float32", "shape": (len(MOTORS),), "names": MOTORS},
        IMAGE_KEY: {"dtype": "image", "shape": (48, 48, 3), "names": ["height", "width", "channels"]},
    }


def raw_observation() -> dict:
    rng = np.random.default_rng(0)
    return {
        "shoulder.pos": 0.3,
        "elbow.pos": -0.7,
        CAMERA: rng.integers(0, 256, size=(48, 48, 3), dtype=np.uint8),
        "task": "pick up the cube",
    }


def expected_actions(checkpoint: Path) -> torch.Tensor:
    """What the server should return: LeRobot's observation conversion, the saved processors, the policy."""
    from lerobot.async_inference.helpers import raw_observation_to_observation
    from lerobot.policies import make_pre_post_processors

    policy = CFVLAPolicy.from_pretrained(checkpoint).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    observation = raw_observation_to_observation(
        raw_observation(), lerobot_features(), policy.config.image_features
    )
    chunk = policy.predict_action_chunk(pre(observation))[:, :ACTIONS_PER_CHUNK]
    again = policy.predict_action_chunk(pre(observation))[:, :ACTIONS_PER_CHUNK]
    torch.testing.assert_close(chunk, again, rtol=0, atol=0)  # deterministic sampling, as assumed
    return torch.stack([post(chunk[:, i]) for i in range(chunk.shape[1])], dim=1)[0]


def test_register_adds_cfvla_to_lerobots_server_policies():
    from lerobot.async_inference import constants, policy_server

    from lerobot_policy_cfvla.policy_server import register_cfvla

    supported = register_cfvla()
    assert "cfvla" in supported and "cfvla" in constants.SUPPORTED_POLICIES
    assert policy_server.SUPPORTED_POLICIES is supported
    assert supported.count("cfvla") == 1 and register_cfvla().count("cfvla") == 1  # idempotent


def test_server_returns_the_policys_action_chunk_to_lerobots_client(checkpoint):
    from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
    from lerobot.transport import services_pb2, services_pb2_grpc
    from lerobot.transport.utils import grpc_channel_options, send_bytes_in_chunks

    port = free_port()
    server_bin = Path(sys.executable).with_name("cfvla-policy-server")
    assert server_bin.is_file(), f"{server_bin} is missing: reinstall the plugin (pip install -e '.[test]')"
    server = subprocess.Popen(
        [str(server_bin), "--host=127.0.0.1", f"--port={port}", "--fps=10", "--inference_latency=0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    channel = grpc.insecure_channel(f"127.0.0.1:{port}", grpc_channel_options())
    try:
        grpc.channel_ready_future(channel).result(timeout=120)
        stub = services_pb2_grpc.AsyncInferenceStub(channel)
        stub.Ready(services_pb2.Empty())
        spec = RemotePolicyConfig(
            policy_type="cfvla",
            pretrained_name_or_path=str(checkpoint),
            lerobot_features=lerobot_features(),
            actions_per_chunk=ACTIONS_PER_CHUNK,
            device="cpu",
        )
        stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(spec)))
        observation = TimedObservation(
            timestamp=time.time(), timestep=0, observation=raw_observation(), must_go=True
        )
        stub.SendObservations(send_bytes_in_chunks(pickle.dumps(observation), services_pb2.Observation))
        reply = stub.GetActions(services_pb2.Empty(), timeout=120)
        assert reply.data, "the server returned no action chunk"
        timed_actions = pickle.loads(
            reply.data
        )  # the local test server's reply, unpickled as RobotClient does
    finally:
        channel.close()
        server.terminate()
        try:
            log = server.communicate(timeout=30)[0]
        except subprocess.TimeoutExpired:
            server.kill()
            log = server.communicate()[0]
    assert [a.get_timestep() for a in timed_actions] == list(range(ACTIONS_PER_CHUNK)), log[-3000:]
    actions = torch.stack([a.get_action() for a in timed_actions])
    torch.testing.assert_close(actions, expected_actions(checkpoint), rtol=1e-5, atol=1e-5)
