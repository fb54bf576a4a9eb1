"""The loop's record of every CAN frame: a preallocated per-cycle buffer the drivers write into.

Each frame the host sends or receives is copied into a fixed-layout row (hil.record.FRAME_DTYPE)
and the rows are handed to the recording side in one batch per cycle, so recording costs the
loop one copy per frame and no allocation.
"""
from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from hil.candump import message_flags
from hil.record import FRAME_DTYPE

#: Frames one cycle can carry before the collector counts the rest as overflow
#: (3 joints CiA 402 = 1 SYNC + 3 RPDO + 3 TPDO1 + 0.3 TPDO2; a babbling node adds more).
MAX_FRAMES_PER_CYCLE = 256
EPOCH_2001_S = 978_307_200.0


class FrameCollector:
    """FrameSink for the drives: copies each frame into a preallocated per-cycle buffer."""

    def __init__(self, bus_index: int, shared: "FrameBuffer") -> None:
        self.bus_index = bus_index
        self.shared = shared

    def __call__(self, msg: Any, tx: bool) -> None:
        self.shared.add(self.bus_index, msg, tx)


class FrameBuffer:
    def __init__(self, capacity: int = MAX_FRAMES_PER_CYCLE) -> None:
        self.rows = np.zeros(capacity, dtype=FRAME_DTYPE)
        self.count = 0
        self.overflow = 0
        self.cycle = 0
        self.tx_total = 0
        self.rx_total = 0
        self.busy_by_bus = np.zeros(256)  # seconds of wire time per bus index
        self._wire_time: Callable[[Any, int], float] | None = None
        self.sink: Any = None  # when set, a full buffer is handed over instead of overflowing

    def flush(self) -> None:
        """Hand the buffered frames to the sink (start-up traffic, or a cycle with many frames)."""
        if self.count and self.sink is not None:
            if not self.sink.submit_frames(self.rows, self.count):
                self.overflow += self.count
            self.count = 0

    def use_wire_time(self, wire_time: Callable[[Any, int], float]) -> None:
        """Account each frame's time on its wire (bus load): wire_time(msg, bus_index) -> s."""
        self._wire_time = wire_time

    def add(self, bus_index: int, msg: Any, tx: bool) -> None:
        if tx:
            self.tx_total += 1
        else:
            self.rx_total += 1
        if self._wire_time is not None:
            self.busy_by_bus[bus_index] += self._wire_time(msg, bus_index)
        if self.count >= self.rows.size:
            if self.sink is None:
                self.overflow += 1
                return
            self.flush()
        row = self.rows[self.count]
        stamp = msg.timestamp
        # an epoch timestamp from the driver (SocketCAN's kernel stamp, the hub's realtime
        # stamp) is the best; anything else (none, a virtual bus clock) gets the local time
        row["stamp_ns"] = int(stamp * 1e9) if stamp > EPOCH_2001_S else time.time_ns()
        row["cycle"] = self.cycle
        row["bus"] = bus_index
        row["tx"] = tx
        row["flags"] = message_flags(msg)
        data = msg.data
        n = len(data)
        row["dlc"] = n
        row["can_id"] = msg.arbitration_id
        if n:
            row["data"][:n] = np.frombuffer(bytes(data), dtype=np.uint8)
        self.count += 1

    def reset(self, cycle: int) -> None:
        self.count = 0
        self.cycle = cycle
