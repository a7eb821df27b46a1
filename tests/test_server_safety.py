"""What ``lerobot-fdp-policy-server`` refuses before it runs or loads anything.

- Payloads (docs/deploy.md, "What the wire carries"): LeRobot's async protocol carries pickles; the server
  unpickles them with ``lerobot_fdp.deploy.wire`` (an allow-list of what LeRobot's messages hold), so a
  payload naming ``os.system`` & co. is refused, nothing of it run, on both endpoints that take client data.
- A checkpoint that does not fit the robot (its inputs, its action width), and an int8 checkpoint asked for
  on a GPU: refused at ``SendPolicyInstructions`` with a message the client receives.
- Binding: 127.0.0.1 unless ``--host``; a warning on any other address.

Unit tests in-process; end to end against the real ``CheckedPolicyServer`` in this process on a free
loopback port (grpc), and, marked slow, the real command with ``lerobot-fdp-robot-client`` on the sim FR3.
"""

from __future__ import annotations

import builtins
import copy
import io
import json
import logging
import os
import pickle
import re
import subprocess
import sys
import time
from concurrent import futures

import numpy as np
import pytest
import torch
from lerobot.async_inference.helpers import (
    RemotePolicyConfig,
    TimedAction,
    TimedObservation,
    map_robot_keys_to_lerobot_features,
)
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_fdp.deploy import wire
from lerobot_fdp.deploy.checks import (
    check_robot_fits,
    check_served_device,
    exposure_warning,
    is_loopback,
    robot_mismatches,
)
from lerobot_fdp.deploy.policy_server import with_default_host
from lerobot_fdp.policy.configuration_fdp import FDPConfig
from lerobot_fdp.policy.modeling_fdp import FDPPolicy

JOINTS = [f"joint_{i}.pos" for i in range(1, 8)]
IMAGE_HW = (24, 32)  # the sim FR3's cameras here; the checkpoints' are 16 x 16 (another H x W fits)
TINY = {"dim_model": 32, "n_layers": 2, "n_heads": 2, "lowdim_hidden_dim": 32, "lowdim_embed_dim": 16, "device": "cpu"}


# --- payloads that would run code if unpickled -----------------------------------------------------------


class Reduces:
    """Pickles as ``func(*args)``: what a malicious client sends."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def touching(marker) -> dict[str, object]:
    """{name: payload that creates ``marker`` when unpickled by ``pickle.loads``}."""
    write = f"open({str(marker)!r}, 'w').close()"
    storage = io.BytesIO()  # a tensor storage smuggling a payload: torch's own loader runs it (weights_only=False)
    torch.save(Reduces(os.system, f"touch {marker}"), storage, _use_new_zipfile_serialization=False)
    return {
        "os.system": Reduces(os.system, f"touch {marker}"),
        "subprocess.check_call": Reduces(subprocess.check_call, ["touch", str(marker)]),
        "builtins.eval": Reduces(builtins.eval, write),
        "builtins.exec": Reduces(builtins.exec, write),
        "in a storage": Reduces(torch.storage._load_from_bytes, storage.getvalue()),
    }


# What the refusal names (a regex): os.system is posix.system on Linux; a storage is refused by torch's
# weights_only loader where the message carries tensors, by name where it does not (policy instructions).
REFUSED_NAME = {"os.system": r"posix\.system", "subprocess.check_call": r"subprocess\.check_call",
                "builtins.eval": r"builtins\.eval", "builtins.exec": r"builtins\.exec",
                "in a storage": r"posix\.system|torch\.storage\._load_from_bytes"}


def test_the_payloads_do_run_under_plain_pickle(tmp_path):
    """The premise: each payload below runs its command when LeRobot's ``pickle.loads`` unpickles it."""
    for name, payload in touching(tmp_path / "marker").items():
        pickle.loads(pickle.dumps(payload))
        assert (tmp_path / "marker").exists(), name
        (tmp_path / "marker").unlink()


# --- the loader: what LeRobot's client and server send round-trips, nothing else loads ----------------------


@pytest.fixture(scope="module")
def fr3():
    """The sim FR3, connected: its features and a real observation (what LeRobot's client sends)."""
    from lerobot_fdp.robots.fr3.config_fr3 import FR3Config
    from lerobot_fdp.robots.fr3.fr3 import FR3

    robot = FR3(FR3Config(backend="sim", sim_image_height=IMAGE_HW[0], sim_image_width=IMAGE_HW[1]))
    robot.connect()
    try:
        yield robot, robot.get_observation()
    finally:
        robot.disconnect()


def client_messages(robot, raw_observation, checkpoint="outputs/some/pretrained_model", device="cpu"):
    """(RemotePolicyConfig, TimedObservation) as LeRobot 0.6.1's RobotClient builds them (__init__,
    control_loop_observation)."""
    config = RemotePolicyConfig("fdp", str(checkpoint), map_robot_keys_to_lerobot_features(robot), 8, device)
    observation = TimedObservation(timestamp=time.time(), observation={**raw_observation, "task": "push the block"},
                                   timestep=3)
    observation.must_go = True
    return config, observation


def test_what_lerobots_client_and_server_send_round_trips(fr3):
    robot, raw = fr3
    config, observation = client_messages(robot, raw)
    assert wire.loads_policy_instructions(pickle.dumps(config)) == config
    for protocol in (4, 5):  # Python 3.12's default; 3.14's (numpy arrays as _frombuffer)
        decoded = wire.loads_observation(pickle.dumps(observation, protocol=protocol))
        assert (decoded.timestamp, decoded.timestep, decoded.must_go) == (observation.timestamp, 3, True)
        assert decoded.observation.keys() == observation.observation.keys()
        for key, value in observation.observation.items():
            assert type(decoded.observation[key]) is type(value)
            assert np.array_equal(decoded.observation[key], value) if isinstance(value, np.ndarray) else \
                decoded.observation[key] == value
    # Other robots' values: numpy scalars, (non-contiguous) numpy arrays, tensors.
    values = {"np.float32": np.float32(0.5), "np.int64": np.int64(3), "np.bool_": np.bool_(True),
              "flipped": np.arange(12, dtype=np.uint8).reshape(3, 4)[::-1], "fortran": np.asfortranarray(np.eye(3)),
              "tensor": torch.arange(6.0).reshape(2, 3)[:, 1:], "uint8 tensor": torch.ones(2, 2, dtype=torch.uint8)}
    decoded = wire.loads_observation(pickle.dumps(TimedObservation(1.0, 0, dict(values))))
    for key, value in values.items():
        got = decoded.observation[key]
        assert type(got) is type(value) and (torch.equal(got, value) if torch.is_tensor(value) else
                                             np.array_equal(got, value)), key
    # The server's answer: TimedAction per action of the chunk (PolicyServer._time_action_chunk).
    chunk = torch.randn(8, 8)
    actions = [TimedAction(timestamp=1.0 + 0.1 * i, timestep=3 + i, action=a) for i, a in enumerate(list(chunk))]
    decoded = wire.loads_actions(pickle.dumps(actions))
    assert [a.timestep for a in decoded] == list(range(3, 11)) and torch.equal(torch.stack([a.action for a in decoded]),
                                                                                chunk)


@pytest.mark.parametrize("name", list(REFUSED_NAME))
def test_a_payload_that_runs_code_is_refused_and_nothing_runs(name, tmp_path):
    marker = tmp_path / "marker"
    payload = touching(marker)[name]
    inside_observation = TimedObservation(1.0, 0, {"joint_1.pos": 0.0, "wrist": payload})
    inside_config = RemotePolicyConfig("fdp", "x", {"observation.state": {"shape": payload}}, 8)
    for message, data in [(wire.OBSERVATION, pickle.dumps(payload)), (wire.OBSERVATION, pickle.dumps(inside_observation)),
                          (wire.POLICY_INSTRUCTIONS, pickle.dumps(inside_config)),
                          (wire.ACTIONS, pickle.dumps([TimedAction(0.0, 0, payload)]))]:
        with pytest.raises(wire.RefusedPayload, match=REFUSED_NAME[name]) as refused:
            wire.loads(data, message)
        assert "refused" in str(refused.value)
        assert not marker.exists()


def test_what_each_message_holds_is_checked():
    # A hand-written protocol-0 pickle naming builtins.eval: refused by name.
    with pytest.raises(wire.RefusedPayload, match=r"refused to unpickle the global builtins\.eval: not allowed in a "
                                                  r"SendPolicyInstructions message"):
        wire.loads_policy_instructions(b"cbuiltins\neval\n(S'1+1'\ntR.")
    # Allowed classes, in the wrong message or with the wrong fields.
    config = RemotePolicyConfig("fdp", "x", {}, 8)
    with pytest.raises(wire.RefusedPayload, match=r"helpers\.TimedObservation: not allowed"):
        wire.loads_policy_instructions(pickle.dumps(TimedObservation(1.0, 0, {})))
    with pytest.raises(wire.RefusedPayload, match="holds a TimedObservation, got dict"):
        wire.loads_observation(pickle.dumps({"timestamp": 1.0}))
    with pytest.raises(wire.RefusedPayload, match="RemotePolicyConfig: not allowed in a GetActions message"):
        wire.loads_actions(pickle.dumps([config]))
    bad = copy.copy(config)
    bad.actions_per_chunk = "8"
    with pytest.raises(wire.RefusedPayload, match=r"RemotePolicyConfig.actions_per_chunk must be int, got str"):
        wire.loads_policy_instructions(pickle.dumps(bad))
    with pytest.raises(wire.RefusedPayload, match="does not unpickle"):
        wire.loads_policy_instructions(pickle.dumps(config)[:-5])
    with pytest.raises(wire.RefusedPayload, match="no SendObservations message received"):
        wire.loads_observation(None)
    # LeRobot's server module's pickle, outside the handlers CheckedPolicyServer wraps: refuses everything.
    with pytest.raises(wire.RefusedPayload, match="outside the handlers"):
        wire.SERVER_PICKLE.loads(pickle.dumps(config))
    with wire.expecting(wire.POLICY_INSTRUCTIONS):
        assert wire.SERVER_PICKLE.loads(pickle.dumps(config)) == config
    assert wire.SERVER_PICKLE.dumps is pickle.dumps


# --- checkpoints that do not fit the robot, int8 on a GPU ------------------------------------------------------


def fdp_checkpoint(path, *, cameras=("wrist", "static"), state=8, action=8, channels=3, env=False, **overrides):
    """A tiny FDP checkpoint (untrained weights) saved by ``save_pretrained``: its config.json is real."""
    features = {"observation.state": PolicyFeature(FeatureType.STATE, (state,))}
    if env:
        features["observation.environment_state"] = PolicyFeature(FeatureType.ENV, (4,))
    for camera in cameras:
        features[f"observation.images.{camera}"] = PolicyFeature(FeatureType.VISUAL, (channels, 16, 16))
    config = FDPConfig(input_features=features, output_features={"action": PolicyFeature(FeatureType.ACTION, (action,))},
                       **{"priority": "prop>vision", "phase": "cfg", **TINY, **overrides})
    FDPPolicy(config).save_pretrained(path)
    return path


def saved_config(path) -> dict:
    return json.loads((path / "config.json").read_text())


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("fit")
    return {
        "fits": fdp_checkpoint(root / "fits"),
        "front": fdp_checkpoint(root / "front", cameras=("front", "static")),
        "state 7, action 7": fdp_checkpoint(root / "seven", state=7, action=7),
        "gray": fdp_checkpoint(root / "gray", channels=1),
        "env": fdp_checkpoint(root / "env", env=True, priority="prop,env-state>vision"),
        "env unused": fdp_checkpoint(root / "env_unused", env=True, priority="prop>vision", phase="base"),
        "int8": fdp_checkpoint(root / "int8", inference_quantization="int8"),
    }


def test_a_checkpoint_that_fits_the_robot_passes(fr3, checkpoints):
    robot, _ = fr3
    features = map_robot_keys_to_lerobot_features(robot)  # cameras 24 x 32; the checkpoint's 16 x 16: resized
    assert robot_mismatches(saved_config(checkpoints["fits"]), features) == []
    # An ENV feature its phase does not read (a prop>vision base reads observation.state only).
    assert robot_mismatches(saved_config(checkpoints["env unused"]), features) == []
    with_action = {**features, "action": {"dtype": "float32", "shape": (8,), "names": list(robot.action_features)}}
    assert robot_mismatches(saved_config(checkpoints["fits"]), with_action) == []


def test_a_checkpoint_that_does_not_fit_the_robot_is_named(fr3, checkpoints):
    robot, _ = fr3
    features = map_robot_keys_to_lerobot_features(robot)
    with_action = {**features, "action": {"dtype": "float32", "shape": (8,), "names": list(robot.action_features)}}
    with pytest.raises(ValueError) as refused:
        check_robot_fits(saved_config(checkpoints["front"]), features, "ck")
    message = str(refused.value)
    assert message.startswith("checkpoint 'ck' does not fit the robot: ")
    assert "checkpoint expects observation.images.front (3, 16, 16), which the robot does not send" in message
    assert "the robot sends observation.images.wrist (24, 32, 3), for which the checkpoint has no image feature" in message
    assert "The robot sends: observation.state (8,), observation.images.wrist (24, 32, 3)" in message
    assert robot_mismatches(saved_config(checkpoints["state 7, action 7"]), with_action) == [
        "observation.state: checkpoint (7,), robot (8,)", "action: checkpoint 7, robot 8"]
    gray = robot_mismatches(saved_config(checkpoints["gray"]), features)
    assert gray == [f"observation.images.{c}: checkpoint 1 channels (1, 16, 16), robot 3 channels (H, W, C) (24, 32, 3)"
                    for c in ("wrist", "static")]
    assert robot_mismatches(saved_config(checkpoints["env"]), features) == [
        ("checkpoint expects observation.environment_state (4,), which LeRobot's policy server never passes (only "
         "observation.state and the cameras)")]
    no_state = {key: f for key, f in features.items() if key != "observation.state"}
    assert "the robot sends no observation.state" in robot_mismatches(saved_config(checkpoints["fits"]), no_state)[0]


def test_int8_on_another_device_than_the_cpu_is_refused_naming_both(checkpoints):
    config = saved_config(checkpoints["int8"])
    for device in ("cuda", "cuda:1", "mps"):
        with pytest.raises(ValueError, match=rf"checkpoint 'ck' has inference_quantization=int8 \(its config.json\), "
                                             rf"which runs on a CPU only, but the client asked for "
                                             rf"--policy_device={device}: serve it with --policy_device=cpu"):
            check_served_device(config, device, "ck")
    check_served_device(config, "cpu", "ck")
    check_served_device(saved_config(checkpoints["fits"]), "cuda", "ck")  # float32 on a GPU: LeRobot's business


def test_int8_copies_are_never_rebuilt_off_the_cpu(checkpoints):
    """LeRobot's server loads the policy on the CPU (Int8Inference checked there), then moves it to
    --policy_device; the int8 copies, rebuilt from the moved weights at the next chunk, refuse instead.
    (No GPU here: the meta device stands for it; the GPU check runs the same on CUDA.)"""
    policy = FDPPolicy.from_pretrained(checkpoints["int8"])
    assert policy.model.inference_weights is not None
    with policy.model.inference_weights.swapped(policy.model):  # on the CPU: built and swapped in
        pass
    policy.to("meta")
    with (pytest.raises(RuntimeError, match=r"--policy.inference_quantization=int8 runs on a CPU only, but the "
                                            r"policy's weights are on meta .*--policy_device=meta"),
          policy.model.inference_weights.swapped(policy.model)):
        pass
    from torch import nn

    from lerobot_fdp.policy import quantization

    assert all(type(m) is nn.Linear for m in quantization.denoising_linears(policy.model).values())  # nothing swapped in


# --- binding -----------------------------------------------------------------------------------------------


def test_the_server_binds_loopback_unless_told_and_warns_otherwise():
    assert with_default_host(["--port=8080"]) == ["--host=127.0.0.1", "--port=8080"]
    assert with_default_host(["--host=0.0.0.0", "--port=1"]) == ["--host=0.0.0.0", "--port=1"]
    assert with_default_host(["--host", "10.0.0.2"]) == ["--host", "10.0.0.2"]
    assert with_default_host(["--config_path=server.yaml"]) == ["--config_path=server.yaml"]
    for host in ("127.0.0.1", "localhost", "127.0.1.1", "::1", "[::1]"):
        assert is_loopback(host) and exposure_warning(host, 8080) is None, host
    for host in ("0.0.0.0", "::", "", "192.168.1.5", "gpu-box"):
        warning = exposure_warning(host, 8080)
        assert not is_loopback(host) and "no authentication and no encryption" in warning, host
        assert "ssh -N -L 8080:127.0.0.1:8080" in warning and "--host=127.0.0.1" in warning


# --- end to end: the real CheckedPolicyServer on loopback (in this process) -------------------------------------


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """CheckedPolicyServer inside fdp_admitted, on a free 127.0.0.1 port; yields (stub, servicer class, lerobot's
    policy_server module). Stopped at the module's end (and with this process)."""
    import grpc
    from lerobot.async_inference.configs import PolicyServerConfig
    from lerobot.transport import services_pb2_grpc

    root, cwd = logging.getLogger(), os.getcwd()
    handlers, level = root.handlers[:], root.level
    os.chdir(tmp_path_factory.mktemp("server"))  # LeRobot's server module writes logs/ where it is imported
    try:
        from lerobot_fdp.deploy.policy_server import fdp_admitted

        with fdp_admitted() as lerobot_server:
            root.handlers[:] = handlers  # LeRobot's import replaced them (init_logging)
            root.setLevel(level)
            os.chdir(cwd)
            port = free_port()
            servicer = lerobot_server.PolicyServer(PolicyServerConfig(host="127.0.0.1", port=port, fps=10))
            server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
            services_pb2_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
            server.add_insecure_port(f"127.0.0.1:{port}")
            server.start()
            channel = grpc.insecure_channel(f"127.0.0.1:{port}")
            try:
                yield services_pb2_grpc.AsyncInferenceStub(channel), servicer, lerobot_server
            finally:
                channel.close()
                server.stop(grace=None)
    finally:
        os.chdir(cwd)
        root.handlers[:] = handlers
        root.setLevel(level)


def send_instructions(stub, data: bytes):
    from lerobot.transport import services_pb2

    stub.Ready(services_pb2.Empty(), timeout=30)
    return stub.SendPolicyInstructions(services_pb2.PolicySetup(data=data), timeout=60)


def send_observation(stub, data: bytes):
    from lerobot.transport import services_pb2
    from lerobot.transport.utils import send_bytes_in_chunks

    return stub.SendObservations(send_bytes_in_chunks(data, services_pb2.Observation), timeout=30)


def refusal(call, *args):
    import grpc

    with pytest.raises(grpc.RpcError) as error:
        call(*args)
    return error.value.code(), error.value.details()


@pytest.mark.parametrize("name", list(REFUSED_NAME))
def test_the_server_refuses_code_on_both_endpoints_and_runs_none(served, name, tmp_path, fr3, caplog):
    import grpc

    stub, _, _ = served
    robot, raw = fr3
    marker = tmp_path / "marker"
    payload = touching(marker)[name]
    config, observation = client_messages(robot, raw)
    config.lerobot_features = {**config.lerobot_features, "x": payload}
    observation.observation["wrist"] = payload
    with caplog.at_level(logging.ERROR, logger="policy_server"):
        for call, data, endpoint in [(send_instructions, pickle.dumps(payload), "SendPolicyInstructions"),
                                     (send_instructions, pickle.dumps(config), "SendPolicyInstructions"),
                                     (send_observation, pickle.dumps(payload), "SendObservations"),
                                     (send_observation, pickle.dumps(observation), "SendObservations")]:
            code, details = refusal(call, stub, data)
            assert code == grpc.StatusCode.INVALID_ARGUMENT and re.search(REFUSED_NAME[name], details), details
            assert not marker.exists(), endpoint
            logged = caplog.text
            assert f"Refusing a {endpoint} message from ipv4:127.0.0.1:" in logged and re.search(REFUSED_NAME[name], logged)
            caplog.clear()


def test_the_server_takes_a_real_observation_and_refuses_what_does_not_fit(served, fr3, checkpoints):
    import grpc

    stub, _, lerobot_server = served
    robot, raw = fr3
    _, observation = client_messages(robot, raw)
    send_observation(stub, pickle.dumps(observation))  # accepted: queued for the policy
    # A checkpoint that does not fit: refused before LeRobot loads it, every mismatch named.
    config, _ = client_messages(robot, raw, checkpoints["front"])
    code, details = refusal(send_instructions, stub, pickle.dumps(config))
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert f"checkpoint '{checkpoints['front']}' does not fit the robot: checkpoint expects observation.images.front" \
        in details and "the robot sends observation.images.wrist (24, 32, 3)" in details
    # An int8 checkpoint asked for on a GPU.
    config, _ = client_messages(robot, raw, checkpoints["int8"], device="cuda")
    code, details = refusal(send_instructions, stub, pickle.dumps(config))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "inference_quantization=int8" in details
    assert "--policy_device=cuda" in details
    assert lerobot_server.pickle is wire.SERVER_PICKLE


def test_checked_server_serves_only_with_the_safe_loader_in_place_and_warns_off_loopback(served, caplog):
    from lerobot.async_inference.configs import PolicyServerConfig

    _, _, lerobot_server = served
    server_class = lerobot_server.PolicyServer
    with caplog.at_level(logging.WARNING, logger="policy_server"):
        server_class(PolicyServerConfig(host="0.0.0.0", port=8080))  # built, never bound
    assert "NOT PROTECTED: listening on 0.0.0.0:8080" in caplog.text and "ssh -N -L 8080:127.0.0.1:8080" in caplog.text
    original, lerobot_server.pickle = lerobot_server.pickle, pickle
    try:
        with pytest.raises(RuntimeError, match=r"serves only inside .*fdp_admitted"):
            server_class(PolicyServerConfig(host="127.0.0.1", port=8080))
    finally:
        lerobot_server.pickle = original


# --- end to end: the real command and the real client (slow) -------------------------------------------------


@pytest.mark.slow
def test_the_command_binds_loopback_refuses_code_and_the_client_names_a_misfit(fr3, checkpoints, tmp_path):
    """``lerobot-fdp-policy-server`` without --host listens on 127.0.0.1; payloads refused on both endpoints;
    ``lerobot-fdp-robot-client`` with a checkpoint whose cameras are not the robot's prints why and exits 2."""
    import grpc

    from benchmarks.harness.fr3_async import client_command, env, start_client, wait_for

    port, log = free_port(), tmp_path / "server.log"
    with open(log, "w") as out:  # `timeout`: the server ends by itself should this test not end it
        server = subprocess.Popen(["timeout", "300", sys.executable, "-m", "lerobot_fdp.deploy.policy_server",
                                   f"--port={port}", "--fps=10"], cwd=tmp_path, env=env(), stdout=out,
                                  stderr=subprocess.STDOUT)
    try:
        assert wait_for(lambda: "PolicyServer started on" in log.read_text() or server.poll() is not None, 120)
        assert f"PolicyServer started on 127.0.0.1:{port}" in log.read_text(), log.read_text()[-3000:]
        channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        from lerobot.transport import services_pb2_grpc

        stub = services_pb2_grpc.AsyncInferenceStub(channel)
        marker = tmp_path / "marker"
        for call in (send_instructions, send_observation):
            code, details = refusal(call, stub, pickle.dumps(touching(marker)["os.system"]))
            assert code == grpc.StatusCode.INVALID_ARGUMENT and "posix.system" in details
        channel.close()
        assert not marker.exists()
        command = client_command(checkpoints["front"], port, 10, image_hw=IMAGE_HW)
        client, client_log = start_client(command, tmp_path, "client")
        client.wait(timeout=120)
        text = client_log.read_text()
        assert client.returncode == 2, text[-3000:]
        assert "could not start" in text and "does not fit the robot" in text, text[-3000:]
        assert "checkpoint expects observation.images.front (3, 16, 16)" in text
        served_log = log.read_text()
        assert "Refusing a SendObservations message" in served_log and "Refusing the policy" in served_log
        assert "NOT PROTECTED" not in served_log
    finally:
        server.terminate()  # `timeout` passes it on to the server
        server.wait(timeout=30)
