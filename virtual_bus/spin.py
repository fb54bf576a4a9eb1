"""How long to spin before a timed wake-up: what the sleeps here actually overshoot, not a guess.

A hybrid wait sleeps until ``spin`` before its target, then spins on the clock. A fixed spin
sized for the worst wake-up burns that much CPU at every wait: the hub waits once per frame
(six to nine thousand times a second on a busy 1 Mbit/s bus), and on two cores that CPU is
what the plant and the loop run on. Under SCHED_FIFO on an idle CPU here a select() wakes
7-10 µs late at p50-p90 and 20-40 µs at p99-p99.9; in the 1 kHz MIT demo, whose plant shares
the hub's priority and its CPUs, the wakes are bimodal: p50 12 µs, but p80 50 µs and p99
110 µs, when the CPU is the plant's. A fixed 50 µs spin (before the tenth session) cost
25-30 % of a CPU there and covered only the wakes that were quick anyway plus a quarter more.

So the spin follows a running estimate of the median of the observed overshoot (the
stochastic-approximation quantile tracker: up by ``step`` when a wake is later than the
estimate, down by ``step·(1-q)/q`` otherwise, which settles where a share q of the wakes are
earlier), plus a margin, between a floor and the configured ceiling: 13 µs in that demo,
the hub's CPU 37 % instead of 48-51 %, with the same misses. A wake later than the spin
hands its frame out late by the difference (a few µs for most of them); its timestamp, and
the wire's order, stay exact (virtual_bus.hub).
"""
from __future__ import annotations

__all__ = ["SpinEstimate"]

#: share of the wakes the spin covers (module doc: the median, plus MARGIN_S)
QUANTILE = 0.5
#: how far one observation moves the estimate up (s); down moves are step·(1-q)/q
STEP_S = 1e-6
#: added to the estimate
MARGIN_S = 3e-6
#: never spin less than this
FLOOR_S = 2e-6


class SpinEstimate:
    """The spin for the next wait (``spin_s``), learnt from each timed sleep's overshoot.

    Starts at the ceiling (the configured spin), so the first wakes are as precise as a fixed
    spin's; ``observe(overshoot)`` after each sleep that ran out its timeout.
    """

    __slots__ = ("ceiling_s", "spin_s", "_quantile_s", "_down")

    def __init__(self, ceiling_s: float, *, quantile: float = QUANTILE) -> None:
        if not ceiling_s >= 0 or not 0.0 < quantile < 1.0:
            raise ValueError(f"SpinEstimate: ceiling_s {ceiling_s} must be >= 0, quantile {quantile} in (0, 1)")
        self.ceiling_s = ceiling_s
        self._quantile_s = max(0.0, ceiling_s - MARGIN_S)
        self._down = STEP_S * (1.0 - quantile) / quantile
        self.spin_s = ceiling_s

    def observe(self, overshoot_s: float) -> None:
        """A sleep that was to end `spin_s` before its target ended `overshoot_s` after that."""
        q = self._quantile_s
        q = q + STEP_S if overshoot_s > q else max(0.0, q - self._down)
        self._quantile_s = q
        self.spin_s = min(self.ceiling_s, max(FLOOR_S, q + MARGIN_S))

    @property
    def overshoot_quantile_s(self) -> float:
        """The running estimate of the overshoot's QUANTILE (s)."""
        return self._quantile_s
