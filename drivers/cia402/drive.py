"""Host side of CiA 402 cyclic synchronous torque: a CyclicBus over an injected python-can Bus.

Coexistence with canopen (the STYLE.md "notify seam"): one `canopen.Network(bus)` that is
never `connect()`ed, so there is no Notifier thread. Its outbound seam (`send_message`) goes
through `_send` (counters + frame sink); inbound, the only frames handed to
`network.notify` are SDO responses. The SDO client waits for its response by pumping
`bus.recv` itself (`_PumpedSdoClient.read_response`), dispatching every other frame it meets
to the same decoder as the cyclic path. canopen thus provides SDO (expedited/segmented,
abort codes), NMT commands, the object dictionary from the EDS and the PDO map writes, while
the cyclic path (SYNC, RPDO1, TPDO1/2, EMCY, heartbeat) is our own lean code.

Start-up per drive: NMT pre-operational; check 0x1000 (CiA 402) and 0x6076 (rated torque
agrees with JointScaling); 0x6060 = 10, 0x6071 = 0, optional 0x6072; RPDO1/TPDO1/TPDO2
remapped and read back; other PDOs disabled; 0x1017, 0x1016:1, 0x6007; NMT start; then the
402 enable sequence with per-state timeouts (RPDO1 + SYNC per step, statusword by SDO).
"""
from __future__ import annotations

import dataclasses
import queue
import struct
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, Sequence

import can
import canopen
import numpy as np
from canopen.sdo import SdoAbortedError, SdoClient, SdoCommunicationError, SdoVariable
from canopen.sdo.constants import REQUEST_DOWNLOAD, REQUEST_UPLOAD, RESPONSE_ABORTED

from drivers.base import BusCounters, DriveLifecycle, DriveStatus, FrameSink
from drivers.cia402 import codec
from drivers.cia402.codec import CobBase, MappingEntry, NmtCommand, NmtState, Od
from drivers.cia402.objects import DEFAULT_EDS_PATH, Cia402Joint, check_joints
from drivers.cia402.statemachine import Controlword, State402, decode_state, next_controlword
from drivers.errors import ConfigurationError, DriveError, DriveTimeoutError, ProtocolDecodeError

PDO_NOT_VALID = 0x80000000
_KIND_TPDO1, _KIND_TPDO2, _KIND_EMCY, _KIND_HEARTBEAT, _KIND_SDO = range(5)
#: tries per SDO request (canopen's MAX_RETRIES counts tries, not retries)
SDO_ATTEMPTS = 3


class _PumpedSdoClient(SdoClient):
    """canopen's SDO client, waiting for responses by pumping the bus instead of a thread."""

    def __init__(self, rx_cobid: int, tx_cobid: int, od, pump: Callable[[Callable[[], bool], float], bool]):
        super().__init__(rx_cobid, tx_cobid, od)
        self._pump = pump
        self.last_object = (0, 0)  # (index, subindex) of the last initiated transfer

    def send_request(self, request) -> None:
        if request[0] & 0xE0 in (REQUEST_UPLOAD, REQUEST_DOWNLOAD):
            self.last_object = struct.unpack_from("<HB", bytes(request), 1)
        super().send_request(request)

    def read_response(self) -> bytes:
        self._pump(lambda: not self.responses.empty(), time.monotonic() + self.RESPONSE_TIMEOUT)
        try:
            response = self.responses.get_nowait()
        except queue.Empty:
            raise SdoCommunicationError("No SDO response received") from None
        if response[0] == RESPONSE_ABORTED:
            raise SdoAbortedError(struct.unpack_from("<L", response, 4)[0])
        return response


class _HostNode(canopen.RemoteNode):
    """RemoteNode whose SDO channel is a _PumpedSdoClient."""

    def __init__(self, node_id: int, eds: str, pump, sdo_timeout: float) -> None:
        self._pump = pump
        self._sdo_timeout = sdo_timeout
        super().__init__(node_id, eds)

    def add_sdo(self, rx_cobid, tx_cobid):
        client = _PumpedSdoClient(rx_cobid, tx_cobid, self.object_dictionary, self._pump)
        client.RESPONSE_TIMEOUT = self._sdo_timeout
        # a lost frame on a noisy bus must not fail commissioning: expedited requests are
        # idempotent, so resend up to SDO_ATTEMPTS times before giving up
        client.MAX_RETRIES = SDO_ATTEMPTS
        self.sdo_channels.append(client)
        if self.has_network():
            self.network.subscribe(client.tx_cobid, client.on_response)
        return client


class _HostNetwork(canopen.Network):
    """canopen Network whose outbound frames go through Cia402Bus._send."""

    def __init__(self, owner: "Cia402Bus") -> None:
        super().__init__(owner._bus)
        self._owner = owner

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        self._owner._send(can_id, bytes(data), remote)

    def send_periodic(self, *args, **kwargs):  # noqa: D401 - never used by the host
        raise DriveError("Cia402Bus paces every frame itself; canopen periodic tasks are not used")


#: When the host sends SYNC (Cia402Bus ``sync``). "in_cycle": begin_cycle sends it and collect
#: waits for its TPDOs. "after_commands" (pipelined, the sequential I/O schedule): SYNC goes out
#: right after the commands, so the drives' answers travel while the host sleeps and are read at
#: the next cycle's start (the state is one period old, the torque is applied one period sooner:
#: the same sample-to-actuation delay, without waiting ≥ 400 µs of wire time inside every
#: cycle). "ahead" (the overlapped schedule): SYNC opens every cycle, and the feedback read is
#: the answer to the previous cycle's SYNC, which travelled during the last period; the commands
#: go out after the compute and are latched until the next SYNC, so the wire carries SYNC, TPDOs
#: and RPDOs back to back while the host computes, at one period more from sample to actuation.
SYNC_MODES = ("in_cycle", "after_commands", "ahead")


class Cia402Bus:
    """CiA 402 CST drives on one CAN bus, run cyclically by the host loop (drivers.base.CyclicBus)."""

    #: Per-transition timeout of the enable sequence (canopen p402 uses the same values).
    # canopen p402 uses 0.4 s; a lost SDO answer on a noisy bus costs one sdo_timeout more
    TIMEOUT_SWITCH_STATE_SINGLE = 2.0
    TIMEOUT_RESET_FAULT = 2.0

    def __init__(
        self,
        bus: can.BusABC,
        joints: Sequence[Cia402Joint],
        *,
        name: str = "can0",
        eds_path: str | None = None,
        frame_sink: FrameSink | None = None,
        sdo_timeout: float = 0.2,
        heartbeat_ms: int = 100,
        master_node_id: int = 127,
        sync: str = "in_cycle",
    ) -> None:
        self._joints = tuple(joints)
        check_joints(self._joints)
        if not 0 < heartbeat_ms <= 0xFFFF:
            raise ConfigurationError(f"bus {name}: heartbeat_ms must be 1..65535, got {heartbeat_ms}")
        if not 1 <= master_node_id <= 127 or master_node_id in {j.node_id for j in self._joints}:
            raise ConfigurationError(f"bus {name}: master_node_id {master_node_id} must be 1..127 and no drive's")
        for joint in self._joints:
            if joint.heartbeat_consumer_ms and joint.heartbeat_consumer_ms <= heartbeat_ms:
                raise ConfigurationError(
                    f"joint {joint.name!r}: heartbeat_consumer_ms {joint.heartbeat_consumer_ms} must exceed "
                    f"the host's heartbeat period {heartbeat_ms} ms"
                )
        self.name = name
        self.joint_names = tuple(j.name for j in self._joints)
        self.counters = BusCounters()
        self._bus = bus
        self._sink = frame_sink
        self._sdo_timeout = sdo_timeout
        self._heartbeat_ms = heartbeat_ms
        if sync not in SYNC_MODES:
            raise ConfigurationError(f"bus {name}: sync must be one of {', '.join(SYNC_MODES)}, got {sync!r}")
        self._pipelined = sync == "after_commands"  # see SYNC_MODES
        self._sync_ahead = sync == "ahead"
        self._master_id = master_node_id
        self._eds = str(Path(eds_path) if eds_path is not None else DEFAULT_EDS_PATH)
        self._network = _HostNetwork(self)
        self._nodes = tuple(_HostNode(j.node_id, self._eds, self._pump, sdo_timeout) for j in self._joints)
        for node in self._nodes:
            self._network.add_node(node)
        n = len(self._joints)
        self._status = [DriveStatus(joint=j.name, node_id=j.node_id) for j in self._joints]
        self._state: list[State402 | None] = [None] * n
        self._nmt: list[NmtState | None] = [None] * n
        self._position = [0] * n
        self._velocity = [0] * n
        self._torque = [0] * n
        self._rpdo_ids = tuple(codec.cob_id(CobBase.RPDO1, j.node_id) for j in self._joints)
        self._routes: dict[int, tuple[int, int]] = {}
        for i, j in enumerate(self._joints):
            self._routes[codec.cob_id(CobBase.TPDO1, j.node_id)] = (_KIND_TPDO1, i)
            self._routes[codec.cob_id(CobBase.TPDO2, j.node_id)] = (_KIND_TPDO2, i)
            self._routes[codec.cob_id(CobBase.EMCY, j.node_id)] = (_KIND_EMCY, i)
            self._routes[codec.cob_id(CobBase.HEARTBEAT, j.node_id)] = (_KIND_HEARTBEAT, i)
            self._routes[codec.cob_id(CobBase.SDO_TX, j.node_id)] = (_KIND_SDO, i)
        self._fresh = [False] * n
        self._missing = n
        self._produce_heartbeat = any(j.heartbeat_consumer_ms for j in self._joints)
        self._next_heartbeat = 0.0
        self._active = False
        self._started = False
        self._configured = False
        self._stopped = False

    # --- frames ------------------------------------------------------------------------

    def _send(self, can_id: int, data: bytes, remote: bool = False) -> None:
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_remote_frame=remote)
        self._bus.send(msg)
        self.counters.frames_tx += 1
        if self._sink is not None:
            self._sink(msg, True)

    def _bump(self, key: str) -> None:
        self.counters.extra[key] = self.counters.extra.get(key, 0) + 1

    def _on_frame(self, msg: can.Message, cyclic: bool) -> None:
        """Decode one received frame; malformed/unknown ones are counted, never raised."""
        self.counters.frames_rx += 1
        if self._sink is not None:
            self._sink(msg, False)
        if msg.is_error_frame:
            self.counters.count_error_frame(msg)
            return
        route = None if msg.is_remote_frame or msg.is_extended_id else self._routes.get(msg.arbitration_id)
        if route is None:
            self.counters.unknown += 1
            return
        kind, i = route
        can_id, data = msg.arbitration_id, msg.data
        try:
            if kind == _KIND_TPDO1:
                frame = codec.decode_tpdo1(can_id, data)
                self._position[i], self._velocity[i] = frame
                if not cyclic:
                    self._bump("late_tpdo1")
                elif not self._fresh[i]:
                    self._fresh[i] = True
                    self._missing -= 1
            elif kind == _KIND_TPDO2:
                statusword, self._torque[i] = codec.decode_tpdo2(can_id, data)
                self._on_statusword(i, statusword)
            elif kind == _KIND_EMCY:
                self._on_emcy(i, codec.decode_emcy(can_id, data))
            elif kind == _KIND_HEARTBEAT:
                self._on_heartbeat(i, codec.decode_heartbeat(can_id, data))
            else:
                self._network.notify(can_id, data, msg.timestamp)
        except ProtocolDecodeError:
            self.counters.malformed += 1

    def _on_statusword(self, i: int, statusword: int) -> None:
        state = decode_state(statusword)
        if state == self._state[i]:
            return
        self._state[i] = state
        status = self._status[i]
        status.state = state.label
        if state in (State402.FAULT, State402.FAULT_REACTION_ACTIVE):
            status.fault = True
            status.fault_text = status.fault_text or f"drive reports {state.label}"
            if status.lifecycle != DriveLifecycle.FINALIZED:
                status.lifecycle = DriveLifecycle.FAULT
        elif status.lifecycle == DriveLifecycle.ACTIVE and state != State402.OPERATION_ENABLED:
            status.fault = True
            status.fault_text = f"drive left OPERATION ENABLED: now {state.label}"
            status.lifecycle = DriveLifecycle.FAULT

    def _on_emcy(self, i: int, frame: codec.EmcyFrame) -> None:
        self.counters.emcy += 1
        status = self._status[i]
        status.last_error_code = frame.code
        if frame.is_reset:
            if self._state[i] not in (State402.FAULT, State402.FAULT_REACTION_ACTIVE):
                status.fault, status.fault_text = False, ""
        else:
            status.fault = True
            status.fault_text = f"EMCY 0x{frame.code:04X} {frame.text} (register 0x{frame.register:02X})"

    def _on_heartbeat(self, i: int, state: NmtState) -> None:
        self._nmt[i] = state
        status = self._status[i]
        if status.lifecycle == DriveLifecycle.ACTIVE and state != NmtState.OPERATIONAL:
            status.fault = True
            status.fault_text = "drive rebooted (boot-up)" if state == NmtState.BOOT_UP else f"drive NMT {state.name}"
            status.lifecycle = DriveLifecycle.FAULT

    def _pump(self, done: Callable[[], bool], deadline: float) -> bool:
        """Receive and dispatch frames until done() or the deadline (start-up / SDO only)."""
        while not done():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            msg = self._bus.recv(remaining)
            if msg is not None:
                self._on_frame(msg, cyclic=False)
        return True

    def _maybe_heartbeat(self) -> None:
        if self._produce_heartbeat:
            now = time.monotonic()
            if now >= self._next_heartbeat:
                self._send(0x700 + self._master_id, codec.encode_heartbeat(NmtState.OPERATIONAL))
                self._next_heartbeat = now + self._heartbeat_ms / 1000.0

    # --- SDO ---------------------------------------------------------------------------

    @contextmanager
    def _sdo_errors(self, i: int, action: str) -> Iterator[None]:
        joint, client = self._joints[i], self._nodes[i].sdo
        try:
            yield
        except SdoAbortedError as err:
            index, sub = client.last_object
            text = SdoAbortedError.CODES.get(err.code, "unknown abort code")
            raise ConfigurationError(
                f"node {joint.node_id} ({joint.name}): SDO {action} of object 0x{index:04X}:{sub:02X} "
                f"aborted with 0x{err.code:08X} ({text})"
            ) from err
        except SdoCommunicationError as err:
            index, sub = client.last_object
            raise DriveTimeoutError(
                f"node {joint.node_id} ({joint.name}): no SDO response for object 0x{index:04X}:{sub:02X} "
                f"within {self._sdo_timeout} s ({action})"
            ) from err

    def _variable(self, i: int, index: int, subindex: int) -> SdoVariable:
        joint = self._joints[i]
        try:
            obj = self._nodes[i].sdo[index]
            return obj if isinstance(obj, SdoVariable) else obj[subindex]
        except KeyError:
            raise ConfigurationError(
                f"node {joint.node_id} ({joint.name}): object 0x{index:04X}:{subindex:02X} is not in {self._eds}"
            ) from None

    def read_object(self, joint: int | str, index: int, subindex: int = 0) -> int:
        """SDO upload (start-up / commissioning; not for the cyclic path)."""
        i = self._index(joint)
        var = self._variable(i, index, subindex)
        with self._sdo_errors(i, "read"):
            return var.raw

    def write_object(self, joint: int | str, index: int, subindex: int, value: int) -> None:
        """SDO download (start-up / commissioning; not for the cyclic path)."""
        i = self._index(joint)
        var = self._variable(i, index, subindex)
        with self._sdo_errors(i, "write"):
            var.raw = value

    def _index(self, joint: int | str) -> int:
        if isinstance(joint, int) and 0 <= joint < len(self._joints):
            return joint
        if joint in self.joint_names:
            return self.joint_names.index(joint)  # type: ignore[arg-type]
        raise DriveError(f"bus {self.name}: no joint {joint!r} (have {self.joint_names})")

    # --- start-up ----------------------------------------------------------------------

    def configure(self, timeout: float = 5.0) -> None:
        """Configure every drive over SDO (device type, PDO mapping and its read-back), leaving
        them pre-operational and disabled; raises DriveError naming the node on failure.

        Why separate from start(): with several buses, the host configures all of them before
        it enables any drive, so no enabled joint hangs at zero torque (and sags) while the
        next bus is set up. start() configures first if this was not called.
        """
        if self._started:
            raise DriveError(f"bus {self.name}: configure() after configure() or start()")
        self._started = True
        try:
            for i in range(len(self._joints)):
                self._configure(i)
                self._status[i].lifecycle = DriveLifecycle.INACTIVE
        except BaseException:
            self.stop()
            raise
        self._configured = True

    def start(self, timeout: float = 5.0) -> None:
        """Configure (unless configure() did) and enable every drive; raises DriveError naming
        the node on failure."""
        if self._active or self._stopped or (self._started and not self._configured):
            raise DriveError(f"bus {self.name}: start() called twice")
        deadline = time.monotonic() + timeout
        if not self._configured:
            self.configure(timeout)
        try:
            for node in self._nodes:
                node.nmt.send_command(NmtCommand.START)
            self._maybe_heartbeat()
            self._enable_all(deadline)
        except BaseException:
            self.stop()
            raise
        for status in self._status:
            status.lifecycle = DriveLifecycle.ACTIVE
            status.fault, status.fault_text = False, ""
        self._active = True
        if self._pipelined or self._sync_ahead:
            self._sync()  # the first cycle reads the answers to this one

    def _configure(self, i: int) -> None:
        joint, node = self._joints[i], self._nodes[i]
        node.nmt.send_command(NmtCommand.ENTER_PRE_OPERATIONAL)
        device_type = self.read_object(i, Od.DEVICE_TYPE)
        if device_type & 0xFFFF != codec.DEVICE_PROFILE_402:
            raise ConfigurationError(
                f"node {joint.node_id} ({joint.name}): 0x1000 device type 0x{device_type:08X} is not CiA 402"
            )
        rated = self.read_object(i, Od.RATED_TORQUE)
        if rated != joint.rated_torque_mnm:
            raise ConfigurationError(
                f"node {joint.node_id} ({joint.name}): 0x6076 rated torque is {rated} mN·m, "
                f"the joint's scaling says {joint.rated_torque_mnm} mN·m"
            )
        self.write_object(i, Od.MODES_OF_OPERATION, 0, codec.MODE_CST)
        self.write_object(i, Od.TARGET_TORQUE, 0, 0)
        if joint.max_torque_permille is not None:
            self.write_object(i, Od.MAX_TORQUE, 0, joint.max_torque_permille)
        self._map_pdos(i)
        self.write_object(i, Od.PRODUCER_HEARTBEAT_TIME, 0, self._heartbeat_ms)
        consumer = (self._master_id << 16) | joint.heartbeat_consumer_ms if joint.heartbeat_consumer_ms else 0
        self.write_object(i, Od.CONSUMER_HEARTBEAT_TIME, 1, consumer)
        if Od.ABORT_CONNECTION_OPTION in node.object_dictionary:
            self.write_object(i, Od.ABORT_CONNECTION_OPTION, 0, joint.abort_connection_option)

    def _map_pdos(self, i: int) -> None:
        joint, node = self._joints[i], self._nodes[i]
        wanted = {
            ("rpdo", 1): (codec.RPDO1_MAPPING, codec.RPDO1_TRANSMISSION, joint.rpdo_watchdog_ms),
            ("tpdo", 1): (codec.TPDO1_MAPPING, codec.TPDO1_TRANSMISSION, None),
            ("tpdo", 2): (codec.TPDO2_MAPPING, codec.TPDO2_TRANSMISSION, None),
        }
        with self._sdo_errors(i, "PDO mapping write"):
            for kind, maps in (("rpdo", node.rpdo), ("tpdo", node.tpdo)):
                for number, pdo in maps.map.items():
                    pdo.cob_id = pdo.predefined_cob_id
                    pdo.clear()
                    spec = wanted.get((kind, number))
                    pdo.enabled = spec is not None
                    if spec is not None:
                        entries, pdo.trans_type, pdo.event_timer = spec
                        for entry in entries:
                            pdo.add_variable(entry.index, entry.subindex, entry.bits)
                    pdo.save()
        for (kind, number), (entries, trans_type, event_timer) in wanted.items():
            base = 0x1400 if kind == "rpdo" else 0x1800
            cob = codec.cob_id(CobBase.RPDO1 if kind == "rpdo" else CobBase.TPDO1, joint.node_id) + (number - 1) * 0x100
            self._verify_pdo(i, f"{kind.upper()}{number}", base + number - 1, cob, trans_type, entries, event_timer)

    def _verify_pdo(self, i, label, comm, cob, trans_type, entries, event_timer) -> None:
        """Read a PDO's parameters back: a drive that silently ignored a write is caught here."""
        joint = self._joints[i]
        mapping = comm + 0x200
        got_cob = self.read_object(i, comm, 1)
        got_type = self.read_object(i, comm, 2)
        got_entries = tuple(
            MappingEntry.from_raw(self.read_object(i, mapping, s))
            for s in range(1, self.read_object(i, mapping, 0) + 1)
        )
        got_timer = self.read_object(i, comm, 5) if event_timer is not None else None
        if (got_cob & 0x7FF, bool(got_cob & PDO_NOT_VALID), got_type, got_entries, got_timer) != (
            cob, False, trans_type, tuple(entries), event_timer
        ):
            raise ConfigurationError(
                f"node {joint.node_id} ({joint.name}): {label} (objects 0x{comm:04X}/0x{mapping:04X}) does not "
                f"read back as written: COB-ID 0x{got_cob:08X}, type {got_type}, timer {got_timer}, "
                f"mapping {[hex(e.raw) for e in got_entries]}; expected COB-ID 0x{cob:03X} valid, type "
                f"{trans_type}, timer {event_timer}, mapping {[hex(e.raw) for e in entries]}"
            )

    def _enable_all(self, deadline: float) -> None:
        """Walk every drive to OPERATION ENABLED: RPDO1 (cw, 0) + SYNC, statusword by SDO."""
        n = len(self._joints)
        sent = [0] * n
        since = [time.monotonic()] * n
        seen: list[State402 | None] = [None] * n
        while True:
            for i in range(n):
                statusword = self.read_object(i, Od.STATUSWORD)
                try:
                    state = decode_state(statusword)
                except ProtocolDecodeError as err:
                    joint = self._joints[i]
                    raise ConfigurationError(f"node {joint.node_id} ({joint.name}): {err}") from err
                self._on_statusword(i, statusword)
                if state != seen[i]:
                    seen[i], since[i] = state, time.monotonic()
            if all(s == State402.OPERATION_ENABLED for s in seen):
                return
            now = time.monotonic()
            for i, state in enumerate(seen):
                assert state is not None
                limit = self.TIMEOUT_RESET_FAULT if state == State402.FAULT else self.TIMEOUT_SWITCH_STATE_SINGLE
                if state != State402.OPERATION_ENABLED and (now - since[i] > limit or now > deadline):
                    joint = self._joints[i]
                    raise DriveTimeoutError(
                        f"node {joint.node_id} ({joint.name}): stuck in {state.label} for "
                        f"{now - since[i]:.2f} s while enabling (last controlword 0x{sent[i]:04X})"
                    )
                sent[i] = next_controlword(state, State402.OPERATION_ENABLED, sent[i])
                self._send(self._rpdo_ids[i], codec.encode_rpdo1(sent[i], 0))
            self._send(codec.Broadcast.SYNC, codec.encode_sync())
            self._maybe_heartbeat()

    # --- cyclic ------------------------------------------------------------------------

    def begin_cycle(self) -> None:
        """Send SYNC (pipelined: it went out with the last commands); late frames are taken first.

        sync "ahead": the answers to the last SYNC that are in are this cycle's feedback; then SYNC.
        """
        if self._pipelined:
            self._maybe_heartbeat()
            return
        if self._sync_ahead:
            self._reset_fresh()
            while (msg := self._bus.recv(0.0)) is not None:
                self._on_frame(msg, cyclic=True)
            self._send(codec.Broadcast.SYNC, b"")
            self._maybe_heartbeat()
            return
        self._sync()
        self._maybe_heartbeat()

    def _reset_fresh(self) -> None:
        fresh = self._fresh
        for i in range(len(fresh)):
            fresh[i] = False
        self._missing = len(fresh)

    def _sync(self) -> None:
        """Take what is still queued (as late), then SYNC: the TPDOs after it are this cycle's."""
        while (msg := self._bus.recv(0.0)) is not None:
            self._on_frame(msg, cyclic=False)
        self._reset_fresh()
        self._send(codec.Broadcast.SYNC, b"")

    def collect(self, deadline: float) -> int:
        """Receive until every joint's TPDO1 of this cycle arrived or the deadline; count missing.

        sync "ahead": a joint whose answer to the previous SYNC was lost may take its answer to
        this cycle's SYNC here (newer); its next cycle then waits for the one after.
        """
        bus = self._bus
        while self._missing:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            msg = bus.recv(remaining)
            if msg is None:
                break
            self._on_frame(msg, cyclic=True)
        self.counters.missing += self._missing
        return self._missing

    def missing_joints(self) -> tuple[str, ...]:
        """Joints (with node ids) whose TPDO1 of this cycle has not arrived."""
        return tuple(f"{j.name} (node {j.node_id})" for j, fresh in zip(self._joints, self._fresh) if not fresh)

    def feedback(self, position: np.ndarray, velocity: np.ndarray, torque: np.ndarray) -> None:
        """Latest joint-side rad, rad/s (TPDO1, every SYNC) and N·m (TPDO2, every 10th SYNC)."""
        for i, joint in enumerate(self._joints):
            scaling = joint.scaling
            position[i] = scaling.counts_to_rad(self._position[i])
            velocity[i] = scaling.counts_to_rad(self._velocity[i])
            torque[i] = scaling.permille_to_torque(self._torque[i])

    def send_torques(self, torque: Sequence[float] | np.ndarray) -> None:
        """One RPDO1 per joint: controlword 0x0F + saturated per-mille torque (0 unless ACTIVE)."""
        if not self._active:
            raise DriveError(f"bus {self.name}: send_torques() while not active (start() first; stop() ends it)")
        for i, joint in enumerate(self._joints):
            permille = 0
            if self._status[i].lifecycle == DriveLifecycle.ACTIVE:
                permille = codec.torque_permille(float(torque[i]), joint.scaling, joint.max_torque_permille)
            self._send(self._rpdo_ids[i], codec.encode_rpdo1(Controlword.ENABLE_OPERATION, permille))
        if self._pipelined:
            self._sync()  # the drives latch these commands at this SYNC and sample for the next cycle

    def statuses(self) -> list[DriveStatus]:
        return [dataclasses.replace(s) for s in self._status]

    def stop(self) -> None:
        """Zero torque (0x0F, 0), disable (0x06 then 0x00), NMT pre-operational. Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        self._active = False
        if self._started:
            steps = (Controlword.ENABLE_OPERATION, Controlword.SHUTDOWN, Controlword.DISABLE_VOLTAGE)
            try:
                for step, controlword in enumerate(steps):
                    for i in range(len(self._joints)):
                        if step == 0 and self._status[i].lifecycle != DriveLifecycle.ACTIVE:
                            continue  # 0x0F would re-enable a drive in QUICK STOP ACTIVE
                        self._send(self._rpdo_ids[i], codec.encode_rpdo1(controlword, 0))
                    self._send(codec.Broadcast.SYNC, b"")
                for node in self._nodes:
                    node.nmt.send_command(NmtCommand.ENTER_PRE_OPERATIONAL)
            except can.CanError:
                self._bump("stop_send_failed")
        for status in self._status:
            status.lifecycle = DriveLifecycle.FINALIZED

    def __enter__(self) -> "Cia402Bus":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
