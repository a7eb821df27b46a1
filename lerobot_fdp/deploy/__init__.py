"""Serving FDP with LeRobot's async inference (``lerobot.async_inference``, ``pip install lerobot_policy_fdp[async]``).

``lerobot-fdp-policy-server`` (:mod:`.policy_server`) is LeRobot's policy server admitting ``fdp``;
``lerobot-fdp-robot-client`` (:mod:`.robot_client`) is LeRobot's robot client with a watchdog that holds the
robot, fails the episode and exits when the server goes away. :mod:`.checks` holds what both refuse on.
Nothing here is imported by ``import lerobot_fdp``.
"""
