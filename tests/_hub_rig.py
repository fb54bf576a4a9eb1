"""Shared rig of the hub tests: frames, a bounded receive, and HubBus clients closed after
each test (``made`` is a test module's ``buses`` fixture list)."""
from __future__ import annotations

import time
from typing import Iterator

import can

from virtual_bus.bus import HubBus


def std(arb: int, n: int = 8, **kw: object) -> can.Message:
    return can.Message(arbitration_id=arb, is_extended_id=False, data=bytes(n), **kw)


def recv_n(bus: can.BusABC, n: int, timeout: float = 5.0) -> list[can.Message]:
    out: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while len(out) < n:
        left = deadline - time.monotonic()
        msg = bus.recv(max(left, 0.0))
        if msg is None:
            raise AssertionError(f"got {len(out)} of {n} frames before the timeout: {out}")
        out.append(msg)
    return out


def drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(0)) is not None:
        out.append(msg)
    return out


def hub_clients() -> Iterator[list[HubBus]]:
    """The clients a test opens with :func:`open_bus`, shut down after it (``buses`` fixtures)."""
    made: list[HubBus] = []
    yield made
    for b in made:
        b.shutdown()


def open_bus(made: list[HubBus], path: str, **kw: object) -> HubBus:
    bus = HubBus(path, **kw)
    made.append(bus)
    return bus
