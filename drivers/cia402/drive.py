"""Host side of CiA 402 cyclic synchronous torque: a CyclicBus over an injected python-can Bus.

Coexistence with canopen (the STYLE.md "notify seam"): one `canopen.Network(bus)` that is
never `connect()`ed, so there is no Notifier thread. Its outbound seam (`send_message`) goes
through `_send` (counters + frame sink); inbound, the only frames handed to
`network.notify` are SDO responses. The SDO client waits for its response by pumping
`bus.recv` itself (`_pump`; the adapters are in drivers/cia402/host_canopen.py), dispatching
every other frame it meets to the same decoder as the cyclic path. canopen thus provides SDO
(expedited/segmented, abort codes), NMT commands, the object dictionary from the EDS and the
PDO map writes, while the cyclic path (SYNC, RPDO1, TPDO1/2, EMCY, heartbeat) is our own lean code.
Heartbeats both ways are drivers/cia402/heartbeat.py, checked after each drain of the receive
queue; start-up per drive (SDO configuration read back, NMT start, the 402 enable sequence) and
the disable steps are drivers/cia402/startup.py; the SYNC modes and counter, drivers/cia402/sync.py.
This module keeps the frame dispatch and the cycle.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable, Sequence

import can
import numpy as np

from drivers.base import BusCounters, DriveLifecycle, DriveStatus, FrameSink
from drivers.cia402 import codec
from drivers.cia402.codec import CobBase, NmtCommand, NmtState
from drivers.cia402.commissioning import SdoAccess
from drivers.cia402.heartbeat import DEFAULT_HEARTBEAT_MS, HostHeartbeats
from drivers.cia402.host_canopen import SDO_ATTEMPTS, DriveSdo, HostNetwork, HostNode
from drivers.cia402.objects import DEFAULT_EDS_PATH, Cia402Joint
from drivers.cia402.startup import PDO_NOT_VALID, check_bus_options, configure_drive, disable_all, enable_all
from drivers.cia402.statemachine import Controlword, State402, decode_state
from drivers.cia402.status import on_emcy, on_heartbeat, on_state_change
from drivers.cia402.sync import SYNC_MODES, SyncProducer, tpdo2_start_values
from drivers.errors import ConfigurationError, DriveError, ProtocolDecodeError

__all__ = ["PDO_NOT_VALID", "SDO_ATTEMPTS", "SYNC_MODES", "Cia402Bus", "Cia402Joint"]

_KIND_TPDO1, _KIND_TPDO2, _KIND_EMCY, _KIND_HEARTBEAT, _KIND_SDO = range(5)


class Cia402Bus(SdoAccess):
    """CiA 402 CST drives on one CAN bus, run cyclically by the host loop (drivers.base.CyclicBus).

    heartbeat_ms: the drives' producer time 0x1017 (and the host's own period); heartbeat_timeout_ms:
    how long an active drive may be silent (None: 3 x heartbeat_ms; 0: off); lockstep_period_s:
    the plant time one begin_cycle stands for in lockstep (None: the wall clock, as on real drives);
    sync_counter: 0x1019, the SYNC counter that spreads the drives' TPDO2s (0: SYNC without counter).
    """

    #: Per-transition timeout of the enable sequence (canopen p402's is 0.4 s; a lost SDO
    #: answer on a noisy bus costs one sdo_timeout more)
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
        heartbeat_ms: int = DEFAULT_HEARTBEAT_MS,
        master_node_id: int = 127,
        sync: str = "in_cycle",
        heartbeat_timeout_ms: int | None = None,
        lockstep_period_s: float | None = None,
        sync_counter: int = 0,
    ) -> None:
        self._joints = tuple(joints)
        check_bus_options(name, self._joints, heartbeat_ms, master_node_id)
        self._sync_producer = SyncProducer(sync_counter, bus=name)
        self.name = name
        self.joint_names = tuple(j.name for j in self._joints)
        self.counters = BusCounters(extra={"commands_held": 0})
        self._held_last = False  # the last send_torques held its RPDOs back (behind schedule)
        self._bus = bus
        self._sink = frame_sink
        self._heartbeat_ms = heartbeat_ms
        if sync not in SYNC_MODES:
            raise ConfigurationError(f"bus {name}: sync must be one of {', '.join(SYNC_MODES)}, got {sync!r}")
        self._pipelined = sync == "after_commands"  # see SYNC_MODES
        self._sync_ahead = sync == "ahead"
        self._master_id = master_node_id
        self._eds = str(Path(eds_path) if eds_path is not None else DEFAULT_EDS_PATH)
        self._network = HostNetwork(bus, self._send)
        self._nodes = tuple(HostNode(j.node_id, self._eds, self._pump, sdo_timeout) for j in self._joints)
        for node in self._nodes:
            self._network.add_node(node)
        self._sdo = tuple(
            DriveSdo(j, node, sdo_timeout=sdo_timeout, eds=self._eds) for j, node in zip(self._joints, self._nodes)
        )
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
        self._heartbeats = HostHeartbeats(
            n, bus=name, producer_ms=heartbeat_ms, timeout_ms=heartbeat_timeout_ms, master_id=master_node_id,
            produce=any(j.heartbeat_consumer_ms for j in self._joints), lockstep_period_s=lockstep_period_s,
        )
        self._feedback_taken = False  # take_feedback() ran, begin_cycle() has not yet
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

    def _send_sync(self) -> None:
        self._send(codec.Broadcast.SYNC, self._sync_producer.next_payload())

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
                emcy = codec.decode_emcy(can_id, data)
                self.counters.emcy += 1
                on_emcy(self._status[i], emcy, self._state[i])
            elif kind == _KIND_HEARTBEAT:
                self._nmt[i] = nmt = codec.decode_heartbeat(can_id, data)
                self._heartbeats.heard(i, nmt)
                on_heartbeat(self._status[i], nmt)
            else:
                self._network.notify(can_id, data, msg.timestamp)
        except ProtocolDecodeError:
            self.counters.malformed += 1

    def _on_statusword(self, i: int, statusword: int) -> None:
        state = decode_state(statusword)
        if state == self._state[i]:
            return
        self._state[i] = state
        on_state_change(self._status[i], state)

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
        self._heartbeats.produce(self._send)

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
            for i, start in enumerate(tpdo2_start_values(len(self._joints))):
                configure_drive(self._sdo[i], heartbeat_ms=self._heartbeat_ms, master_id=self._master_id,
                                sync_counter=self._sync_producer.overflow, tpdo2_start=start)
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
            enable_all(
                self._sdo, self._rpdo_ids, deadline, send=self._send, send_sync=self._send_sync,
                on_statusword=self._on_statusword,
                heartbeat=self._maybe_heartbeat, timeout_single=self.TIMEOUT_SWITCH_STATE_SINGLE,
                timeout_fault=self.TIMEOUT_RESET_FAULT,
            )
        except BaseException:
            self.stop()
            raise
        for status in self._status:
            status.lifecycle = DriveLifecycle.ACTIVE
            status.fault, status.fault_text = False, ""
        self._active = True
        self._heartbeats.started()
        if self._pipelined or self._sync_ahead:
            self._sync()  # the first cycle reads the answers to this one
        else:
            self._drain(cyclic=False)
            self._heartbeats.check(self._status)

    # --- cyclic ------------------------------------------------------------------------

    def begin_cycle(self) -> None:
        """Send SYNC (pipelined: it went out with the last commands); late frames are taken first.

        sync "ahead": take_feedback() (unless the host called it already), then SYNC: taken first,
        none of this SYNC's own answers can be among the feedback (a virtual-timed bus sends them
        back at once, and lockstep runs would not repeat).
        """
        if self._sync_ahead:
            if not self._feedback_taken:
                self.take_feedback()
            self._feedback_taken = False
            self._send_sync()
            self._heartbeats.check(self._status)
        else:
            self._heartbeats.cycle()
            if not self._pipelined:
                self._sync()
        self._maybe_heartbeat()

    @property
    def feedback_before_sync(self) -> bool:
        """sync "ahead": the feedback answers the previous SYNC, so it can be taken (take_feedback,
        collect) and the command computed before this cycle's SYNC (SYNC_MODES)."""
        return self._sync_ahead

    def take_feedback(self) -> None:
        """sync "ahead": open the cycle without its SYNC: the answers to the last SYNC that are in
        are taken, collect() waits for the rest, begin_cycle() then only sends the SYNC."""
        if not self._sync_ahead:
            raise DriveError(f"bus {self.name}: take_feedback() needs sync 'ahead' (the overlapped schedule)")
        self._heartbeats.cycle()
        self._reset_fresh()
        self._drain(cyclic=True)
        self._feedback_taken = True

    def _reset_fresh(self) -> None:
        fresh = self._fresh
        for i in range(len(fresh)):
            fresh[i] = False
        self._missing = len(fresh)

    def _drain(self, *, cyclic: bool) -> None:
        """Take every frame already queued (cyclic: this cycle's feedback; else counted late)."""
        while (msg := self._bus.recv(0.0)) is not None:
            self._on_frame(msg, cyclic=cyclic)

    def _sync(self) -> None:
        """Take what is still queued (as late), then SYNC: the TPDOs after it are this cycle's."""
        self._drain(cyclic=False)
        self._heartbeats.check(self._status)
        self._reset_fresh()
        self._send_sync()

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

    holds_when_behind = True  # send_torques takes ``behind`` (hil.torque_out.TorqueOut)

    def send_torques(self, torque: Sequence[float] | np.ndarray, *, behind: bool = False) -> None:
        """One RPDO1 per joint: controlword 0x0F + saturated per-mille torque (0 unless ACTIVE).
        ``behind`` (two overruns in a row, hil.supervisor.behind_schedule): held back instead,
        never two cycles in a row, so a backlog drains at once, not by the period's slack per
        cycle; each drive keeps its latched command a period more (its RPDO watchdog 0x1400:5
        is many periods). Counted per frame in ``counters.extra["commands_held"]``."""
        if not self._active:
            raise DriveError(f"bus {self.name}: send_torques() while not active (start() first; stop() ends it)")
        if behind and not self._held_last:
            self._held_last = True
            self.counters.extra["commands_held"] += len(self._joints)
        else:
            self._held_last = False
            for i, joint in enumerate(self._joints):
                permille = 0
                if self._status[i].lifecycle == DriveLifecycle.ACTIVE:
                    permille = codec.torque_permille(float(torque[i]), joint.scaling, joint.max_torque_permille)
                self._send(self._rpdo_ids[i], codec.encode_rpdo1(Controlword.ENABLE_OPERATION, permille))
        if self._pipelined:
            self._sync()  # the drives latch these commands at this SYNC and sample for the next cycle

    @property
    def heartbeat_timeout_ms(self) -> int:
        """The host's consumer time for the drives' heartbeats (0 = off)."""
        return self._heartbeats.consumer.timeout_ms

    def statuses(self) -> list[DriveStatus]:
        return [dataclasses.replace(s) for s in self._status]

    def stop(self) -> None:
        """Zero torque (0x0F, 0), disable (0x06 then 0x00), NMT pre-operational. Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        self._active = False
        if self._started:
            try:
                disable_all(self._rpdo_ids, [s.lifecycle == DriveLifecycle.ACTIVE for s in self._status],
                            send=self._send, send_sync=self._send_sync)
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
