"""The realtime CiA 402 plant's compiled serving loop (virtual_bus/_cia402_server.hpp), seen from the emulator.

Why: at 1-1.5 kHz the plant wakes for each RPDO and each SYNC of a cycle. Each wake that runs
Python first reloads the interpreter's working set, which the hub and the controller, on the
same two CPUs, evicted meanwhile: at 95 % of the CiA 402 wire the plant took ~45 % of a CPU and
the hub, at its priority, waited 15-25 % of the time for one; compiled, ~17 % and 5-7 %
(docs/performance.md, "Sixteenth session": the highest rate the loop sustains did not change).

The compiled loop serves the steady state: drives in OPERATION ENABLED in cyclic synchronous
torque, their synchronous RPDOs latched and their TPDOs answered at each SYNC exactly as
Cia402DeviceGroup and Emulator._answer_then_integrate do (same order, same arithmetic:
tests/test_cia402_server.py replays it the Python way and compares the bytes and the arm). It returns to Python, with the drives' state written back, for
anything else: another frame or a control message (left in HubBus's receive buffer:
take_datagram), a controlword that would leave OPERATION ENABLED, a SYNC that finds the arm
stalled, a fault or disturbance step in the cycle, the drives' timers (heartbeats, RPDO and
heartbeat watchdogs: Python's poll), a stop (request_return), and at least every RETURN_EVERY_S.

It serves only what it was written for; otherwise the emulator runs its Python way: one HubBus
without filters, a realtime CiA 402 emulator on one bus driving every joint, the compiled plant
loops with RK4, no on_trigger callback; and at each entry: the arm released, no node silenced,
every drive OPERATIONAL and in OPERATION ENABLED in mode 10 with its PDOs compiled on their
struct fast path, nothing latched.
"""
from __future__ import annotations

import functools
import math
import struct
import time
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from drivers.cia402.codec import NmtState, Od, error_register_for
from drivers.cia402.statemachine import State402, device_transition, statusword_for
from virtual_bus.cia402_device import Cia402DeviceGroup
from virtual_bus.cia402_pdo import Pdo
from virtual_bus.mit_realtime import next_event_t
from virtual_bus.mit_server import RETURN_EVERY_S, serve_outcome

if TYPE_CHECKING:
    from virtual_bus.cia402_drive_model import EmulatedDrive
    from virtual_bus.emulator import Emulator

#: PDO entries by the field kind the compiled loop packs or applies (_cia402_server.hpp, Field)
FIELD_KINDS = {Od.STATUSWORD: 0, Od.POSITION_ACTUAL: 1, Od.VELOCITY_ACTUAL: 2, Od.TORQUE_ACTUAL: 3,
               Od.CONTROLWORD: 4, Od.TARGET_TORQUE: 5, Od.MODES_OF_OPERATION_DISPLAY: 6, Od.ERROR_CODE_402: 7,
               Od.ERROR_REGISTER: 8}
SLOTS = 4  # PDOs 1-4 of each direction
INTEGER_CODES = "bBhHiIlLqQ"  # struct codes of the integers the loop packs (lower case: signed)
CST = 10  # cyclic synchronous torque (0x6060)


@functools.lru_cache(maxsize=1)
def keeps_enabled() -> np.ndarray:
    """Per controlword 0..0xFFFF: 1 where applying it leaves a drive in OPERATION ENABLED (the
    FSA's device_transition; the previous controlword matters only in FAULT)."""
    enabled = State402.OPERATION_ENABLED
    return np.frombuffer(bytes(device_transition(enabled, cw, cw) == enabled for cw in range(0x10000)),
                         dtype=np.uint8).copy()


def field_code(entry: Any, var: Any, kinds: dict[int, int]) -> int | None:
    """kind + 16 · size + 256 · signed for one mapped entry, None where the loop has no such field."""
    kind = kinds.get(entry.index)
    packer = var.STRUCT_TYPES.get(var.data_type)
    if kind is None or entry.subindex != 0 or not isinstance(packer, struct.Struct):
        return None
    code, size = packer.format[-1], packer.size
    if code not in INTEGER_CODES or size * 8 != entry.bits:
        return None  # a float or an odd size: the loop packs integers only
    return kind + 16 * size + 256 * code.islower()


class CompiledCiaServer:
    """The compiled loop of one emulator (build() says whether it can have one). Its native half
    is made at the first entry that finds the drives in the steady state, and made again when
    their layout (PDOs, limits) changed since: the RPDOs' COB-IDs are its routes."""

    def __init__(self, emu: Emulator, native: Any, model: object, rx: tuple[int, bytearray], period_s: float,
                 lag_max_s: float, trace_rows: int) -> None:
        self._emu, self._native, self._model, self._rx = emu, native, model, rx
        self._period_s, self._lag_max_s = period_s, lag_max_s
        eb = emu.buses[0]
        self._bus, self._group, self._silencer = eb.bus, eb.group, eb.silencer
        self._drives: tuple[EmulatedDrive, ...] = eb.group._drives
        n = emu.plant.q.size
        self._consts = np.zeros((n, native.CIA_NC))
        self._state = np.zeros((n, native.CIA_NF))
        self._trace = np.zeros((trace_rows, 4)) if trace_rows else None
        self._io = np.zeros(native.CIA_IO_SIZE + 2 * n)
        self._n = n
        self._server: object | None = None
        self._served_layout = b""  # the constants the native half was made with

    @classmethod
    def build(cls, emu: Emulator, period_s: float, lag_max_periods: float, *,
              trace_rows: int = 0) -> CompiledCiaServer | None:
        """The loop for `emu`, or None where it does not apply (module doc). With `trace_rows`,
        it notes the frames it handles (trace()), for tests that replay them the Python way."""
        if not emu._predict or not emu._whole or emu.on_trigger is not None:
            return None
        plant, eb = emu.plant, emu.buses[0]
        native, model = plant.native_loops()
        receiver = getattr(eb.bus, "raw_receiver", None)
        rx = receiver() if receiver is not None else None
        if (native is None or not hasattr(native, "cia_server") or plant.method != "rk4"
                or type(eb.group) is not Cia402DeviceGroup or rx is None):
            return None
        keeps_enabled()  # 60 ms the first time: here, before the drives cycle, not at the first entry
        return cls(emu, native, model, rx, period_s, lag_max_periods * period_s, trace_rows)

    def _layout(self) -> bool:
        """The drives' constants (scaling, limits, PDO layouts) into self._consts; False where a drive is
        not in the steady state this loop serves (module doc)."""
        native, consts = self._native, self._consts
        kinds = FIELD_KINDS
        for i, drive in enumerate(self._drives):
            if (drive.nmt_state != NmtState.OPERATIONAL or drive.state != State402.OPERATION_ENABLED
                    or drive.pdo_dirty or drive.rpdo_latch or drive._u(Od.MODES_OF_OPERATION) != CST):
                return False
            row = consts[i]
            row[:] = 0.0
            s = drive.scaling
            row[native.CIA_NODE_ID] = drive.joint.node_id
            row[native.CIA_COUNTS_PER_RAD] = s.counts_per_rad
            row[native.CIA_RATED_NM] = s.rated_torque_nm
            row[native.CIA_GEAR] = s.gear_ratio
            row[native.CIA_MAX_TORQUE] = drive._u(Od.MAX_TORQUE)
            row[native.CIA_STATUSWORD] = statusword_for(drive.state)
            row[native.CIA_MODE_DISPLAY] = CST
            row[native.CIA_ERROR_CODE] = drive.error_code
            row[native.CIA_ERROR_REGISTER] = error_register_for(drive.error_code)
            row[native.CIA_SYNC_OVERFLOW] = drive.sync_overflow
            for base, pdos, rx in ((native.CIA_RPDO0, drive.rpdos, True), (native.CIA_TPDO0, drive.tpdos, False)):
                for pdo in pdos:
                    if not self._slot(row, base, pdo, rx, kinds):
                        return False
        return True

    def _slot(self, row: np.ndarray, base: int, pdo: Pdo, rx: bool, kinds: dict[int, int]) -> bool:
        """One PDO into its slot of a drive's constants; False where the loop cannot serve it."""
        native = self._native
        if not 1 <= pdo.number <= SLOTS:
            return False
        at = base + (pdo.number - 1) * native.CIA_SLOT
        row[at + native.CIA_P_ENABLED] = pdo.enabled
        if not pdo.enabled:
            return True
        if pdo.fast is None or len(pdo.entries) > 8:
            return False  # the generic per-entry path: Python's
        codes = [field_code(entry, var, kinds) for entry, var in pdo.entries]
        if any(c is None or (rx and c & 0xF not in (4, 5)) for c in codes):
            return False
        row[at + native.CIA_P_COB] = pdo.cob_id
        row[at + native.CIA_P_TRANS] = pdo.trans_type
        row[at + native.CIA_P_NBYTES] = pdo.nbytes
        row[at + native.CIA_P_SYNC_START] = pdo.sync_start
        row[at + native.CIA_P_NFIELDS] = len(codes)
        row[at + native.CIA_P_FIELD0:at + native.CIA_P_FIELD0 + len(codes)] = codes
        return True

    def trace(self) -> list[tuple[float, bytes, int, float]]:
        """The frames the loop handled so far, if built with trace_rows: (wall time, data bytes,
        CAN id, the frame's timestamp), in order; a full trace stops noting."""
        if self._trace is None:
            return []
        rows = self._trace[:int(self._io[self._native.CIA_IO_TRACED])]
        data = rows[:, 1].tobytes()  # the frames' bytes as the doubles' bits, not their values
        return [(float(now), data[8 * i:8 * i + (int(code) >> 12)], int(code) & 0xFFF, float(stamp))
                for i, (now, code, stamp) in enumerate(zip(rows[:, 0], rows[:, 2], rows[:, 3]))]

    def ready(self) -> bool:
        """Whether the compiled loop may serve now (module doc: the entry conditions); loads the
        drives' state into it when so."""
        emu = self._emu
        if (not emu._released or emu._answered or emu._braked.any() or self._group._closed
                or (self._silencer is not None and self._silencer.silenced)):
            return False
        if not self._layout():
            return False  # a drive is not in the steady state
        layout = self._consts.tobytes()
        if layout != self._served_layout:
            group, plant = self._group, emu.plant
            self._server = self._native.cia_server(
                self._model, self._consts, self._state, keeps_enabled(), self._rx[0], self._rx[1], plant.substep_s,
                self._period_s, self._lag_max_s, self._trace, group.answer_delay_s)
            self._served_layout = layout
        self._load()
        return True

    def _load(self) -> None:
        native, state = self._native, self._state
        for i, d in enumerate(self._drives):
            row = state[i]
            row[native.CIA_CONTROLWORD] = d.controlword
            row[native.CIA_PREVIOUS_CONTROLWORD] = d.previous_controlword
            row[native.CIA_TARGET] = d.target_permille
            row[native.CIA_APPLIED] = d.applied_permille
            row[native.CIA_POSITION] = d.position_counts
            row[native.CIA_VELOCITY] = d.velocity_counts
            row[native.CIA_SYNC_COUNT] = d.sync_count
            for k in range(SLOTS):
                started = d.tpdo_started.get(k + 1)
                row[native.CIA_STARTED0 + k] = -1.0 if started is None else started
                row[native.CIA_RPDO_TIME0 + k] = d.rpdo_time.get(k + 1, math.nan)
                row[native.CIA_LATCH_ORDER0 + k] = -1.0
                row[native.CIA_LATCH_LEN0 + k] = -1.0

    def request_return(self) -> None:
        """Make serve() return as soon as it looks at its clock (another thread's stop)."""
        self._io[self._native.CIA_IO_RETURN_BY] = 0.0

    def serve(self) -> can.Message | None:
        """Serve until Python's turn; returns TIMER (None) or the frame to handle the Python way.

        :raises can.CanError: the bus failed (as HubBus.recv raises it).
        :raises PlantError: the arm's state became non-finite.
        """
        emu, io, n, native, bus = self._emu, self._io, self._n, self._native, self._bus
        plant = emu.plant
        io[native.CIA_IO_T0] = emu._t0
        io[native.CIA_IO_RETURN_BY] = time.monotonic() + RETURN_EVERY_S
        io[native.CIA_IO_DRIVES_DUE] = emu._drives_due
        io[native.CIA_IO_STOP_AT_T] = next_event_t(plant, emu._faults)
        io[native.CIA_IO_SEQ] = bus.rx_seq
        io[native.CIA_IO_PLANT_T] = plant.t
        io[native.CIA_IO_CYCLE_START] = emu._cycle_start
        base = native.CIA_IO_SIZE
        io[base:base + n] = plant.q
        io[base + n:base + 2 * n] = plant.dq
        io[native.CIA_IO_DROPS:native.CIA_IO_TRIGGERS + 1] = 0.0
        if emu._stop.is_set():  # after IO_RETURN_BY was set: a stop() racing this entry is seen
            io[native.CIA_IO_RETURN_BY] = 0.0
        reason = native.cia_serve(self._server, io)
        self._settle()
        return serve_outcome(reason, native, bus, plant, int(io[native.CIA_IO_LENGTH]), "CiA 402")

    def _settle(self) -> None:
        """What the compiled loop did, into the emulator, its plant, drives and bus."""
        emu, io, native, n = self._emu, self._io, self._native, self._n
        base = native.CIA_IO_SIZE
        emu.plant.reset(io[base:base + n], io[base + n:base + 2 * n], t=float(io[native.CIA_IO_PLANT_T]))
        emu._cycle_start = float(io[native.CIA_IO_CYCLE_START])
        self._bus.note_received(int(io[native.CIA_IO_SEQ]), int(io[native.CIA_IO_DROPS]))
        frames, triggers = int(io[native.CIA_IO_FRAMES]), int(io[native.CIA_IO_TRIGGERS])
        if frames:
            emu.stats.frames += frames
            emu.stats.compiled_frames += frames
            emu._last_rx = float(io[native.CIA_IO_LAST_RX])
        emu.stats.triggers += triggers
        emu.stats.plant_time_s = emu.plant.t
        for i, d in enumerate(self._drives):
            row = self._state[i]
            d.controlword = int(row[native.CIA_CONTROLWORD])
            d.previous_controlword = int(row[native.CIA_PREVIOUS_CONTROLWORD])
            d.target_permille = int(row[native.CIA_TARGET])
            d.applied_permille = int(row[native.CIA_APPLIED])
            d.position_counts = int(row[native.CIA_POSITION])
            d.velocity_counts = int(row[native.CIA_VELOCITY])
            d.sync_count = int(row[native.CIA_SYNC_COUNT])
            latched = []
            for k in range(SLOTS):
                if row[native.CIA_STARTED0 + k] >= 0:
                    d.tpdo_started[k + 1] = int(row[native.CIA_STARTED0 + k])
                if not math.isnan(row[native.CIA_RPDO_TIME0 + k]):
                    d.rpdo_time[k + 1] = float(row[native.CIA_RPDO_TIME0 + k])
                if row[native.CIA_LATCH_ORDER0 + k] >= 0:
                    data = row[native.CIA_LATCH_DATA0 + k:native.CIA_LATCH_DATA0 + k + 1].tobytes()
                    latched.append((row[native.CIA_LATCH_ORDER0 + k], k + 1,
                                    data[:int(row[native.CIA_LATCH_LEN0 + k])]))
            for _, number, data in sorted(latched):  # rpdo_latch's order: first latched first
                d.rpdo_latch[number] = data

