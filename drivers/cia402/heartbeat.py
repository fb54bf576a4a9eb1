"""The host's heartbeat consumer for its CiA 402 drives, and the clock it shares with the host's
own heartbeat producer.

What: an active drive whose heartbeat (0x700 + node) has been silent longer than the bus's
heartbeat_timeout_ms is faulted (status.on_heartbeat_silence), so the supervisor stops as on any
drive fault. A drive is monitored from its first heartbeat on (CiA 301 0x1016 rule).

Time base. Real drives produce their heartbeat (0x1017) on wall time, so on a real bus the host
times the drives' heartbeats, and its own, by `time.monotonic()`. The emulated drives run every
timer (heartbeat producer, RPDO deadline, consumer of the host's heartbeat) on the emulator's
device time (virtual_bus/emulator.py `device_time`): the wall clock until the arm's time starts
(the first SYNC with a drive enabled), then, in lockstep, the arm's time, one period per SYNC
however fast or slow the loop runs. A lockstep host timing the drives by the wall would fault
them falsely whenever the loop runs slower than real time (their 100 cycles between heartbeats
take longer than the timeout), and its own heartbeat would starve the drives' consumers whenever
it runs faster. So `HostClock` is the wall clock, or, given the lockstep period, the wall clock
until the loop's first cycle and from then on that instant plus one period per cycle: the shape
of the emulator's device time, so that host and drives agree on how long a silence lasted, in
both directions. The other way round (emulated drives beating on the wall in lockstep) would
make a lockstep run's frames depend on how fast the host ran, and split the drives' timers over
two clocks; real hardware, the case that matters, is the wall clock either way. Before the
first lockstep cycle the arm's time may stand still while the wall runs (another bus still
enabling, no SYNC), so the lockstep consumer counts silence from the loop's first cycle on.
"""
from __future__ import annotations

import math
import time
from typing import Callable

from drivers.base import DriveStatus
from drivers.cia402.codec import CobBase, NmtState, cob_id, encode_heartbeat
from drivers.cia402.status import heartbeat_overdue, on_heartbeat_silence
from drivers.errors import ConfigurationError

#: The heartbeat producer time (ms) the host writes to every drive's 0x1017, and its own period.
DEFAULT_HEARTBEAT_MS = 100
#: Consumer time over producer time when the config does not say: CiA 301 practice is 1.5-3;
#: 3 rides out one lost heartbeat plus a loaded host's scheduling jitter.
HEARTBEAT_TIMEOUT_FACTOR = 3


def default_heartbeat_timeout_ms(producer_ms: int) -> int:
    """The host's consumer time for drives that produce every `producer_ms`."""
    return HEARTBEAT_TIMEOUT_FACTOR * producer_ms


def check_heartbeat_timeout(bus: str, timeout_ms: int, producer_ms: int) -> None:
    """0 (off) or longer than the drives' heartbeat period: a shorter one fires between beats."""
    if not isinstance(timeout_ms, int) or isinstance(timeout_ms, bool) or timeout_ms < 0:
        raise ConfigurationError(
            f"bus {bus}: heartbeat_timeout_ms must be a whole number of ms >= 0, got {timeout_ms!r}"
        )
    if 0 < timeout_ms <= producer_ms:
        raise ConfigurationError(
            f"bus {bus}: heartbeat_timeout_ms {timeout_ms} must exceed the drives' heartbeat period "
            f"{producer_ms} ms (0x1017), or be 0 (off); {default_heartbeat_timeout_ms(producer_ms)} is the default"
        )


class HostClock:
    """Seconds on the time base of the drives' timers (see the module docstring)."""

    def __init__(self, lockstep_period_s: float | None = None, wall: Callable[[], float] = time.monotonic) -> None:
        if lockstep_period_s is not None and not (math.isfinite(lockstep_period_s) and lockstep_period_s > 0):
            raise ConfigurationError(
                f"lockstep_period_s must be a positive number of seconds, got {lockstep_period_s!r}"
            )
        self._period = lockstep_period_s
        self._wall = wall
        self._origin: float | None = None
        self._cycles = 0

    @property
    def counts_silence(self) -> bool:
        """Is a silence on this clock one the drives saw too? Always on the wall; in lockstep
        only from the loop's first cycle (the arm's time may stand still before it)."""
        return self._period is None or self._origin is not None

    def now(self) -> float:
        if self._origin is None:
            return self._wall()
        return self._origin + self._cycles * self._period  # type: ignore[operator]

    def cycle(self) -> bool:
        """A controller cycle begins (lockstep: one period passes). True at the first lockstep cycle."""
        if self._period is None:
            return False
        if self._origin is None:
            self._origin = self._wall()
            return True
        self._cycles += 1
        return False


class HeartbeatConsumer:
    """When each drive's heartbeat was last heard, and whose silence is overdue (each reported once
    until it is heard again). Times come from the caller's clock; 0 ms = off.

    CiA 301 (0x1016) starts monitoring a producer at its first heartbeat. The host goes one step
    further once the drives are started (:meth:`watch`): it wrote their producer time (0x1017)
    itself, so a drive that has not beaten by then is monitored from that moment too, and one that
    never beats is a fault after the timeout instead of a drive nobody watches. (Emulated drives
    start producing within virtual_bus.cia402_drive_model.POLL_IDLE_S of the write.)
    """

    def __init__(self, n_drives: int, timeout_ms: int) -> None:
        self.timeout_ms = timeout_ms
        self._timeout_s = timeout_ms / 1000.0
        self._heard: list[float | None] = [None] * n_drives  # None: no heartbeat yet, not monitored
        self._reported = [False] * n_drives
        self._watching = False
        self._check_at = math.inf

    def heard(self, i: int, now: float) -> None:
        """A heartbeat from drive i (its first arms the monitoring)."""
        if self._heard[i] is None or self._reported[i]:
            self._reported[i] = False
            self._check_at = min(self._check_at, now + self._timeout_s)
        self._heard[i] = now

    def watch(self, now: float, *, forgive_before: bool = False) -> None:
        """Check from `now` on, a drive not heard yet as if it had just beaten; forgive_before: a
        silence counts from `now` at the earliest."""
        self._heard = [now if t is None else max(t, now) if forgive_before else t for t in self._heard]
        self._watching = True
        self._check_at = now

    def overdue(self, now: float) -> list[tuple[int, float]]:
        """(drive, silence s) of every monitored drive newly overdue at `now`; cheap while none can be."""
        if not self._watching or now < self._check_at or not self.timeout_ms:
            return []
        found = []
        next_check = math.inf
        for i, heard in enumerate(self._heard):
            if heard is None or self._reported[i]:
                continue
            if heartbeat_overdue(heard, now, self.timeout_ms):
                self._reported[i] = True
                found.append((i, now - heard))
            else:
                next_check = min(next_check, heard + self._timeout_s)
        self._check_at = next_check  # a heartbeat heard since only makes this early: one more check
        return found


class HostHeartbeats:
    """The host's side of the heartbeats on one bus, on one HostClock: its own heartbeat (for
    drives whose consumer 0x1016 watches the host) and its consumer of the drives' heartbeats."""

    def __init__(self, n_drives: int, *, bus: str, producer_ms: int, timeout_ms: int | None, produce: bool,
                 master_id: int, lockstep_period_s: float | None = None) -> None:
        if timeout_ms is None:
            timeout_ms = default_heartbeat_timeout_ms(producer_ms)
        check_heartbeat_timeout(bus, timeout_ms, producer_ms)
        self.bus = bus
        self.clock = HostClock(lockstep_period_s)
        self.consumer = HeartbeatConsumer(n_drives, timeout_ms)
        self._period_s = producer_ms / 1000.0
        self._produce = produce
        self._own_id = cob_id(CobBase.HEARTBEAT, master_id)
        self._own_data = encode_heartbeat(NmtState.OPERATIONAL)
        self._next_own = 0.0

    def produce(self, send: Callable[[int, bytes], None]) -> None:
        """The host's own heartbeat, when due (only if a drive consumes it)."""
        if self._produce:
            now = self.clock.now()
            if now >= self._next_own:
                send(self._own_id, self._own_data)
                self._next_own = now + self._period_s

    def heard(self, i: int, state: NmtState) -> None:
        """Drive i's heartbeat was received. A boot-up message is not one (no producer timer sent
        it; a reboot of an active drive is a fault of its own, status.on_heartbeat)."""
        if state != NmtState.BOOT_UP:
            self.consumer.heard(i, self.clock.now())

    def started(self) -> None:
        """The drives are active: watch them (in lockstep from the first cycle on, see counts_silence)."""
        self.consumer.watch(self.clock.now())

    def cycle(self) -> None:
        """A controller cycle begins; at lockstep's first one, silence counts from here."""
        if self.clock.cycle():
            self.consumer.watch(self.clock.now(), forgive_before=True)

    def check(self, statuses: list[DriveStatus]) -> None:
        """Fault every active drive whose heartbeat is overdue; call right after the receive
        queue was drained, so a heartbeat that came in is never still waiting in it."""
        if not self.clock.counts_silence:
            return
        timeout_ms = self.consumer.timeout_ms
        for i, silence in self.consumer.overdue(self.clock.now()):
            on_heartbeat_silence(statuses[i], bus=self.bus, silence_s=silence, timeout_ms=timeout_ms)
