"""Single-producer / single-consumer rings of fixed-layout numpy rows, in any byte buffer.

Why a ring of its own: the loop must hand records over without blocking, allocating buffers
or taking a lock the consumer may hold. Each ring is a counter block plus ``capacity`` rows in
one buffer (a bytearray for a thread consumer, a multiprocessing.shared_memory block for a
process consumer: the same code either way).

Contract:
- exactly one producer calls ``push``/``push_many`` and owns ``head`` and the overflow
  counters; exactly one consumer calls ``available``/``segments``/``advance`` and owns
  ``tail``. Counters only grow (uint64, never wrap in practice).
- the producer writes the row bytes first and publishes them by storing ``head`` after; the
  consumer reads rows only below the ``head`` it loaded, and frees them by storing ``tail``.
  Aligned 8-byte stores are atomic and stores are not reordered with stores on x86-64 (TSO),
  which is what makes the cross-process case safe there. A weakly ordered CPU (ARM) would need
  a fence between the copy and the head store that Python cannot express: there, use the thread
  consumer (the GIL orders everything).
- when full, ``push`` refuses (returns False) and counts the loss; it never overwrites
  unread rows and never waits.
"""
from __future__ import annotations

import numpy as np

_HEAD, _TAIL, _LOST_ROWS, _LOST_CALLS = 0, 1, 2, 3
COUNTER_BYTES = 64  # one cache line: head, tail, lost rows, lost calls, 4 spare


class SpscRing:
    """A ring of ``capacity`` rows of ``dtype`` over ``buffer`` (or a private bytearray)."""

    def __init__(self, dtype: np.dtype, capacity: int, buffer: memoryview | bytearray | None = None,
                 *, offset: int = 0, initialize: bool = True) -> None:
        if capacity < 1:
            raise ValueError(f"ring capacity must be >= 1, got {capacity}")
        self.dtype = np.dtype(dtype)
        self.capacity = int(capacity)
        if buffer is None:
            buffer = bytearray(self.nbytes(self.dtype, self.capacity))
            offset = 0
        self._counters = np.ndarray((COUNTER_BYTES // 8,), dtype="<u8", buffer=buffer, offset=offset)
        self.rows = np.ndarray((self.capacity,), dtype=self.dtype, buffer=buffer, offset=offset + COUNTER_BYTES)
        if initialize:
            self._counters[:] = 0
        self._head = int(self._counters[_HEAD])  # producer's own copy of head
        self._tail_seen = int(self._counters[_TAIL])  # producer's last view of tail

    @staticmethod
    def nbytes(dtype: np.dtype, capacity: int) -> int:
        return COUNTER_BYTES + np.dtype(dtype).itemsize * int(capacity)

    # ---------------------------------------------------------------- producer side
    def _free(self, needed: int) -> bool:
        if self._head - self._tail_seen + needed <= self.capacity:
            return True
        self._tail_seen = int(self._counters[_TAIL])  # reload only when the cached view says full
        return self._head - self._tail_seen + needed <= self.capacity

    def _lose(self, rows: int) -> bool:
        self._counters[_LOST_ROWS] += rows
        self._counters[_LOST_CALLS] += 1
        return False

    def push(self, row: np.void | np.ndarray) -> bool:
        """Copy one row in; False (and counted) if the ring is full."""
        if not self._free(1):
            return self._lose(1)
        self.rows[self._head % self.capacity] = row
        self._head += 1
        self._counters[_HEAD] = self._head
        return True

    def push_many(self, rows: np.ndarray, count: int) -> bool:
        """Copy rows[:count] in, all or nothing (keeps a cycle's frames together)."""
        if count <= 0:
            return True
        if not self._free(count):
            return self._lose(count)
        start = self._head % self.capacity
        first = min(count, self.capacity - start)
        self.rows[start:start + first] = rows[:first]
        if first < count:
            self.rows[:count - first] = rows[first:count]
        self._head += count
        self._counters[_HEAD] = self._head
        return True

    # ---------------------------------------------------------------- consumer side
    def available(self) -> int:
        return int(self._counters[_HEAD]) - int(self._counters[_TAIL])

    def segments(self, limit: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Views of the unread rows (oldest first) as at most two contiguous pieces; the
        rows stay owned by the consumer until ``advance``."""
        tail = int(self._counters[_TAIL])
        n = int(self._counters[_HEAD]) - tail
        if limit is not None:
            n = min(n, limit)
        start = tail % self.capacity
        first = min(n, self.capacity - start)
        return self.rows[start:start + first], self.rows[:n - first]

    def advance(self, n: int) -> None:
        """Free the n oldest unread rows."""
        self._counters[_TAIL] = int(self._counters[_TAIL]) + n

    # ---------------------------------------------------------------- either side
    @property
    def pushed(self) -> int:
        return int(self._counters[_HEAD])

    @property
    def popped(self) -> int:
        return int(self._counters[_TAIL])

    @property
    def lost_rows(self) -> int:
        return int(self._counters[_LOST_ROWS])

    @property
    def lost_calls(self) -> int:
        return int(self._counters[_LOST_CALLS])
