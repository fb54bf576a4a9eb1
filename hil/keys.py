"""Zenoh key expressions of the service, in one place.

Layout (versioned: ``@v1`` is a verbatim chunk, so ``hil/**`` wildcards of a future ``@v2``
never match v1 data and vice versa)::

    hil/@v1/<robot>/state          joint q, dq, tau (decimated)
    hil/@v1/<robot>/control        controller internals (decimated)
    hil/@v1/<robot>/timing         loop timing over the window since the last sample
    hil/@v1/<robot>/bus/<bus>      bus load and counters (on change)
    hil/@v1/<robot>/drive/<joint>  drive status (on change)
    hil/@v1/<robot>/events         log events (every one, reliable)

A monitor subscribes to ``hil/@v1/<robot>/**`` or ``hil/@v1/*/events``.
"""
from __future__ import annotations

from hil.errors import ConfigError

ROOT = "hil"
VERSION = "@v1"
_FORBIDDEN = set("*$?#/ ")


def check_chunk(field: str, name: str) -> str:
    """A name used as one key chunk: non-empty, no ``/ * $ ? #`` or spaces, not ``@``-prefixed.

    :raises ConfigError: naming the field and the offending name.
    """
    if not isinstance(name, str) or not name or name.startswith("@") or _FORBIDDEN & set(name):
        raise ConfigError("<keys>", field, f"{name!r} is not a valid key chunk (non-empty, no '/*$?# ', not '@...')")
    return name


def prefix(robot: str) -> str:
    return f"{ROOT}/{VERSION}/{check_chunk('robot', robot)}"


def state(robot: str) -> str:
    return f"{prefix(robot)}/state"


def control(robot: str) -> str:
    return f"{prefix(robot)}/control"


def timing(robot: str) -> str:
    return f"{prefix(robot)}/timing"


def events(robot: str) -> str:
    return f"{prefix(robot)}/events"


def bus(robot: str, bus_name: str) -> str:
    return f"{prefix(robot)}/bus/{check_chunk('bus', bus_name)}"


def drive(robot: str, joint: str) -> str:
    return f"{prefix(robot)}/drive/{check_chunk('joint', joint)}"


def everything(robot: str = "*") -> str:
    """Subscription key for all telemetry of one robot (or of all robots with "*")."""
    return f"{ROOT}/{VERSION}/{robot}/**"
