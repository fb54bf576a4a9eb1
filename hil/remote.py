"""Remote commands in the service: the ``[commands]`` config, and the glue between the
authenticated CommandServer (hil.commands, Zenoh thread) and the control loop (once per cycle).

Off unless ``[commands] enabled = true``; then a credentials file is required and the command
server gets its own Zenoh session (user/password on every link, default
``tcp/127.0.0.1:7450``), separate from the telemetry session in the sink process.

What each verb does (honest and simple on purpose):

- ``stop {"reason"}``: a clean stop, the same path as SIGTERM: the loop finishes the cycle it
  is in and ends; the service then runs its stop sequence (torque zero, drives disabled,
  recording finished). It is also the *disable*: there is no separate verb, because "drives
  disabled while the loop goes on" is not a state this service has.
- ``enable``: only meaningful with ``wait_for_enable = true``: the service opens the command
  server, then waits for an authenticated ``enable`` (all joints) before it enables the drives
  and starts the loop; a ``stop`` while waiting aborts the start. Otherwise (the default: the
  service enables the drives itself at start) and once the loop runs, ``enable`` is refused
  with that reason: a run that stopped is over and cannot be re-enabled remotely.
- ``gain {"gains": {...}}``: each value is range-checked against ``[commands.gains]``
  (hil.commands.validate_command), then the new controller is built **on the Zenoh thread** with
  ``make_controller(name, model, dt, overrides)``, so the controller's own cross-checks
  (K_max > K0, ...) apply and a ParameterError is refused with its message, synchronously, to
  the client. The loop then only swaps the object in ``apply_pending``, between two cycles, and
  keeps the controller state (same state class: the integral, the adaptive gain's history and
  the conditional integrator carry over). Overrides accumulate on the config's
  ``[controller.params]``: a parameter not given keeps its value, and derived defaults follow
  (ismc_plus ``I_max`` = ln K_max when not set).

Every request is recorded by the CommandServer when it arrives (accepted or refused, with the
reason), and again by ``apply_pending`` when the loop applies it (``record`` is the sink's
``submit_event``: /events in MCAP, Zenoh and live Foxglove, name ``rpc``).
"""
from __future__ import annotations

import json
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import zenoh

from controller.errors import ParameterError
from controller.registry import CONTROLLERS, allowed_keys, make_controller, params_dict
from hil.commands import (DEFAULT_QUEUE_DEPTH, Command, CommandLimits, CommandQueue, CommandRejected,
                          CommandServer, CommandSettings, Recorder, Verb, check_credentials_file, start_commands)
from hil.errors import ConfigError
from hil.validate import Table

DEFAULT_COMMANDS_ENDPOINT = CommandSettings().listen[0]
_NO_RESULTS: tuple = ()


#: event name of a gain change's resolved parameters (JSON), stamped with the cycle after which
#: the new controller took over
PARAMS_EVENT = "rpc.params"


@dataclass(frozen=True)
class CommandsConfig:
    """``[commands]``: off by default. ``gains``: public parameter name -> (min, max) a remote
    client may set; none listed means no ``gain`` queryable. ``source``: the config file, for
    errors found later (a gain the controller does not take)."""

    enabled: bool = False
    listen: tuple[str, ...] = (DEFAULT_COMMANDS_ENDPOINT,)
    credentials_file: str = ""
    gains: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    wait_for_enable: bool = False
    queue_depth: int = DEFAULT_QUEUE_DEPTH
    source: str = "<commands>"

    def settings(self) -> CommandSettings:
        return CommandSettings(enabled=self.enabled, listen=self.listen, credentials_file=self.credentials_file)


def parse_commands_table(table: Table) -> CommandsConfig:
    """Read ``[commands]`` (call ``root.table("commands")`` and pass it here; it calls finish()).

    ::

        [commands]
        enabled = true
        credentials_file = "commands.creds"   # relative to the config file; chmod 600
        listen = ["tcp/127.0.0.1:7450"]
        wait_for_enable = false
        queue_depth = 16
        [commands.gains]                      # what a remote client may set, [min, max]
        K0 = [0.5, 20.0]
        K_max = [5.0, 200.0]

    :raises ConfigError: naming the file, the field (``commands.…``) and what is allowed.
    """
    enabled = table.boolean("enabled", False)
    listen = table.raw("listen", [DEFAULT_COMMANDS_ENDPOINT])
    if not isinstance(listen, list) or not listen or not all(isinstance(e, str) for e in listen):
        raise table.error("listen", f"must be a non-empty list of Zenoh endpoints like "
                                    f"\"{DEFAULT_COMMANDS_ENDPOINT}\", got {listen!r}")
    for endpoint in listen:
        proto, sep, address = endpoint.partition("/")
        if not sep or proto not in ("tcp", "tls", "quic") or ":" not in address:
            raise table.error("listen", f"{endpoint!r} is not a tcp/, tls/ or quic/ endpoint "
                                        f"(expected e.g. \"{DEFAULT_COMMANDS_ENDPOINT}\")")
    creds = table.string("credentials_file", "")
    if creds:
        creds = str((Path(table.path).resolve().parent / creds).resolve())
    if enabled:
        if not creds:
            raise table.error("credentials_file", "is required when enabled = true (commands need authentication)")
        try:
            check_credentials_file(creds)
        except ConfigError as err:
            raise table.error("credentials_file", f"{creds}: {err.field}: {err.problem}") from None
    gains_t = table.table("gains")
    gains: dict[str, tuple[float, float]] = {}
    for name in sorted(gains_t.data):
        if not isinstance(gains_t.data[name], list):
            raise gains_t.error(name, f"must be [min, max], got {gains_t.data[name]!r}")
        lo, hi = gains_t.numbers(name, length=2)
        if not lo <= hi:
            raise gains_t.error(name, f"must be [min, max] with min <= max, got {[lo, hi]}")
        gains[name] = (float(lo), float(hi))
    gains_t.finish()
    cfg = CommandsConfig(enabled=enabled, listen=tuple(listen), credentials_file=creds, gains=gains,
                         wait_for_enable=table.boolean("wait_for_enable", False),
                         queue_depth=table.integer("queue_depth", DEFAULT_QUEUE_DEPTH, lo=1, hi=1024),
                         source=table.path)
    table.finish()
    return cfg


class LoopHandle(Protocol):
    """What apply_pending needs from the loop (ControlLoop has both)."""

    controller: Any

    def request_stop(self) -> None: ...


class CommandResult(NamedTuple):
    """What the loop did with one queued command."""

    id: int
    verb: str
    applied: bool
    message: str


class RemoteControl:
    """Owns the command session, the CommandServer and the CommandQueue (see the module doc).

    Build it with :meth:`start` (None when ``[commands]`` is off). The loop calls
    :meth:`apply_pending` once per cycle; the service calls :meth:`close` at the end.
    """

    def __init__(self, config: CommandsConfig, robot: str, joint_names: Sequence[str], *, controller: Any,
                 overrides: Mapping[str, Any] | None = None, record: Recorder | None = None) -> None:
        self.config = config
        self.record = record
        self.queue = CommandQueue(config.queue_depth)
        self.stop_reason = ""  # set when a remote stop was applied
        self._lock = threading.Lock()  # gain builds (Zenoh may run callbacks concurrently)
        self._enable_gate = threading.Event()
        self._stop_seen = threading.Event()
        self.waiting = threading.Event()  # set while wait_for_enable waits (for the service's log, and tests)
        self._n_joints = len(joint_names)
        self._controller_name = getattr(controller, "name", "")
        self._model = getattr(controller, "model", None)
        self._dt = getattr(controller, "dt", None)
        self._overrides = dict(overrides or {})
        self._state_class = type(controller.initial_state())
        handlers: dict[Verb, Any] = {Verb.STOP: self._on_stop, Verb.ENABLE: self._on_enable}
        if config.gains:
            self._check_gains_settable(controller)
            handlers[Verb.GAIN] = self._on_gain
        limits = CommandLimits(joint_names=tuple(joint_names), gains=dict(config.gains))
        try:
            started = start_commands(config.settings(), robot, handlers, limits, record=record)
        except zenoh.ZError as err:
            raise ConfigError(config.source, "commands.listen",
                              f"cannot open the command session on {list(config.listen)}: {err}") from err
        if started is None:
            raise ConfigError(config.source, "commands.enabled", "is false: no RemoteControl to build")
        self.session: zenoh.Session = started[0]
        self.server: CommandServer = started[1]

    @classmethod
    def start(cls, config: CommandsConfig, robot: str, joint_names: Sequence[str], *, controller: Any,
              overrides: Mapping[str, Any] | None = None, record: Recorder | None = None) -> RemoteControl | None:
        """None when ``[commands]`` is off (the default): no session, no queryable."""
        if not config.enabled:
            return None
        return cls(config, robot, joint_names, controller=controller, overrides=overrides, record=record)

    def _check_gains_settable(self, controller: Any) -> None:
        name = self._controller_name
        spec = CONTROLLERS.get(name)
        if spec is None or type(controller) is not spec.cls or self._model is None or self._dt is None:
            raise ConfigError(self.config.source, "commands.gains",
                              f"the controller {name!r} ({type(controller).__name__}) cannot be rebuilt "
                              "(wrapped, e.g. by --fault nan, or not from the registry): remove [commands.gains]")
        allowed = allowed_keys(name)
        for key in self.config.gains:
            if key not in allowed:
                raise ConfigError(self.config.source, f"commands.gains.{key}",
                                  f"controller {name!r} does not take it; allowed: {', '.join(allowed)}")

    # ------------------------------------------------------------------ Zenoh thread
    def _on_stop(self, cmd: Command) -> Mapping[str, Any]:
        reply = self.queue.submit(cmd)
        self._stop_seen.set()
        return reply

    def _on_enable(self, cmd: Command) -> Mapping[str, Any]:
        if not (self.waiting.is_set() and not self._enable_gate.is_set()):
            raise CommandRejected("enable", "the drives are enabled by hil run at start and stay enabled until a "
                                            "stop; a stopped run cannot be re-enabled remotely (start a new run; "
                                            "commands.wait_for_enable = true makes a run wait for enable)")
        if tuple(cmd.args["joints"]) != tuple(range(self._n_joints)):
            raise CommandRejected("enable", "enable takes all joints: the loop drives every joint together")
        self._enable_gate.set()
        return {"enabled": "starting the drives"}

    def _on_gain(self, cmd: Command) -> Mapping[str, Any]:
        new = {key: list(values) for key, values in cmd.args["gains"].items()}
        with self._lock:
            overrides = {**self._overrides, **new}
            try:
                controller = make_controller(self._controller_name, self._model, self._dt, overrides)
            except (ParameterError, ValueError) as err:
                raise CommandRejected("gain", f"controller {self._controller_name!r} refuses {new}: {err}") from None
            if type(controller.initial_state()) is not self._state_class:
                raise CommandRejected("gain", "the new controller's state class differs; not swappable")
            reply = self.queue.submit(Command(cmd.verb, {"gains": cmd.args["gains"], "controller": controller},
                                              cmd.id, cmd.received_ns, cmd.source))
            self._overrides = overrides  # only once queued: a "busy" refusal changes nothing
        return {**reply, "applies": "next cycle"}

    # ------------------------------------------------------------------ service, before the loop
    def wait_for_enable(self, timeout_s: float | None = None) -> bool:
        """Block until an authenticated ``enable`` (True) or a ``stop`` / the timeout (False).
        For ``wait_for_enable = true``, before the drives are enabled; never in the loop."""
        self.waiting.set()
        try:
            step = 0.1
            remaining = timeout_s
            while not self._enable_gate.is_set() and not self._stop_seen.is_set():
                if remaining is not None and remaining <= 0:
                    break
                wait = step if remaining is None else min(step, remaining)
                self._enable_gate.wait(wait)  # short waits so a stop is seen too
                if remaining is not None:
                    remaining -= wait
            return self._enable_gate.is_set() and not self._stop_seen.is_set()
        finally:
            self.waiting.clear()

    # ------------------------------------------------------------------ loop thread, once per cycle
    def apply_pending(self, loop: LoopHandle, stamp_ns: int = 0) -> Sequence[CommandResult]:
        """Apply what the Zenoh side queued: ``stop`` -> ``loop.request_stop()``; ``gain`` ->
        ``loop.controller`` is replaced (the loop keeps its state object). Never blocks: a
        deque pop per command, nothing at all when the queue is empty (the usual cycle).
        Call it between cycles (after the cycle's send and record); ``stamp_ns`` is the cycle's
        stamp for the recorded outcome (0: now)."""
        if not len(self.queue):
            return _NO_RESULTS
        stamp_ns = stamp_ns or time.time_ns()
        results = []
        while (cmd := self.queue.poll()) is not None:
            if cmd.verb is Verb.STOP:
                loop.request_stop()
                self.stop_reason = cmd.args["reason"]
                result = CommandResult(cmd.id, "stop", True, f"remote stop #{cmd.id} applied: {cmd.args['reason']}")
            elif cmd.verb is Verb.GAIN:
                loop.controller = cmd.args["controller"]
                gains = {k: list(v) for k, v in cmd.args["gains"].items()}
                result = CommandResult(cmd.id, "gain", True, f"remote gain #{cmd.id} applied: {gains}")
            else:  # enable never reaches the queue; say so rather than drop it silently
                result = CommandResult(cmd.id, cmd.verb.value, False, f"remote {cmd.verb.value} #{cmd.id} ignored")
            results.append(result)
            if self.record is not None:
                self.record("info" if result.applied else "warning", "rpc", result.message, stamp_ns)
                if cmd.verb is Verb.GAIN:  # the new controller's whole parameter set: what hil replay rebuilds
                    self.record("info", PARAMS_EVENT, json.dumps(params_dict(loop.controller)), stamp_ns)
        return results

    @property
    def overrides(self) -> dict[str, Any]:
        """The controller overrides in force once everything queued is applied."""
        with self._lock:
            return dict(self._overrides)

    def close(self) -> None:
        self.server.close()
        self.session.close()

    def __enter__(self) -> RemoteControl:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
