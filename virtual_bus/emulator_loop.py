"""The plant emulator's I/O: waiting for frames on its buses and handing each to the emulator.

A mixin of virtual_bus.emulator.Emulator, apart from its logic (what a frame does to the drives
and the arm) so that the blocking calls (recv, select, reader threads) live in one place. It is
a mixin, not an object the emulator calls, so that a frame costs no extra call on the 1 kHz
path: per frame `handle`, then the drives' timers (`_next_poll`, `_idle`) when due.
"""
from __future__ import annotations

import queue
import select
import threading
import time
from typing import TYPE_CHECKING, Any, Callable, Optional, Sequence

import can

from virtual_bus.bus import HubBus
from virtual_bus.emulator_types import EmulatedBus, EmulatorError, EmulatorStats

if TYPE_CHECKING:
    from virtual_bus.cia402_server import CompiledCiaServer
    from virtual_bus.mit_server import CompiledMitServer

#: frames already waiting that are handled before the drives' timers run. When the emulator
#: itself was stalled (a host stall freezes it with the controller and the hub), the commands
#: that arrived meanwhile must count before a watchdog judges the silence: a real drive would
#: have had them. Bounded, so that a babbling bus cannot starve the timers.
PENDING_BEFORE_TIMERS = 64

#: the next frame already waiting, without blocking (None: nothing waiting)
Pending = Callable[[], Optional[tuple[EmulatedBus, can.Message]]]


class RunLoop:
    """Serves the emulator's buses from the calling thread (Emulator.run)."""

    buses: list[EmulatedBus]
    stats: EmulatorStats
    _stop: threading.Event
    _drives_due: float  # when the drives' own timers are next due (set by _next_poll)
    _serving: CompiledMitServer | CompiledCiaServer | None = None  # the compiled loop run() serves with, if any

    if TYPE_CHECKING:  # the Emulator's, which this mixin drives
        def device_time(self, wall: float) -> float: ...
        def handle(self, eb: EmulatedBus, msg: can.Message, now: float) -> None: ...
        def _next_poll(self, dev: float) -> float: ...
        def _idle(self, now: float) -> None: ...
        def _compiled_server(self) -> CompiledMitServer | CompiledCiaServer | None: ...

    def stop(self) -> None:
        """End run() (from a signal handler or another thread): the compiled loop returns at once."""
        self._stop.set()
        serving = self._serving
        if serving is not None:
            serving.request_return()

    def run(self) -> EmulatorStats:
        """Serve frames until stop(); one bus is read directly, several by select() on their
        sockets (hilbus, SocketCAN) or else through reader threads."""
        next_poll = 0.0
        if len(self.buses) > 1 and (fds := selectable(self.buses)) is not None:
            return self._run_select(fds)
        if len(self.buses) == 1:
            eb = self.buses[0]
            pending = self._pending_on(self.buses)
            server = self._serving = self._compiled_server()
            while not self._stop.is_set():
                if server is not None and server.ready():  # the steady state, compiled
                    try:
                        msg = server.serve()
                    except can.CanError as err:
                        raise EmulatorError(f"bus {eb.bus.channel_info}: {err}") from err
                    # what it left, then the timers it returned for (due now: judged afresh)
                    next_poll = self._served(eb, msg, time.monotonic(), 0.0, pending)
                    continue
                timeout = max(0.0, min(0.05, next_poll - self.device_time(time.monotonic()))) if next_poll else 0.05
                try:
                    msg = eb.bus.recv(timeout)
                except can.CanError as err:
                    raise EmulatorError(f"bus {eb.bus.channel_info}: {err}") from err
                next_poll = self._served(eb, msg, time.monotonic(), next_poll, pending)
            return self.stats
        inbox: queue.SimpleQueue[tuple[EmulatedBus, can.Message | Exception]] = queue.SimpleQueue()
        readers = [threading.Thread(target=self._reader, args=(eb, inbox), daemon=True) for eb in self.buses]
        for r in readers:
            r.start()

        def waiting() -> tuple[EmulatedBus, can.Message] | None:
            try:
                eb, item = inbox.get_nowait()
            except queue.Empty:
                return None
            if isinstance(item, Exception):
                raise EmulatorError(f"bus {eb.bus.channel_info}: {item}") from item
            return eb, item

        while not self._stop.is_set():
            dev = self.device_time(time.monotonic())
            try:
                eb, item = inbox.get(timeout=max(0.0, min(0.05, next_poll - dev)) if next_poll else 0.05)
            except queue.Empty:
                eb, item = self.buses[0], None
            if isinstance(item, Exception):
                raise EmulatorError(f"bus {eb.bus.channel_info}: {item}") from item
            next_poll = self._served(eb, item, time.monotonic(), next_poll, waiting)
        return self.stats

    def _run_select(self, fds: list[int]) -> EmulatorStats:
        """Several buses in this thread: wait on all their sockets at once, then take one frame
        from each readable bus per round (no reader thread, so no thread hop per frame)."""
        pairs = list(zip(fds, self.buses))
        pending = self._pending_on(self.buses)
        next_poll = 0.0
        while not self._stop.is_set():
            dev = self.device_time(time.monotonic())
            timeout = max(0.0, min(0.05, next_poll - dev)) if next_poll else 0.05
            try:
                ready = select.select(fds, [], [], timeout)[0]
            except (OSError, ValueError) as err:
                raise EmulatorError(f"waiting on the buses: {err}") from err
            for fd, eb in pairs:
                if fd not in ready:
                    continue
                try:
                    msg = eb.bus.recv(0.0)
                except can.CanError as err:
                    raise EmulatorError(f"bus {eb.bus.channel_info}: {err}") from err
                next_poll = self._served(eb, msg, time.monotonic(), next_poll, pending)
            if not ready:
                now = time.monotonic()
                dev = self.device_time(now)
                if dev >= next_poll:
                    next_poll = self._next_poll(dev)
                    self._idle(now)
        return self.stats

    def _served(self, eb: EmulatedBus, msg: can.Message | None, now: float, next_poll: float,
                pending: Pending) -> float:
        """Handle one frame (or none: a timeout), then run the timers when due: the drives'
        after the frames already waiting (:data:`PENDING_BEFORE_TIMERS`), the realtime MIT
        arm's catch-up at once; returns when the timers are next due (device time)."""
        if msg is not None:
            self.handle(eb, msg, now)
        dev = self.device_time(now)
        if dev >= next_poll:
            for _ in range(PENDING_BEFORE_TIMERS if dev >= self._drives_due else 0):
                waiting = pending()
                if waiting is None:
                    break
                now = time.monotonic()
                self.handle(waiting[0], waiting[1], now)
            dev = self.device_time(now)
            next_poll = self._next_poll(dev)
            self._idle(now)
        return next_poll

    @staticmethod
    def _pending_on(buses: Sequence[EmulatedBus]) -> Pending:
        """The next frame already waiting on any of `buses`, in bus order (recv without waiting)."""
        def waiting() -> tuple[EmulatedBus, can.Message] | None:
            for eb in buses:
                try:
                    msg = eb.bus.recv(0.0)
                except can.CanError as err:
                    raise EmulatorError(f"bus {eb.bus.channel_info}: {err}") from err
                if msg is not None:
                    return eb, msg
            return None
        return waiting

    def _reader(self, eb: EmulatedBus, inbox: "queue.SimpleQueue[Any]") -> None:
        while not self._stop.is_set():
            try:
                msg = eb.bus.recv(0.05)
            except Exception as err:  # noqa: BLE001 - handed to the main thread, which raises it
                inbox.put((eb, err))
                return
            if msg is not None:
                inbox.put((eb, msg))


def selectable(buses: Sequence[EmulatedBus]) -> list[int] | None:
    """The file descriptors to select() on, when every bus is one whose readable socket means
    a frame for recv (hilbus, python-can SocketCAN); None otherwise (reader threads)."""
    fds = []
    for eb in buses:
        bus = eb.bus
        if not (isinstance(bus, HubBus) or type(bus).__name__ == "SocketcanBus"):
            return None
        try:
            fd = bus.fileno()
        except (NotImplementedError, OSError, ValueError):
            return None
        if not isinstance(fd, int) or fd < 0:
            return None
        fds.append(fd)
    return fds
