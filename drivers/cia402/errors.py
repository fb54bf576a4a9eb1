"""CiA 402 additions to the drivers exception tree (drivers/errors.py has no encode error)."""
from __future__ import annotations

from drivers.errors import DriveError


class ProtocolEncodeError(DriveError, ValueError):
    """A value that cannot be put on the wire as the field it is meant for (out of range)."""


class TransitionError(DriveError, ValueError):
    """A CiA 402 state that cannot be entered on command (FAULT, NOT READY, ...)."""
