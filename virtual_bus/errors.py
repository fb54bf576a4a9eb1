"""One exception tree for the virtual_bus package (the stand-ins for hardware)."""
from __future__ import annotations


class VirtualBusError(Exception):
    """Base class of every error raised by the virtual_bus package."""


class PlantError(VirtualBusError):
    """The emulated arm cannot advance: non-finite torque or state, bad step or duration."""


# --- userspace CAN bus (wire, hub, HubBus, faults) ------------------------------------------
# Mixed with builtins / python-can exceptions so callers that only know python-can still catch
# them (a HubBus is a python-can Bus: drivers catch can.CanError).
import can as _can  # noqa: E402  (kept below the controller-model author's classes)


class WireDecodeError(VirtualBusError, ValueError):
    """A datagram is not a valid SocketCAN can_frame / canfd_frame; the message says which field."""


class WireEncodeError(VirtualBusError, ValueError):
    """A can.Message cannot be put on the wire (id out of range, too much data for the format)."""


class FaultSpecError(VirtualBusError, ValueError):
    """A fault configuration or `KIND[:ARGS]` spec is invalid; the message names the field."""


class HubError(VirtualBusError):
    """The hub cannot start or run (socket path in use, bad parameter)."""


class HubInitError(VirtualBusError, _can.CanInitializationError):
    """A HubBus could not join its hub (no answer, or the hub cannot do what was asked)."""


class HubNotFoundError(HubInitError):
    """No hub listens at the socket path a HubBus was asked to connect to."""


class HubConnectionLost(VirtualBusError, _can.CanOperationError):
    """The hub went away (or closed this client) while the bus was in use."""


class HubTimeoutError(VirtualBusError, _can.CanOperationError, _can.CanTimeoutError):
    """The hub did not answer (handshake, stats request, transmit buffer) in time."""
