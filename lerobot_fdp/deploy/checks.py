"""What the policy server and the robot client refuse before any episode starts.

Both reach into LeRobot's async-inference internals (``SUPPORTED_POLICIES``, ``PolicyServer`` and
``RobotClient`` methods), so both run only on the LeRobot versions they were checked and tested on
(``TESTED_LEROBOT_VERSIONS``: 0.6.1, and main at 0.6.2, whose ``async_inference`` has 0.6.1's server, policy
gate and ``RobotClient`` class; ``docs/lerobot-versions.md``).
"""

from __future__ import annotations

import ipaddress
import json
from pathlib import Path

from lerobot_fdp.lerobot_version import TESTED_LEROBOT_VERSION, TESTED_LEROBOT_VERSIONS
from lerobot_fdp.policy.checkpoint_files import CONFIG_NAME, find_checkpoint_file

ASYNC_EXTRA_HINT = "pip install 'lerobot_policy_fdp[async]'"
DEFAULT_HOST = "127.0.0.1"  # lerobot-fdp-policy-server's, without --host (LeRobot's own: "localhost")
OBS_STATE, OBS_IMAGES, OBS_ENV_STATE, ACTION = (
    "observation.state", "observation.images.", "observation.environment_state", "action")


def start_async_command(program: str) -> None:
    """What both commands do first: exit naming the problem on another LeRobot or without LeRobot's async
    extra, then register the installed plugins (the ``fdp`` policy, the ``fr3`` robot, ...)."""
    try:
        check_lerobot_version(program)
    except RuntimeError as e:
        raise SystemExit(f"{program}: {e}") from None
    try:
        import grpc  # noqa: F401
    except ImportError:
        raise SystemExit(f"{program} needs LeRobot's async extra (grpcio, protobuf): {ASYNC_EXTRA_HINT}") from None
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()


def check_lerobot_version(program: str, installed: str | None = None) -> None:
    """Raise RuntimeError naming both versions unless LeRobot is one of ``TESTED_LEROBOT_VERSIONS``."""
    if installed is None:
        import lerobot

        installed = lerobot.__version__
    if installed not in TESTED_LEROBOT_VERSIONS:
        raise RuntimeError(
            f"{program} was written for LeRobot {TESTED_LEROBOT_VERSION}, but LeRobot {installed} is installed: "
            f"it relies on LeRobot's async-inference internals, checked on LeRobot {', '.join(TESTED_LEROBOT_VERSIONS)} "
            f"only, which {installed} may not share. Install lerobot=={TESTED_LEROBOT_VERSION}."
        )


def checkpoint_config(pretrained_name_or_path: str) -> Path:
    """The checkpoint's config.json: in the directory itself (LeRobot's server loads that folder, so
    unlike ``--policy.base_path`` neither a run folder nor ``checkpoints/last`` is looked into), else from
    the Hub repo of that name; ValueError naming the checkpoint if it has none."""
    path = Path(pretrained_name_or_path).expanduser()
    if path.is_dir():
        config = find_checkpoint_file(path, CONFIG_NAME, nested=False)
        if config is None:
            raise ValueError(f"checkpoint '{pretrained_name_or_path}' (--pretrained_name_or_path) has no {CONFIG_NAME}: "
                             "expected a policy directory as lerobot-train writes it (.../pretrained_model)")
        return config
    if path.exists():
        raise ValueError(f"checkpoint '{pretrained_name_or_path}' (--pretrained_name_or_path) is a file; expected a "
                         "policy directory (.../pretrained_model) or a Hub repo id")
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import (
        EntryNotFoundError,
        HfHubHTTPError,
        LocalEntryNotFoundError,
    )

    try:
        return Path(hf_hub_download(repo_id=pretrained_name_or_path, filename=CONFIG_NAME))
    except (ValueError, EntryNotFoundError, HfHubHTTPError, LocalEntryNotFoundError, OSError) as e:
        # ValueError: HFValidationError, a name that cannot be a repo id (e.g. an absolute path)
        raise ValueError(f"checkpoint '{pretrained_name_or_path}' (--pretrained_name_or_path) does not exist: no such "
                         f"directory, and no Hub repo of that name ({type(e).__name__})") from e


def check_policy_request(policy_type: str, pretrained_name_or_path: str, supported: list[str]) -> dict:
    """The checkpoint's config.json (a dict); ValueError naming the flag, the checkpoint and what was
    expected unless ``policy_type`` is served and the checkpoint exists and holds a policy of that type."""
    if policy_type not in supported:
        raise ValueError(f"--policy_type={policy_type!r} is not served; accepted values: {', '.join(supported)}")
    config = checkpoint_config(pretrained_name_or_path)
    try:
        saved = json.loads(config.read_text())
        found = saved.get("type")
    except (OSError, json.JSONDecodeError, AttributeError) as e:
        raise ValueError(f"checkpoint '{pretrained_name_or_path}': {config} is not a policy config ({e})") from e
    if found != policy_type:
        raise ValueError(f"checkpoint '{pretrained_name_or_path}' holds a policy of type '{found}' (its {CONFIG_NAME}), "
                         f"but the client asked for --policy_type={policy_type}")
    return saved


def _shape(feature: dict) -> tuple:
    return tuple(feature.get("shape") or ())


def _required_inputs(config: dict) -> dict[str, dict]:
    """{key: config.json feature} of the inputs the checkpoint's policy reads: for FDP the keys of its
    priority that its phase uses (a base reads its prioritised group), for another policy every input."""
    inputs = {key: feature for key, feature in (config.get("input_features") or {}).items()
              if isinstance(feature, dict)}
    if config.get("type") != "fdp" or "priority" not in config:
        return inputs
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_fdp.policy.priority import parse_priority

    try:
        features = {key: PolicyFeature(FeatureType[f["type"]], _shape(f)) for key, f in inputs.items()}
        priority = parse_priority(config["priority"], features)
    except (KeyError, ValueError, TypeError):  # loading the policy names what is wrong with it
        return inputs
    used = priority.prioritized if config.get("phase", "base") == "base" else priority.all_keys
    return {key: inputs[key] for key in used}


def robot_mismatches(config: dict, lerobot_features: dict, rename_map: dict | None = None) -> list[str]:
    """What LeRobot 0.6.1's server would fail on (or feed the policy wrongly) serving the checkpoint whose
    config.json is ``config`` to a robot whose features are ``lerobot_features`` (``RemotePolicyConfig``'s,
    which the client builds with ``map_robot_keys_to_lerobot_features``: ``observation.state`` with the
    joint names, ``observation.images.<camera>`` of shape (H, W, C); with an ``action`` entry, the robot's
    action width is compared too). Empty if it fits.

    As LeRobot's server passes them (``raw_observation_to_observation``): ``observation.state`` always
    (its absence fails every observation), every robot camera resized to the H x W of the checkpoint's
    feature of that key (so another H x W fits, another key or channel count does not), then renamed by
    ``rename_map``; never ``observation.environment_state``."""
    rename_map = rename_map or {}
    checkpoint_inputs = {key: f for key, f in (config.get("input_features") or {}).items() if isinstance(f, dict)}
    checkpoint_images = {key for key, f in checkpoint_inputs.items() if f.get("type") == "VISUAL"}
    robot = {key: f for key, f in lerobot_features.items() if isinstance(f, dict)}
    robot_images = {key: _shape(f) for key, f in robot.items() if key.startswith(OBS_IMAGES)}
    sent = {rename_map.get(key, key): _shape(f) for key, f in robot.items() if key.startswith(OBS_IMAGES)}
    problems = []
    if OBS_STATE in robot:
        sent[rename_map.get(OBS_STATE, OBS_STATE)] = _shape(robot[OBS_STATE])
    else:
        problems.append(f"the robot sends no {OBS_STATE} (no joint features), which LeRobot's server reads "
                        "from every observation")
    for key, feature in _required_inputs(config).items():
        expected = _shape(feature)
        if key not in sent:
            never = (", which LeRobot's policy server never passes (only observation.state and the cameras)"
                     if key == OBS_ENV_STATE else ", which the robot does not send")
            problems.append(f"checkpoint expects {key} {expected}{never}")
        elif feature.get("type") == "VISUAL":
            robot_channels = sent[key][-1] if sent[key] else None
            if expected and robot_channels != expected[0]:
                problems.append(f"{key}: checkpoint {expected[0]} channels {expected}, robot {robot_channels} "
                                f"channels (H, W, C) {sent[key]}")
        elif expected and sent[key] and tuple(sent[key]) != expected:
            problems.append(f"{key}: checkpoint {expected}, robot {sent[key]}")
    for key, shape in robot_images.items():
        if key not in checkpoint_images:
            problems.append(f"the robot sends {key} {shape}, for which the checkpoint has no image feature "
                            "(LeRobot's server sizes each camera by the checkpoint's feature of its key)")
    action = _shape((config.get("output_features") or {}).get(ACTION) or {})
    robot_action = robot.get(ACTION)
    if robot_action is not None and action:
        width = len(robot_action.get("names") or ()) or (_shape(robot_action) or (None,))[0]
        if width != action[0]:
            problems.append(f"action: checkpoint {action[0]}, robot {width}")
    return problems


def check_robot_fits(config: dict, lerobot_features: dict, pretrained_name_or_path: str,
                     rename_map: dict | None = None) -> None:
    """Raise ValueError naming each mismatch (:func:`robot_mismatches`) and what the robot sends."""
    problems = robot_mismatches(config, lerobot_features, rename_map)
    if problems:
        sends = ", ".join(f"{key} {_shape(f)}" for key, f in lerobot_features.items() if isinstance(f, dict))
        raise ValueError(f"checkpoint '{pretrained_name_or_path}' does not fit the robot: {'; '.join(problems)}. "
                         f"The robot sends: {sends or 'nothing'}")


def check_served_device(config: dict, device: str, pretrained_name_or_path: str) -> None:
    """Raise ValueError naming --policy_device and inference_quantization where an int8 checkpoint would be
    moved off the CPU (LeRobot's server moves the loaded policy to the client's --policy_device)."""
    if config.get("inference_quantization") != "int8":
        return
    if str(device).split(":")[0].strip().lower() != "cpu":
        raise ValueError(f"checkpoint '{pretrained_name_or_path}' has inference_quantization=int8 (its {CONFIG_NAME}), "
                         f"which runs on a CPU only, but the client asked for --policy_device={device}: serve it "
                         "with --policy_device=cpu, or set inference_quantization to none in its config.json for "
                         f"{device}")


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` listens on this machine only ("localhost", 127.0.0.0/8, ::1)."""
    host = host.strip().strip("[]")
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to any interface
        return False


def exposure_warning(host: str, port: int) -> str | None:
    """The warning for a server listening beyond this machine; None on a loopback address."""
    if is_loopback(host):
        return None
    return (f"listening on {host}:{port}, which other machines can reach. LeRobot's async-inference protocol has "
            "no authentication and no encryption: anyone who reaches this port can make the server load any "
            "checkpoint path or Hub repo of a served type, stream it observations and read its actions, and anyone "
            "on the path can read or alter both (the robot executes the actions it receives). Prefer the "
            f"default --host={DEFAULT_HOST} and an SSH tunnel from the robot's machine: "
            f"`ssh -N -L {port}:127.0.0.1:{port} <this-gpu-box>`, then --server_address=127.0.0.1:{port} "
            "(docs/deploy.md)")
