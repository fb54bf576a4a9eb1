"""Emulated CiA 402 CST drives (device side), several on one bus, for the plant emulator.

Each drive is a canopen LocalNode built from the same EDS as the host uses (object
dictionary, SDO server, NMT slave, EMCY producer) plus the glue canopen lacks
(FIELD_NOTES §1a): SYNC consumer, RPDOs latched on reception and applied at the next SYNC,
TPDOs packed from the mapping currently in the object dictionary (so a master that maps
differently gets what it mapped), the CiA 402 FSA, the RPDO deadline watchdog (0x1400:5 ->
EMCY 0x8250 + FAULT) and the heartbeat consumer (0x1016 -> EMCY 0x8130 + 0x6007 reaction).

No threads and no clock: the caller feeds every frame (`handle`, `on_sync`) and calls
`poll(now)` with its own clock, so watchdogs are deterministic under simulated time. That is
also why the canopen Network here has no Notifier and an inert `send_periodic`: heartbeats
are produced by `poll`, not by a python-can background task.

This module routes one bus's frames to the drives; one drive (NMT, OD glue, FSA, timers) is
virtual_bus/cia402_drive_model.py, and what its PDOs carry virtual_bus/cia402_pdo.py.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Callable, Sequence

import can
import canopen
import numpy as np

from drivers.cia402.codec import Broadcast, NmtState, decode_heartbeat, decode_nmt
from drivers.cia402.objects import DEFAULT_EDS_PATH, Cia402Joint, check_joints
from drivers.cia402.statemachine import State402
from drivers.errors import DriveError, ProtocolDecodeError
from virtual_bus.bus import answer_delay_on
from virtual_bus.cia402_drive_model import POLL_IDLE_S, EmulatedDrive
from virtual_bus.cia402_pdo import Pdo, compile_fast, wrap_int32

#: the names this module had for them before the drive and its PDOs got modules of their own
#: (tests import them from here)
_Drive, _Pdo, _compile_fast = EmulatedDrive, Pdo, compile_fast


def _by_id(frame: tuple[int, bytes]) -> int:
    """Arbitration order of 11-bit data frames: the lower id wins."""
    return frame[0]


class _InertTask:
    """Stands in for python-can's periodic task: heartbeats come from poll(now)."""

    def stop(self) -> None:
        pass

    def update(self, data: bytes) -> None:
        pass


class _DeviceNetwork(canopen.Network):
    """canopen Network on the injected bus without a Notifier (frames come via notify)."""

    def send_periodic(self, can_id, data, period, remote=False):  # type: ignore[override]
        return _InertTask()


class Cia402DeviceGroup:
    """Several emulated CiA 402 drives on one bus, driven by the plant emulator's loop.

    The caller receives every frame from `bus` and routes it: `is_sync(msg)` -> `on_sync`,
    everything else -> `handle` (SYNC frames given to `handle` are ignored). Replies (SDO,
    TPDOs, EMCY, heartbeats) go out on `bus`. `now` is the caller's clock in seconds.
    On a bus that takes ready times (HubBus.takes_ready_at) a SYNC's TPDOs are ready
    `answer_delay_s` after the SYNC's end (the firmware's turnaround), not when this process woke.
    """

    def __init__(
        self, bus: can.BusABC, joints: Sequence[Cia402Joint], *, eds_path: str | None = None,
        answer_delay_s: float = 0.0,
    ) -> None:
        joints = tuple(joints)
        check_joints(joints)
        self._bus = bus
        self._network = _DeviceNetwork(bus)
        path = Path(eds_path) if eds_path is not None else DEFAULT_EDS_PATH
        self._drives = tuple(EmulatedDrive(joint, path, self._network) for joint in joints)
        for drive in self._drives:
            drive.on_pdo_change = self._invalidate_routes
        self._by_sdo = {0x600 + d.joint.node_id: d for d in self._drives}
        self._by_name = {d.joint.name: d for d in self._drives}
        self._rpdo_routes: dict[int, tuple[EmulatedDrive, Pdo]] = {}
        self._routes_valid = False
        self._closed = False
        self._send_lock = self._network.send_lock
        #: added to a SYNC's timestamp for its TPDOs' ready time; None: the bus takes none
        self.answer_delay_s = answer_delay_on(bus, answer_delay_s, "Cia402DeviceGroup", DriveError)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(d.joint.name for d in self._drives)

    def _send(self, can_id: int, data: bytes, ready_at: float | None = None) -> None:
        """A frame the drives produce themselves (TPDO, heartbeat): what canopen's
        Network.send_message does for an 11-bit id, without its per-frame checks (no Notifier)."""
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
        with self._send_lock:
            self._bus.send(msg) if ready_at is None else self._bus.send(msg, ready_at=ready_at)

    def _invalidate_routes(self) -> None:
        self._routes_valid = False

    def _routes(self) -> dict[int, tuple[EmulatedDrive, Pdo]]:
        """RPDO COB-ID -> (drive, PDO), rebuilt (compiling dirty drives) after any PDO change."""
        if not self._routes_valid:
            for drive in self._drives:
                if drive.pdo_dirty:
                    drive.compile_pdos()
            routes: dict[int, tuple[EmulatedDrive, Pdo]] = {}
            for drive in self._drives:
                for pdo in drive.rpdos:
                    if pdo.enabled:
                        routes[pdo.cob_id] = (drive, pdo)
            self._rpdo_routes = routes
            self._routes_valid = True
        return self._rpdo_routes

    @staticmethod
    def is_sync(msg: can.Message) -> bool:
        return (
            msg.arbitration_id == Broadcast.SYNC
            and not msg.is_extended_id
            and not msg.is_remote_frame
            and not msg.is_error_frame
            and msg.dlc <= 1
        )

    def handle(self, msg: can.Message, now: float) -> None:
        """Process one non-SYNC frame (NMT, SDO request, RPDO, the master's heartbeat)."""
        if self._closed or msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        can_id = msg.arbitration_id
        data = bytes(msg.data)
        if can_id == Broadcast.NMT:
            self._on_nmt(data, msg.timestamp, now)
            return
        drive = self._by_sdo.get(can_id)
        if drive is not None:
            self._network.notify(can_id, bytearray(data), msg.timestamp)
            return
        route = self._routes().get(can_id)
        if route is not None:
            route[0].on_rpdo(route[1], data, now)
            return
        if 0x701 <= can_id <= 0x77F:
            for drive in self._drives:
                producer, timeout = drive.consumer()
                if producer == can_id - 0x700 and timeout > 0:
                    try:
                        decode_heartbeat(can_id, data)
                    except ProtocolDecodeError:
                        continue
                    drive.on_master_heartbeat(now)

    def _on_nmt(self, data: bytes, timestamp: float, now: float) -> None:
        try:
            frame = decode_nmt(data)
        except ProtocolDecodeError:
            return
        before = {d: d.nmt_state for d in self._drives}
        self._network.notify(Broadcast.NMT, bytearray(data), timestamp)
        for drive in self._drives:
            if frame.node in (0, drive.joint.node_id):
                drive.after_nmt(frame.command, before[drive], now)
        self._routes_valid = False

    def on_sync(self, now: float, sampled: Callable[[], None] | None = None, data: bytes = b"",
                stamp: float | None = None) -> None:
        """Send the TPDOs sampled from set_state's state, then apply the latched RPDOs; `data`
        is the SYNC's payload (its counter, if it has one), `stamp` its end-of-frame timestamp.

        Every drive's TPDOs go out first (in drive order, as before), then every drive applies
        its latched RPDOs: a drive's TPDOs never depend on another drive, so the frames and the
        drives' states are those of one drive after the other, but the last TPDO leaves sooner.
        `sampled()`, if given, is called exactly once in between (torques() still the ones that
        held until this SYNC), also when the group is closed.
        """
        if self._closed:
            if sampled is not None:
                sampled()
            return
        self._routes()
        # each drive is its own CAN node: what they all have pending after a SYNC arbitrates by
        # id, so every TPDO1 (0x18x) goes before any TPDO2 (0x28x); one bus client is one FIFO
        # at the hub, so the order is made here
        pending: list[tuple[int, bytes]] = []
        counter = data[0] if len(data) == 1 else None
        synced = [drive for drive in self._drives if drive.sample_tpdos(lambda i, d: pending.append((i, d)), counter)]
        pending.sort(key=_by_id)
        ready = None if stamp is None or self.answer_delay_s is None else stamp + self.answer_delay_s
        for can_id, payload in pending:
            self._send(can_id, payload, ready)
        if sampled is not None:
            sampled()
        for drive in synced:
            drive.apply_latched()

    def poll(self, now: float) -> float:
        """Heartbeat production, RPDO and heartbeat-consumer watchdogs; next poll time."""
        if self._closed:
            return now + POLL_IDLE_S
        return min(drive.poll(now, self._send) for drive in self._drives)

    def torques(self) -> np.ndarray:
        """Joint-side N·m each drive applies now (0 unless OPERATION ENABLED in CST)."""
        return np.array([d.torque_nm() for d in self._drives], dtype=float)

    def set_state(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Latest joint-side state (rad, rad/s); each drive quantizes it to encoder counts."""
        for drive, position, velocity in zip(self._drives, q, dq):
            if math.isfinite(position):
                drive.position_counts = wrap_int32(drive.scaling.rad_to_counts(float(position)))
            if math.isfinite(velocity):
                drive.velocity_counts = wrap_int32(drive.scaling.rad_to_counts(float(velocity)))

    def enabled(self) -> np.ndarray:
        """Per joint: is the drive in OPERATION ENABLED (torque on, holding brake released)?"""
        return np.array([d.state == State402.OPERATION_ENABLED for d in self._drives])

    def last_commands(self) -> np.ndarray:
        """Per joint: device time of its last RPDO (or of enabling, where its RPDO deadline starts),
        NaN before either: what its RPDO watchdog counts from."""
        return np.array([max(d.rpdo_time.values(), default=math.nan) for d in self._drives])

    def node_ids(self) -> tuple[int, ...]:
        return tuple(d.joint.node_id for d in self._drives)

    def inject_fault(self, joint: str | int, emcy_code: int) -> None:
        """Make a drive fault as if it detected `emcy_code` (EMCY sent, FAULT, zero torque)."""
        self._drive(joint).fault(emcy_code)

    def state_of(self, joint: str | int) -> State402:
        """The FSA state of one drive (for tests and the emulator's status display)."""
        return self._drive(joint).state

    def nmt_state_of(self, joint: str | int) -> NmtState:
        return self._drive(joint).nmt_state

    def _drive(self, joint: str | int) -> EmulatedDrive:
        if isinstance(joint, int):
            if not 0 <= joint < len(self._drives):
                raise DriveError(f"joint index {joint} out of range 0..{len(self._drives) - 1}")
            return self._drives[joint]
        try:
            return self._by_name[joint]
        except KeyError:
            raise DriveError(f"no emulated CiA 402 joint named {joint!r} (have {self.joint_names})") from None

    def close(self) -> None:
        """Stop processing; the bus belongs to the caller and is left open."""
        if self._closed:
            return
        self._closed = True
        for drive in self._drives:
            drive.node.nmt.stop_heartbeat()
