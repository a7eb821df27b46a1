"""Unpickling LeRobot's async-inference messages without running what they name.

LeRobot 0.6.1's async protocol carries Python pickles: the robot client pickles a ``RemotePolicyConfig``
(``SendPolicyInstructions``) and ``TimedObservation``\\ s (``SendObservations``), the server pickles a list of
``TimedAction`` (``GetActions``), and each side ``pickle.loads`` what arrives. A pickle names the callables
its loading calls (``__reduce__``), so a payload naming ``os.system`` runs a shell command on the side that
loads it. :class:`WireUnpickler` resolves only the globals those messages hold (:func:`allowed_globals`,
listed from pickles of real messages with ``pickletools.genops``) and refuses every other one, naming it,
before anything is called; a tensor's storage, which torch pickles as ``torch.save`` bytes loaded with
``weights_only=False``, is loaded with ``torch.load(weights_only=True)`` instead.

:data:`SERVER_PICKLE` stands in for the ``pickle`` module inside LeRobot's ``policy_server`` module while
``lerobot-fdp-policy-server`` runs (``policy_server.fdp_admitted``): LeRobot's own handlers then decode with
it. :func:`loads_actions` is the client side's loader for the server's answers.
"""

from __future__ import annotations

import functools
import io
import pickle  # nosec: only pickle.Unpickler with find_class restricted, and pickle.dumps
import threading
import types
from contextlib import contextmanager

POLICY_INSTRUCTIONS, OBSERVATION, ACTIONS = "SendPolicyInstructions", "SendObservations", "GetActions"
HELPERS = "lerobot.async_inference.helpers"
# What each message holds at the top (ACTIONS: a list of them), a class of LeRobot's HELPERS module.
TOP = {POLICY_INSTRUCTIONS: "RemotePolicyConfig", OBSERVATION: "TimedObservation", ACTIONS: "TimedAction"}


class RefusedPayload(pickle.UnpicklingError):
    """A message that is not what LeRobot's async protocol carries; nothing it names was called."""


def _storage_from_bytes(data):
    """``torch.storage._load_from_bytes`` (a tensor's storage, pickled as legacy ``torch.save`` bytes),
    loaded by torch's ``weights_only`` unpickler instead of the unrestricted one torch's own uses."""
    import torch

    if not isinstance(data, bytes):
        raise RefusedPayload(f"refused a tensor storage: it must be bytes, got {type(data).__name__}")
    try:
        storage = torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")
    except Exception as e:  # noqa: BLE001  (weights_only's UnpicklingError, or a malformed stream)
        raise RefusedPayload(f"refused a tensor storage that torch's weights_only loader rejects: {type(e).__name__}: "
                             f"{_weights_only_reason(str(e))}") from None
    if not isinstance(storage, torch.storage.TypedStorage):
        raise RefusedPayload(f"refused a tensor storage: it must hold a torch storage, got {type(storage).__name__}")
    return storage


def _weights_only_reason(message: str) -> str:
    """The reason in torch's weights_only error, without its advice to load with weights_only=False."""
    lines = [line.strip() for line in message.splitlines() if line.strip()]
    kept = [line.split("WeightsUnpickler error:", 1)[-1].strip() for line in lines
            if not line.startswith(("Weights only load failed", "Check the documentation"))]
    return " ".join(line for line in kept if line) or (lines[0] if lines else "")


@functools.cache
def allowed_globals() -> dict[str, dict[tuple[str, str], object]]:
    """{message: {(module, name): the object it resolves to}}: every global a pickle of that message holds."""
    import collections

    import numpy as np
    import torch._utils
    from lerobot.async_inference.helpers import (
        RemotePolicyConfig,
        TimedAction,
        TimedObservation,
    )
    from numpy._core import multiarray, numeric

    tensor = {
        ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,  # torch.Tensor.__reduce_ex__
        ("torch.storage", "_load_from_bytes"): _storage_from_bytes,  # its storage (see _storage_from_bytes)
        ("collections", "OrderedDict"): collections.OrderedDict,  # _rebuild_tensor_v2's backward_hooks argument
    }
    array = {  # numpy >= 2 names them numpy._core, numpy 1.x numpy.core: a client may run either
        **{(f"numpy.{core}.multiarray", "_reconstruct"): multiarray._reconstruct for core in ("_core", "core")},
        **{(f"numpy.{core}.multiarray", "scalar"): multiarray.scalar for core in ("_core", "core")},
        **{(f"numpy.{core}.numeric", "_frombuffer"): numeric._frombuffer for core in ("_core", "core")},
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
    }
    return {
        POLICY_INSTRUCTIONS: {(HELPERS, "RemotePolicyConfig"): RemotePolicyConfig},
        OBSERVATION: {(HELPERS, "TimedObservation"): TimedObservation, **tensor, **array},
        ACTIONS: {(HELPERS, "TimedAction"): TimedAction, **tensor},
    }


def _fields(message: str) -> dict[str, tuple[type, ...]]:
    """{field: accepted types} of the dataclass a message holds, as LeRobot's client and server build it."""
    import torch

    number = (int, float)
    return {
        POLICY_INSTRUCTIONS: {"policy_type": (str,), "pretrained_name_or_path": (str,), "lerobot_features": (dict,),
                              "actions_per_chunk": (int,), "device": (str,), "rename_map": (dict,)},
        OBSERVATION: {"timestamp": number, "timestep": (int,), "observation": (dict,), "must_go": (bool,)},
        ACTIONS: {"timestamp": number, "timestep": (int,), "action": (torch.Tensor,)},
    }[message]


class WireUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` resolving only ``allowed``; any other global raises :class:`RefusedPayload`
    naming it, before the payload can call it (``find_class`` is how a pickle reaches any callable)."""

    def __init__(self, file, allowed: dict[tuple[str, str], object], message: str):
        super().__init__(file)
        self._allowed, self._message = allowed, message

    def find_class(self, module, name):
        try:
            return self._allowed[(module, name)]
        except (KeyError, TypeError):
            raise RefusedPayload(f"refused to unpickle the global {module}.{name}: not allowed in a {self._message} "
                                 "message (what it may hold: lerobot_fdp.deploy.wire.allowed_globals)") from None

    def persistent_load(self, pid):
        raise RefusedPayload(f"refused a persistent id in a {self._message} message")


def loads(data: bytes, message: str):
    """``data`` unpickled as ``message`` (POLICY_INSTRUCTIONS, OBSERVATION or ACTIONS), its type and fields
    checked; :class:`RefusedPayload` otherwise, with nothing the payload names called."""
    allowed = allowed_globals()[message]
    if not isinstance(data, (bytes, bytearray)):  # LeRobot's receiver returns None once the server stops
        raise RefusedPayload(f"no {message} message received (got {type(data).__name__}: the server stopped "
                             "receiving, e.g. on another client's Ready)")
    try:
        obj = WireUnpickler(io.BytesIO(data), allowed, message).load()
    except RefusedPayload:
        raise
    except Exception as e:  # noqa: BLE001  (truncated or malformed pickles raise all sorts)
        raise RefusedPayload(f"a {message} message that does not unpickle: {type(e).__name__}: {e}") from None
    top = allowed[(HELPERS, TOP[message])]
    items = obj if message == ACTIONS else [obj]
    if message == ACTIONS and not isinstance(obj, list):
        raise RefusedPayload(f"a {message} message holds a list of TimedAction, got {type(obj).__name__}")
    for item in items:
        if type(item) is not top:
            raise RefusedPayload(f"a {message} message holds a {top.__name__}, got {type(item).__name__}")
        for field, accepted in _fields(message).items():
            value = getattr(item, field, None)
            if not isinstance(value, accepted) or (accepted == (int,) and isinstance(value, bool)):
                raise RefusedPayload(f"a {message} message's {top.__name__}.{field} must be "
                                     f"{' or '.join(t.__name__ for t in accepted)}, got {type(value).__name__}")
    return obj


def loads_policy_instructions(data: bytes):
    """The ``RemotePolicyConfig`` a client sends with ``SendPolicyInstructions``."""
    return loads(data, POLICY_INSTRUCTIONS)


def loads_observation(data: bytes):
    """The ``TimedObservation`` a client sends with ``SendObservations``."""
    return loads(data, OBSERVATION)


def loads_actions(data: bytes):
    """The list of ``TimedAction`` a server answers ``GetActions`` with (for the robot client)."""
    return loads(data, ACTIONS)


_expected = threading.local()  # the message the current gRPC handler's thread decodes (see expecting)


@contextmanager
def expecting(message: str):
    """Within the block, :data:`SERVER_PICKLE` on this thread decodes ``message`` only."""
    previous = getattr(_expected, "message", None)
    _expected.message = message
    try:
        yield
    finally:
        _expected.message = previous


def _server_loads(data: bytes):
    message = getattr(_expected, "message", None)
    if message is None:  # a handler of LeRobot's that CheckedPolicyServer does not wrap: nothing to expect
        raise RefusedPayload("refused to unpickle a message outside the handlers FDP's server checks "
                             "(SendPolicyInstructions, SendObservations)")
    return loads(data, message)


# What LeRobot's policy_server module finds under its name ``pickle`` while FDP's server runs: it calls
# ``pickle.loads`` on what clients send and ``pickle.dumps`` on the action chunks it answers with.
SERVER_PICKLE = types.SimpleNamespace(loads=_server_loads, dumps=pickle.dumps, __name__=__name__ + ".SERVER_PICKLE")
