"""Process faults of `hil demo` (sigstop, stall, kill, plant_crash): carried out on the demo's
child processes when the loop reaches their time (hil.faults parses them and routes them here).
"""
from __future__ import annotations

import os
import signal
import threading
from typing import Any, Iterable, Sequence

from hil.procs import Child

#: SCHED_FIFO priority of the thread that carries out a `stall` fault (the loop runs at 80)
STALL_PRIORITY = 90


class ProcessFaultInjector:
    """Carries out sigstop / stall / kill / plant_crash faults when the loop reaches their time."""

    def __init__(self, faults: Any, *, controller: Child, plant: Child, console: Any,
                 hubs: Sequence[Child] = ()) -> None:
        self.pending = sorted(faults, key=lambda f: f.at_s)
        self.controller = controller
        self.plant = plant
        self.hubs = list(hubs)
        self.console = console
        self.killed_controller = False
        self._timers: list[threading.Timer] = []
        self._cancelled = threading.Event()
        self._stalls: list[threading.Thread] = []

    def at(self, loop_time_s: float) -> None:
        while self.pending and self.pending[0].at_s <= loop_time_s:
            fault = self.pending.pop(0)
            if fault.kind == "sigstop":
                os.kill(self.controller.proc.pid, signal.SIGSTOP)
                timer = threading.Timer(fault.duration_s, self._resume)
                timer.start()
                self._timers.append(timer)
            elif fault.kind == "stall":
                stall = threading.Thread(target=self._stall, args=(fault,), name="stall", daemon=True)
                stall.start()
                self._stalls.append(stall)
            elif fault.kind == "kill":
                self.killed_controller = True
                os.kill(self.controller.proc.pid, signal.SIGKILL)
            elif fault.kind == "plant_crash":
                os.kill(self.plant.proc.pid, signal.SIGKILL)
            self.console.print(f"[yellow]fault injected:[/] {fault.kind} at loop time {loop_time_s:.1f} s")

    def _resume(self) -> None:
        if self.controller.proc.poll() is None:
            os.kill(self.controller.proc.pid, signal.SIGCONT)

    def _stall(self, fault: Any) -> None:
        """Freeze every process of the HIL at once, `count` times: what a host stall does to a
        VM, where the emulated drives and the bus stop with the controller. Each frozen stretch
        lasts `duration_s`; between two, everything runs for `gap_s`."""
        procs = [self.plant, *self.hubs, self.controller]
        try:  # above the HIL's own SCHED_FIFO priorities, or the stalls' gaps stretch
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(STALL_PRIORITY))
        except (AttributeError, OSError):
            pass  # not permitted: the gaps are as long as the scheduler makes them
        for k in range(fault.count):
            if k and self._cancelled.wait(fault.gap_s):
                return
            self._signal(procs, signal.SIGSTOP)
            try:
                self._cancelled.wait(fault.duration_s)
            finally:
                self._signal(reversed(procs), signal.SIGCONT)

    @staticmethod
    def _signal(procs: Iterable[Child], sig: signal.Signals) -> None:
        for child in procs:
            if child.proc.poll() is None:
                try:
                    os.kill(child.proc.pid, sig)
                except ProcessLookupError:  # it exited in between
                    pass

    def cancel(self) -> None:
        self._cancelled.set()
        for timer in self._timers:
            timer.cancel()
        for stall in self._stalls:
            stall.join(timeout=5.0)
        self._resume()
