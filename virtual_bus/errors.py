"""One exception tree for the virtual_bus package (the stand-ins for hardware)."""
from __future__ import annotations


class VirtualBusError(Exception):
    """Base class of every error raised by the virtual_bus package."""


class PlantError(VirtualBusError):
    """The emulated arm cannot advance: non-finite torque or state, bad step or duration."""
