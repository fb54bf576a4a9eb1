"""Remote commands (stop, enable, gain change) as Zenoh queryables: off by default, authenticated.

Nothing here runs unless the service builds a CommandServer, and ``start_commands`` only does
that when ``CommandSettings.enabled`` is true and a credentials file is given: the command
session then requires Zenoh user/password authentication on every link
(``transport/auth/usrpwd/dictionary_file``, one ``user:password`` per line), so a peer or
client without valid credentials cannot even open a transport to it (tests/test_commands.py).
Telemetry stays on its own (read-only) session, so monitors need no credentials.

Three layers, each testable alone:

- ``validate_command(verb, payload, limits)``: pure; every value is type- and range-checked
  and a refusal (CommandRejected) says which field, which value and what is allowed.
- ``CommandQueue``: the hand-off to the loop. Zenoh's thread appends; the loop calls
  ``poll()`` once per cycle, which never blocks (a deque popleft, no lock on that side).
- ``CommandServer``: one queryable per handled verb under ``hil/@v1/<robot>/rpc/<verb>``;
  replies ``{"ok": true, ...}`` or an error reply ``{"ok": false, "reason": ...}``; every
  request, accepted or refused, goes to the ``record`` callback (the service connects it to
  the recorder's /events log and to Zenoh events).
"""
from __future__ import annotations

import itertools
import json
import math
import os
import stat
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import zenoh

from hil import keys
from hil.errors import ConfigError, HilError
from hil.zenoh_config import make_zenoh_config

#: Largest request payload accepted (bytes); anything bigger is refused unparsed.
MAX_PAYLOAD = 4096
#: Commands waiting for the loop; more are refused with "busy" rather than queued without bound.
DEFAULT_QUEUE_DEPTH = 16


class Verb(str, Enum):
    STOP = "stop"
    ENABLE = "enable"
    GAIN = "gain"


def rpc_key(robot: str, verb: Verb | str) -> str:
    """``hil/@v1/<robot>/rpc/<verb>`` (the ``rpc`` chunk keeps commands apart from telemetry keys)."""
    return f"{keys.prefix(robot)}/rpc/{Verb(verb).value}"


class CommandRejected(HilError):
    """A command was refused; ``reason`` names the field, the value and what is allowed."""

    def __init__(self, verb: str, reason: str) -> None:
        super().__init__(f"{verb}: {reason}")
        self.verb = verb
        self.reason = reason


@dataclass(frozen=True)
class CommandLimits:
    """What a remote client may ask for.

    gains: parameter name -> (min, max), inclusive; a gain command may set any subset, each as
    one number (all joints) or a list with one number per joint.
    """

    joint_names: tuple[str, ...]
    gains: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    max_reason_chars: int = 200

    def __post_init__(self) -> None:
        for name, (lo, hi) in self.gains.items():
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ConfigError("<commands>", f"limits.gains.{name}", f"need finite min <= max, got ({lo}, {hi})")


@dataclass(frozen=True)
class Command:
    """A validated command. args: stop {"reason"}; enable {"joints": tuple of indices};
    gain {"gains": {name: tuple of per-joint floats}}."""

    verb: Verb
    args: Mapping[str, Any]
    id: int = 0
    received_ns: int = 0
    source: str = ""


def _decode(verb: str, payload: bytes | str | Mapping[str, Any] | None) -> dict[str, Any]:
    if payload is None or payload == b"" or payload == "":
        return {}
    if isinstance(payload, Mapping):
        return dict(payload)
    raw = payload.encode() if isinstance(payload, str) else bytes(payload)
    if len(raw) > MAX_PAYLOAD:
        raise CommandRejected(verb, f"payload is {len(raw)} bytes, at most {MAX_PAYLOAD} allowed")
    try:
        data = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as err:
        raise CommandRejected(verb, f"payload is not JSON: {err}") from None
    if not isinstance(data, dict):
        raise CommandRejected(verb, f"payload must be a JSON object, got {type(data).__name__}")
    return data


def _only(verb: str, data: Mapping[str, Any], allowed: Sequence[str]) -> None:
    extra = sorted(set(data) - set(allowed))
    if extra:
        raise CommandRejected(verb, f"unknown field(s) {extra}; allowed: {list(allowed)}")


def _number(verb: str, where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise CommandRejected(verb, f"{where}: {v!r} is not a finite number")
    return float(v)


def validate_command(verb: Verb | str, payload: bytes | str | Mapping[str, Any] | None,
                     limits: CommandLimits) -> Command:
    """Check a request completely; return the Command or raise CommandRejected (pure).

    stop:   {} or {"reason": str}
    enable: {} (all joints) or {"joints": [name or index, ...]}
    gain:   {"gains": {"K0": 8.0, "K_max": [40, 40, 30], ...}} (names and ranges from limits)
    """
    try:
        verb = Verb(verb)
    except ValueError:
        raise CommandRejected(str(verb), f"unknown verb; one of {[v.value for v in Verb]}") from None
    v = verb.value
    data = _decode(v, payload)
    n = len(limits.joint_names)
    if verb is Verb.STOP:
        _only(v, data, ("reason",))
        reason = data.get("reason", "remote stop")
        if not isinstance(reason, str) or len(reason) > limits.max_reason_chars:
            raise CommandRejected(v, f"reason must be a string of at most {limits.max_reason_chars} characters")
        return Command(verb, {"reason": reason})
    if verb is Verb.ENABLE:
        _only(v, data, ("joints",))
        joints = data.get("joints", list(range(n)))
        if not isinstance(joints, list) or not joints:
            raise CommandRejected(v, f"joints must be a non-empty list of names {list(limits.joint_names)} or indices")
        index = []
        for j in joints:
            if isinstance(j, str) and j in limits.joint_names:
                index.append(limits.joint_names.index(j))
            elif isinstance(j, int) and not isinstance(j, bool) and 0 <= j < n:
                index.append(j)
            else:
                raise CommandRejected(v, f"joints: {j!r} is not one of {list(limits.joint_names)} or 0..{n - 1}")
        return Command(verb, {"joints": tuple(sorted(set(index)))})
    _only(v, data, ("gains",))
    gains = data.get("gains")
    if not isinstance(gains, dict) or not gains:
        raise CommandRejected(v, f"gains must be a non-empty object of {sorted(limits.gains)}")
    out: dict[str, tuple[float, ...]] = {}
    for name, value in gains.items():
        if name not in limits.gains:
            raise CommandRejected(v, f"gains.{name}: not a remotely settable gain; allowed: {sorted(limits.gains)}")
        lo, hi = limits.gains[name]
        values = value if isinstance(value, list) else [value] * n
        if len(values) != n:
            raise CommandRejected(v, f"gains.{name}: {len(values)} values for {n} joints {list(limits.joint_names)}")
        checked = []
        for j, x in enumerate(values):
            where = f"gains.{name}[{limits.joint_names[j]}]"
            x = _number(v, where, x)
            if not lo <= x <= hi:
                raise CommandRejected(v, f"{where} = {x:g} is out of range [{lo:g}, {hi:g}]")
            checked.append(x)
        out[name] = tuple(checked)
    return Command(verb, {"gains": out})


class CommandQueue:
    """Commands for the loop: any thread ``submit``s, the loop ``poll``s once per cycle without blocking."""

    def __init__(self, depth: int = DEFAULT_QUEUE_DEPTH) -> None:
        self.depth = depth
        self._items: deque[Command] = deque()
        self._lock = threading.Lock()  # producers only: the check-then-append must be atomic

    def submit(self, command: Command) -> dict[str, Any]:
        """A CommandServer handler: queue it, or refuse when the loop is not keeping up."""
        with self._lock:
            if len(self._items) >= self.depth:
                raise CommandRejected(command.verb.value, f"busy: {self.depth} commands already wait for the loop")
            self._items.append(command)
        return {"queued": True}

    def poll(self) -> Command | None:
        """The next command or None, at once (deque.popleft is atomic; no lock, no wait)."""
        try:
            return self._items.popleft()
        except IndexError:
            return None

    def __len__(self) -> int:
        return len(self._items)


Handler = Callable[[Command], Mapping[str, Any] | None]
Recorder = Callable[[str, str, str, int], None]  # (level, name, message, stamp_ns), as RecordSink.event


class CommandServer:
    """Queryables ``hil/@v1/<robot>/rpc/<verb>`` for each verb in ``handlers``.

    A request is validated, then handed to its handler (typically ``CommandQueue.submit``)
    on Zenoh's thread; handlers may raise CommandRejected too. ``record`` is called once per
    request with level "info" (accepted) or "warning" (refused) and a message naming the verb,
    the source and the arguments or the reason.
    """

    def __init__(self, session: zenoh.Session, robot: str, handlers: Mapping[Verb | str, Handler],
                 limits: CommandLimits, *, record: Recorder | None = None) -> None:
        self.robot = keys.check_chunk("robot", robot)
        self.limits = limits
        self.handlers = {Verb(v): h for v, h in handlers.items()}
        self.record = record
        self.accepted = self.rejected = 0
        self._ids = itertools.count(1)
        self._queryables = [session.declare_queryable(rpc_key(robot, verb), self._make_callback(verb))
                            for verb in self.handlers]

    def _make_callback(self, verb: Verb) -> Callable[[zenoh.Query], None]:
        return lambda query: self._serve(verb, query)

    def _serve(self, verb: Verb, query: zenoh.Query) -> None:
        stamp = time.time_ns()
        source = _source(query)
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            cmd = validate_command(verb, payload, self.limits)
            cmd = Command(cmd.verb, cmd.args, next(self._ids), stamp, source)
            extra = self.handlers[verb](cmd) or {}
        except CommandRejected as err:
            self.rejected += 1
            self._record("warning", f"remote {verb.value} from {source} refused: {err.reason}", stamp)
            query.reply_err(json.dumps({"ok": False, "verb": verb.value, "reason": err.reason}))
            return
        self.accepted += 1
        self._record("info", f"remote {verb.value} #{cmd.id} from {source} accepted: {_args_text(cmd)}", stamp)
        query.reply(query.key_expr, json.dumps({"ok": True, "verb": verb.value, "id": cmd.id, **dict(extra)}))

    def _record(self, level: str, message: str, stamp: int) -> None:
        if self.record is not None:
            self.record(level, "rpc", message, stamp)

    def close(self) -> None:
        for q in self._queryables:
            try:
                q.undeclare()
            except zenoh.ZError:
                pass
        self._queryables = []

    def __enter__(self) -> CommandServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _source(query: zenoh.Query) -> str:
    """Who asked, when the client attached source info (an unstable zenoh API: best effort)."""
    try:
        info = query.source_info
        return str(info.source_id.zid) if info is not None else "unknown"
    except Exception:  # noqa: BLE001 - unstable API may be absent or raise; the id is informational
        return "unknown"


def _args_text(cmd: Command) -> str:
    return json.dumps({k: (dict(v) if isinstance(v, Mapping) else v) for k, v in cmd.args.items()})


# -- configuration: off by default, authenticated when on ------------------------------------

@dataclass(frozen=True)
class CommandSettings:
    """How the service exposes commands. ``enabled`` is False unless the operator turns it on."""

    enabled: bool = False
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7450",)
    credentials_file: str = ""


def check_credentials_file(path: str | os.PathLike[str]) -> str:
    """The usrpwd dictionary: exists, one ``user:password`` per line, not readable by others.

    :raises ConfigError: naming the file, the line and the problem.
    """
    path = os.fspath(path)
    if not path or not os.path.isfile(path):
        raise ConfigError(path or "<commands>", "credentials_file", "no such file (commands need authentication)")
    mode = os.stat(path).st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(path, "credentials_file", f"mode {stat.filemode(mode)} lets others read it; chmod 600")
    lines = [ln for ln in open(path, encoding="utf-8").read().splitlines() if ln.strip()]
    if not lines:
        raise ConfigError(path, "credentials_file", "no user:password line")
    for i, line in enumerate(lines, 1):
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise ConfigError(path, f"line {i}", "expected user:password")
    return path


def command_zenoh_config(listen: Sequence[str], credentials_file: str | os.PathLike[str]) -> zenoh.Config:
    """Loopback-only peer config (hil.zenoh_config) that accepts only authenticated links."""
    path = check_credentials_file(credentials_file)
    config = make_zenoh_config(listen=list(listen))
    config.insert_json5("transport/auth/usrpwd", json.dumps({"dictionary_file": os.path.abspath(path)}))
    return config


def client_zenoh_config(connect: Sequence[str], user: str, password: str) -> zenoh.Config:
    """Config for a command client: client mode (fails at open if the link is refused), credentials."""
    config = make_zenoh_config(connect=list(connect), mode="client")
    config.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return config


def start_commands(settings: CommandSettings, robot: str, handlers: Mapping[Verb | str, Handler],
                   limits: CommandLimits, *, record: Recorder | None = None
                   ) -> tuple[zenoh.Session, CommandServer] | None:
    """None when disabled (the default); else an authenticated session and its server."""
    if not settings.enabled:
        return None
    session = zenoh.open(command_zenoh_config(settings.listen, settings.credentials_file))
    return session, CommandServer(session, robot, handlers, limits, record=record)


def send_command(session: zenoh.Session, robot: str, verb: Verb | str, payload: Mapping[str, Any] | None = None,
                 *, timeout: float = 5.0) -> dict[str, Any]:
    """Ask once; the decoded reply. :raises CommandRejected: refused (with the server's reason)
    or no reply within timeout."""
    verb = Verb(verb)
    for reply in session.get(rpc_key(robot, verb), payload=json.dumps(payload or {}), timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
        body = json.loads(reply.err.payload.to_bytes())
        raise CommandRejected(verb.value, body.get("reason", "refused"))
    raise CommandRejected(verb.value, f"no reply from {rpc_key(robot, verb)} within {timeout:g} s")
