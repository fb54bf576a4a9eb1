"""The realtime MIT plant's compiled serving loop (virtual_bus/_mit_server.hpp), seen from the emulator.

Why: at 1-1.6 kHz the plant wakes for each of the three commands of a cycle and for the arm's
catch-ups. Each wake that runs Python first reloads the interpreter's working set, which the
hub and the controller, on the same two CPUs, evicted meanwhile: that, more than the arithmetic,
was most of the plant's CPU (docs/performance.md, "Eleventh session"). The compiled loop serves
the steady state: a plain command to a motor in motor mode is answered exactly as
Emulator._handle_mit_realtime and MitDeviceGroup.handle answer it (same order, same
arithmetic: tests/test_mit_server.py compares them frame by frame), and the catch-ups with no
frames are integrated as Emulator._idle integrates them. It returns to Python, with the spans
integrated, for anything else: another frame or a control message (left in HubBus's receive
buffer: take_datagram), a watchdog that trips (one that a command moved on is followed here, as
MitDeviceGroup.poll follows it), a scheduled fault or disturbance step in the span, a catch-up
long enough to need AB4, a stop (request_return), and at least every RETURN_EVERY_S.

It serves only what it was written for; otherwise the emulator runs its Python way: one
HubBus without filters, a realtime MIT emulator on one bus driving every joint, the compiled
plant loops with RK4, the group's compiled way, no on_trigger callback; and at each entry: the
arm released, every drive enabled (no brake), no node silenced, no span pending.
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from virtual_bus.errors import PlantError
from virtual_bus.mit_device import DEFAULT_WATCHDOG_S
from virtual_bus.mit_realtime import MIT_CATCH_UP_S, next_event_t

if TYPE_CHECKING:
    from virtual_bus.emulator import Emulator

#: the longest the compiled loop serves before Python looks at its stop flag, as a safety net:
#: Emulator.stop() returns it at once (request_return), and so does a signal (SIGTERM). Each
#: return costs the plant a cold Python wake-up, and a command that comes meanwhile waits for it
RETURN_EVERY_S = 1.0

#: what serve() found: nothing for Python but its timers, or this frame to handle the Python way
TIMER = None


def serve_outcome(reason: int, native: Any, bus: Any, plant: Any, length: int, kind: str) -> can.Message | None:
    """What a compiled plant loop's return means for the emulator's run loop (both return the
    same way, _plant_server.hpp): TIMER, the frame it left for Python, or the error it stopped on.

    :raises can.CanError: the bus failed (``length`` 0: recv raises, naming it).
    :raises PlantError: the arm's state became non-finite.
    """
    if reason == native.SERVE_NONFINITE:
        raise PlantError(f"plant state became non-finite near t={plant.t:.6f} s in the compiled {kind} loop "
                         f"(q={plant.q.tolist()}, dq={plant.dq.tolist()})")
    if reason == native.SERVE_TIMER:
        return TIMER
    if length == 0:
        return bus.recv(0.0)  # the socket failed or the hub went away: recv raises, naming it
    return bus.take_datagram(length)


class CompiledMitServer:
    """The compiled loop of one emulator (build() says whether it can have one)."""

    def __init__(self, emu: Emulator, native: Any, server: object, trace: np.ndarray | None) -> None:
        self._emu, self._native, self._server = emu, native, server
        self._trace = trace
        eb = emu.buses[0]
        self._bus, self._group, self._silencer = eb.bus, eb.group, eb.silencer
        n = emu.plant.q.size
        self._io = np.zeros(native.IO_SIZE + 2 * n)
        self._n = n

    @classmethod
    def build(cls, emu: Emulator, period_s: float, catch_up_ab4_periods: float, predict_max_s: float, *,
              trace_rows: int = 0) -> CompiledMitServer | None:
        """The loop for `emu`, or None where it does not apply (module doc). With `trace_rows`,
        it notes what it does (trace()), for tests that replay it the Python way."""
        if not emu._mit_realtime or not emu._whole or emu.on_trigger is not None:
            return None
        plant, eb = emu.plant, emu.buses[0]
        native, model = plant.native_loops()
        group = eb.group
        receiver = getattr(eb.bus, "raw_receiver", None)
        rx = receiver() if receiver is not None else None
        if native is None or plant.method != "rk4" or not getattr(group, "compiled", False) or rx is None:
            return None
        consts, state = group.compiled_arrays()
        trace = np.zeros((trace_rows, 4)) if trace_rows else None
        server = native.mit_server(model, consts, state, rx[0], rx[1], plant.substep_s, predict_max_s,
                                   MIT_CATCH_UP_S, catch_up_ab4_periods * period_s, trace, group.answer_delay_s)
        return cls(emu, native, server, trace)

    def trace(self) -> list[tuple[str, float, bytes, int]]:
        """What the loop did so far, if built with trace_rows: ("frame", wall time, its 8 data
        bytes, its CAN id), ("catch_up", wall time, b"", 0), ("flush", wall time, b"", 0: the
        spans integrated as it returned), in order; a full trace stops noting."""
        if self._trace is None:
            return []
        native = self._native
        kinds = {native.TRACE_FRAME: "frame", native.TRACE_CATCH_UP: "catch_up", native.TRACE_FLUSH: "flush"}
        rows = self._trace[:int(self._io[native.IO_TRACED])]
        frame = native.TRACE_FRAME
        return [(kinds[int(r[0])], float(r[1]), r[2:3].tobytes() if int(r[0]) == frame else b"", int(r[3])) for r in rows]

    def ready(self) -> bool:
        """Whether the compiled loop may serve now (module doc: the entry conditions)."""
        emu = self._emu
        return (emu._released and not emu._mit_spans and not emu._braked.any()
                and not (self._silencer is not None and self._silencer.silenced)
                and bool(self._group.enabled().all()))

    def request_return(self) -> None:
        """Make serve() return as soon as it looks at its clock (another thread's stop)."""
        self._io[self._native.IO_RETURN_BY] = 0.0

    def serve(self) -> can.Message | None:
        """Serve until Python's turn; returns TIMER (None) or the frame to handle the Python way.

        :raises can.CanError: the bus failed (as HubBus.recv raises it).
        :raises PlantError: the arm's state became non-finite.
        """
        emu, io, n = self._emu, self._io, self._n
        native, bus = self._native, self._bus
        plant = emu.plant
        io[native.IO_T0] = emu._t0
        io[native.IO_RETURN_BY] = time.monotonic() + RETURN_EVERY_S
        io[native.IO_DRIVES_DUE] = emu._drives_due
        group = self._group  # MitDeviceGroup.poll's constants: the loop runs it where it trips nothing
        io[native.IO_WATCHDOG_S] = group.watchdog_s if not group.lockstep else 0.0
        io[native.IO_WATCHDOG_IDLE_S] = group.watchdog_s if group.watchdog_s > 0 else DEFAULT_WATCHDOG_S
        io[native.IO_STOP_AT_T] = next_event_t(plant, emu._faults)
        io[native.IO_CATCH_UP_AT] = emu._mit_catch_up_at
        io[native.IO_SEQ] = bus.rx_seq
        io[native.IO_PLANT_T] = plant.t
        base = native.IO_SIZE
        io[base:base + n] = plant.q
        io[base + n:base + 2 * n] = plant.dq
        io[native.IO_DROPS:native.IO_CATCH_UPS + 1] = 0.0
        if emu._stop.is_set():  # after IO_RETURN_BY was set: a stop() racing this entry is seen
            io[native.IO_RETURN_BY] = 0.0
        reason = native.mit_serve(self._server, io)
        self._settle()
        return serve_outcome(reason, native, bus, plant, int(io[native.IO_LENGTH]), "MIT")

    def _settle(self) -> None:
        """What the compiled loop did, into the emulator, its plant, group and bus."""
        emu, io, native, n = self._emu, self._io, self._native, self._n
        base = native.IO_SIZE
        emu.plant.reset(io[base:base + n], io[base + n:base + 2 * n], t=float(io[native.IO_PLANT_T]))
        emu._mit_catch_up_at = float(io[native.IO_CATCH_UP_AT])
        emu._drives_due = float(io[native.IO_DRIVES_DUE])
        self._bus.note_received(int(io[native.IO_SEQ]), int(io[native.IO_DROPS]))
        frames, rounds = int(io[native.IO_FRAMES]), int(io[native.IO_ROUNDS])
        if frames:
            emu.stats.frames += frames
            emu._last_rx = float(io[native.IO_LAST_RX])
        if rounds:
            emu.stats.triggers += rounds
        emu.stats.plant_time_s = emu.plant.t
        self._group.count_compiled(frames, int(io[native.IO_FRAMES_TX]), int(io[native.IO_TX_ERRORS]), rounds)
