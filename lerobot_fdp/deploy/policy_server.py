"""``lerobot-fdp-policy-server``: LeRobot's async-inference policy server, serving FDP.

    lerobot-fdp-policy-server --port=8080 --fps=10        # listens on 127.0.0.1 only

The flags are exactly LeRobot 0.6.1's ``PolicyServerConfig`` (``--host``, ``--port``, ``--fps``,
``--inference_latency``, ``--obs_queue_timeout``): this runs LeRobot's own draccus ``serve``, except that
without ``--host`` it listens on ``127.0.0.1`` (LeRobot's default: ``localhost``), and on any other than a
loopback address it warns that the protocol has no authentication and no encryption. Before that, in this
process only and without editing LeRobot's files, it refuses a LeRobot version it was not written for
(naming both), registers the plugins (LeRobot's server module never calls ``register_third_party_plugins``),
appends ``fdp`` to LeRobot's ``SUPPORTED_POLICIES`` list, makes LeRobot's server module unpickle what clients
send with :mod:`~lerobot_fdp.deploy.wire` (only what LeRobot's messages hold: a payload naming anything else
is refused before it runs) and serves with :class:`~lerobot_fdp.deploy.checked_server.CheckedPolicyServer`,
which checks the checkpoint a client names. Robots connect with LeRobot's ``robot_client`` or
``lerobot-fdp-robot-client`` (``--policy_type=fdp``). docs/deploy.md: what is and is not protected.
"""

from __future__ import annotations

import contextlib
import sys

from lerobot_fdp.deploy.checks import DEFAULT_HOST, start_async_command

PROGRAM = "lerobot-fdp-policy-server"


@contextlib.contextmanager
def fdp_admitted():
    """LeRobot's server serving ``fdp`` through ``CheckedPolicyServer``, its handlers unpickling with
    ``wire.SERVER_PICKLE``, while inside; all undone after."""
    from lerobot.async_inference import policy_server as lerobot_server
    from lerobot.async_inference.constants import SUPPORTED_POLICIES

    from lerobot_fdp.deploy import wire
    from lerobot_fdp.deploy.checked_server import CheckedPolicyServer

    added = "fdp" not in SUPPORTED_POLICIES
    if added:
        SUPPORTED_POLICIES.append("fdp")  # the list object LeRobot's server module checks against
    original, original_pickle = lerobot_server.PolicyServer, lerobot_server.pickle
    lerobot_server.PolicyServer = CheckedPolicyServer  # what LeRobot's serve() instantiates
    lerobot_server.pickle = wire.SERVER_PICKLE  # what LeRobot's handlers call pickle.loads/dumps on
    try:
        yield lerobot_server
    finally:
        lerobot_server.PolicyServer, lerobot_server.pickle = original, original_pickle
        if added:
            SUPPORTED_POLICIES.remove("fdp")


def with_default_host(argv: list[str]) -> list[str]:
    """``argv`` with ``--host=127.0.0.1`` added unless it names a host (``--host``, or a ``--config_path``
    file, which may)."""
    if any(arg == flag or arg.startswith(flag + "=") for arg in argv for flag in ("--host", "--config_path")):
        return list(argv)
    return [f"--host={DEFAULT_HOST}", *argv]


def main() -> None:
    start_async_command(PROGRAM)
    sys.argv[1:] = with_default_host(sys.argv[1:])  # LeRobot's serve() parses sys.argv (draccus)
    with fdp_admitted() as lerobot_server:
        lerobot_server.serve()


if __name__ == "__main__":
    main()
