"""Zenoh telemetry: decimated state/control/timing samples, drive/bus status and every event.

Runs on the consumer side of the RecordSink (never in the loop's thread): a ``put`` costs
≈ 37 µs of Python time (FIELD_NOTES.md §8), so the 1 kHz stream is decimated and batched.

Payloads are UTF-8 JSON objects (encoding ``application/json``). Keys are in ``hil.keys``.
Non-finite floats are sent as ``null``. Arrays are ordered as ``names`` / the joint list.

=============================  =========  ===========================================================
key                            rate       payload fields
=============================  =========  ===========================================================
hil/@v1/<robot>/state          decimated  seq, t [s], stamp_ns, names[], q[] [rad], dq[] [rad/s],
                                          tau[] (measured, N·m), tau_cmd[] [N·m]
hil/@v1/<robot>/control        decimated  seq, t, stamp_ns, flags, q_d[], dq_d[], e[], s[], k[],
                                          integral[], tau_ctrl[], tau_cmd[]
hil/@v1/<robot>/timing         decimated  seq, t, stamp_ns, cycles (in window), rate_hz (window),
                                          late_ns {last,max}, io_ns {last,max},
                                          compute_ns {last,max}, missing (window),
                                          missing_total, overruns (window), overruns_total
hil/@v1/<robot>/bus/<bus>      on call    stamp_ns, bus, + caller's fields (load, tx, rx, errors…)
hil/@v1/<robot>/drive/<joint>  on call    stamp_ns, joint, + caller's fields (state, statusword,
                                          fault_code, fault_text…)
hil/@v1/<robot>/events         every one  stamp_ns, level (0-5 as foxglove.Log), level_name, name,
                                          message
=============================  =========  ===========================================================

Decimation: a decimated channel publishes the newest record of a batch whose ``seq`` is a
multiple of ``decimation`` (at most one sample per batch), so samples land on a fixed seq grid
and a consumer that fell behind sends one fresh sample, not a backlog. Telemetry uses
congestion control DROP (a slow subscriber never backs up the publisher); events use BLOCK and
reliable delivery because losing a fault report is worse than a short wait on the consumer side.
"""
from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from enum import IntEnum

import numpy as np
import zenoh

from hil import keys
from hil.errors import HilError


class LogLevel(IntEnum):
    """foxglove.Log levels (same numbers on Zenoh and in MCAP)."""

    UNKNOWN = 0
    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


def as_level(level: int | str | LogLevel) -> LogLevel:
    """Accept a LogLevel, its number or its name ("warning", "WARN")."""
    if isinstance(level, str):
        name = level.strip().upper()
        name = {"WARN": "WARNING", "CRITICAL": "FATAL"}.get(name, name)
        try:
            return LogLevel[name]
        except KeyError:
            raise HilError(f"log level {level!r} is not one of {[m.name for m in LogLevel]}") from None
    return LogLevel(int(level))


def clean_floats(values: list) -> list:
    """Replace non-finite floats (NaN has no JSON spelling) by None, in place, and return it."""
    for i, v in enumerate(values):
        if not math.isfinite(v):
            values[i] = None
    return values


def row_lists(row: np.void, names: Sequence[str]) -> dict[str, list]:
    """Per-joint fields of one cycle record as JSON-ready lists."""
    return {name: clean_floats(row[name].tolist()) for name in names}


class TelemetryPublisher:
    """Publishes cycle batches, events and status on an open Zenoh session (not owned)."""

    def __init__(self, session: zenoh.Session, robot: str, joint_names: Sequence[str], *,
                 decimation: int = 10, bus_names: Sequence[str] = ()) -> None:
        if decimation < 1:
            raise HilError(f"telemetry decimation must be >= 1, got {decimation}")
        self.robot = keys.check_chunk("robot", robot)
        self.joint_names = [keys.check_chunk("joint", j) for j in joint_names]
        self.decimation = int(decimation)
        self._session = session
        self._json = zenoh.Encoding.APPLICATION_JSON
        self._state = self._declare(keys.state(robot))
        self._control = self._declare(keys.control(robot))
        self._timing = self._declare(keys.timing(robot))
        self._events = session.declare_publisher(
            keys.events(robot), encoding=self._json, congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE, priority=zenoh.Priority.DATA_HIGH, express=True)
        self._drives = {j: self._declare(keys.drive(robot, j)) for j in self.joint_names}
        self._buses = {b: self._declare(keys.bus(robot, b)) for b in bus_names}
        self._window_reset()
        self.missing_total = 0
        self.overruns_total = 0
        self.published = 0
        self._closed = False

    def _declare(self, key: str) -> zenoh.Publisher:
        return self._session.declare_publisher(
            key, encoding=self._json, congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.BEST_EFFORT, priority=zenoh.Priority.DATA)

    def _window_reset(self) -> None:
        self._w_cycles = 0
        self._w_first_stamp: int | None = None
        self._w_late_max = self._w_io_max = self._w_compute_max = 0
        self._w_missing = self._w_overruns = 0

    def _put(self, publisher: zenoh.Publisher, payload: dict) -> None:
        publisher.put(json.dumps(payload, separators=(",", ":")))
        self.published += 1

    def _accumulate(self, records: np.ndarray) -> None:
        if len(records) == 0:
            return
        missing = int(records["missing"].sum())
        overruns = int(records["overrun"].sum())
        self.missing_total += missing
        self.overruns_total += overruns
        if self._w_first_stamp is None:
            self._w_first_stamp = int(records["stamp_ns"][0])
        self._w_cycles += len(records)
        self._w_late_max = max(self._w_late_max, int(records["late_ns"].max()))
        self._w_io_max = max(self._w_io_max, int(records["io_ns"].max()))
        self._w_compute_max = max(self._w_compute_max, int(records["compute_ns"].max()))
        self._w_missing += missing
        self._w_overruns += overruns

    def publish_cycles(self, records: np.ndarray) -> None:
        """Take one contiguous batch of cycle records (cycle_dtype); publish the decimated samples.

        The timing window of a sample covers every cycle after the previous sample up to and
        including the sample's own cycle.
        """
        if self._closed or len(records) == 0:
            return
        on_grid = np.flatnonzero(records["seq"] % self.decimation == 0)
        if on_grid.size == 0:
            self._accumulate(records)
            return
        last = int(on_grid[-1])
        self._accumulate(records[: last + 1])
        self._publish_sample(records[last])
        self._accumulate(records[last + 1:])

    def _publish_sample(self, row: np.void) -> None:
        head = {"seq": int(row["seq"]), "t": float(row["t"]), "stamp_ns": int(row["stamp_ns"])}
        state = dict(head, names=self.joint_names)
        state.update(row_lists(row, ("q", "dq")))
        state["tau"] = clean_floats(row["tau_meas"].tolist())
        state["tau_cmd"] = clean_floats(row["tau_cmd"].tolist())
        self._put(self._state, state)
        control = dict(head, flags=int(row["flags"]))
        control.update(row_lists(row, ("q_d", "dq_d", "e", "s", "k", "integral", "tau_ctrl", "tau_cmd")))
        self._put(self._control, control)
        span_ns = head["stamp_ns"] - (self._w_first_stamp or head["stamp_ns"])
        rate = (self._w_cycles - 1) / (span_ns * 1e-9) if span_ns > 0 and self._w_cycles > 1 else None
        timing = dict(
            head, cycles=self._w_cycles, rate_hz=rate,
            late_ns={"last": int(row["late_ns"]), "max": self._w_late_max},
            io_ns={"last": int(row["io_ns"]), "max": self._w_io_max},
            compute_ns={"last": int(row["compute_ns"]), "max": self._w_compute_max},
            missing=self._w_missing, missing_total=self.missing_total,
            overruns=self._w_overruns, overruns_total=self.overruns_total)
        self._put(self._timing, timing)
        self._window_reset()

    def publish_event(self, level: int | str | LogLevel, name: str, message: str, stamp_ns: int) -> None:
        """Publish one log event (never decimated; reliable)."""
        if self._closed:
            return
        lvl = as_level(level)
        self._put(self._events, {"stamp_ns": int(stamp_ns), "level": int(lvl), "level_name": lvl.name,
                                 "name": name, "message": message})

    def publish_drive_status(self, joint: str, status: Mapping[str, object], stamp_ns: int) -> None:
        """Publish a drive's status (state, statusword, fault…) under drive/<joint>."""
        if self._closed:
            return
        publisher = self._drives.get(joint)
        if publisher is None:
            publisher = self._drives[joint] = self._declare(keys.drive(self.robot, joint))
        self._put(publisher, {"stamp_ns": int(stamp_ns), "joint": joint, **status})

    def publish_bus_status(self, bus: str, status: Mapping[str, object], stamp_ns: int) -> None:
        """Publish a bus's load and counters under bus/<bus>."""
        if self._closed:
            return
        publisher = self._buses.get(bus)
        if publisher is None:
            publisher = self._buses[bus] = self._declare(keys.bus(self.robot, bus))
        self._put(publisher, {"stamp_ns": int(stamp_ns), "bus": bus, **status})

    def publish_status(self, *, stamp_ns: int, drives: Mapping[str, Mapping[str, object]] | None = None,
                       buses: Mapping[str, Mapping[str, object]] | None = None) -> None:
        """Publish several drive and bus statuses at once."""
        for joint, status in (drives or {}).items():
            self.publish_drive_status(joint, status, stamp_ns)
        for bus, status in (buses or {}).items():
            self.publish_bus_status(bus, status, stamp_ns)

    @property
    def publishers(self) -> tuple[zenoh.Publisher, ...]:
        """Every publisher declared so far. Zenoh routes a new publisher asynchronously: what it
        puts before it matches a subscriber is lost, so a caller that must not miss the first
        samples waits on their ``matching_status`` / matching listeners."""
        return (self._state, self._control, self._timing, self._events, *self._drives.values(), *self._buses.values())

    def close(self) -> None:
        """Undeclare the publishers (idempotent). The session stays open: its owner closes it."""
        if self._closed:
            return
        self._closed = True
        for publisher in self.publishers:
            try:
                publisher.undeclare()
            except zenoh.ZError:
                pass

    def __enter__(self) -> TelemetryPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
