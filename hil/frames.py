"""The loop's record of every CAN frame: a preallocated per-cycle buffer the drivers write into.

Each frame the host sends or receives is copied into a fixed-layout row (hil.record.FRAME_DTYPE)
and the rows are handed to the recording side in one batch per cycle, so recording costs the
loop one copy per frame and no allocation.

The copy is one ``struct.pack_into`` straight into the rows' buffer (the format is derived from
FRAME_DTYPE and checked against its offsets at import), and a frame's wire time is looked up per
frame kind (bus, flags, dlc, length) instead of recomputed: ~1 µs per frame instead of ~4 µs.
"""
from __future__ import annotations

import struct
import time
from typing import Any, Callable

import numpy as np

from hil.record import (FRAME_DTYPE, FRAME_FLAG_BRS, FRAME_FLAG_ERROR, FRAME_FLAG_EXTENDED,
                        FRAME_FLAG_FD, FRAME_FLAG_REMOTE, MAX_FRAME_DATA)

#: Frames one cycle can carry before the collector counts the rest as overflow
#: (3 joints CiA 402 = 1 SYNC + 3 RPDO + 3 TPDO1 + 0.3 TPDO2; a babbling node adds more).
MAX_FRAMES_PER_CYCLE = 256
EPOCH_2001_S = 978_307_200.0


def _row_struct() -> struct.Struct:
    """FRAME_DTYPE as a struct (stamp_ns, cycle, bus, tx, flags, dlc, can_id, data); the payload
    is written zero-padded to MAX_FRAME_DATA bytes, so no byte of a previous frame survives."""
    codes = {"stamp_ns": "q", "cycle": "Q", "bus": "B", "tx": "B", "flags": "B", "dlc": "B",
             "can_id": "I", "data": f"{MAX_FRAME_DATA}s"}
    names = list(FRAME_DTYPE.names or ())
    if names != list(codes):
        raise AssertionError(f"FRAME_DTYPE fields {names} changed: update hil.frames._row_struct")
    st = struct.Struct("<" + "".join(codes.values()))
    offset = 0
    for name in names:
        dt, off = FRAME_DTYPE.fields[name][:2]
        if off != offset or (name != "data" and struct.calcsize("<" + codes[name]) != dt.itemsize):
            raise AssertionError(f"FRAME_DTYPE.{name} is not where hil.frames packs it")
        offset += dt.itemsize
    if st.size != FRAME_DTYPE.itemsize:
        raise AssertionError("FRAME_DTYPE has padding hil.frames does not pack")
    return st


_ROW = _row_struct()
_ROW_SIZE = _ROW.size


class FrameCollector:
    """FrameSink for the drives: copies each frame into a preallocated per-cycle buffer."""

    __slots__ = ("bus_index", "shared", "_add")

    def __init__(self, bus_index: int, shared: "FrameBuffer") -> None:
        self.bus_index = bus_index
        self.shared = shared
        self._add = shared.add

    def __call__(self, msg: Any, tx: bool) -> None:
        self._add(self.bus_index, msg, tx)


class FrameBuffer:
    def __init__(self, capacity: int = MAX_FRAMES_PER_CYCLE) -> None:
        self.rows = np.zeros(capacity, dtype=FRAME_DTYPE)
        self._capacity = capacity
        self.count = 0
        self.overflow = 0
        self.cycle = 0
        self.tx_total = 0
        self.rx_total = 0
        self._busy = [0.0] * 256  # seconds of wire time per bus index (a list: += is 5x cheaper)
        self._wire_time: Callable[[Any, int], float] | None = None
        self._wire_cache: dict[int, float] = {}
        self.sink: Any = None  # when set, a full buffer is handed over instead of overflowing

    @property
    def busy_by_bus(self) -> np.ndarray:
        """Seconds of wire time per bus index (a snapshot: 256 entries)."""
        return np.array(self._busy)

    def flush(self) -> None:
        """Hand the buffered frames to the sink (start-up traffic, or a cycle with many frames)."""
        if self.count and self.sink is not None:
            if not self.sink.submit_frames(self.rows, self.count):
                self.overflow += self.count
            self.count = 0

    def use_wire_time(self, wire_time: Callable[[Any, int], float]) -> None:
        """Account each frame's time on its wire (bus load): wire_time(msg, bus_index) -> s.

        wire_time must depend only on the bus and the frame's kind (extended, FD, BRS, error,
        remote, dlc, data length), as a frame's length on the wire does: it is called once per
        kind and its answer reused.
        """
        self._wire_time = wire_time
        self._wire_cache = {}

    def add(self, bus_index: int, msg: Any, tx: bool) -> None:
        if tx:
            self.tx_total += 1
        else:
            self.rx_total += 1
        data = msg.data
        n = len(data)
        flags = ((FRAME_FLAG_EXTENDED if msg.is_extended_id else 0)
                 | (FRAME_FLAG_FD if msg.is_fd else 0)
                 | (FRAME_FLAG_BRS if msg.bitrate_switch else 0)
                 | (FRAME_FLAG_ERROR if msg.is_error_frame else 0)
                 | (FRAME_FLAG_REMOTE if msg.is_remote_frame else 0))
        if self._wire_time is not None:
            key = (((msg.dlc << 8 | n) << 8 | bus_index) << 8) | flags
            dur = self._wire_cache.get(key)
            if dur is None:
                dur = self._wire_cache[key] = self._wire_time(msg, bus_index)
            self._busy[bus_index] += dur
        count = self.count
        if count >= self._capacity:
            if self.sink is None:
                self.overflow += 1
                return
            self.flush()
            count = self.count
        stamp = msg.timestamp
        # an epoch timestamp from the driver (SocketCAN's kernel stamp, the hub's realtime
        # stamp) is the best; anything else (none, a virtual bus clock) gets the local time
        _ROW.pack_into(self.rows, count * _ROW_SIZE,
                       int(stamp * 1e9) if stamp > EPOCH_2001_S else time.time_ns(),
                       self.cycle, bus_index, 1 if tx else 0, flags, n, msg.arbitration_id, data)
        self.count = count + 1

    def reset(self, cycle: int) -> None:
        self.count = 0
        self.cycle = cycle

    def after_last_cycle(self) -> None:
        """Tag what follows the last cycle (the stop sequence) with the seq after it: no recorded
        cycle then carries frames that are not its own (one that held its commands back while
        behind schedule has none, and the replay must not take the stop's for them)."""
        self.flush()
        self.cycle += 1
