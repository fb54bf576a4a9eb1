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
"""
from __future__ import annotations

import logging
import math
import struct
from operator import attrgetter
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import can
import canopen
import numpy as np
from canopen import objectdictionary as cod
from canopen.sdo import SdoAbortedError

from drivers.cia402.codec import (
    Broadcast,
    MappingEntry,
    NmtCommand,
    NmtState,
    Od,
    decode_heartbeat,
    decode_nmt,
    encode_heartbeat,
    error_register_for,
)
from drivers.cia402.objects import DEFAULT_EDS_PATH, Cia402Joint, check_joints
from drivers.cia402.statemachine import (
    POWER_ENABLED,
    State402,
    device_auto_transition,
    device_fault,
    device_transition,
    statusword_for,
)
from drivers.errors import DriveError, ProtocolDecodeError

logger = logging.getLogger(__name__)

EMCY_RPDO_TIMEOUT = 0x8250
EMCY_HEARTBEAT = 0x8130
EMCY_PDO_LENGTH = 0x8210
PDO_NOT_VALID = 0x80000000
_NMT_BY_NAME = {
    "INITIALISING": NmtState.BOOT_UP,
    "STOPPED": NmtState.STOPPED,
    "OPERATIONAL": NmtState.OPERATIONAL,
    "PRE-OPERATIONAL": NmtState.PRE_OPERATIONAL,
}
_SUPPORTED_MODES = (0, 10)  # no mode, cyclic synchronous torque
_POLL_IDLE_S = 1.0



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


class _Pdo(NamedTuple):
    number: int
    cob_id: int
    enabled: bool
    trans_type: int
    event_timer_ms: int
    entries: tuple[tuple[MappingEntry, cod.ODVariable], ...]
    nbytes: int
    #: the cyclic fast path compiled from `entries`, None where the generic path is needed:
    #: TPDO (struct pack, per entry a getter of the live value); RPDO (struct unpack_from,
    #: per entry the _Drive attribute it sets)
    fast: tuple[Callable[..., Any], tuple[Any, ...]] | None = None


#: Objects whose value lives in the drive, not in the OD's data store (the read callback's
#: answers): a function of the drive per index, whatever the subindex.
_LIVE: dict[int, Callable[["_Drive"], int]] = {
    Od.STATUSWORD: lambda d: statusword_for(d.state),
    Od.POSITION_ACTUAL: attrgetter("position_counts"),
    Od.VELOCITY_ACTUAL: attrgetter("velocity_counts"),
    Od.TORQUE_ACTUAL: attrgetter("applied_permille"),
    Od.CONTROLWORD: attrgetter("controlword"),
    Od.TARGET_TORQUE: attrgetter("target_permille"),
    Od.MODES_OF_OPERATION_DISPLAY: lambda d: d._u(Od.MODES_OF_OPERATION),
    Od.ERROR_CODE_402: attrgetter("error_code"),
    Od.ERROR_REGISTER: lambda d: error_register_for(d.error_code),
}
#: RPDO entries the drive keeps as attributes (applied at SYNC without the OD's set_data)
_RPDO_ATTRS = {Od.CONTROLWORD: "controlword", Od.TARGET_TORQUE: "target_permille"}


def _struct_code(var: cod.ODVariable) -> str | None:
    """The struct code canopen's encode_raw/decode_raw use for `var`, if a plain one with no
    range to warn about (else the PDO takes the generic path, which does what canopen does)."""
    packer = var.STRUCT_TYPES.get(var.data_type)
    if not isinstance(packer, struct.Struct) or var.min is not None or var.max is not None:
        return None
    return packer.format.lstrip("<>=!@")


class _Drive:
    """One emulated drive: LocalNode + 402 FSA + PDO glue. Driven by Cia402DeviceGroup."""

    def __init__(self, joint: Cia402Joint, eds_path: Path, network: _DeviceNetwork) -> None:
        self.joint = joint
        self.scaling = joint.scaling
        self.node = canopen.LocalNode(joint.node_id, str(eds_path))
        self.od = self.node.object_dictionary
        network.add_node(self.node)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.state = State402.NOT_READY_TO_SWITCH_ON
        self.controlword = 0
        self.previous_controlword = 0
        self.target_permille = 0
        self.applied_permille = 0
        self.position_counts = 0
        self.velocity_counts = 0
        self.error_code = 0
        self.sync_count = 0
        self.rpdo_latch: dict[int, bytes] = {}
        self.rpdo_time: dict[int, float] = {}
        self.master_heartbeat_time: float | None = None
        self.next_heartbeat: float | None = None
        self.next_event: dict[int, float] = {}
        self.rpdos: tuple[_Pdo, ...] = ()
        self.tpdos: tuple[_Pdo, ...] = ()
        self.pdo_dirty = True
        #: called whenever this drive's PDO set changes (marked dirty or recompiled), so the
        #: group's COB-ID routes are rebuilt before the next frame is routed
        self.on_pdo_change: Callable[[], None] = _nothing
        self.frames_ignored = 0
        #: decoded OD values read on the cyclic path (0x6060, 0x6072, 0x1017, ...) by index,
        #: subindex: the data store stays the truth, every write through the node drops its
        #: index here (write callback) and a reset drops everything
        self._od_cache: dict[int, dict[int, int]] = {}
        self._by_number: dict[int, _Pdo] = {}
        self._boot(NmtCommand.RESET_NODE)

    # --- NMT -----------------------------------------------------------------------------

    @property
    def nmt_state(self) -> NmtState:
        return _NMT_BY_NAME.get(self.node.nmt.state, NmtState.STOPPED)

    def _boot(self, reset: NmtCommand) -> None:
        """Reset (node: whole OD, communication: 0x1000-0x1FFF), boot-up, PRE-OPERATIONAL."""
        store = self.node.data_store
        for index in list(store):
            if reset == NmtCommand.RESET_NODE or 0x1000 <= index <= 0x1FFF:
                del store[index]
        store.setdefault(Od.RATED_TORQUE, {})[0] = self.od[Od.RATED_TORQUE].encode_raw(
            self.joint.rated_torque_mnm
        )
        self._od_cache.clear()
        if reset == NmtCommand.RESET_NODE:
            self.controlword = self.previous_controlword = self.target_permille = 0
            self.error_code = 0
            self.state = device_auto_transition(State402.NOT_READY_TO_SWITCH_ON)
        self._power_off_if_enabled()
        self.pdo_dirty = True
        self.on_pdo_change()
        self.rpdo_latch.clear()
        self.rpdo_time.clear()
        self.master_heartbeat_time = None
        self.next_heartbeat = None
        self.node.nmt.send_command(NmtCommand.RESET_NODE)  # canopen sends the boot-up frame
        self.node.nmt.send_command(NmtCommand.ENTER_PRE_OPERATIONAL)

    def after_nmt(self, command: NmtCommand, before: NmtState, now: float) -> None:
        if command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            self._boot(command)
            return
        after = self.nmt_state
        if after == NmtState.OPERATIONAL and before != NmtState.OPERATIONAL:
            self.compile_pdos()
            self.sync_count = 0
            self.rpdo_latch.clear()
            self.rpdo_time.clear()
        elif before == NmtState.OPERATIONAL and after != NmtState.OPERATIONAL:
            # Leaving OPERATIONAL with the power stage on: no more set-points, so power off.
            self._power_off_if_enabled()

    # --- object dictionary glue ----------------------------------------------------------

    def _u(self, index: int, subindex: int = 0) -> int:
        subs = self._od_cache.get(index)
        if subs is not None and subindex in subs:
            return subs[subindex]
        obj = self.od[index]
        var = obj if isinstance(obj, cod.ODVariable) else obj[subindex]
        value = var.decode_raw(self.node.get_data(index, subindex))
        if index not in _LIVE:
            self._od_cache.setdefault(index, {})[subindex] = value
        return value

    def _on_read(self, index: int, subindex: int, od: cod.ODVariable):
        live = _LIVE.get(index)
        return None if live is None else live(self)

    def _on_write(self, index: int, subindex: int, od: cod.ODVariable, data: bytes) -> None:
        """Validate and act on SDO writes (raising SdoAbortedError aborts and discards)."""
        self._act_on_write(index, subindex, od, data)
        # accepted: the node stores `data` right after this callback returns
        self._od_cache.pop(index, None)

    def _act_on_write(self, index: int, subindex: int, od: cod.ODVariable, data: bytes) -> None:
        value = od.decode_raw(data)
        if 0x1400 <= index <= 0x1BFF:
            self._check_pdo_write(index, subindex, value)
            self.pdo_dirty = True
            self.on_pdo_change()
        elif index == Od.CONTROLWORD:
            self.controlword = value
            self._apply_controlword()
        elif index == Od.TARGET_TORQUE:
            self.target_permille = value
            self._update_torque()
        elif index == Od.MODES_OF_OPERATION:
            if value not in _SUPPORTED_MODES:
                raise SdoAbortedError(0x06090030)  # value range exceeded
        elif index == Od.PRODUCER_HEARTBEAT_TIME:
            self.next_heartbeat = None  # produce at once with the new period
        elif index == Od.CONSUMER_HEARTBEAT_TIME:
            self.master_heartbeat_time = None  # armed by the first heartbeat received

    def _check_pdo_write(self, index: int, subindex: int, value: int) -> None:
        is_mapping = 0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF
        is_rx = index < 0x1800
        if not is_mapping:
            if subindex == 2 and not (value <= 240 or value in (254, 255)):
                raise SdoAbortedError(0x06090030)
            return
        comm = index - 0x200
        if not self._u(comm, 1) & PDO_NOT_VALID:
            raise SdoAbortedError(0x08000022)  # mapping of a valid PDO cannot change
        if subindex == 0:
            if value > 8:
                raise SdoAbortedError(0x06090030)
            bits = sum(MappingEntry.from_raw(self._u(index, i)).bits for i in range(1, value + 1))
            if bits > 64:
                raise SdoAbortedError(0x06040042)  # PDO length exceeded
            return
        if value == 0:
            return
        entry = MappingEntry.from_raw(value)
        var = self._resolve(entry)
        if var is None:
            raise SdoAbortedError(0x06020000)  # object does not exist
        mappable = var.pdo_mappable and (var.writable if is_rx else var.readable)
        if not mappable or entry.bits != len(var):
            raise SdoAbortedError(0x06040041)  # object cannot be mapped to the PDO

    def _resolve(self, entry: MappingEntry) -> cod.ODVariable | None:
        obj = self.od.get(entry.index)
        if obj is None:
            return None
        if isinstance(obj, cod.ODVariable):
            return obj if entry.subindex == 0 else None
        return obj.get(entry.subindex)

    def compile_pdos(self) -> None:
        """Read the PDO communication and mapping parameters currently in the OD."""
        self.rpdos = tuple(self._compile(0x1400, n) for n in range(4) if 0x1400 + n in self.od)
        self.tpdos = tuple(self._compile(0x1800, n) for n in range(4) if 0x1800 + n in self.od)
        self._by_number = {p.number: p for p in self.rpdos}
        self.next_event.clear()
        self.pdo_dirty = False
        self.on_pdo_change()

    def _compile(self, comm_base: int, n: int) -> _Pdo:
        comm, mapping = comm_base + n, comm_base + 0x200 + n
        cob = self._u(comm, 1)
        event_timer = self._u(comm, 5) if 5 in self.od[comm] else 0
        entries = []
        for i in range(1, self._u(mapping, 0) + 1):
            entry = MappingEntry.from_raw(self._u(mapping, i))
            var = self._resolve(entry)
            if var is not None:
                entries.append((entry, var))
        return _Pdo(
            number=n + 1,
            cob_id=cob & 0x7FF,
            enabled=not cob & PDO_NOT_VALID,
            trans_type=self._u(comm, 2),
            event_timer_ms=event_timer,
            entries=tuple(entries),
            nbytes=sum(e.bits for e, _ in entries) // 8,
            fast=_compile_fast(tuple(entries), rx=comm_base == 0x1400),
        )

    # --- PDOs ------------------------------------------------------------------------------

    def pack_tpdo(self, pdo: _Pdo) -> bytes:
        if pdo.fast is not None:
            pack, getters = pdo.fast
            return pack(*[get(self) for get in getters])
        return self._pack_tpdo_generic(pdo)

    def _pack_tpdo_generic(self, pdo: _Pdo) -> bytes:
        """What canopen does per entry: the live value encoded, else the stored bytes."""
        out = bytearray()
        for entry, var in pdo.entries:
            live = self._on_read(entry.index, entry.subindex, var)
            out += var.encode_raw(live) if live is not None else self.node.get_data(entry.index, entry.subindex)
        return bytes(out)

    def on_rpdo(self, pdo: _Pdo, data: bytes, now: float) -> None:
        if self.nmt_state != NmtState.OPERATIONAL:
            self.frames_ignored += 1
            return
        if len(data) < pdo.nbytes:
            self.node.emcy.send(EMCY_PDO_LENGTH, error_register_for(EMCY_PDO_LENGTH))
            return
        self.rpdo_time[pdo.number] = now
        if pdo.trans_type <= 240:
            self.rpdo_latch[pdo.number] = bytes(data)  # applied at the next SYNC
        else:
            self._apply_rpdo(pdo, bytes(data))
            self._apply_controlword()

    def _apply_rpdo(self, pdo: _Pdo, data: bytes) -> None:
        if pdo.fast is not None:
            unpack_from, attrs = pdo.fast
            for attr, value in zip(attrs, unpack_from(data)):
                setattr(self, attr, value)
            return
        offset = 0
        for entry, var in pdo.entries:
            size = entry.bits // 8
            chunk = data[offset : offset + size]
            offset += size
            if entry.index == Od.CONTROLWORD:
                self.controlword = var.decode_raw(chunk)
            elif entry.index == Od.TARGET_TORQUE:
                self.target_permille = var.decode_raw(chunk)
            else:
                try:
                    self.node.set_data(entry.index, entry.subindex, chunk)
                except SdoAbortedError as err:
                    logger.info("node %d: RPDO%d entry %s rejected: %s", self.joint.node_id, pdo.number, entry, err)

    def on_sync(self, send) -> None:
        if self.sample_tpdos(send):
            self.apply_latched()

    def sample_tpdos(self, send) -> bool:
        """SYNC, first half: the synchronous TPDOs due now, sampled and sent; False when not
        OPERATIONAL (then the SYNC is ignored altogether)."""
        if self.nmt_state != NmtState.OPERATIONAL:
            return False
        if self.pdo_dirty:
            self.compile_pdos()
        self.sync_count += 1
        count = self.sync_count
        for pdo in self.tpdos:
            trans_type = pdo.trans_type
            if pdo.enabled and trans_type <= 240 and (trans_type == 0 or count % trans_type == 0):
                send(pdo.cob_id, self.pack_tpdo(pdo))
        return True

    def apply_latched(self) -> None:
        """SYNC, second half: the RPDOs latched since the last SYNC take effect."""
        if self.rpdo_latch:
            by_number = self._by_number
            for number, data in self.rpdo_latch.items():
                self._apply_rpdo(by_number[number], data)
            self.rpdo_latch.clear()
        self._apply_controlword()

    # --- CiA 402 ---------------------------------------------------------------------------

    def _apply_controlword(self) -> None:
        new = device_transition(self.state, self.controlword, self.previous_controlword)
        self.previous_controlword = self.controlword
        if self.state == State402.FAULT and new != State402.FAULT:
            self.error_code = 0
            self.node.emcy.reset()
        if new == State402.OPERATION_ENABLED and self.state != new:
            self.rpdo_time.clear()  # the deadline runs from enabling (set in poll)
        self.state = new
        self._update_torque()

    def _update_torque(self) -> None:
        if self.state == State402.OPERATION_ENABLED and self._u(Od.MODES_OF_OPERATION) == 10:
            limit = self._u(Od.MAX_TORQUE)
            self.applied_permille = max(-limit, min(limit, self.target_permille))
        else:
            self.applied_permille = 0

    def fault(self, code: int) -> None:
        """Fault reaction (zero torque) -> FAULT, EMCY `code`, 0x603F/0x1001 set."""
        self.state = device_auto_transition(device_fault(self.state))
        self.applied_permille = 0
        self.error_code = code
        self.node.emcy.send(code, error_register_for(code))

    def _power_off_if_enabled(self) -> None:
        if self.state in POWER_ENABLED:
            self.state = State402.SWITCH_ON_DISABLED
        self.applied_permille = 0

    def _connection_lost(self, code: int) -> None:
        """0x6007 abort connection option: 0 none, 1 fault, 2 disable voltage, 3 quick stop."""
        option = self._u(Od.ABORT_CONNECTION_OPTION)
        if option == 1:
            self.fault(code)
            return
        self.node.emcy.send(code, error_register_for(code))
        if option == 2:
            self._power_off_if_enabled()
        elif option == 3 and self.state == State402.OPERATION_ENABLED:
            self.state = State402.QUICK_STOP_ACTIVE
            self.applied_permille = 0

    # --- timers ----------------------------------------------------------------------------

    def on_master_heartbeat(self, now: float) -> None:
        self.master_heartbeat_time = now

    def consumer(self) -> tuple[int, float]:
        """(producer node id, timeout s) of 0x1016:1, (0, 0) when off."""
        value = self._u(Od.CONSUMER_HEARTBEAT_TIME, 1)
        return (value >> 16) & 0x7F, (value & 0xFFFF) / 1000.0

    def poll(self, now: float, send) -> float:
        deadlines = [now + _POLL_IDLE_S]
        period = self._u(Od.PRODUCER_HEARTBEAT_TIME) / 1000.0
        if period > 0:
            if self.next_heartbeat is None or now >= self.next_heartbeat:
                send(0x700 + self.joint.node_id, encode_heartbeat(self.nmt_state))
                late = self.next_heartbeat is None or now - self.next_heartbeat >= period
                self.next_heartbeat = (now if late else self.next_heartbeat) + period
            deadlines.append(self.next_heartbeat)
        if self.nmt_state != NmtState.OPERATIONAL:
            return min(deadlines)
        if self.pdo_dirty:
            self.compile_pdos()
        if self.state == State402.OPERATION_ENABLED:
            for pdo in self.rpdos:
                if pdo.enabled and pdo.event_timer_ms > 0:
                    last = self.rpdo_time.setdefault(pdo.number, now)
                    due = last + pdo.event_timer_ms / 1000.0
                    if now >= due:
                        self.fault(EMCY_RPDO_TIMEOUT)
                        break
                    deadlines.append(due)
        producer, timeout = self.consumer()
        if producer and timeout > 0 and self.master_heartbeat_time is not None:
            due = self.master_heartbeat_time + timeout
            if now >= due:
                self.master_heartbeat_time = None  # re-armed by the next heartbeat
                self._connection_lost(EMCY_HEARTBEAT)
            else:
                deadlines.append(due)
        for pdo in self.tpdos:  # event-driven TPDOs (254/255) with an event timer
            if pdo.enabled and pdo.trans_type >= 254 and pdo.event_timer_ms > 0:
                due = self.next_event.setdefault(pdo.number, now)
                if now >= due:
                    send(pdo.cob_id, self.pack_tpdo(pdo))
                    due = max(due + pdo.event_timer_ms / 1000.0, now)
                    self.next_event[pdo.number] = due
                deadlines.append(due)
        return min(deadlines)

    def torque_nm(self) -> float:
        return self.scaling.permille_to_torque(self.applied_permille)


def _nothing() -> None:
    pass


def _compile_fast(entries: tuple[tuple[MappingEntry, cod.ODVariable], ...], *, rx: bool
                  ) -> tuple[Callable[..., Any], tuple[Any, ...]] | None:
    """One struct for a whole PDO when every entry is a drive value (TPDO: a live object; RPDO:
    controlword or target torque) of a plain struct type whose size is the entry's: the same
    bytes as canopen's per-entry encode_raw/decode_raw, in one call. None otherwise."""
    codes = []
    for entry, var in entries:
        code = _struct_code(var)
        if code is None or entry.subindex != 0 or struct.calcsize("<" + code) * 8 != entry.bits:
            return None
        if (entry.index not in _RPDO_ATTRS) if rx else (entry.index not in _LIVE):
            return None
        codes.append(code)
    layout = struct.Struct("<" + "".join(codes))
    if rx:
        return layout.unpack_from, tuple(_RPDO_ATTRS[e.index] for e, _ in entries)
    return layout.pack, tuple(_LIVE[e.index] for e, _ in entries)


def _wrap_int32(value: int) -> int:
    """Encoders roll over; an int32 object wraps like the drive's register would."""
    return (value + 2**31) % 2**32 - 2**31


class Cia402DeviceGroup:
    """Several emulated CiA 402 drives on one bus, driven by the plant emulator's loop.

    The caller receives every frame from `bus` and routes it: `is_sync(msg)` -> `on_sync`,
    everything else -> `handle` (SYNC frames given to `handle` are ignored). Replies (SDO,
    TPDOs, EMCY, heartbeats) go out on `bus`. `now` is the caller's clock in seconds.
    """

    def __init__(
        self, bus: can.BusABC, joints: Sequence[Cia402Joint], *, eds_path: str | None = None
    ) -> None:
        joints = tuple(joints)
        check_joints(joints)
        self._bus = bus
        self._network = _DeviceNetwork(bus)
        path = Path(eds_path) if eds_path is not None else DEFAULT_EDS_PATH
        self._drives = tuple(_Drive(joint, path, self._network) for joint in joints)
        for drive in self._drives:
            drive.on_pdo_change = self._invalidate_routes
        self._by_sdo = {0x600 + d.joint.node_id: d for d in self._drives}
        self._by_name = {d.joint.name: d for d in self._drives}
        self._rpdo_routes: dict[int, tuple[_Drive, _Pdo]] = {}
        self._routes_valid = False
        self._closed = False
        self._send_lock = self._network.send_lock

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(d.joint.name for d in self._drives)

    def _send(self, can_id: int, data: bytes) -> None:
        """A frame the drives produce themselves (TPDO, heartbeat): what canopen's
        Network.send_message does for an 11-bit id, without its per-frame checks (no Notifier)."""
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
        with self._send_lock:
            self._bus.send(msg)

    def _invalidate_routes(self) -> None:
        self._routes_valid = False

    def _routes(self) -> dict[int, tuple[_Drive, _Pdo]]:
        """RPDO COB-ID -> (drive, PDO), rebuilt (compiling dirty drives) after any PDO change."""
        if not self._routes_valid:
            for drive in self._drives:
                if drive.pdo_dirty:
                    drive.compile_pdos()
            routes: dict[int, tuple[_Drive, _Pdo]] = {}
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

    def on_sync(self, now: float, sampled: Callable[[], None] | None = None) -> None:
        """Send the TPDOs sampled from set_state's state, then apply the latched RPDOs.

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
        synced = [drive for drive in self._drives if drive.sample_tpdos(lambda i, d: pending.append((i, d)))]
        pending.sort(key=_by_id)
        for can_id, data in pending:
            self._send(can_id, data)
        if sampled is not None:
            sampled()
        for drive in synced:
            drive.apply_latched()

    def poll(self, now: float) -> float:
        """Heartbeat production, RPDO and heartbeat-consumer watchdogs; next poll time."""
        if self._closed:
            return now + _POLL_IDLE_S
        return min(drive.poll(now, self._send) for drive in self._drives)

    def torques(self) -> np.ndarray:
        """Joint-side N·m each drive applies now (0 unless OPERATION ENABLED in CST)."""
        return np.array([d.torque_nm() for d in self._drives], dtype=float)

    def set_state(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Latest joint-side state (rad, rad/s); each drive quantizes it to encoder counts."""
        for drive, position, velocity in zip(self._drives, q, dq):
            if math.isfinite(position):
                drive.position_counts = _wrap_int32(drive.scaling.rad_to_counts(float(position)))
            if math.isfinite(velocity):
                drive.velocity_counts = _wrap_int32(drive.scaling.rad_to_counts(float(velocity)))

    def enabled(self) -> np.ndarray:
        """Per joint: is the drive in OPERATION ENABLED (torque on, holding brake released)?"""
        return np.array([d.state == State402.OPERATION_ENABLED for d in self._drives])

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

    def _drive(self, joint: str | int) -> _Drive:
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
