"""LeRobot's ``PolicyServer`` decoding what clients send without running it, and checking the checkpoint a
client names before LeRobot loads it.

Importing this imports LeRobot's async-inference server (grpcio; its logger writes ``logs/`` in the current
directory): :mod:`.policy_server` imports it only after the version gate.
"""

from __future__ import annotations

import grpc
from lerobot.async_inference import policy_server as lerobot_server
from lerobot.async_inference.constants import SUPPORTED_POLICIES
from lerobot.async_inference.policy_server import PolicyServer

from lerobot_fdp.deploy import wire
from lerobot_fdp.deploy.checks import (
    check_policy_request,
    check_robot_fits,
    check_served_device,
    exposure_warning,
)


class CheckedPolicyServer(PolicyServer):
    """LeRobot's server, except:

    - what clients send is unpickled by :mod:`.wire` (only the globals LeRobot's messages hold; anything
      else is refused, logged with the peer, and the call aborted with gRPC ``INVALID_ARGUMENT`` before
      any of it runs): here for ``SendPolicyInstructions``, and inside LeRobot's own handlers through
      ``wire.SERVER_PICKLE``, which ``policy_server.fdp_admitted`` puts in place of LeRobot's server
      module's ``pickle`` (so this class serves only inside it);
    - ``SendPolicyInstructions`` refuses (``INVALID_ARGUMENT``, a message the client receives) a policy type
      that is not served, a checkpoint that does not exist or is of another policy type, one that does not
      fit the robot (its inputs or action against the client's ``lerobot_features``), an int8 checkpoint
      asked for on another device than the CPU; and reports a policy that fails to load
      (``FAILED_PRECONDITION``) instead of gRPC's bare "Exception calling application";
    - it warns, at start, when it listens beyond this machine.

    Everything else is LeRobot's: ``get_policy_class(type).from_pretrained``, the checkpoint's
    pre/post-processors and, per observation, ``policy.predict_action_chunk``."""

    def __init__(self, config):
        if lerobot_server.pickle is not wire.SERVER_PICKLE:
            raise RuntimeError("CheckedPolicyServer serves only inside lerobot_fdp.deploy.policy_server.fdp_admitted(), "
                               "which makes LeRobot's server handlers unpickle with lerobot_fdp.deploy.wire")
        super().__init__(config)
        warning = exposure_warning(config.host, config.port)
        if warning:
            self.logger.warning(f"NOT PROTECTED: {warning}")

    def _refuse(self, context, what: str, error: Exception, code=grpc.StatusCode.INVALID_ARGUMENT):
        self.logger.error(f"Refusing {what} from {context.peer()}: {error}")
        context.abort(code, str(error))  # raises: the handler ends here

    def SendPolicyInstructions(self, request, context):
        if self.running:  # LeRobot's server ignores the instructions otherwise
            try:
                specs = wire.loads_policy_instructions(request.data)
            except wire.RefusedPayload as e:
                self._refuse(context, "a SendPolicyInstructions message", e)
            try:
                path = specs.pretrained_name_or_path
                config = check_policy_request(specs.policy_type, path, SUPPORTED_POLICIES)
                check_robot_fits(config, specs.lerobot_features, path, specs.rename_map)
                check_served_device(config, specs.device, path)
            except ValueError as e:
                self._refuse(context, "the policy", e)
        try:
            with wire.expecting(wire.POLICY_INSTRUCTIONS):
                return super().SendPolicyInstructions(request, context)
        except Exception as e:  # noqa: BLE001  (whatever LeRobot's loading raised goes to the client)
            message = f"loading the policy failed: {type(e).__name__}: {e}"
            self.logger.error(message)
        context.abort(grpc.StatusCode.FAILED_PRECONDITION, message)

    def SendObservations(self, request_iterator, context):
        try:
            with wire.expecting(wire.OBSERVATION):
                return super().SendObservations(request_iterator, context)
        except wire.RefusedPayload as e:
            error = e
        self._refuse(context, "a SendObservations message", error)
