"""One exception tree for the controller package."""
from __future__ import annotations


class ControllerError(Exception):
    """Base class of every error raised by the controller package."""


class ParameterError(ControllerError, ValueError):
    """A controller parameter is out of its allowed range; the message names it."""


class ModelError(ControllerError):
    """The robot model cannot be built or evaluated (bad URDF, wrong dimension)."""
