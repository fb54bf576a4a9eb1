"""Live monitor: subscribes to the telemetry of one or many robots and keeps the newest state.

Read-only by construction: the monitor declares one subscriber (``hil/@v1/<robot>/**`` or
``hil/@v1/*/**``) and nothing else, so watching a robot can never command it. Its session
connects (peer mode, scouting off, no listening port) to ``tcp/127.0.0.1:7447`` unless a
Zenoh config file says otherwise (docs/foxglove.md, "Watching from another machine").

Cheap on purpose: the publisher already decimates (TelemetryPublisher), the subscriber
callback only parses JSON into a per-robot dict under a lock, and the terminal is redrawn
at most ``MAX_REDRAW_HZ`` times a second from a snapshot, never from the callback.
"""
from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import zenoh

from hil import keys
from hil.errors import HilError
from hil.zenoh_config import DEFAULT_ENDPOINT, make_zenoh_config

MAX_REDRAW_HZ = 10.0
#: Events kept per robot (newest last).
EVENT_HISTORY = 50
#: Samples over which the per-joint "max |e|" and limit-hit counts are taken.
ERROR_WINDOW = 100
#: Supervisor flag bits (hil.record.cycle_dtype "flags"; hil.supervisor FLAG_*).
FLAG_NAMES = {0x01: "soft_start", 0x02: "torque_limited", 0x04: "stopping"}
#: A robot snapshot is "complete" once these keys have been received.
REQUIRED_KINDS = ("state", "control", "timing")


class MonitorError(HilError):
    """Nothing (or not enough) arrived in time, or the monitor could not connect."""


def parse_key(key: str) -> tuple[str, str, str] | None:
    """``hil/@v1/<robot>/<kind>[/<name>]`` -> (robot, kind, name); None for foreign keys."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != keys.ROOT or parts[1] != keys.VERSION:
        return None
    return parts[2], parts[3], "/".join(parts[4:])


def flag_names(flags: int) -> list[str]:
    return [name for bit, name in FLAG_NAMES.items() if flags & bit]


def _num(v: Any) -> float | None:
    return v if isinstance(v, (int, float)) and math.isfinite(v) else None


@dataclass
class _Robot:
    name: str
    state: dict | None = None
    control: dict | None = None
    timing: dict | None = None
    first_rx: float = 0.0
    last_rx: float = 0.0

    def __post_init__(self) -> None:
        self.drives: dict[str, dict] = {}
        self.buses: dict[str, dict] = {}
        self.events: deque[dict] = deque(maxlen=EVENT_HISTORY)
        self.counts: dict[str, int] = {}
        self.abs_e: deque[list] = deque(maxlen=ERROR_WINDOW)
        self.limited: deque[list] = deque(maxlen=ERROR_WINDOW)

    @property
    def complete(self) -> bool:
        return all(getattr(self, kind) is not None for kind in REQUIRED_KINDS)


def _limited(control: Mapping[str, Any]) -> list[bool]:
    """Per joint: the supervisor sent less torque than the controller asked (a limit hit)."""
    out = []
    for a, b in zip(control.get("tau_ctrl") or [], control.get("tau_cmd") or []):
        a, b = _num(a), _num(b)
        out.append(a is not None and b is not None and abs(b) < abs(a) - 1e-9 * max(1.0, abs(a)))
    return out


class MonitorState:
    """Newest telemetry per robot; fed by the subscriber thread, read by the display (thread-safe)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._lock = threading.RLock()  # the wait_for predicate re-enters
        self._robots: dict[str, _Robot] = {}
        self._clock = clock
        self._changed = threading.Condition(self._lock)
        self.ignored = 0

    def ingest(self, key: str, payload: Mapping[str, Any]) -> None:
        """Take one sample (key as published, payload as decoded JSON)."""
        parsed = parse_key(key)
        if parsed is None or not isinstance(payload, Mapping):
            self.ignored += 1
            return
        robot, kind, name = parsed
        now = self._clock()
        with self._lock:
            r = self._robots.get(robot)
            if r is None:
                r = self._robots[robot] = _Robot(robot, first_rx=now)
            r.last_rx = now
            r.counts[kind] = r.counts.get(kind, 0) + 1
            if kind in ("state", "timing"):
                setattr(r, kind, dict(payload))
            elif kind == "control":
                r.control = dict(payload)
                r.abs_e.append([abs(v) if _num(v) is not None else None for v in payload.get("e") or []])
                r.limited.append(_limited(payload))
            elif kind == "drive":
                r.drives[name or str(payload.get("joint"))] = dict(payload)
            elif kind == "bus":
                r.buses[name or str(payload.get("bus"))] = dict(payload)
            elif kind == "events":
                r.events.append(dict(payload))
            else:
                r.counts[kind] -= 1
                self.ignored += 1
            self._changed.notify_all()

    def wait_for(self, predicate: Callable[[MonitorState], bool], timeout: float) -> bool:
        """Block until predicate(self) holds (re-checked after every sample) or timeout."""
        deadline = self._clock() + timeout
        with self._changed:
            while True:
                if predicate(self):
                    return True
                remaining = deadline - self._clock()
                if remaining <= 0:
                    return False
                self._changed.wait(remaining)

    def robots(self, complete_only: bool = False) -> list[str]:
        with self._lock:
            return sorted(n for n, r in self._robots.items() if r.complete or not complete_only)

    def snapshot(self) -> dict[str, Any]:
        """JSON-ready view of everything known, one entry per robot (sorted by name)."""
        now = self._clock()
        with self._lock:
            return {"robots": {n: _robot_view(r, now) for n, r in sorted(self._robots.items())}}


def _robot_view(r: _Robot, now: float) -> dict[str, Any]:
    st, ct, tm = r.state or {}, r.control or {}, r.timing or {}
    names = list(st.get("names") or [])
    n = max(len(names), len(ct.get("e") or []), len(st.get("q") or []))
    names += [f"j{i}" for i in range(len(names), n)]

    def at(d: Mapping, field: str, i: int) -> float | None:
        values = d.get(field) or []
        return _num(values[i]) if i < len(values) else None

    joints = []
    for i, name in enumerate(names):
        window = [row[i] for row in r.abs_e if i < len(row) and row[i] is not None]
        hits = sum(1 for row in r.limited if i < len(row) and row[i])
        latest = r.limited[-1] if r.limited else []
        joints.append({
            "name": name, "q": at(st, "q", i), "dq": at(st, "dq", i), "tau": at(st, "tau", i),
            "q_d": at(ct, "q_d", i), "e": at(ct, "e", i), "e_abs_max": max(window) if window else None,
            "s": at(ct, "s", i), "k": at(ct, "k", i), "tau_ctrl": at(ct, "tau_ctrl", i),
            "tau_cmd": at(ct, "tau_cmd", i) if ct else at(st, "tau_cmd", i),
            "limited": bool(latest[i]) if i < len(latest) else False, "limit_hits": hits,
            "drive": r.drives.get(name)})
    flags = int(ct.get("flags", 0) or 0)
    return {
        "robot": r.name, "complete": r.complete, "seq": (ct or st or tm).get("seq"),
        "t": (ct or st or tm).get("t"), "stamp_ns": (ct or st or tm).get("stamp_ns"),
        "age_s": round(now - r.last_rx, 3), "flags": flags, "flag_names": flag_names(flags),
        "joints": joints, "timing": tm or None, "buses": dict(r.buses), "drives": dict(r.drives),
        "events": list(r.events), "received": dict(r.counts), "limit_window": len(r.limited),
    }


class Monitor:
    """One Zenoh session + one subscriber feeding a MonitorState. Close it (or use ``with``)."""

    def __init__(self, *, robot: str = "all", connect: str | None = None, zenoh_config: str | None = None,
                 state: MonitorState | None = None) -> None:
        self.robot = robot
        self.selector = keys.everything("*" if robot == "all" else keys.check_chunk("robot", robot))
        self.endpoint = connect or (None if zenoh_config else DEFAULT_ENDPOINT)
        self.state = state or MonitorState()
        config = make_zenoh_config(connect=[self.endpoint] if self.endpoint else None, config_file=zenoh_config)
        try:
            self._session = zenoh.open(config)
        except zenoh.ZError as err:
            raise MonitorError(f"cannot open a Zenoh session to {self.endpoint or zenoh_config}: {err}") from err
        self._subscriber = self._session.declare_subscriber(self.selector, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            payload = json.loads(sample.payload.to_bytes())
        except (ValueError, UnicodeDecodeError):
            self.state.ignored += 1
            return
        self.state.ingest(str(sample.key_expr), payload)

    def where(self) -> str:
        return self.endpoint or "the endpoints of the Zenoh config file"

    def close(self) -> None:
        try:
            self._subscriber.undeclare()
        except zenoh.ZError:
            pass
        self._session.close()

    def __enter__(self) -> Monitor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def wait_snapshot(monitor: Monitor, *, timeout: float = 5.0, min_robots: int = 1) -> dict[str, Any]:
    """Wait until ``min_robots`` robots (or the one asked for) sent state, control and timing.

    :raises MonitorError: not enough arrived within ``timeout`` seconds; the message says what
        arrived, from where and on which key.
    """
    need = 1 if monitor.robot != "all" else max(1, min_robots)
    ok = monitor.state.wait_for(lambda s: len(s.robots(complete_only=True)) >= need, timeout)
    snap = monitor.state.snapshot()
    snap.update(selector=monitor.selector, endpoint=monitor.endpoint, unix_ns=time.time_ns())
    if not ok:
        seen = {n: sorted(v["received"]) for n, v in snap["robots"].items()}
        raise MonitorError(
            f"no complete telemetry ({'+'.join(REQUIRED_KINDS)}) from {need} robot(s) on {monitor.selector} "
            f"via {monitor.where()} within {timeout:g} s (received: {seen or 'nothing'}); "
            f"is `hil run` running with telemetry enabled and listening there?")
    return snap


def snapshot_once(*, robot: str = "all", connect: str | None = None, zenoh_config: str | None = None,
                  timeout: float = 5.0, min_robots: int = 1) -> dict[str, Any]:
    """Open, wait for one complete snapshot, close: what ``hil monitor --once --json`` prints."""
    with Monitor(robot=robot, connect=connect, zenoh_config=zenoh_config) as monitor:
        return wait_snapshot(monitor, timeout=timeout, min_robots=min_robots)


def _fmt(v: Any, spec: str = ".3f") -> str:
    return "—" if v is None else format(v, spec)


def render(snapshot: Mapping[str, Any], title: str = "hil monitor") -> Any:
    """A rich renderable of a snapshot: per robot a joint table, loop/bus/drive lines, events."""
    from rich.console import Group
    from rich.panel import Panel
    from rich.table import Table
    from rich.text import Text

    panels = []
    robots = snapshot.get("robots") or {}
    if not robots:
        panels.append(Text(f"waiting for telemetry on {snapshot.get('selector', 'hil/@v1/**')} …", style="dim"))
    for name, r in robots.items():
        table = Table(expand=True, show_edge=False, pad_edge=False)
        for col in ("joint", "q", "e", "max|e|", "τ cmd", "τ meas", "K", "limit", "drive"):
            table.add_column(col, justify="right" if col not in ("joint", "drive") else "left")
        for j in r["joints"]:
            drive = j["drive"] or {}
            fault = drive.get("fault") or drive.get("fault_text")
            table.add_row(
                j["name"], _fmt(j["q"]), _fmt(j["e"], ".4f"), _fmt(j["e_abs_max"], ".4f"), _fmt(j["tau_cmd"], ".2f"),
                _fmt(j["tau"], ".2f"), _fmt(j["k"], ".2f"),
                Text(f"{j['limit_hits']}/{r['limit_window']}", style="bold red" if j["limited"] else ""),
                Text(str(drive.get("state", "—")) + (f" FAULT {fault}" if fault else ""), style="red" if fault else ""))
        tm = r.get("timing") or {}
        late, comp = tm.get("late_ns") or {}, tm.get("compute_ns") or {}
        lines = [Text.assemble(
            ("loop ", "bold"), f"{_fmt(tm.get('rate_hz'), '.1f')} Hz · late last/max "
            f"{_fmt((late.get('last') or 0) / 1e3, '.0f')}/{_fmt((late.get('max') or 0) / 1e3, '.0f')} µs · "
            f"compute max {_fmt((comp.get('max') or 0) / 1e3, '.0f')} µs · overruns {tm.get('overruns_total', '—')} · "
            f"missing {tm.get('missing_total', '—')} · seq {r.get('seq')} t={_fmt(r.get('t'), '.2f')} s"
            + (f" · flags {','.join(r['flag_names'])}" if r["flag_names"] else ""))]
        for bus, b in sorted(r["buses"].items()):
            load = _num(b.get("load"))
            lines.append(Text.assemble(("bus  ", "bold"), f"{bus}: load {_fmt(None if load is None else load * 100, '.1f')} % "
                                       + " ".join(f"{k}={v}" for k, v in b.items() if k not in ("bus", "load", "stamp_ns"))))
        for e in list(r["events"])[-5:]:
            style = {3: "yellow", 4: "red", 5: "bold red"}.get(int(e.get("level", 0)), "")
            lines.append(Text(f"{e.get('level_name', e.get('level'))} {e.get('name')}: {e.get('message')}", style=style))
        stale = r["age_s"] > 2.0
        panels.append(Panel(Group(table, *lines), title=f"{name}" + (f" (stale {r['age_s']:.0f} s)" if stale else ""),
                            border_style="red" if stale else "green"))
    return Panel(Group(*panels), title=title)


def run_live(monitor: Monitor, *, redraw_hz: float = MAX_REDRAW_HZ, duration_s: float | None = None,
             console: Any = None, stop: threading.Event | None = None) -> None:
    """Redraw the dashboard at ≤ ``MAX_REDRAW_HZ`` until Ctrl-C, ``stop`` or ``duration_s``."""
    from rich.live import Live

    hz = min(max(redraw_hz, 0.5), MAX_REDRAW_HZ)
    stop = stop or threading.Event()
    end = None if duration_s is None else time.monotonic() + duration_s
    title = f"hil monitor · {monitor.selector} via {monitor.where()}"
    with Live(render({}, title), console=console, refresh_per_second=hz, auto_refresh=False) as live:
        try:
            while not stop.is_set() and (end is None or time.monotonic() < end):
                snap = monitor.state.snapshot()
                snap["selector"] = monitor.selector
                live.update(render(snap, title), refresh=True)
                stop.wait(1.0 / hz)
        except KeyboardInterrupt:
            pass
