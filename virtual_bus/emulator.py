"""The plant emulator's event loop: arm dynamics behind emulated drives on one or more buses.

Two clocks (DESIGN.md §2): `realtime` integrates the arm to wall-clock time at every cycle
trigger (SYNC for CiA 402, a complete command round for MIT) and before every torque change;
`lockstep` advances exactly one period per trigger, so a run is deterministic and as fast
as the controller. The arm is held (brakes on) until the controller starts cycling.
In realtime, a SYNC is answered first (from the arm as integrated so far) and the next period
is integrated once every SYNC bus answered the cycle's SYNC, while the controller computes.

MIT motors have no SYNC: each applies a command when it arrives and answers at once with the
arm's state at that instant. In realtime the answer reports the arm predicted to the frame's
arrival and the exact integration follows once the command round is complete
(virtual_bus/mit_realtime.py says why and when a frame waits for it instead; the path itself is
the mixin virtual_bus/emulator_mit.py). With the arm
released and every drive enabled, that steady state is served by a compiled loop
(virtual_bus/mit_server.py) that hands everything else back to the code here; so is CiA 402's
(virtual_bus/cia402_server.py: RPDOs latched, SYNCs answered, the cycle integrated).

Frames come from the run loop (virtual_bus/emulator_loop.py, mixed in); this module decides
what each does to the drives and the arm. The shared types are virtual_bus/emulator_types.py.
"""
from __future__ import annotations

import math
import os
import threading
import time
from typing import Callable, Sequence

import can
import numpy as np

from virtual_bus.arm import ArmPlant
from virtual_bus.emulator_loop import RunLoop, selectable
from virtual_bus.emulator_mit import MitRealtimePath
from virtual_bus.emulator_types import (
    DriveFaultEvent,
    EmulatedBus,
    EmulatorError,
    EmulatorStats,
    SilenceableBus,
    uses_sync,
)
from virtual_bus.errors import VirtualBusError
from virtual_bus.cia402_server import CompiledCiaServer
from virtual_bus.mit_server import CompiledMitServer

from virtual_bus import emulator_mit
from virtual_bus.mit_realtime import MIT_CATCH_UP_S, MIT_PREDICT_MAX_S

__all__ = ["CLOCKS", "MIT_CATCH_UP_S", "MIT_PREDICT_MAX_S", "DriveFaultEvent", "EmulatedBus", "Emulator",
           "EmulatorError", "EmulatorStats", "SilenceableBus"]
#: the name the run loop's bus check had here (tests import it)
_selectable = selectable

CLOCKS = ("realtime", "lockstep")

#: Realtime SYNC: the drives answer at once from the arm as integrated so far, which is at most
#: a period behind. When a SYNC finds it further behind than this many periods (the emulator
#: itself was stalled, as a host stall freezes it with the controller), the arm first catches up
#: on the torques that held: an answer from the arm as of the stall would be stale by the whole
#: stall, where a real drive samples the arm as it is. (Realtime MIT: MIT_PREDICT_MAX_S.)
SYNC_ANSWER_MAX_LAG_PERIODS = 4

#: Realtime: a span of at least this many periods integrated at once (the emulator catching up
#: after its own stall) goes through 4-step Adams–Bashforth, a third of RK4's ABA calls at the
#: same sub-step and accuracy (tests/test_arm.py), so that the drives answer again sooner.
CATCH_UP_AB4_PERIODS = 5


class Emulator(RunLoop, MitRealtimePath):
    def __init__(self, plant: ArmPlant, buses: Sequence[EmulatedBus], *, clock: str, period_s: float,
                 on_trigger: Callable[[float], None] | None = None,
                 faults: Sequence[DriveFaultEvent] = ()) -> None:
        if clock not in CLOCKS:
            raise EmulatorError(f"clock must be one of {CLOCKS}, got {clock!r}")
        self.plant = plant
        self.buses = list(buses)
        n = plant.q.size
        self._ix = [np.asarray(eb.indices, dtype=np.intp) for eb in self.buses]
        #: one bus driving every joint in order: whole arrays instead of fancy indexing
        self._whole = len(self.buses) == 1 and tuple(self.buses[0].indices) == tuple(range(n))
        self._held = np.zeros(n)  # at a SYNC: the torques that held until it
        self.clock = clock
        self.period_s = period_s
        self.on_trigger = on_trigger
        self.stats = EmulatorStats()
        self._stop = threading.Event()
        self._tau = np.zeros(plant.q.size)
        self._released = False  # the arm's clock starts at the first cycle trigger
        self._t0 = 0.0
        # holding brakes: a joint whose drive is not enabled is held where it was when the
        # drive let go (real arms brake on disable and on fault)
        self._braked = np.ones(plant.q.size, dtype=bool)
        self._enabled_key = b""  # _update_brakes: the drives' enabled flags it last saw (bytes)
        self._brake_q = plant.q
        self._faults = sorted(faults, key=lambda f: f.at_s)
        self.fired: list[DriveFaultEvent] = []
        #: (joint index, seconds from that drive's last command to its brake engaging, plant time):
        #: how fast the drives' own watchdogs stop the arm when the controller goes silent (from the
        #: last frame received, for a drive that never had a command)
        self.brake_log: list[tuple[int, float, float]] = []
        self._last_rx = time.monotonic()
        sync_buses = [eb for eb in self.buses if uses_sync(eb)]
        #: the bus whose SYNC marks the cycle; None when no bus uses SYNC (MIT rounds do)
        self._primary: EmulatedBus | None = sync_buses[0] if sync_buses else None
        self._sync_buses = sync_buses
        #: realtime: every SYNC is answered at once, and each period is integrated right after
        #: every SYNC bus answered its SYNC of the cycle
        self._predict = clock == "realtime" and bool(sync_buses)
        #: realtime with MIT buses only: answer first from the predicted arm
        #: (virtual_bus/mit_realtime.py); the spans answered so and not integrated yet (end,
        #: torques held over it), and the predicted state at the last one's end
        self._mit_realtime = clock == "realtime" and not sync_buses
        self._mit_spans: list[tuple[float, np.ndarray]] = []
        self._mit_pred: tuple[float, np.ndarray, np.ndarray] = (0.0, plant.q, plant.dq)
        #: wall clock of the next catch-up with no frames (MIT_CATCH_UP_S after the last frame)
        self._mit_catch_up_at = 0.0
        #: device time the drives' timers (watchdogs, heartbeats) are next due (_next_poll)
        self._drives_due = 0.0
        #: SYNC buses (by position in self.buses) answered since the last integration, and the
        #: wall clock of the first of those SYNCs (the cycle boundary)
        self._answered: set[int] = set()
        self._key = {id(eb): i for i, eb in enumerate(self.buses)}
        self._cycle_start = 0.0
        #: per bus: snapshot its drives' torques into self._held (on_sync's `sampled`)
        self._hold = [self._hold_torques if self._whole else self._holder(eb, ix)
                      for eb, ix in zip(self.buses, self._ix)]
        self._publish_state()

    def device_time(self, wall: float) -> float:
        """The clock the emulated drives run on (watchdogs, heartbeats).

        realtime: the wall clock. lockstep: the wall clock until the arm's time starts, then
        the arm's own time, so a lockstep run's watchdogs count sim time and trip the same way
        however fast or slow the host is.
        """
        if self.clock == "realtime" or not self._released:
            return wall
        return self._t0 + self.plant.t

    @property
    def braked(self) -> np.ndarray:
        """Per joint: is its holding brake on (drive not enabled)?"""
        return self._braked.copy()

    # -- physics ---------------------------------------------------------------------------
    def _torques(self) -> np.ndarray:
        if self._whole:
            self._tau[:] = self.buses[0].group.torques()
        else:
            for eb, ix in zip(self.buses, self._ix):
                self._tau[ix] = eb.group.torques()
        return self._tau

    def _hold_torques(self) -> None:
        self._held[:] = self._torques()

    def _holder(self, eb: EmulatedBus, ix: np.ndarray) -> Callable[[], None]:
        held, group = self._held, eb.group

        def hold() -> None:
            held[ix] = group.torques()

        return hold

    def _publish_state(self) -> None:
        self._publish(self.plant.q, self.plant.dq)  # copies

    def _publish(self, q: np.ndarray, dq: np.ndarray) -> None:
        if self._whole:
            self.buses[0].group.set_state(q, dq)
            return
        for eb, ix in zip(self.buses, self._ix):
            eb.group.set_state(q[ix], dq[ix])

    def _update_brakes(self) -> None:
        if self._whole:
            enabled = np.asarray(self.buses[0].group.enabled(), dtype=bool)
        else:
            enabled = np.zeros(self._braked.size, dtype=bool)
            for eb, ix in zip(self.buses, self._ix):
                enabled[ix] = eb.group.enabled()
        key = enabled.tobytes()
        if key == self._enabled_key:  # as at the last call: _braked is ~enabled already (hot path)
            return
        self._enabled_key = key
        engage = ~enabled & ~self._braked
        if engage.any():
            self._brake_q[engage] = self.plant.q[engage]
            now = time.monotonic()
            since = self.device_time(now) - self._last_commands()  # each drive's own silence
            for i in np.flatnonzero(engage):
                latency = float(since[i]) if math.isfinite(since[i]) else now - self._last_rx
                self.brake_log.append((int(i), latency, self.plant.t))
        self._braked = ~enabled

    def _last_commands(self) -> np.ndarray:
        """Per joint: device time of its drive's last command (NaN before the first)."""
        last = np.full(self._braked.size, math.nan)
        for eb, ix in zip(self.buses, self._ix):
            last[ix] = eb.group.last_commands()
        return last

    def _apply_brakes(self) -> None:
        if self._braked.any():
            q, dq = self.plant.q, self.plant.dq
            q[self._braked] = self._brake_q[self._braked]
            dq[self._braked] = 0.0
            self.plant.reset(q, dq)

    def _move(self, duration: float, tau: np.ndarray | None = None) -> None:
        """Integrate the arm for `duration` (on `tau`, default the drives' torques now), then
        hold the braked joints."""
        self._update_brakes()
        if duration > 0:
            catch_up = self.clock == "realtime" and duration >= CATCH_UP_AB4_PERIODS * self.period_s
            self.plant.advance(self._torques().copy() if tau is None else tau, duration,
                               method="ab4" if catch_up else None)
        self._apply_brakes()
        self._fire_faults()

    def _fire_faults(self) -> None:
        while self._faults and self._faults[0].at_s <= self.plant.t:
            f = self._faults.pop(0)
            for eb in self.buses:
                if f.index in eb.indices:
                    local = eb.indices.index(f.index)
                    if f.code is None and eb.silencer is not None:
                        eb.silencer.silenced.add(eb.group.node_ids()[local])
                    elif f.code is not None:
                        try:
                            eb.group.inject_fault(local, f.code)
                        except VirtualBusError:  # MIT error codes are one byte or a nibble
                            eb.group.inject_fault(local, 1)
            self.fired.append(f)

    def _advance_realtime(self, now: float) -> None:
        if not self._released:
            return
        target = now - self._t0
        if target > self.plant.t:
            self._move(target - self.plant.t)

    def _trigger(self, now: float) -> None:
        """A cycle boundary: the arm moves on, then the drives sample it."""
        if not self._released:
            self._update_brakes()
            if not self._braked.all():  # the arm's time starts with the first enabled drive
                self._released = True
                self._t0 = now
        elif self.clock == "lockstep":
            self._move(self.period_s)
        else:
            self._advance_realtime(now)
        self.stats.triggers += 1
        self.stats.plant_time_s = self.plant.t
        self._publish_state()
        if self.on_trigger is not None:
            self.on_trigger(self.plant.t)

    def _answer_then_integrate(self, eb: EmulatedBus, now: float, data: bytes = b"", stamp: float | None = None) -> None:
        """Realtime SYNC: the drives answer at once with the arm as integrated so far (a drive
        samples in microseconds; a plant step takes longer), unless that is further behind than
        :data:`SYNC_ANSWER_MAX_LAG_PERIODS` (then the arm catches up first). Once every SYNC bus
        answered its SYNC of this cycle (at once with one bus), the arm catches up with the cycle boundary
        (the first of those SYNCs) on the torques that held until each bus's SYNC, and the next
        period is integrated on the torques just latched, while the controller computes.

        A bus's group snapshots its held torques (`sampled`) after its TPDOs went out and
        before it applies the latched RPDOs: the same values as before on_sync, off the path
        from the SYNC to the first TPDO. A SYNC bus that answers twice before the others did
        (another bus went quiet) closes the cycle first, integrating before it answers."""
        key = self._key[id(eb)]
        if key in self._answered:
            self._integrate_cycle()
        if not self._answered:
            self._cycle_start = now
            lag = now - self._t0 - self.plant.t
            if lag > SYNC_ANSWER_MAX_LAG_PERIODS * self.period_s:
                self._move(lag)
                self._publish_state()
        eb.group.on_sync(self.device_time(now), self._hold[key], data, stamp)
        self._answered.add(key)
        if len(self._answered) == len(self._sync_buses):
            self._integrate_cycle()

    def _integrate_cycle(self) -> None:
        for key, (eb, ix) in enumerate(zip(self.buses, self._ix)):
            if key not in self._answered:  # no SYNC this cycle: nothing was latched
                self._held[ix] = eb.group.torques()
        self._answered.clear()
        target = self._cycle_start - self._t0
        if target > self.plant.t:
            self._move(target - self.plant.t, self._held)
        self.stats.triggers += 1
        self._move(self.period_s)
        self.stats.plant_time_s = self.plant.t
        self._publish_state()
        if self.on_trigger is not None:
            self.on_trigger(self.plant.t)

    # -- frames ----------------------------------------------------------------------------
    def handle(self, eb: EmulatedBus, msg: can.Message, now: float) -> None:
        """One received frame; `now` is the wall clock (monotonic)."""
        self.stats.frames += 1
        self._last_rx = now
        if eb.group.is_sync(msg):
            # with several SYNC buses, the first one's SYNC is the cycle boundary; the others
            # only make their drives sample the (already advanced) arm
            data = bytes(msg.data)
            if self._predict and self._released:
                self._answer_then_integrate(eb, now, data, msg.timestamp)
                return
            if eb is self._primary:
                self._trigger(now)
            eb.group.on_sync(self.device_time(now), None, data, msg.timestamp)
            return
        if self._mit_realtime:
            # MIT motors apply a command on receipt and answer with the arm as it is now.
            # CiA 402 drives latch RPDOs until the next SYNC, so nothing moves here.
            if self._handle_mit_realtime(eb, msg, now):
                self._trigger(now)
            return
        round_complete = eb.group.handle(msg, self.device_time(now))
        if round_complete and self._primary is None:
            self._trigger(now)

    def _compiled_server(self) -> CompiledMitServer | CompiledCiaServer | None:
        """The realtime plant's compiled serving loop, where one applies: MIT (virtual_bus/mit_server.py)
        or CiA 402 (virtual_bus/cia402_server.py). ``HIL_PLANT_SERVER=0`` in the environment serves
        every frame the Python way (for comparisons: the same frames, bit for bit)."""
        if os.environ.get("HIL_PLANT_SERVER", "1").strip() == "0":
            return None
        if self._mit_realtime:
            return CompiledMitServer.build(self, self.period_s, CATCH_UP_AB4_PERIODS, emulator_mit.MIT_PREDICT_MAX_S)
        return CompiledCiaServer.build(self, self.period_s, SYNC_ANSWER_MAX_LAG_PERIODS)

    def _next_poll(self, dev: float) -> float:
        """When the drives' timers are next due (device time); realtime MIT: also when the arm
        should next catch up with the wall clock. The drives run their timers only when they
        are due (a command moves a watchdog's due later, never earlier, so the due kept is
        never late), not at every catch-up."""
        if dev >= self._drives_due:
            self._drives_due = min(b.group.poll(dev) for b in self.buses)
        due = self._drives_due
        return min(due, max(self._mit_catch_up_at, dev)) if self._mit_realtime else due

    def _idle(self, now: float) -> None:
        """After the drives' timers ran: a realtime arm keeps moving (or is braked) with no frames."""
        if self._mit_realtime:
            if now < self._mit_catch_up_at:  # a command round may be under way: no integrating in it
                return
            self._mit_catch_up_at = now + MIT_CATCH_UP_S
            self._flush_spans()
            self._advance_realtime(now)
        elif self.clock == "realtime":
            self._advance_realtime(now)
        else:
            self._update_brakes()
        self._publish_state()

    def close(self) -> None:
        for eb in self.buses:
            eb.group.close()

