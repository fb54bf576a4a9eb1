"""What the plant emulator serves and reports: its buses, stats, scheduled drive faults, errors.

Apart from emulator.py so that the emulator, its run loop (emulator_loop.py) and the processes
that build it (hil/plant_main.py) share them without importing each other.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Any, Callable

import can

from virtual_bus.errors import VirtualBusError


class EmulatorError(VirtualBusError):
    """The emulator cannot run (bad clock, a bus that went away)."""


@dataclass
class EmulatedBus:
    """One bus with the device group on it and which arm joints that group drives."""

    bus: can.BusABC
    # Cia402DeviceGroup | MitDeviceGroup: handle, is_sync, torques, set_state, enabled, last_commands,
    # on_sync, poll, close (a group whose is_sync is ever true takes on_sync(now, sampled, data,
    # stamp): `sampled()` once its TPDOs are out, data the SYNC's payload, stamp its timestamp)
    group: Any
    indices: tuple[int, ...]
    silencer: "SilenceableBus | None" = None  # what the group sends through, to make drives go silent


@dataclass
class EmulatorStats:
    frames: int = 0
    triggers: int = 0
    plant_time_s: float = 0.0
    errors: list[str] = field(default_factory=list)
    #: CiA 402: frames (RPDOs and SYNCs) served by the compiled loop (virtual_bus/cia402_server.py)
    compiled_frames: int = 0


@dataclass(frozen=True)
class DriveFaultEvent:
    """A scheduled drive-side fault: at plant time `at_s`, joint `index` faults (EMCY `code`)
    or, with code None, goes silent (lost power: no heartbeat, no PDOs, no replies)."""

    at_s: float
    index: int
    code: int | None


class SilenceableBus:
    """The device side's view of a bus, with frames of silenced nodes swallowed.

    Why a proxy: a dead drive sends nothing; the device group keeps running its state machine,
    but nothing it says reaches the wire.
    """

    def __init__(self, bus: can.BusABC) -> None:
        self._bus = bus
        self.silenced: set[int] = set()

    def send(self, msg: can.Message, timeout: float | None = None, ready_at: float | None = None) -> None:
        """`ready_at` only where the wrapped bus takes it (HubBus.takes_ready_at)."""
        if self.silenced and _sender_node(msg) in self.silenced:
            return
        if ready_at is None:
            self._bus.send(msg, timeout)
        else:
            self._bus.send(msg, timeout, ready_at=ready_at)

    @property
    def send_raw(self) -> Callable[..., None] | None:
        """The wrapped bus's send_raw (HubBus), with silenced nodes swallowed; None without one."""
        send = getattr(self._bus, "send_raw", None)
        if send is None:
            return None

        def send_raw(frame: bytes | bytearray | memoryview, timeout: float | None = None,
                     ready_at: float | None = None) -> None:
            if self.silenced and _raw_sender_node(frame) in self.silenced:
                return
            if ready_at is None:
                send(frame, timeout)
            else:
                send(frame, timeout, ready_at=ready_at)

        return send_raw

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)


def _sender_node(msg: can.Message) -> int:
    """Node id of a device-side frame: CANopen puts it in the id, MIT replies in data[0]."""
    if msg.arbitration_id >= 0x080:
        return msg.arbitration_id & 0x7F
    return msg.data[0] & 0x0F if msg.data else -1



def _raw_sender_node(frame: bytes | bytearray | memoryview) -> int:
    """_sender_node of a frame in SocketCAN layout (can_id in host order, data from byte 8)."""
    can_id = int.from_bytes(frame[0:4], sys.byteorder) & 0x1FFFFFFF
    if can_id >= 0x080:
        return can_id & 0x7F
    return frame[8] & 0x0F if frame[4] else -1


def uses_sync(eb: EmulatedBus) -> bool:
    """True for groups whose cycle is triggered by SYNC (CiA 402), False for MIT."""
    return bool(eb.group.is_sync(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)))
