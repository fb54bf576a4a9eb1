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


#: CFS bandwidth control's default period (cpu.cfs_period_us; Docker --cpus, Kubernetes CPU
#: limits and VM quotas use it): a quota used up early freezes the whole group until it ends
QUOTA_PERIOD_NS = 100_000_000
#: stalls needed before their timing is judged, and the Rayleigh test's p below which their
#: phases in the quota period count as one (random stalls: p is uniform)
QUOTA_MIN_STALLS = 5
QUOTA_MAX_P = 1e-3


def schedule_stalls(t: np.ndarray, rate_hz: float, stamp_ns: np.ndarray | None = None) -> dict[str, object]:
    """Deadlines the loop skipped after stalls, from its recorded slot times t = slot / rate.

    ``skipped``: slots no cycle ran in; ``stalls``: how many times it happened; ``longest_s``
    and ``longest_at_s``: the longest stretch between two cycles, and the loop time of the first
    cycle after it (None without a skipped slot). With the cycles' wall-clock deadlines
    (``stamp_ns``) and enough stalls, ``quota``: see :func:`quota_pattern`.
    """
    slots = np.rint(np.asarray(t, dtype=float) * rate_hz).astype(np.int64)
    steps = np.diff(slots)
    over = steps > 1
    if not over.any():
        return {"skipped": 0, "stalls": 0, "longest_s": None, "longest_at_s": None, "quota": None}
    i = int(np.argmax(steps))
    resumed = None if stamp_ns is None else np.asarray(stamp_ns, dtype=np.int64)[1:][over]
    return {"skipped": int((steps[over] - 1).sum()), "stalls": int(over.sum()),
            "longest_s": float(steps[i]) / rate_hz, "longest_at_s": float(t[i + 1]),
            "quota": None if resumed is None else quota_pattern(resumed)}


def quota_pattern(resumed_ns: np.ndarray) -> dict[str, float | bool] | None:
    """Do the stalls end at the same point of the wall clock's 100 ms period, as a CPU quota's do?

    ``resumed_ns``: the wall-clock deadline of the first cycle after each stall. Their phases in
    QUOTA_PERIOD_NS are tested for one common phase (Rayleigh: ``alignment`` R = length of the
    mean unit vector, p ≈ exp(−n R²)); ``likely`` when p < QUOTA_MAX_P. None with fewer than
    QUOTA_MIN_STALLS stalls.
    """
    n = len(resumed_ns)
    if n < QUOTA_MIN_STALLS:
        return None
    angle = 2.0 * np.pi * (np.asarray(resumed_ns, dtype=np.int64) % QUOTA_PERIOD_NS) / QUOTA_PERIOD_NS
    mean = complex(np.cos(angle).mean(), np.sin(angle).mean())
    alignment = abs(mean)
    p = float(np.exp(-n * alignment * alignment))
    phase_ms = (np.angle(mean) % (2.0 * np.pi)) / (2.0 * np.pi) * QUOTA_PERIOD_NS / 1e6
    return {"alignment": float(alignment), "phase_ms": float(phase_ms), "p": p, "likely": p < QUOTA_MAX_P}


def quota_hint(stalls: dict[str, object] | None) -> str | None:
    """One sentence for a summary when the stalls look like a CPU quota's, else None."""
    quota = (stalls or {}).get("quota")
    if not quota or not quota["likely"]:
        return None
    return (f"the stalls end at the same point of the wall clock's 100 ms period ({quota['phase_ms']:.0f} ms, "
            f"alignment {quota['alignment']:.2f}): the pattern of a CPU quota (cgroup cpu.max, docker --cpus, "
            "a Kubernetes CPU limit, a VM's share) used up before the period ends; give the HIL more CPU or "
            "make it need less (docs/performance.md, 'The machine')")
