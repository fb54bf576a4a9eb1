"""Streaming loop statistics without per-cycle allocation: a fixed-bin lateness histogram."""
from __future__ import annotations

import numpy as np


class LatencyHistogram:
    """1 µs bins up to `max_us`, one overflow bin; percentiles without keeping every sample."""

    def __init__(self, max_us: int = 20_000) -> None:
        self.counts = np.zeros(max_us + 2, dtype=np.int64)
        self.max_ns = 0
        self.total = 0

    def add(self, value_ns: int) -> None:
        us = value_ns // 1000
        if us < 0:
            us = 0
        elif us >= self.counts.size - 1:
            us = self.counts.size - 1
        self.counts[us] += 1
        self.total += 1
        if value_ns > self.max_ns:
            self.max_ns = value_ns

    def percentile_us(self, q: float) -> float:
        if self.total == 0:
            return 0.0
        target = q / 100.0 * self.total
        index = int(np.searchsorted(np.cumsum(self.counts), target, side="left"))
        return float(min(index, self.counts.size - 1))

    def summary(self) -> dict[str, float]:
        return {
            "p50": self.percentile_us(50),
            "p99": self.percentile_us(99),
            "p999": self.percentile_us(99.9),
            "max": self.max_ns / 1000.0,
        }


def schedule_stalls(t: np.ndarray, rate_hz: float) -> dict[str, float | int | None]:
    """Deadlines the loop skipped after stalls, from its recorded slot times t = slot / rate.

    ``skipped``: slots no cycle ran in; ``stalls``: how many times it happened; ``longest_s``
    and ``longest_at_s``: the longest stretch between two cycles, and the loop time of the first
    cycle after it (None without a skipped slot).
    """
    slots = np.rint(np.asarray(t, dtype=float) * rate_hz).astype(np.int64)
    steps = np.diff(slots)
    over = steps > 1
    if not over.any():
        return {"skipped": 0, "stalls": 0, "longest_s": None, "longest_at_s": None}
    i = int(np.argmax(steps))
    return {"skipped": int((steps[over] - 1).sum()), "stalls": int(over.sum()),
            "longest_s": float(steps[i]) / rate_hz, "longest_at_s": float(t[i + 1])}
