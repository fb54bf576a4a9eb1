"""Host side of the MIT protocol: the motors of one CAN bus, run cyclically (drivers.base.CyclicBus).

Cycle k, as the loop calls it: ``begin_cycle()`` (MIT has no SYNC), ``collect(deadline)``
(the replies to cycle k-1's commands), ``feedback(...)``, controller step, ``send_torques(τ_k)``
(one command per motor; each motor applies it on receipt and answers at once). With
``commands_ahead`` (the overlapped schedule) a cycle sends its commands right after
``begin_cycle``, before its collect, and their replies are due at the next cycle's collect: the
commands leave on the deadline whenever the last replies come (drivers.mit.accounting), encoded
after the last compute (``prepare_torques``, then ``send_prepared`` on the deadline).

One-period state delay: a motor answers a command with the state it had when the command
arrived, and the host reads that answer at the next cycle. So the state used at cycle k is
the reply to the command of cycle k-1 (at cycle 0: the reply to ENTER_MOTOR_MODE).

Matching replies to commands (MIT frames carry no sequence number) is counting, per motor, the
replies it owes: drivers.mit.accounting says when a cycle's feedback is in, which motors are
missing at the deadline (``counters.missing``: the loop holds their torque) and which replies are
late (``counters.extra["late_replies"]``) or lost (``"replies_written_off"``). MitBus does the
I/O and the clock for it: a reply still owed ``LOST_AFTER_S`` after the last command is lost.

Pure torque control only: kp = kd = 0, t_ff = τ, clamped to the motor's T range (counted in
``counters.extra["torque_clamped"]``). A non-finite τ is sent as 0 and counted
(``"torque_nonfinite"``): the supervisor should have caught it; the motor must not get garbage.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Sequence

import can
import numpy as np

from drivers.base import BusCounters, DriveLifecycle, DriveStatus, FrameSink
from drivers.errors import DriveError, DriveFaultError, DriveTimeoutError
from drivers.mit.accounting import LIMP_REPLIES, LOST_AFTER, ReplyAccounts
from drivers.mit.codec import (
    REPLY_DLCS,
    MitSpecial,
    ReplyFlavour,
    encode_command,
    reply_error_is_fault,
    reply_error_text,
    special_frame,
)
from drivers.mit.host_tables import joint_tables, reply_routes, torque_command, torque_templates
from drivers.mit.models import MitMotor

__all__ = ["MitBus", "MitMotor", "DEFAULT_START_TIMEOUT", "CYCLIC_SEND_TIMEOUT", "LOST_AFTER", "LOST_AFTER_S"]

DEFAULT_START_TIMEOUT = 5.0
#: A reply not in this long after the last command was sent is lost, not late (a live bus
#: answers in well under a millisecond; lockstep waits 20 ms and more for a reply).
LOST_AFTER_S = 0.01
#: Longest a cyclic send may wait for room in the adapter's TX queue (s). A full queue is
#: counted (extra["tx_errors"]), not waited out: the loop's deadline matters more.
CYCLIC_SEND_TIMEOUT = 0.001


class MitBus:
    """MIT motors on one python-can bus (host side); implements drivers.base.CyclicBus.

    :param bus: injected python-can bus; MitBus never shuts it down.
    :param motors: one MitMotor per joint, in joint order.
    :param reply_flavour: layout of reply bytes 0/6/7 (all motors of one bus share it).
    :param fd: send commands as CAN FD frames with bit-rate switch (same 8-byte payloads).
    :param set_zero_on_start: send SET_ZERO after entering motor mode. Off by default: zeroing
        redefines the arm's joint angles, never do it silently on a real arm.
    :param clear_errors_on_start: send Damiao CLEAR_ERROR before entering motor mode.
    :param commands_ahead: each cycle's commands go out before its collect (module doc).
    """

    def __init__(
        self,
        bus: can.BusABC,
        motors: Sequence[MitMotor],
        *,
        name: str = "can0",
        frame_sink: FrameSink | None = None,
        reply_flavour: ReplyFlavour = ReplyFlavour.CUBEMARS,
        fd: bool = False,
        set_zero_on_start: bool = False,
        clear_errors_on_start: bool = False,
        commands_ahead: bool = False,
    ) -> None:
        if not motors:
            raise DriveError(f"MitBus {name}: no motors")
        self.name = name
        self.motors: tuple[MitMotor, ...] = tuple(motors)
        self.joint_names: tuple[str, ...] = tuple(m.name for m in self.motors)
        self.counters = BusCounters()
        self.reply_flavour = ReplyFlavour(reply_flavour)
        self.fd = fd
        self.set_zero_on_start = set_zero_on_start
        self.clear_errors_on_start = clear_errors_on_start
        self.send_timeout = CYCLIC_SEND_TIMEOUT
        self._bus = bus
        self._sink = frame_sink
        self._route = reply_routes(name, self.motors, self.reply_flavour)  # (id, byte0 key) -> motor index
        self._master_ids = frozenset(m.master_id for m in self.motors)
        n = len(self.motors)
        self._q, self._dq, self._tau = [0.0] * n, [0.0] * n, [0.0] * n  # the latest feedback, joint side
        self.commands_ahead = commands_ahead
        self._replies = ReplyAccounts(self.motors, self.counters, ahead=commands_ahead)  # what each owes, limp counts
        self._sent_at = self._due_sent_at = 0.0  # monotonic: the last send; the one the next collect answers
        self._cmd = [0.0] * n  # per motor: the last torque sent (joint side), judged against the replies'
        self._to_joint = [m.direction * m.gear_ratio for m in self.motors]
        self._status = [DriveStatus(joint=m.name, node_id=m.motor_id) for m in self.motors]
        self._engaged = False  # some motor may be in motor mode: stop() must exit it
        self._active = False  # start() completed: torque commands accepted
        # Per motor: the pure-torque command template and its torque encoder; reply code ->
        # joint-side value tables (drivers.mit.host_tables: bit-identical to the codec).
        self._tx = torque_templates(self.motors)
        self._rx = [joint_tables(m) for m in self.motors]
        # the next commands, encoded (prepare_torques), their joint-side torques, and whether unsent
        self._prepared: list[can.Message | None] = [None] * n
        self._prepared_cmd, self._armed = [0.0] * n, False
        self.counters.extra.update(dict.fromkeys(("torque_clamped", "torque_nonfinite", "tx_errors", "late_replies",
                                                  "replies_written_off", "commands_held"), 0))

    _joint_tables = staticmethod(joint_tables)  # the reply tables of a motor, as MitBus decodes

    # ------------------------------------------------------------------ frames

    def _message(self, motor: MitMotor, data: bytes) -> can.Message:
        return can.Message(arbitration_id=motor.motor_id, data=data, is_extended_id=False,
                           is_fd=self.fd, bitrate_switch=self.fd)

    def _send(self, msg: can.Message, *, cyclic: bool) -> bool:
        if sent := self._put(msg, cyclic=cyclic):
            self._sent(msg)
        return sent

    def _put(self, msg: can.Message, *, cyclic: bool) -> bool:
        """msg on the bus, stamped with when (as recorded); False: a cyclic send refused (counted)."""
        try:
            self._bus.send(msg, timeout=self.send_timeout if cyclic else None)
        except can.CanError as err:
            if not cyclic:
                raise DriveError(f"MitBus {self.name}: send to id 0x{msg.arbitration_id:03X} failed: {err}") from err
            self.counters.extra["tx_errors"] += 1
            return False
        msg.timestamp = time.time()
        return True

    def _sent(self, msg: can.Message) -> None:
        self.counters.frames_tx += 1
        if self._sink is not None:
            self._sink(msg, True)

    def _on_frame(self, msg: can.Message) -> None:
        """Account for and decode one received frame; never raises for bad frames.

        Decodes as ``decode_reply`` + ``MitMotor.joint_*`` do, through the per-motor tables.
        """
        c = self.counters
        c.frames_rx += 1
        if self._sink is not None:
            self._sink(msg, False)
        if msg.is_error_frame:
            c.count_error_frame(msg)
            return
        can_id = msg.arbitration_id
        if msg.is_remote_frame or msg.is_extended_id or can_id not in self._master_ids:
            c.unknown += 1
            return
        data = msg.data
        n = len(data)
        if n not in REPLY_DLCS:
            c.malformed += 1
            return
        b0 = data[0]
        damiao = self.reply_flavour is ReplyFlavour.DAMIAO
        i = self._route.get((can_id, b0 & 0xF if damiao else b0))
        if i is None:
            c.unknown += 1
            return
        q_tab, dq_tab, tau_tab = self._rx[i]
        b4 = data[4]
        self._q[i] = q_tab[(data[1] << 8) | data[2]]
        self._dq[i] = dq_tab[(data[3] << 4) | (b4 >> 4)]
        tau = self._tau[i] = tau_tab[((b4 & 0xF) << 8) | data[5]]
        cmd = self._cmd[i]
        if self._replies.on_reply(i, tau, cmd):
            self._limp_fault(i, tau, cmd)
        if damiao:
            error: int | None = b0 >> 4
        elif n == 8:
            error = data[7]
        else:
            return
        self._status[i].last_error_code = error
        if reply_error_is_fault(error, self.reply_flavour):
            self._mark_fault(i, reply_error_text(error, self.reply_flavour))

    def _mark_fault(self, i: int, text: str) -> None:
        st = self._status[i]
        st.fault, st.fault_text = True, text
        st.lifecycle = DriveLifecycle.FAULT
        st.state = "FAULT"

    def _limp_fault(self, i: int, tau: float, cmd: float) -> None:
        """The motor answers but does not produce the torque it is sent: a drive fault."""
        if not self._status[i].fault:
            self._mark_fault(i, f"reports {tau:.2f} N·m against {cmd:.2f} N·m commanded for {LIMP_REPLIES} replies "
                                f"in a row: not producing torque (faulted or unpowered; its replies carry no error code)")

    def _reset_replies(self) -> None:
        self._replies.reset()
        self._cmd = [0.0] * len(self.motors)

    def _receive(self, deadline: float) -> int:
        """Receive until no reply is owed or awaited, or the deadline passes; returns how many
        motors owe one."""
        replies = self._replies
        while replies.n_missing or replies.n_extra:
            remaining = deadline - time.monotonic()
            try:
                msg = self._bus.recv(timeout=remaining if remaining > 0.0 else 0.0)
            except can.CanError as err:
                raise DriveError(f"MitBus {self.name}: receive failed: {err}") from err
            if msg is None:
                if remaining <= 0.0:
                    break
                continue
            self._on_frame(msg)
        return replies.n_missing

    def _drain(self) -> None:
        """Process whatever is already queued (stale replies from before start, late ones)."""
        try:
            while (msg := self._bus.recv(timeout=0.0)) is not None:
                self._on_frame(msg)
        except can.CanError as err:
            raise DriveError(f"MitBus {self.name}: receive failed: {err}") from err

    def _special_round(self, kind: MitSpecial, deadline: float, timeout: float) -> None:
        for i, m in enumerate(self.motors):
            self._replies.expect(i)
            self._send(self._message(m, special_frame(kind)), cyclic=False)
        if self._receive(deadline):
            owing = self._replies.owing()
            missing = [f"{self.motors[i].name} (id 0x{self.motors[i].motor_id:X})" for i in owing]
            for i in owing:
                self._status[i].lifecycle = DriveLifecycle.FAULT
                self._status[i].state = "NO REPLY"
            raise DriveTimeoutError(
                f"MitBus {self.name}: no reply to {kind.name} from {', '.join(missing)} within {timeout:g} s")
        self._replies.clear_heard()

    # ------------------------------------------------------------------ CyclicBus

    def start(self, timeout: float = DEFAULT_START_TIMEOUT) -> None:
        """Enter motor mode on every motor and wait for each one's reply (its initial state).

        :raises DriveTimeoutError: naming the motors that did not answer within ``timeout``.
        :raises DriveFaultError: a motor's reply carries a fault code.
        :raises DriveError: the bus refused a frame.
        """
        deadline = time.monotonic() + timeout
        self._active = False
        self._reset_replies()
        self._drain()
        self._reset_replies()  # what the drain read answered frames of an earlier session
        self._engaged = True
        if self.clear_errors_on_start:
            for m in self.motors:
                self._send(self._message(m, special_frame(MitSpecial.CLEAR_ERROR)), cyclic=False)
        for st in self._status:
            st.fault, st.fault_text, st.last_error_code = False, "", 0
        self._special_round(MitSpecial.ENTER_MOTOR_MODE, deadline, timeout)
        if self.set_zero_on_start:
            self._special_round(MitSpecial.SET_ZERO, deadline, timeout)
        for st, m in zip(self._status, self.motors):
            if st.fault:
                raise DriveFaultError(f"MitBus {self.name}: {m.name} (id 0x{m.motor_id:X}) reports fault "
                                      f"{st.last_error_code}: {st.fault_text}", node=m.motor_id, code=st.last_error_code)
            st.lifecycle = DriveLifecycle.ACTIVE
            st.state = "MOTOR MODE"
        self._active = True

    def begin_cycle(self) -> None:
        """No SYNC: MIT motors answer each command. commands_ahead: the replies to the last
        cycle's commands are now due."""
        if self.commands_ahead:
            self._replies.begin_cycle()
            self._due_sent_at = self._sent_at

    def collect(self, deadline: float) -> int:
        """Receive the replies to the previous cycle's commands (one-period delay, see module doc).

        Waits until every motor answered every frame sent to it (so a reply that was late last
        cycle is read, and then the answer to the newer command), or the deadline. Returns how
        many motors are missing at ``deadline`` (also added to ``counters.missing``; see the
        module doc); their feedback keeps the newest value received.

        :raises DriveError: only if the bus itself fails (bad frames are counted, not raised).
        """
        self._receive(deadline)
        replies = self._replies
        if replies.unaccounted:
            self._drain()
        # the clock is read only when some motor owes (not in the usual cycle)
        overdue = bool(replies.n_missing) and time.monotonic() - self._due_sent_at >= LOST_AFTER_S
        missing = replies.settle(overdue)
        if missing:
            self.counters.missing += missing
        return missing

    def missing_joints(self) -> tuple[str, ...]:
        """Motors (with ids) that were missing at the last deadline."""
        return tuple(f"{self.motors[i].name} (id 0x{self.motors[i].motor_id:X})" for i in self._replies.missing())

    def feedback(self, position: np.ndarray, velocity: np.ndarray, torque: np.ndarray) -> None:
        """Latest joint-side state: rad, rad/s, N·m (the reply's measured torque)."""
        position[:] = self._q
        velocity[:] = self._dq
        torque[:] = self._tau

    def send_torques(self, torque: Sequence[float] | np.ndarray) -> None:
        """One pure-torque command per motor (kp = kd = 0, t_ff = τ at the motor, clamped).
        :raises DriveError: not started, or wrong number of torques."""
        self.prepare_torques(torque)
        self.send_prepared()

    def prepare_torques(self, torque: Sequence[float] | np.ndarray) -> None:
        """send_torques up to the wire, for send_prepared(): the loop prepares after its compute so
        that the deadline only sends (hil/torque_out.py). :raises DriveError: as send_torques."""
        if not self._active:
            raise DriveError(f"MitBus {self.name}: send_torques before start() or after stop()")
        if len(torque) != len(self.motors):
            raise DriveError(f"MitBus {self.name}: {len(torque)} torques for {len(self.motors)} motors")
        extra = self.counters.extra
        frames, cmd = self._prepared, self._prepared_cmd
        for i, m in enumerate(self.motors):
            tau = float(torque[i])
            if not math.isfinite(tau):
                extra["torque_nonfinite"] += 1
                tau = 0.0
            wanted = m.motor_torque(tau)
            data, t = torque_command(self._tx[i], wanted)
            if t != wanted:
                extra["torque_clamped"] += 1
            cmd[i] = t * self._to_joint[i]
            frames[i] = self._message(m, data)
        self._armed = True

    def send_prepared(self, *, behind: bool = False) -> None:
        """The prepared commands back to back on the wire, then their accounting. ``behind`` (the loop's
        last two cycles overran): a motor that still owes its last answer gets none (accounting.hold_owing).
        :raises DriveError: nothing prepared since the last send (each is sent once)."""
        if not self._armed:
            raise DriveError(f"MitBus {self.name}: send_prepared without prepare_torques")
        self._armed = False
        self._sent_at = time.monotonic()
        if not self.commands_ahead:
            self._due_sent_at = self._sent_at
        frames, cmd = self._prepared, self._prepared_cmd
        replies = self._replies
        replies.begin_commands()
        if behind:  # the answers that came since the last collect are not owed any more
            self._drain()
        held = replies.hold_owing() if behind else replies.hold_none()
        sent = [i not in held and self._put(msg, cyclic=True) for i, msg in enumerate(frames)]
        for i, msg in enumerate(frames):
            if sent[i]:  # (a motor not sent to keeps its last command, judged by the limp check)
                self._cmd[i] = cmd[i]
                self._sent(msg)
                replies.sent(i)
            elif i not in held:  # not on the wire: no answer to wait for, but next cycle's feedback is stale
                replies.not_sent(i)

    def statuses(self) -> list[DriveStatus]:
        """Copies of the per-motor status (faults are latched until the next start())."""
        return [dataclasses.replace(st) for st in self._status]

    def stop(self) -> None:
        """Zero torque, then exit motor mode on every motor. Idempotent; tries every motor.

        :raises DriveError: after trying all motors, if the bus refused some frame.
        """
        if not self._engaged:
            return
        self._engaged = False
        self._active = self._armed = False
        failures: list[str] = []
        for m, st in zip(self.motors, self._status):
            zero = self._message(m, encode_command(0.0, 0.0, 0.0, 0.0, 0.0, m.ranges))
            for msg in (zero, self._message(m, special_frame(MitSpecial.EXIT_MOTOR_MODE))):
                try:
                    self._send(msg, cyclic=False)
                except DriveError as err:
                    failures.append(str(err))
            if st.lifecycle is not DriveLifecycle.FAULT:
                st.lifecycle = DriveLifecycle.INACTIVE
                st.state = "REST"
        self._reset_replies()
        if failures:
            raise DriveError(f"MitBus {self.name}: stop incomplete: {'; '.join(failures)}")
