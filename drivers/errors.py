"""One exception tree for the drive side: every error a drive raises is a DriveError."""
from __future__ import annotations


class DriveError(Exception):
    """Base class of every error raised by the drivers package."""


class DriveTimeoutError(DriveError, TimeoutError):
    """A drive did not answer (state change, SDO, heartbeat, cyclic frame) in time."""


class DriveFaultError(DriveError):
    """A drive reported a fault (EMCY, statusword fault bit, MIT error code)."""

    def __init__(self, message: str, *, node: int | None = None, code: int | None = None) -> None:
        super().__init__(message)
        self.node = node
        self.code = code


class ProtocolDecodeError(DriveError, ValueError):
    """Bytes on the wire that do not decode as the frame they claim to be (wrong DLC, garbage)."""


class ConfigurationError(DriveError):
    """Drive configuration failed: SDO abort, a PDO mapping that does not read back, bad object."""
