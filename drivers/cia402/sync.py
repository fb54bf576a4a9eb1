"""The host's SYNC with the CiA 301 counter, and the SYNC start values that spread TPDO2s.

Every drive counts SYNCs from its own start, so drives enabled together send their
every-10th-SYNC TPDO2 on the same SYNC: one cycle in ten carries all of them (3 joints: 237 µs
more wire at 1 Mbit/s), and above ~1.2 kHz that cycle no longer fits its period. With the SYNC
counter (0x1019 = overflow value, SYNC DLC 1 carrying 1..overflow) each TPDO2 starts at the SYNC
whose counter equals its SYNC start value (0x1800+n:6, CiA 301), so a bus's drives can
take turns: at most ceil(n / 10) TPDO2s per SYNC.
"""
from __future__ import annotations

from drivers.cia402 import codec
from drivers.errors import ConfigurationError

#: When the host sends SYNC (Cia402Bus ``sync``). "in_cycle": begin_cycle sends it and collect
#: waits for its TPDOs. "after_commands" (pipelined, the sequential I/O schedule): SYNC goes out
#: right after the commands, so the drives' answers travel while the host sleeps and are read at
#: the next cycle's start (the state is one period old, the torque is applied one period sooner:
#: the same sample-to-actuation delay, without waiting ≥ 400 µs of wire time inside every
#: cycle). "ahead" (the overlapped schedule): SYNC opens every cycle, and the feedback read is
#: the answer to the previous cycle's SYNC, which travelled during the last period; the commands
#: are latched until the next SYNC, at one period more from sample to actuation. The host either
#: computes after the SYNC, while the wire carries the TPDOs, or takes the feedback and computes
#: before it (Cia402Bus.take_feedback): then SYNC and RPDOs go out back to back, and the RPDOs
#: fill the drives' reaction time after SYNC, which would otherwise leave the wire idle.
SYNC_MODES = ("in_cycle", "after_commands", "ahead")

#: CiA 301: 0 = SYNC without counter, else the counter runs 1..overflow (2..240)
MAX_SYNC_COUNTER = 240


def check_sync_counter(name: str, overflow: int, every: int = codec.TPDO2_TRANSMISSION) -> None:
    """0 (no counter) or a multiple of the TPDO2 period up to 240, so that a start value recurs
    in step with its TPDO (CiA 301: the overflow value should be a common multiple of the
    synchronous PDOs' transmission types)."""
    if overflow == 0:
        return
    if not (every <= overflow <= MAX_SYNC_COUNTER and overflow % every == 0):
        raise ConfigurationError(
            f"bus {name}: sync_counter must be 0 (SYNC without counter) or a multiple of {every} (the "
            f"TPDO2 period) up to {MAX_SYNC_COUNTER}, got {overflow}"
        )


def tpdo2_start_values(n_drives: int, every: int = codec.TPDO2_TRANSMISSION) -> tuple[int, ...]:
    """SYNC start value of each drive's TPDO2, spread evenly over the `every` SYNCs of its period
    (3 drives: 1, 4, 7)."""
    return tuple(1 + i * every // n_drives for i in range(n_drives))


class SyncProducer:
    """The payload of each SYNC the host sends: empty, or the counter 1, 2, ..., overflow, 1, ..."""

    def __init__(self, overflow: int = 0, *, bus: str = "can0") -> None:
        """:raises ConfigurationError: see :func:`check_sync_counter`."""
        check_sync_counter(bus, overflow)
        self.overflow = overflow
        self._payloads = tuple(codec.encode_sync(c) for c in range(1, overflow + 1)) or (codec.encode_sync(),)
        self._next = 0

    def next_payload(self) -> bytes:
        payload = self._payloads[self._next]
        self._next = (self._next + 1) % len(self._payloads)
        return payload
