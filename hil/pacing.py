"""When the loop wakes: absolute deadlines from a monotonic base (no drift), or sim time.

The loop owns time and passes it down; pacing policies only decide how to wait
(ros2_control's sleep policies, STYLE.md practice 4).
"""
from __future__ import annotations

import ctypes
import gc
import os
import time
from typing import Protocol

#: The last stretch before a deadline is spun, not slept: the kernel wakes sleepers
#: ~30-100 µs late here (FIELD_NOTES §8), and spinning takes most of that out. The spin is CPU
#: burnt every period (200 µs at 1 kHz was a fifth of a core); on a VM under a CPU quota (this
#: one: about 1.85 CPUs per 100 ms, docs/performance.md) that CPU is what gets the whole VM
#: frozen at the end of a period, so the default covers the usual wake-up and no more.
DEFAULT_SPIN_NS = 60_000


class Pacer(Protocol):
    period_ns: int

    def start(self) -> None: ...

    def wait(self, cycle: int, lead_ns: int = 0) -> int:
        """Block until ``lead_ns`` before cycle's deadline; return the wake lateness in ns
        (0 in lockstep)."""

    def loop_time(self, cycle: int) -> float:
        """The loop's time of cycle (s since start): what the controller and trajectory see."""

    def stamp_ns(self, cycle: int) -> int:
        """Unix time ns of cycle's deadline, for log times."""

    def deadline_ns(self, cycle: int) -> int:
        """Monotonic ns of cycle's deadline."""


class RealtimePacer:
    """Hybrid wait: sleep until `spin_ns` before the deadline, then spin.

    An overrun is reported by the lateness it causes; the schedule is never stretched: the
    next deadline stays base + k * period.
    """

    def __init__(self, period_s: float, *, spin_ns: int = DEFAULT_SPIN_NS) -> None:
        self.period_ns = int(round(period_s * 1e9))
        self.spin_ns = min(spin_ns, self.period_ns // 2)
        self._base_mono = 0
        self._base_unix = 0

    def start(self) -> None:
        self._base_mono = time.monotonic_ns() + self.period_ns  # first deadline one period out
        self._base_unix = time.time_ns() + self.period_ns

    def deadline_ns(self, cycle: int) -> int:
        return self._base_mono + cycle * self.period_ns

    def wait(self, cycle: int, lead_ns: int = 0) -> int:
        deadline = self.deadline_ns(cycle) - lead_ns
        now = time.monotonic_ns()
        remaining = deadline - now - self.spin_ns
        if remaining > 0:
            time.sleep(remaining / 1e9)
        while (now := time.monotonic_ns()) < deadline:
            pass
        return now - deadline

    def loop_time(self, cycle: int) -> float:
        return cycle * self.period_ns / 1e9

    def stamp_ns(self, cycle: int) -> int:
        return self._base_unix + cycle * self.period_ns


class LockstepPacer:
    """No waiting: cycle k happens at sim time k * period, as fast as the plant answers."""

    def __init__(self, period_s: float) -> None:
        self.period_ns = int(round(period_s * 1e9))
        self._base_unix = 0

    def start(self) -> None:
        self._base_unix = time.time_ns()

    def wait(self, cycle: int, lead_ns: int = 0) -> int:
        return 0

    def deadline_ns(self, cycle: int) -> int:
        return time.monotonic_ns()

    def loop_time(self, cycle: int) -> float:
        return cycle * self.period_ns / 1e9

    def stamp_ns(self, cycle: int) -> int:
        return self._base_unix + cycle * self.period_ns


def make_pacer(clock: str, period_s: float, *, spin_ns: int = DEFAULT_SPIN_NS) -> Pacer:
    if clock == "realtime":
        return RealtimePacer(period_s, spin_ns=spin_ns)
    if clock == "lockstep":
        return LockstepPacer(period_s)
    raise ValueError(f"clock must be 'realtime' or 'lockstep', got {clock!r}")


def realtime_permitted() -> bool:
    """Can this process use SCHED_FIFO (root, CAP_SYS_NICE or an RLIMIT_RTPRIO)?"""
    if not hasattr(os, "sched_setscheduler"):
        return False
    if os.geteuid() == 0:
        return True
    try:
        import resource

        return resource.getrlimit(resource.RLIMIT_RTPRIO)[0] > 0
    except (ImportError, ValueError, OSError):
        return False


def set_fifo(priority: int) -> str | None:
    """SCHED_FIFO for this process (threads started later inherit it); a warning if refused."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as err:
        return f"SCHED_FIFO priority {priority} not permitted: {err}"
    return None


def prepare_realtime(*, priority: int = 0, cpu: int | None = None, lock_memory: bool = False) -> list[str]:
    """Best-effort real-time set-up; returns warnings for what was asked and not permitted.

    Always: 1 ns timer slack (wakes ~50 µs earlier here), gc collected and frozen so no
    collection runs inside the loop.
    """
    warnings: list[str] = []
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_TIMERSLACK = 29
        libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0)
        if lock_memory:
            MCL_CURRENT, MCL_FUTURE = 1, 2
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
                warnings.append(f"mlockall not permitted: {os.strerror(ctypes.get_errno())}")
    except OSError as err:
        warnings.append(f"libc not available for prctl/mlockall: {err}")
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except (OSError, ValueError) as err:
            warnings.append(f"cannot pin to CPU {cpu}: {err}")
    if priority > 0 and (warning := set_fifo(priority)) is not None:
        warnings.append(warning)
    gc.collect()
    gc.freeze()
    return warnings
