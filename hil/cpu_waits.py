"""How long each process of a HIL run waited for a CPU, from the kernel's schedstat.

`hil demo` measures it over each run: its summary's ``cpu`` line, ``cpu_waits`` in its JSON
and so in every bench run. Why: cyclictest, the benches' floor, says what the machine takes
from a thread that only sleeps and wakes. The HIL's own real-time processes (loop, hub, plant)
also wait for each other on two CPUs, for the recorder's and kernel threads' system calls (a
kernel booted ``preempt=none`` switches only at their scheduling points: kdamond on this VM),
and for vCPUs the host took away. ``/proc/<pid>/task/<tid>/schedstat`` counts, per thread,
the ns it ran and the ns it was runnable but waited for a CPU (run_delay). The wait reported
is the main thread's (the loop, the hub's and the plant's serving loops, the recorder's
drain): over the window it is what a core of its own would give that process back, measured
in the same run. The CPU time reported is all of the process's threads'.
"""
from __future__ import annotations

import os
import time
from collections.abc import Mapping
from typing import Any

#: kernel threads whose CPU time a report shows: the platform's DAMON monitor, which runs for
#: hundreds of µs between scheduling points (docs/performance.md, "What PREEMPT_RT ... change")
KERNEL_THREADS = ("kdamond",)

#: the window opens at this cycle, as the benches' floor does (hil.bench_loop): start-up
#: (configuration, enabling, the recorder's first chunk) is not what the loop runs on
WINDOW_AFTER_CYCLES = 100

Schedstat = tuple[int, int, int]  # (ns on a CPU, ns runnable but waiting for one, time slices)


def parse_schedstat(text: str) -> Schedstat | None:
    """The three fields of a schedstat file, or None if it is not one."""
    fields = text.split()
    if len(fields) < 3:
        return None
    try:
        run_ns, wait_ns, slices = (int(x) for x in fields[:3])
    except ValueError:
        return None
    return run_ns, wait_ns, slices


def _per_thread(pid: int, name: str, proc: str) -> list[str] | None:
    """The text of /proc/<pid>/task/<tid>/<name> for each of its threads still there; None
    once the process is gone."""
    try:
        tids = os.listdir(f"{proc}/{pid}/task")
    except OSError:
        return None
    texts = []
    for tid in tids:
        try:
            with open(f"{proc}/{pid}/task/{tid}/{name}") as f:
                texts.append(f.read())
        except OSError:
            continue  # a thread that just ended
    return texts


def process_schedstat(pid: int, *, proc: str = "/proc") -> Schedstat | None:
    """The sums over a process's threads, or None once it is gone (or without schedstats)."""
    stats = [stat for text in _per_thread(pid, "schedstat", proc) or () if (stat := parse_schedstat(text))]
    if not stats:
        return None
    run_ns, wait_ns, slices = (sum(column) for column in zip(*stats))
    return run_ns, wait_ns, slices


def thread_schedstat(pid: int, tid: int | None = None, *, proc: str = "/proc") -> Schedstat | None:
    """One thread's (the main thread's by default), or None once it is gone."""
    try:
        with open(f"{proc}/{pid}/task/{pid if tid is None else tid}/schedstat") as f:
            return parse_schedstat(f.read())
    except OSError:
        return None


def children_of(pid: int, *, proc: str = "/proc") -> list[int]:
    """The processes `pid`'s threads started (the kernel's children lists)."""
    found: list[int] = []
    for text in _per_thread(pid, "children", proc) or ():
        try:
            found += [int(x) for x in text.split()]
        except ValueError:
            continue
    return found


def kernel_threads(prefixes: tuple[str, ...] = KERNEL_THREADS, *, proc: str = "/proc") -> dict[str, int]:
    """name -> pid of the running kernel threads whose name starts with one of `prefixes`."""
    found: dict[str, int] = {}
    try:
        entries = os.listdir(proc)
    except OSError:
        return found
    for entry in entries:
        if not entry.isdigit():
            continue
        try:
            with open(f"{proc}/{entry}/comm") as f:
                name = f.read().strip()
        except OSError:
            continue
        if name.startswith(prefixes):
            found[name] = int(entry)
    return found


class CpuWaits:
    """The CPU waits of a run's processes over a window: ``watch`` them, ``start`` the window
    (the first reading), ``sample`` as the run goes (the last reading before they exit ends it),
    then ``result``. A process first read after the start is measured from that reading."""

    def __init__(self, *, proc: str = "/proc") -> None:
        self._proc = proc
        self._pids: dict[str, int] = {}
        self._first: dict[str, tuple[float, Schedstat]] = {}
        self._last: dict[str, tuple[float, Schedstat]] = {}
        self._started = False

    def watch(self, pids: Mapping[str, int]) -> None:
        """Processes to measure, by name (a name seen again is replaced)."""
        self._pids.update(pids)

    def start(self) -> None:
        """Open the window: kernel threads and the controller's recorder are looked up now."""
        self._pids.update({name: pid for name, pid in kernel_threads(proc=self._proc).items()})
        controller = self._pids.get("controller")
        if controller is not None:
            for child in children_of(controller, proc=self._proc):
                if self._is_recorder(child):
                    self._pids.setdefault("recorder", child)
        self._started = True
        self.sample()

    def _is_recorder(self, pid: int) -> bool:
        """Whether a child of the controller is its record sink (``python -m hil.sink``), not,
        say, multiprocessing's resource tracker."""
        try:
            with open(f"{self._proc}/{pid}/cmdline", "rb") as f:
                return b"hil.sink" in f.read().split(b"\0")
        except OSError:
            return False

    def at_cycle(self, done: int) -> None:
        """The run's progress: the window opens at WINDOW_AFTER_CYCLES, later calls read."""
        if self._started:
            self.sample()
        elif done >= WINDOW_AFTER_CYCLES:
            self.start()

    def sample(self) -> None:
        """One reading of every process still there (a no-op before start)."""
        if not self._started:
            return
        now = time.monotonic()
        for name, pid in self._pids.items():
            every = process_schedstat(pid, proc=self._proc)
            main = thread_schedstat(pid, proc=self._proc)
            if every is None or main is None:
                continue
            stat = (every[0], main[1], every[2])  # CPU and slices of all threads, the main one's wait
            self._first.setdefault(name, (now, stat))
            self._last[name] = (now, stat)

    def result(self) -> dict[str, dict[str, Any]] | None:
        """name -> {window_s, run_ms and slices (all its threads), waited_ms and waited_share of
        the window (its main thread)}; None if nothing was read twice (no schedstats here, or
        the run ended before the window)."""
        out: dict[str, dict[str, Any]] = {}
        for name, (t0, first) in self._first.items():
            t1, last = self._last[name]
            window = t1 - t0
            if window <= 0:
                continue
            run_ns, wait_ns, slices = (b - a for a, b in zip(first, last))
            out[name] = {"window_s": round(window, 3), "run_ms": round(run_ns / 1e6, 3),
                         "waited_ms": round(wait_ns / 1e6, 3), "waited_share": wait_ns / 1e9 / window,
                         "slices": slices}
        return out or None


def waits_text(waits: Mapping[str, Mapping[str, Any]] | None) -> str:
    """Each process's wait for a CPU (share of the window), and the kernel threads' CPU time."""
    if not waits:
        return ""
    kernel = [f"{n} ran {w['run_ms']:.0f} ms" for n, w in waits.items() if n.startswith(KERNEL_THREADS)]
    ours = [f"{n} {w['waited_share']:.1%}" for n, w in waits.items() if not n.startswith(KERNEL_THREADS)]
    return "waited for a CPU: " + ", ".join(ours) + (f" ({', '.join(kernel)})" if kernel else "")


def waits_note(waits: Mapping[str, Mapping[str, Any]] | None) -> str:
    """waits_text as the tail of a bench log line ("" without it)."""
    text = waits_text(waits)
    return f"; {text}" if text else ""
