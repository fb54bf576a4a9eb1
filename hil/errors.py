"""One exception tree for the service."""
from __future__ import annotations


class HilError(Exception):
    """Base class of every error raised by the hil package."""

    exit_code = 1


class ConfigError(HilError, ValueError):
    """A config file is wrong; the message names the file, the field and what is allowed."""

    exit_code = 2

    def __init__(self, path: str, field: str, problem: str) -> None:
        super().__init__(f"{path}: {field}: {problem}")
        self.path = path
        self.field = field
        self.problem = problem


class RecordingError(HilError):
    """The recording could not be written or read."""


class SafetyStop(HilError):
    """The supervisor stopped the robot; the message says why."""

    exit_code = 3


class StartFailed(HilError):
    """The service could not start (bus, drives, recording): nothing was commanded.

    Exit code 4 is the one a supervisor (systemd) may restart on; every other failure needs a
    person to look first (configs/hil.service).
    """

    exit_code = 4
