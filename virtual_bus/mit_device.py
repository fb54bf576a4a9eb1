"""Emulated MIT motors (device side), for the plant emulator process.

Behaves like the Katz firmware (FIELD_NOTES §1b) as far as the host can see:
- special frames ENTER (FC) / EXIT (FD) / SET_ZERO (FE) / Damiao CLEAR_ERROR (FB);
- a command is applied on receipt (only in motor mode), with the full firmware law
  T = kp (p_des - p) + kd (v_des - v) + t_ff, evaluated with the current state and clamped to
  the T range (motor side);
- every frame addressed to a motor with DLC 8 is answered at once with the state of the last
  ``set_state``, quantized by the codec (frames of another DLC are ignored, as the ISR does),
  ready ``answer_delay_s`` after the frame's end on a bus that takes ready times (HubBus);
- watchdog: no command for ``watchdog_s`` while in motor mode -> commands zeroed (zero torque,
  motor stays in motor mode, the next command re-arms it). Evaluated in ``poll(now)``.

The emulator owns the bus and the clock: it calls ``handle(msg, now)`` for each received
frame, ``set_state`` after each plant step, ``torques()`` before each step, and ``poll(now)``
when the time it returned has come. ``lockstep=True``: the plant advances one period when
``handle`` reports a completed command round, and the wall-clock watchdog is off (sim time
does not pass without commands, and a slow host must not change a deterministic run).

The motors' state is one array (STATE_COLUMNS, a row per motor). A plain command to a motor in
motor mode takes the compiled way where it is built (virtual_bus/_mit_native.cpp: decode, apply,
answer in one call, the reply written as a SocketCAN frame for ``send_raw``); the torques and
``set_state`` are compiled there too. Everything else takes the Python way, on the same rows.
Both give the same bytes and the same state (tests/test_mit_native.py).

Thread-safe (one lock), so tests may pump ``handle`` in a thread and call ``set_state`` from
another.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from types import ModuleType
from typing import Sequence

import can
import numpy as np

from drivers.errors import ProtocolDecodeError
from drivers.mit.codec import (
    REPLY_DLCS,
    MitCommand,
    MitSpecial,
    ReplyFlavour,
    classify,
    encode_reply,
    prepare,
    unpack_command_uints,
)
from drivers.mit.models import MitMotor
from virtual_bus.bus import answer_delay_on
from virtual_bus.errors import VirtualBusError
from virtual_bus import mit_rows
from virtual_bus.mit_rows import CMD as _CMD
from virtual_bus.mit_rows import (FAULT, IN_ROUND, KD, KP, LAST_CMD, MODE, P_DES, P_RAW, ROUND_COMPLETE, STATE_COLUMNS,
                                  T_FF, TRIPPED, V, V_DES, ZERO)
from virtual_bus.mit_rows import vector as _vector

__all__ = ["MitDeviceGroup", "MitDeviceCounters", "DEFAULT_WATCHDOG_S"]

#: Katz CAN_TIMEOUT default: 1000 commutation cycles x 25 µs [DERIVED, FIELD_NOTES §1b].
DEFAULT_WATCHDOG_S = 0.025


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
    compiled: int = 0  # commands decoded, applied and answered the compiled way


class MitDeviceGroup:
    """The MIT motors of one bus, emulated.

    :param watchdog_s: command timeout (<= 0 disables, like Katz CAN_TIMEOUT = 0).
    :param reply_length: 6 (Katz) or 8 (CubeMars temperature + error, Damiao temperatures).
    :param lockstep: see module doc (watchdog off).
    :param reply_flavour: layout of reply bytes 0/6/7.
    :param temperature_c: temperature reported in 8-byte replies.
    :param native: plain commands through the compiled module (virtual_bus/_mit_native.cpp):
        None = where it is built and ``HIL_PLANT_NATIVE`` is not 0, True = required, False = never.
        It needs a bus with ``send_raw`` (HubBus); on any other bus the Python way answers.
    :param answer_delay_s: the firmware's turnaround, from a frame's end to its answer (0: at once).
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
        native: bool | None = None,
        answer_delay_s: float = 0.0,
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
        #: the motors' state, one row each (STATE_COLUMNS): what both ways through a frame share
        self._m = np.zeros((len(self.motors), len(STATE_COLUMNS)))
        self._rows = list(self._m)  # row views, for the Python way
        # Precomputed codec tables (bit-identical to the codec's functions): command decode by
        # lookup, reply velocity/torque encode by threshold table (drivers.mit.codec.FieldCodec).
        self._codecs = [prepare(m.ranges) for m in self.motors]
        for rc in self._codecs:
            rc.v.with_thresholds()
            rc.t.with_thresholds()
        self._native = self._compiled(native)
        self._consts = mit_rows.constants(self.motors, self.reply_length, self.reply_flavour, self.temperature_c,
                                          temperature_bytes=self._native is not None)
        self._send_raw = getattr(bus, "send_raw", None)
        #: added to a frame's timestamp for its answer's ready time; None: the bus takes none
        self.answer_delay_s = answer_delay_on(bus, answer_delay_s, "MitDeviceGroup")
        self._reply_frame = bytearray(72)  # the compiled way's reply (SocketCAN layout)
        self._reply_views = {16: memoryview(self._reply_frame)[:16], 72: memoryview(self._reply_frame)}
        self._lock = threading.RLock()
        self._closed = False

    def _compiled(self, native: bool | None) -> ModuleType | None:
        """The compiled per-frame module this group uses (module doc), or None: the Python way."""
        if native is False:
            return None
        if native and not mit_rows.built():
            raise VirtualBusError("MitDeviceGroup(native=True): virtual_bus._mit_native is not built "
                                  "(install a C++17 compiler and reinstall: uv sync --reinstall-package hil)")
        if not math.isfinite(self.temperature_c):
            if native:
                raise VirtualBusError(f"MitDeviceGroup(native=True): temperature_c {self.temperature_c!r} is not finite")
            return None  # the Python way raises MitEncodeError at the first 8-byte reply, naming it
        return mit_rows._mit_native if native else mit_rows.compiled_module()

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
            data = msg.data
            ready = None if self.answer_delay_s is None else msg.timestamp + self.answer_delay_s
            if self._native is not None and self._send_raw is not None:
                done = self._native.command(self._consts, self._m, i, data, now, msg.is_fd, self._reply_frame)
                if done:  # a plain command in motor mode, applied and answered (module doc)
                    c.commands += 1
                    c.compiled += 1
                    try:
                        view = self._reply_views[done & 0xFF]
                        self._send_raw(view) if ready is None else self._send_raw(view, ready_at=ready)
                    except can.CanError:
                        c.tx_errors += 1
                    else:
                        c.frames_tx += 1
                    if done & ROUND_COMPLETE:
                        c.rounds += 1
                        return True
                    return False
            s = self._rows[i]
            try:
                kind = classify(data, can_id=msg.arbitration_id)
            except ProtocolDecodeError:
                c.malformed += 1
                return False
            if kind is None:  # decode_command, by table
                c.commands += 1
                if s[MODE]:
                    p, v, kp, kd, t = unpack_command_uints(data)
                    rc = self._codecs[i]
                    s[_CMD] = (rc.p.decode_table[p], rc.v.decode_table[v], rc.kp.decode_table[kp],
                               rc.kd.decode_table[kd], rc.t.decode_table[t])
                    s[LAST_CMD], s[TRIPPED], s[IN_ROUND] = now, 0.0, 1.0
                else:
                    c.commands_outside_motor_mode += 1
            else:
                c.specials += 1
                self._special(s, kind, now)
            self._reply(i, msg.is_fd, ready)
            return kind is None and self._round_complete()

    def _special(self, s: np.ndarray, kind: MitSpecial | None, now: float) -> None:
        if kind is MitSpecial.ENTER_MOTOR_MODE:
            if not s[MODE]:
                s[_CMD], s[IN_ROUND] = 0.0, 0.0
            s[MODE], s[LAST_CMD], s[TRIPPED] = 1.0, now, 0.0
        elif kind is MitSpecial.EXIT_MOTOR_MODE:
            s[MODE], s[IN_ROUND], s[TRIPPED] = 0.0, 0.0, 0.0
            s[_CMD] = 0.0
        elif kind is MitSpecial.SET_ZERO:
            s[ZERO] = s[P_RAW]
        elif kind is MitSpecial.CLEAR_ERROR:
            s[FAULT] = 0.0

    def _round_complete(self) -> bool:
        m = self._m
        active = m[:, MODE] != 0.0
        if not active.any() or not m[active, IN_ROUND].all():
            return False
        m[:, IN_ROUND] = 0.0
        self.counters.rounds += 1
        return True

    def _motor_torque(self, i: int) -> float:
        """Firmware law at the motor, with the current state, clamped to the T range."""
        s = self._rows[i]
        if not s[MODE] or s[FAULT]:
            return 0.0
        row = s.tolist()  # Python floats: the law in the same double arithmetic as the compiled way
        t = row[KP] * (row[P_DES] - (row[P_RAW] - row[ZERO])) + row[KD] * (row[V_DES] - row[V]) + row[T_FF]
        if not math.isfinite(t):
            return 0.0
        r = self.motors[i].ranges
        return min(max(t, r.t_min), r.t_max)

    def _reply(self, i: int, fd: bool, ready: float | None) -> None:
        """The answer; a non-finite state raises MitEncodeError to the emulator (a plant bug)."""
        m, s = self.motors[i], self._rows[i]
        fault = int(s[FAULT])
        if self.reply_flavour is ReplyFlavour.DAMIAO:
            error = fault if fault else int(s[MODE])
        else:
            error = fault
        data = encode_reply(
            m.motor_id, float(s[P_RAW] - s[ZERO]), float(s[V]), self._motor_torque(i), m.ranges,
            temperature=self.temperature_c, error=error, length=self.reply_length,
            flavour=self.reply_flavour, temperature_driver=self.temperature_c,
        )
        msg = can.Message(arbitration_id=m.master_id, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd)
        try:
            self._bus.send(msg) if ready is None else self._bus.send(msg, ready_at=ready)
        except can.CanError:
            self.counters.tx_errors += 1
            return
        self.counters.frames_tx += 1

    def enabled(self) -> np.ndarray:
        """Per joint: in motor mode and not faulted (torque on, brake released)?"""
        with self._lock:
            return (self._m[:, MODE] != 0.0) & (self._m[:, FAULT] == 0.0)

    def last_commands(self) -> np.ndarray:
        """Per joint: device time of its last command or motor-mode entry (NaN before either):
        what its command watchdog counts from."""
        with self._lock:
            last = self._m[:, LAST_CMD].copy()
            last[last == 0.0] = math.nan
            return last

    def node_ids(self) -> tuple[int, ...]:
        return tuple(m.motor_id for m in self.motors)

    def torques(self) -> np.ndarray:
        """Joint-side torques (N·m) the motors apply now, in joint order."""
        with self._lock:
            if self._native is not None:
                out = np.empty(len(self.motors))
                self._native.torques(self._consts, self._m, out)
                return out
            return np.array([m.joint_torque(self._motor_torque(i)) for i, m in enumerate(self.motors)])

    def set_state(self, q: Sequence[float] | np.ndarray, dq: Sequence[float] | np.ndarray) -> None:
        """Joint-side state of the arm (rad, rad/s) that the next replies report."""
        if len(q) != len(self.motors) or len(dq) != len(self.motors):
            raise VirtualBusError(f"MitDeviceGroup.set_state: need {len(self.motors)} values, got {len(q)}, {len(dq)}")
        with self._lock:
            if self._native is not None:
                self._native.publish(self._consts, self._m, _vector(q), _vector(dq))
                return
            for i, m in enumerate(self.motors):
                s = self._rows[i]
                s[P_RAW] = m.motor_position(float(q[i]))
                s[V] = m.motor_velocity(float(dq[i]))

    def poll(self, now: float) -> float:
        """Run the watchdog at time ``now``; returns when to poll next."""
        idle = self.watchdog_s if self.watchdog_s > 0 else DEFAULT_WATCHDOG_S
        if self.lockstep or self.watchdog_s <= 0:
            return now + idle
        next_due = math.inf
        with self._lock:
            for s in self._rows:
                if not s[MODE] or s[TRIPPED]:
                    continue
                due = float(s[LAST_CMD]) + self.watchdog_s
                if now >= due:
                    s[_CMD], s[TRIPPED] = 0.0, 1.0  # Katz: commands zeroed, stays in motor mode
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
            self._m[i, FAULT] = code

    def close(self) -> None:
        """Stop answering; torque off. The bus belongs to the caller and stays open."""
        with self._lock:
            self._closed = True
            self._m[:, MODE] = 0.0
            self._m[:, _CMD] = 0.0

    # ------------------------------------------------------------------ inspection

    @property
    def motor_mode(self) -> tuple[bool, ...]:
        return tuple(bool(x) for x in self._m[:, MODE])

    @property
    def watchdog_tripped(self) -> tuple[bool, ...]:
        return tuple(bool(x) for x in self._m[:, TRIPPED])

    def compiled_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(constants, state): the arrays the compiled code reads and writes (module doc)."""
        return self._consts, self._m

    def count_compiled(self, commands: int, sent: int, tx_errors: int, rounds: int) -> None:
        """Counters of commands a compiled server answered itself (virtual_bus/mit_server.py)."""
        with self._lock:
            c = self.counters
            c.frames_rx += commands
            c.commands += commands
            c.compiled += commands
            c.frames_tx += sent
            c.tx_errors += tx_errors
            c.rounds += rounds

    @property
    def compiled(self) -> bool:
        """Whether plain commands take the compiled way (virtual_bus/_mit_native.cpp)."""
        return self._native is not None and self._send_raw is not None

    def commands(self) -> list[MitCommand]:
        """The command each motor is applying now (decoded, motor side)."""
        with self._lock:
            return [MitCommand(*(float(x) for x in row[_CMD])) for row in self._rows]

    def _index(self, joint: str | int) -> int:
        if isinstance(joint, int) and 0 <= joint < len(self.motors):
            return joint
        if joint in self.joint_names:
            return self.joint_names.index(joint)
        raise VirtualBusError(f"MitDeviceGroup: no joint {joint!r}; joints: {', '.join(self.joint_names)}")

