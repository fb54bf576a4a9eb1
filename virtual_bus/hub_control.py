"""The hub's control protocol, both ends: the hub's answers to hello/filters/stats, and a client
that asks a running hub for its stats.

HubControl is a mixin of virtual_bus.hub.Hub (whose __init__ owns the state), kept apart from
the per-frame wire model and I/O because nothing here is on the latency-critical path.
"""
from __future__ import annotations

import os
import socket
import time
from typing import TYPE_CHECKING, Any

from virtual_bus import wire
from virtual_bus.errors import HubNotFoundError, HubTimeoutError, WireDecodeError
from virtual_bus.hub_sockets import SEND_FLAGS
from virtual_bus.hub_wire import parse_filters

if TYPE_CHECKING:
    from collections import deque

    from virtual_bus.faults import FaultConfig, FaultInjector
    from virtual_bus.hub_sockets import Client
    from virtual_bus.spin import SpinEstimate


class HubControl:
    """Hub's control messages (see the protocol in virtual_bus.hub) and its stats snapshot."""

    # the Hub's state (set in Hub.__init__) that this mixin reads and writes
    socket_path: str
    bitrate: int
    data_bitrate: int | None
    fd: bool
    timing: str
    stuffing: str
    faults: FaultConfig
    window_s: float
    frames: int
    bits: int
    error_frames: int
    malformed: int
    busy_s: float
    drops: dict[str, int]
    retransmissions: int
    bus_off: bool
    spin: SpinEstimate
    _realtime: bool
    _inj: FaultInjector | None
    _all: list[Client]
    _t0: float
    _epoch: float
    _free_at: float
    _busy_log: deque[tuple[float, float]]

    if TYPE_CHECKING:  # the Hub's, which this mixin calls
        def _now(self) -> float: ...

    # --- control ----------------------------------------------------------------------------
    def _control(self, c: Client, data: bytes) -> None:
        try:
            msg = wire.decode_control(data)
            op = msg["op"]
            if op == "hello":
                c.name = str(msg.get("name") or c.name)
                c.pid = int(msg.get("pid") or 0)
                c.role = "control" if msg.get("role") == "control" else "bus"
                c.recv_own = bool(msg.get("recv_own", False))
                c.fd = bool(msg.get("fd", False))
                c.filters = parse_filters(msg.get("filters"))
                c.ready = True
                if c.role == "control":
                    self._all.remove(c)  # transient stats readers are not bus nodes
                self._reply(c, {"op": "welcome", "client_id": c.cid, "bitrate": self.bitrate,
                                "data_bitrate": self.data_bitrate, "fd": self.fd,
                                "timing": self.timing, "clock": self._now() + self._epoch})
            elif op == "filters":
                c.filters = parse_filters(msg.get("filters"))
            elif op == "stats":
                self._reply(c, {"op": "stats", "stats": self.stats()})
            else:
                raise WireDecodeError(f"control: unknown op {op!r}")
        except (WireDecodeError, ValueError, TypeError, KeyError) as err:
            c.malformed += 1
            self.malformed += 1
            self._reply(c, {"op": "error", "error": str(err)})

    def _reply(self, c: Client, obj: dict) -> None:
        try:
            c.sock.send(wire.encode_control(obj), SEND_FLAGS)
        except OSError:
            pass  # a reader that cannot take a reply loses it, like a frame

    # --- stats ------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Snapshot of the counters (approximate while running in a thread, exact after stop)."""
        now = self._now() if self._realtime else self._free_at
        elapsed = now - self._t0
        lo = now - self.window_s
        log = tuple(self._busy_log)  # one C-level copy: safe against the hub thread appending
        busy_window = sum(min(e, now) - max(s, lo) for s, e in log if e > lo and s < now)
        faults = dict(self._inj.counts) if self._inj else {}
        return {
            "socket": self.socket_path, "timing": self.timing, "bitrate": self.bitrate,
            "data_bitrate": self.data_bitrate, "fd": self.fd, "stuffing": self.stuffing,
            "epoch": self._epoch, "clock_s": elapsed, "frames": self.frames, "bits": self.bits,
            "error_frames": self.error_frames, "busy_s": self.busy_s,
            "load": self.busy_s / elapsed if elapsed > 0 else 0.0,
            "load_window": max(0.0, busy_window) / self.window_s, "window_s": self.window_s,
            "malformed": self.malformed, "drops": dict(self.drops),
            "retransmissions": self.retransmissions, "bus_off": self.bus_off,
            "fault_config": self.faults.to_dict() if self._inj else None, "faults": faults,
            "clients": [c.info() for c in self._all],
            "spin_us": self.spin.spin_s * 1e6 if self._realtime else None,  # the learnt spin now
        }


def read_hub_stats(socket_path: str | os.PathLike[str], timeout: float = 2.0) -> dict[str, Any]:
    """Ask a running hub for its stats (a short-lived control connection).

    :raises HubNotFoundError: nothing listens at socket_path.
    :raises HubTimeoutError: the hub did not answer within timeout.
    """
    path = os.fspath(socket_path)
    deadline = time.monotonic() + timeout
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        try:
            sock.connect(path)
        except (FileNotFoundError, ConnectionRefusedError) as err:
            raise HubNotFoundError(f"no hub listening at {path}: start one with `hil bus` "
                                   "or use `hil demo`") from err
        sock.send(wire.encode_control({"op": "hello", "role": "control", "name": "stats",
                                       "pid": os.getpid()}))
        sock.send(wire.encode_control({"op": "stats"}))
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise HubTimeoutError(f"hub at {path} did not answer a stats request in {timeout} s")
            sock.settimeout(left)
            try:
                data = sock.recv(1 << 20)
            except socket.timeout:
                continue
            if not data:
                raise HubTimeoutError(f"hub at {path} closed the connection before answering")
            try:
                msg = wire.decode_control(data)
            except WireDecodeError:
                continue
            if msg["op"] == "stats":
                return msg["stats"]
    finally:
        sock.close()

