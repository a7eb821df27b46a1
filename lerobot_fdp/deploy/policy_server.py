"""``lerobot-fdp-policy-server``: LeRobot's async-inference policy server, serving FDP.

    lerobot-fdp-policy-server --host=127.0.0.1 --port=8080 --fps=10

The flags are exactly LeRobot 0.6.1's ``PolicyServerConfig`` (``--host``, ``--port``, ``--fps``,
``--inference_latency``, ``--obs_queue_timeout``): this runs LeRobot's own draccus ``serve``. Before that, in
this process only and without editing LeRobot's files, it refuses a LeRobot version it was not written for
(naming both), registers the plugins (LeRobot's server module never calls ``register_third_party_plugins``),
appends ``fdp`` to LeRobot's ``SUPPORTED_POLICIES`` list and serves with
:class:`~lerobot_fdp.deploy.checked_server.CheckedPolicyServer`, which checks the checkpoint a client names.
Robots connect with LeRobot's ``robot_client`` or ``lerobot-fdp-robot-client`` (``--policy_type=fdp``).
"""

from __future__ import annotations

import contextlib

from lerobot_fdp.deploy.checks import start_async_command

PROGRAM = "lerobot-fdp-policy-server"


@contextlib.contextmanager
def fdp_admitted():
    """LeRobot's server serving ``fdp`` through ``CheckedPolicyServer`` while inside; both undone after."""
    from lerobot.async_inference import policy_server as lerobot_server
    from lerobot.async_inference.constants import SUPPORTED_POLICIES

    from lerobot_fdp.deploy.checked_server import CheckedPolicyServer

    added = "fdp" not in SUPPORTED_POLICIES
    if added:
        SUPPORTED_POLICIES.append("fdp")  # the list object LeRobot's server module checks against
    original = lerobot_server.PolicyServer
    lerobot_server.PolicyServer = CheckedPolicyServer  # what LeRobot's serve() instantiates
    try:
        yield lerobot_server
    finally:
        lerobot_server.PolicyServer = original
        if added:
            SUPPORTED_POLICIES.remove("fdp")


def main() -> None:
    start_async_command(PROGRAM)
    with fdp_admitted() as lerobot_server:
        lerobot_server.serve()


if __name__ == "__main__":
    main()
