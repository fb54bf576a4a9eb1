"""Zenoh session configuration: loopback-only unless a config file says otherwise.

Why: Zenoh's defaults listen on every interface (``tcp/[::]:0``) and scout by multicast on
224.0.0.224:7446, so a stock session announces the robot to the whole LAN. The service starts
closed (peer mode, one loopback endpoint, no scouting, no gossip) and only a JSON5 config file
chosen by the operator opens it to a LAN or a router (DESIGN.md §6, FIELD_NOTES.md §4).
"""
from __future__ import annotations

import json
import os

import zenoh

from hil.errors import ConfigError

#: Where the controller listens by default; monitors connect here.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: Zenoh session modes the service accepts.
MODES = ("peer", "client", "router")
#: Sentinel for ``config_file``: load the file named by the ZENOH_CONFIG environment variable.
FROM_ENV = "env"


def _check_endpoints(field: str, endpoints: list[str]) -> list[str]:
    if isinstance(endpoints, str) or not all(isinstance(e, str) and "/" in e for e in endpoints):
        raise ConfigError("<zenoh>", field, f"expected a list of endpoints like {DEFAULT_ENDPOINT!r}, got {endpoints!r}")
    return list(endpoints)


def _insert(config: zenoh.Config, source: str, key: str, value: object) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as err:
        raise ConfigError(source, key, f"zenoh rejected {value!r}: {err}") from err


def make_zenoh_config(
    *,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    config_file: str | os.PathLike[str] | None = None,
    mode: str | None = None,
) -> zenoh.Config:
    """Build the session config.

    Without ``config_file``: ``mode`` (default "peer"), multicast scouting off, gossip off, and
    ``listen`` endpoints (default ``[DEFAULT_ENDPOINT]`` when ``connect`` is not given either;
    ``[]`` when only ``connect`` is given, so a monitor never opens a port on all interfaces).

    With ``config_file`` (a JSON5 path, or ``"env"`` for the file named by ZENOH_CONFIG, read
    only because the caller asked): the file is authoritative; ``listen``/``connect``/``mode``
    are applied on top only when passed.

    :raises ConfigError: the file is missing or invalid, ZENOH_CONFIG is unset, or an endpoint
        or mode is malformed.
    """
    if mode is not None and mode not in MODES:
        raise ConfigError("<zenoh>", "mode", f"must be one of {MODES}, got {mode!r}")
    if listen is not None:
        listen = _check_endpoints("listen/endpoints", listen)
    if connect is not None:
        connect = _check_endpoints("connect/endpoints", connect)

    if config_file is not None:
        if str(config_file) == FROM_ENV:
            source = os.environ.get("ZENOH_CONFIG", "")
            if not source:
                raise ConfigError("ZENOH_CONFIG", "ZENOH_CONFIG", "config_file='env' but the variable is unset")
        else:
            source = os.fspath(config_file)
        if not os.path.isfile(source):
            raise ConfigError(source, "config_file", "no such file")
        try:
            config = zenoh.Config.from_file(source)
        except zenoh.ZError as err:
            raise ConfigError(source, "config_file", f"not a valid Zenoh JSON5 config: {err}") from err
        if mode is not None:
            _insert(config, source, "mode", mode)
        if listen is not None:
            _insert(config, source, "listen/endpoints", listen)
        if connect is not None:
            _insert(config, source, "connect/endpoints", connect)
        return config

    source = "<zenoh>"
    config = zenoh.Config()
    _insert(config, source, "mode", mode or "peer")
    _insert(config, source, "scouting/multicast/enabled", False)
    _insert(config, source, "scouting/gossip/enabled", False)
    if listen is None:
        listen = [] if connect else [DEFAULT_ENDPOINT]
    _insert(config, source, "listen/endpoints", listen)
    _insert(config, source, "connect/endpoints", connect or [])
    return config
