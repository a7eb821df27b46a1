"""LeRobot's ``PolicyServer`` checking the checkpoint a client names before LeRobot loads it.

Importing this imports LeRobot's async-inference server (grpcio; its logger writes ``logs/`` in the current
directory): :mod:`.policy_server` imports it only after the version gate.
"""

from __future__ import annotations

import pickle  # nosec: LeRobot's own wire format; the server trusts its client as LeRobot's does

import grpc
from lerobot.async_inference.constants import SUPPORTED_POLICIES
from lerobot.async_inference.helpers import RemotePolicyConfig
from lerobot.async_inference.policy_server import PolicyServer

from lerobot_fdp.deploy.checks import check_policy_request


class CheckedPolicyServer(PolicyServer):
    """``SendPolicyInstructions`` refuses, with a message the client receives (gRPC ``INVALID_ARGUMENT``):
    a policy type that is not served, a checkpoint that does not exist, one of another policy type; and
    reports a policy that fails to load (``FAILED_PRECONDITION``) instead of gRPC's bare "Exception calling
    application". Everything else is LeRobot's: ``get_policy_class(type).from_pretrained``, the
    checkpoint's pre/post-processors and, per observation, ``policy.predict_action_chunk``."""

    def SendPolicyInstructions(self, request, context):
        if self.running:  # LeRobot's server ignores the instructions otherwise
            specs = pickle.loads(request.data)  # nosec
            if isinstance(specs, RemotePolicyConfig):  # LeRobot raises its TypeError otherwise
                try:
                    check_policy_request(specs.policy_type, specs.pretrained_name_or_path, SUPPORTED_POLICIES)
                except ValueError as e:
                    self.logger.error(f"Refusing the policy from {context.peer()}: {e}")
                    context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
        try:
            return super().SendPolicyInstructions(request, context)
        except Exception as e:  # noqa: BLE001  (whatever LeRobot's loading raised goes to the client)
            message = f"loading the policy failed: {type(e).__name__}: {e}"
            self.logger.error(message)
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, message)
