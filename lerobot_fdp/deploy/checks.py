"""What the policy server and the robot client refuse before any episode starts.

Both reach into LeRobot's async-inference internals (``SUPPORTED_POLICIES``, ``PolicyServer`` and
``RobotClient`` methods), so both run only on the LeRobot version they were written and tested for.
"""

from __future__ import annotations

import json
from pathlib import Path

from lerobot_fdp.lerobot_version import TESTED_LEROBOT_VERSION

CONFIG_NAME = "config.json"  # what PreTrainedPolicy.save_pretrained writes next to the weights
ASYNC_EXTRA_HINT = "pip install 'lerobot_policy_fdp[async]'"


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
    """Raise RuntimeError naming both versions unless LeRobot is ``TESTED_LEROBOT_VERSION``."""
    if installed is None:
        import lerobot

        installed = lerobot.__version__
    if installed != TESTED_LEROBOT_VERSION:
        raise RuntimeError(
            f"{program} was written for LeRobot {TESTED_LEROBOT_VERSION}, but LeRobot {installed} is installed: "
            f"it relies on LeRobot {TESTED_LEROBOT_VERSION}'s async-inference internals, which {installed} may "
            f"not share. Install lerobot=={TESTED_LEROBOT_VERSION}."
        )


def checkpoint_config(pretrained_name_or_path: str) -> Path:
    """The checkpoint's config.json: in the directory, else from the Hub repo of that name; ValueError
    naming the checkpoint if it has none."""
    path = Path(pretrained_name_or_path).expanduser()
    if path.is_dir():
        config = path / CONFIG_NAME
        if not config.is_file():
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


def check_policy_request(policy_type: str, pretrained_name_or_path: str, supported: list[str]) -> None:
    """Raise ValueError naming the flag, the checkpoint and what was expected unless ``policy_type`` is
    served and the checkpoint exists and holds a policy of that type."""
    if policy_type not in supported:
        raise ValueError(f"--policy_type={policy_type!r} is not served; accepted values: {', '.join(supported)}")
    config = checkpoint_config(pretrained_name_or_path)
    try:
        found = json.loads(config.read_text()).get("type")
    except (OSError, json.JSONDecodeError, AttributeError) as e:
        raise ValueError(f"checkpoint '{pretrained_name_or_path}': {config} is not a policy config ({e})") from e
    if found != policy_type:
        raise ValueError(f"checkpoint '{pretrained_name_or_path}' holds a policy of type '{found}' (its {CONFIG_NAME}), "
                         f"but the client asked for --policy_type={policy_type}")
