"""Emulated MIT motors (device side), for the plant emulator process.

Behaves like the Katz firmware (FIELD_NOTES §1b) as far as the host can see:
- special frames ENTER (FC) / EXIT (FD) / SET_ZERO (FE) / Damiao CLEAR_ERROR (FB);
- a command is applied on receipt (only in motor mode), with the full firmware law
  T = kp (p_des - p) + kd (v_des - v) + t_ff, evaluated with the current state and clamped to
  the T range (motor side);
- every frame addressed to a motor with DLC 8 is answered at once with the state of the last
  ``set_state``, quantized by the codec (frames of another DLC are ignored, as the ISR does);
- watchdog: no command for ``watchdog_s`` while in motor mode -> commands zeroed (zero torque,
  motor stays in motor mode, the next command re-arms it). Evaluated in ``poll(now)``.

The emulator owns the bus and the clock: it calls ``handle(msg, now)`` for each received
frame, ``set_state`` after each plant step, ``torques()`` before each step, and ``poll(now)``
when the time it returned has come. ``lockstep=True``: the plant advances one period when
``handle`` reports a completed command round, and the wall-clock watchdog is off (sim time
does not pass without commands, and a slow host must not change a deterministic run).

Thread-safe (one lock), so tests may pump ``handle`` in a thread and call ``set_state`` from
another.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Sequence

import can
import numpy as np

from drivers.errors import ProtocolDecodeError
from drivers.mit.codec import (
    REPLY_DLCS,
    MitCommand,
    MitEncodeError,
    MitSpecial,
    ReplyFlavour,
    classify,
    encode_reply,
    prepare,
    unpack_command_uints,
)
from drivers.mit.models import MitMotor
from virtual_bus.errors import VirtualBusError

__all__ = ["MitDeviceGroup", "MitDeviceCounters", "DEFAULT_WATCHDOG_S"]

#: Katz CAN_TIMEOUT default: 1000 commutation cycles x 25 µs [DERIVED, FIELD_NOTES §1b].
DEFAULT_WATCHDOG_S = 0.025
_ZERO = MitCommand(0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(slots=True)
class MitDeviceCounters:
    """What the emulated motors saw (for the emulator's status and for tests)."""

    frames_rx: int = 0  # frames addressed to one of our motors
    frames_tx: int = 0  # replies sent
    commands: int = 0
    specials: int = 0
    malformed: int = 0  # our id, wrong DLC: ignored, no reply
    commands_outside_motor_mode: int = 0  # answered, not applied
    watchdog_trips: int = 0
    rounds: int = 0
    tx_errors: int = 0


@dataclass(slots=True)
class _Motor:
    motor_mode: bool = False
    cmd: MitCommand = _ZERO
    last_cmd: float = 0.0
    tripped: bool = False
    fault: int = 0
    zero_offset: float = 0.0  # motor-side position that reads as 0 after SET_ZERO
    p_raw: float = 0.0  # motor-side position from set_state
    v: float = 0.0
    in_round: bool = False  # got a command since the last completed round


class MitDeviceGroup:
    """The MIT motors of one bus, emulated.

    :param watchdog_s: command timeout (<= 0 disables, like Katz CAN_TIMEOUT = 0).
    :param reply_length: 6 (Katz) or 8 (CubeMars temperature + error, Damiao temperatures).
    :param lockstep: see module doc (watchdog off).
    :param reply_flavour: layout of reply bytes 0/6/7.
    :param temperature_c: temperature reported in 8-byte replies.
    """

    def __init__(
        self,
        bus: can.BusABC,
        motors: Sequence[MitMotor],
        *,
        watchdog_s: float = DEFAULT_WATCHDOG_S,
        reply_length: int = 6,
        lockstep: bool = False,
        reply_flavour: ReplyFlavour = ReplyFlavour.CUBEMARS,
        temperature_c: float = 25.0,
    ) -> None:
        if not motors:
            raise VirtualBusError("MitDeviceGroup: no motors")
        if reply_length not in REPLY_DLCS:
            raise VirtualBusError(f"MitDeviceGroup: reply_length must be 6 or 8, got {reply_length!r}")
        if not math.isfinite(watchdog_s):
            raise VirtualBusError(f"MitDeviceGroup: watchdog_s must be finite, got {watchdog_s!r}")
        self.motors: tuple[MitMotor, ...] = tuple(motors)
        self.joint_names: tuple[str, ...] = tuple(m.name for m in self.motors)
        self._by_id: dict[int, int] = {}
        for i, m in enumerate(self.motors):
            if m.motor_id in self._by_id:
                raise VirtualBusError(f"MitDeviceGroup: motor id 0x{m.motor_id:X} used twice ({m.name})")
            self._by_id[m.motor_id] = i
        if len(set(self.joint_names)) != len(self.joint_names):
            raise VirtualBusError(f"MitDeviceGroup: duplicate joint names in {self.joint_names}")
        self.watchdog_s = float(watchdog_s)
        self.reply_length = reply_length
        self.lockstep = lockstep
        self.reply_flavour = ReplyFlavour(reply_flavour)
        self.temperature_c = temperature_c
        self.counters = MitDeviceCounters()
        self._bus = bus
        self._state = [_Motor() for _ in self.motors]
        # Precomputed codec tables (bit-identical to the codec's functions): command decode by
        # lookup, reply velocity/torque encode by threshold table (drivers.mit.codec.FieldCodec).
        self._codecs = [prepare(m.ranges) for m in self.motors]
        for rc in self._codecs:
            rc.v.with_thresholds()
            rc.t.with_thresholds()
        self._lock = threading.RLock()
        self._closed = False

    # ------------------------------------------------------------------ emulator interface

    def is_sync(self, msg: can.Message) -> bool:
        """MIT has no SYNC frame."""
        return False

    def on_sync(self, now: float) -> None:
        """No-op (MIT has no SYNC)."""

    def handle(self, msg: can.Message, now: float) -> bool:
        """Process one received frame; True when it completes a command round.

        A round is complete when every motor in motor mode has received at least one command
        since the last completed round (the lockstep plant then advances one period).
        """
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return False
        i = self._by_id.get(msg.arbitration_id)
        if i is None:
            return False
        with self._lock:
            if self._closed:
                return False
            c = self.counters
            c.frames_rx += 1
            s = self._state[i]
            data = msg.data
            try:
                kind = classify(data, can_id=msg.arbitration_id)
            except ProtocolDecodeError:
                c.malformed += 1
                return False
            if kind is None:  # decode_command, by table
                p, v, kp, kd, t = unpack_command_uints(data)
                rc = self._codecs[i]
                cmd: MitCommand | None = MitCommand(rc.p.decode_table[p], rc.v.decode_table[v], rc.kp.decode_table[kp],
                                                    rc.kd.decode_table[kd], rc.t.decode_table[t])
            else:
                cmd = None
            if cmd is None:
                c.specials += 1
                self._special(s, kind, now)
            else:
                c.commands += 1
                if s.motor_mode:
                    s.cmd, s.last_cmd, s.tripped, s.in_round = cmd, now, False, True
                else:
                    c.commands_outside_motor_mode += 1
            self._reply(i, msg.is_fd)
            return cmd is not None and self._round_complete()

    def _special(self, s: _Motor, kind: MitSpecial | None, now: float) -> None:
        if kind is MitSpecial.ENTER_MOTOR_MODE:
            if not s.motor_mode:
                s.cmd, s.in_round = _ZERO, False
            s.motor_mode, s.last_cmd, s.tripped = True, now, False
        elif kind is MitSpecial.EXIT_MOTOR_MODE:
            s.motor_mode, s.cmd, s.in_round, s.tripped = False, _ZERO, False, False
        elif kind is MitSpecial.SET_ZERO:
            s.zero_offset = s.p_raw
        elif kind is MitSpecial.CLEAR_ERROR:
            s.fault = 0

    def _round_complete(self) -> bool:
        active = [s for s in self._state if s.motor_mode]
        if not active or not all(s.in_round for s in active):
            return False
        for s in self._state:
            s.in_round = False
        self.counters.rounds += 1
        return True

    def _motor_torque(self, i: int) -> float:
        """Firmware law at the motor, with the current state, clamped to the T range."""
        m, s = self.motors[i], self._state[i]
        if not s.motor_mode or s.fault:
            return 0.0
        cmd = s.cmd
        t = cmd.kp * (cmd.p_des - (s.p_raw - s.zero_offset)) + cmd.kd * (cmd.v_des - s.v) + cmd.t_ff
        if not math.isfinite(t):
            return 0.0
        return min(max(t, m.ranges.t_min), m.ranges.t_max)

    def _reply(self, i: int, fd: bool) -> None:
        m, s = self.motors[i], self._state[i]
        if self.reply_flavour is ReplyFlavour.DAMIAO:
            error = s.fault if s.fault else int(s.motor_mode)
        else:
            error = s.fault
        data = encode_reply(
            m.motor_id, s.p_raw - s.zero_offset, s.v, self._motor_torque(i), m.ranges,
            temperature=self.temperature_c, error=error, length=self.reply_length,
            flavour=self.reply_flavour, temperature_driver=self.temperature_c,
        )
        msg = can.Message(arbitration_id=m.master_id, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd)
        try:
            self._bus.send(msg)
        except can.CanError:
            self.counters.tx_errors += 1
            return
        self.counters.frames_tx += 1

    def enabled(self) -> np.ndarray:
        """Per joint: in motor mode and not faulted (torque on, brake released)?"""
        with self._lock:
            return np.array([bool(s.motor_mode and not s.fault) for s in self._state])

    def last_commands(self) -> np.ndarray:
        """Per joint: device time of its last command or motor-mode entry (NaN before either):
        what its command watchdog counts from."""
        with self._lock:
            return np.array([s.last_cmd or math.nan for s in self._state])

    def node_ids(self) -> tuple[int, ...]:
        return tuple(m.motor_id for m in self.motors)

    def torques(self) -> np.ndarray:
        """Joint-side torques (N·m) the motors apply now, in joint order."""
        with self._lock:
            return np.array([m.joint_torque(self._motor_torque(i)) for i, m in enumerate(self.motors)])

    def set_state(self, q: Sequence[float] | np.ndarray, dq: Sequence[float] | np.ndarray) -> None:
        """Joint-side state of the arm (rad, rad/s) that the next replies report."""
        if len(q) != len(self.motors) or len(dq) != len(self.motors):
            raise VirtualBusError(f"MitDeviceGroup.set_state: need {len(self.motors)} values, got {len(q)}, {len(dq)}")
        with self._lock:
            for i, m in enumerate(self.motors):
                self._state[i].p_raw = m.motor_position(float(q[i]))
                self._state[i].v = m.motor_velocity(float(dq[i]))

    def poll(self, now: float) -> float:
        """Run the watchdog at time ``now``; returns when to poll next."""
        idle = self.watchdog_s if self.watchdog_s > 0 else DEFAULT_WATCHDOG_S
        if self.lockstep or self.watchdog_s <= 0:
            return now + idle
        next_due = math.inf
        with self._lock:
            for s in self._state:
                if not s.motor_mode or s.tripped:
                    continue
                due = s.last_cmd + self.watchdog_s
                if now >= due:
                    s.cmd, s.tripped = _ZERO, True  # Katz: commands zeroed, stays in motor mode
                    self.counters.watchdog_trips += 1
                else:
                    next_due = min(next_due, due)
        return next_due if next_due < math.inf else now + idle

    def inject_fault(self, joint: str | int, code: int) -> None:
        """Put a motor in fault: torque off, ``code`` in 8-byte replies (CubeMars byte7, Damiao
        byte0 high nibble). code 0 clears; so does a CLEAR_ERROR frame."""
        i = self._index(joint)
        limit = 0xF if self.reply_flavour is ReplyFlavour.DAMIAO else 0xFF
        if not (isinstance(code, int) and 0 <= code <= limit):
            raise VirtualBusError(f"MitDeviceGroup.inject_fault({joint!r}): code must be 0..{limit}, got {code!r}")
        with self._lock:
            self._state[i].fault = code

    def close(self) -> None:
        """Stop answering; torque off. The bus belongs to the caller and stays open."""
        with self._lock:
            self._closed = True
            for s in self._state:
                s.motor_mode, s.cmd = False, _ZERO

    # ------------------------------------------------------------------ inspection

    @property
    def motor_mode(self) -> tuple[bool, ...]:
        return tuple(s.motor_mode for s in self._state)

    @property
    def watchdog_tripped(self) -> tuple[bool, ...]:
        return tuple(s.tripped for s in self._state)

    def commands(self) -> list[MitCommand]:
        """The command each motor is applying now (decoded, motor side)."""
        with self._lock:
            return [s.cmd for s in self._state]

    def _index(self, joint: str | int) -> int:
        if isinstance(joint, int) and 0 <= joint < len(self.motors):
            return joint
        if joint in self.joint_names:
            return self.joint_names.index(joint)
        raise VirtualBusError(f"MitDeviceGroup: no joint {joint!r}; joints: {', '.join(self.joint_names)}")


# MitEncodeError is what encode_reply raises for a non-finite state; let it surface to the
# emulator (a NaN plant state is a plant bug, not a bus condition).
_ = MitEncodeError
