"""One emulated CiA 402 drive (device side): a canopen LocalNode, the 402 FSA and the PDO glue.

Driven by Cia402DeviceGroup (virtual_bus/cia402_device.py), which routes the bus's frames to it
and owns the clock: no threads, every timer is evaluated in `poll(now)`. What a PDO carries
and how it is packed is virtual_bus/cia402_pdo.py.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import canopen
from canopen import objectdictionary as cod
from canopen.sdo import SdoAbortedError

from drivers.cia402.codec import MappingEntry, NmtCommand, NmtState, Od, encode_heartbeat, error_register_for
from drivers.cia402.objects import Cia402Joint
from drivers.cia402.statemachine import (
    POWER_ENABLED,
    State402,
    device_auto_transition,
    device_fault,
    device_transition,
)
from virtual_bus.cia402_pdo import (
    LIVE,
    Pdo,
    apply_generic,
    check_pdo_write,
    compile_pdo,
    pack_generic,
    resolve,
)

EMCY_RPDO_TIMEOUT = 0x8250
EMCY_HEARTBEAT = 0x8130
EMCY_PDO_LENGTH = 0x8210
_NMT_BY_NAME = {
    "INITIALISING": NmtState.BOOT_UP,
    "STOPPED": NmtState.STOPPED,
    "OPERATIONAL": NmtState.OPERATIONAL,
    "PRE-OPERATIONAL": NmtState.PRE_OPERATIONAL,
}
_SUPPORTED_MODES = (0, 10)  # no mode, cyclic synchronous torque
#: how far ahead poll() says it is next due when nothing is (no heartbeat, no watchdog): also how
#: late a timer set up by an SDO write (0x1017 heartbeat, 0x1016 consumer, RPDO event timers) can
#: start, since the write does not reschedule the poll; 50 ms costs 20 polls a second
POLL_IDLE_S = 0.05


class EmulatedDrive:
    """One emulated drive: LocalNode + 402 FSA + PDO glue. Driven by Cia402DeviceGroup."""

    def __init__(self, joint: Cia402Joint, eds_path: Path, network: canopen.Network) -> None:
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
        #: 0x1019 as of the last PDO compile (> 1: SYNCs carry a counter), and the sync_count at
        #: which each TPDO with a SYNC start value met its start (by PDO number)
        self.sync_overflow = 0
        self.tpdo_started: dict[int, int] = {}
        self.rpdo_latch: dict[int, bytes] = {}
        self.rpdo_time: dict[int, float] = {}
        self.master_heartbeat_time: float | None = None
        self.next_heartbeat: float | None = None
        self.next_event: dict[int, float] = {}
        self.rpdos: tuple[Pdo, ...] = ()
        self.tpdos: tuple[Pdo, ...] = ()
        self.pdo_dirty = True
        #: called whenever this drive's PDO set changes (marked dirty or recompiled), so the
        #: group's COB-ID routes are rebuilt before the next frame is routed
        self.on_pdo_change: Callable[[], None] = _nothing
        self.frames_ignored = 0
        #: decoded OD values read on the cyclic path (0x6060, 0x6072, 0x1017, ...) by index,
        #: subindex: the data store stays the truth, every write through the node drops its
        #: index here (write callback) and a reset drops everything
        self._od_cache: dict[int, dict[int, int]] = {}
        self._by_number: dict[int, Pdo] = {}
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
        self._pdos_changed()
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
            self.tpdo_started.clear()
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
        if index not in LIVE:
            self._od_cache.setdefault(index, {})[subindex] = value
        return value

    def _on_read(self, index: int, subindex: int, od: cod.ODVariable):
        live = LIVE.get(index)
        return None if live is None else live(self)

    def _on_write(self, index: int, subindex: int, od: cod.ODVariable, data: bytes) -> None:
        """Validate and act on SDO writes (raising SdoAbortedError aborts and discards)."""
        self._act_on_write(index, subindex, od, data)
        # accepted: the node stores `data` right after this callback returns
        self._od_cache.pop(index, None)

    def _act_on_write(self, index: int, subindex: int, od: cod.ODVariable, data: bytes) -> None:
        value = od.decode_raw(data)
        if 0x1400 <= index <= 0x1BFF:
            check_pdo_write(self.od, self._u, index, subindex, value)
            self._pdos_changed()
        elif index == Od.SYNC_COUNTER_OVERFLOW:  # read when the PDOs are compiled
            if value == 1 or value > 240:
                raise SdoAbortedError(0x06090030)  # CiA 301: 0 or 2..240
            self._pdos_changed()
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

    def _pdos_changed(self) -> None:
        """Recompile the PDOs before the next SYNC or RPDO, and have the group reroute."""
        self.pdo_dirty = True
        self.on_pdo_change()

    def _resolve(self, entry: MappingEntry) -> cod.ODVariable | None:
        """The variable `entry` maps in this drive's OD (virtual_bus/cia402_pdo.py)."""
        return resolve(self.od, entry)

    def compile_pdos(self) -> None:
        """Read the PDO communication and mapping parameters currently in the OD."""
        od, read = self.od, self._u
        self.rpdos = tuple(compile_pdo(od, read, 0x1400, n) for n in range(4) if 0x1400 + n in od)
        self.tpdos = tuple(compile_pdo(od, read, 0x1800, n) for n in range(4) if 0x1800 + n in od)
        self._by_number = {p.number: p for p in self.rpdos}
        self.sync_overflow = self._u(Od.SYNC_COUNTER_OVERFLOW) if Od.SYNC_COUNTER_OVERFLOW in od else 0
        self.tpdo_started.clear()
        self.next_event.clear()
        self.pdo_dirty = False
        self.on_pdo_change()

    # --- PDOs ------------------------------------------------------------------------------

    def pack_tpdo(self, pdo: Pdo) -> bytes:
        if pdo.fast is not None:
            pack, getters = pdo.fast
            return pack(*[get(self) for get in getters])
        return self._pack_tpdo_generic(pdo)

    def _pack_tpdo_generic(self, pdo: Pdo) -> bytes:
        """canopen's per-entry path, for a mapping the fast path does not cover."""
        return pack_generic(self, pdo)

    def on_rpdo(self, pdo: Pdo, data: bytes, now: float) -> None:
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

    def _apply_rpdo(self, pdo: Pdo, data: bytes) -> None:
        if pdo.fast is not None:
            unpack_from, attrs = pdo.fast
            for attr, value in zip(attrs, unpack_from(data)):
                setattr(self, attr, value)
            return
        apply_generic(self, pdo, data)

    def on_sync(self, send, counter: int | None = None) -> None:
        if self.sample_tpdos(send, counter):
            self.apply_latched()

    def sample_tpdos(self, send, counter: int | None = None) -> bool:
        """SYNC, first half: the synchronous TPDOs due now, sampled and sent; False when not
        OPERATIONAL (then the SYNC is ignored altogether). `counter`: the SYNC's counter byte."""
        if self.nmt_state != NmtState.OPERATIONAL:
            return False
        if self.pdo_dirty:
            self.compile_pdos()
        self.sync_count += 1
        count = self.sync_count
        for pdo in self.tpdos:
            trans_type = pdo.trans_type
            if not pdo.enabled or trans_type > 240:
                continue
            if trans_type and pdo.sync_start and self.sync_overflow > 1 and counter is not None:
                start = self.tpdo_started.get(pdo.number)
                if start is None:  # waiting for the SYNC that counts as this PDO's first
                    if counter != pdo.sync_start:
                        continue
                    start = self.tpdo_started[pdo.number] = count
                due = (count - start) % trans_type == 0
            else:
                due = trans_type == 0 or count % trans_type == 0
            if due:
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
        deadlines = [now + POLL_IDLE_S]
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
