"""The hub's learnt spin (virtual_bus.spin): it follows a high quantile of what the sleeps overshoot."""
from __future__ import annotations

import random

import pytest

from virtual_bus.spin import FLOOR_S, MARGIN_S, QUANTILE, SpinEstimate


def test_the_spin_settles_at_the_quantile_of_the_overshoot_plus_the_margin() -> None:
    rng = random.Random(7)
    est = SpinEstimate(50e-6)
    assert est.spin_s == 50e-6  # as precise as the fixed spin until it has learnt
    samples = [rng.uniform(5e-6, 15e-6) for _ in range(20_000)]  # an idle machine's wake-ups
    for x in samples:
        est.observe(x)
    expected = 5e-6 + QUANTILE * 10e-6
    assert est.overshoot_quantile_s == pytest.approx(expected, abs=1.5e-6)
    assert est.spin_s == pytest.approx(est.overshoot_quantile_s + MARGIN_S)


def test_the_spin_rises_when_the_wake_ups_get_later_and_stays_within_its_bounds() -> None:
    est = SpinEstimate(50e-6)
    for _ in range(5_000):
        est.observe(1e-6)
    assert est.spin_s == pytest.approx(max(FLOOR_S, 1e-6 + MARGIN_S), abs=1.5e-6)
    for _ in range(200):  # a loaded machine: every wake 40 µs late
        est.observe(40e-6)
    assert est.spin_s > 40e-6
    for _ in range(1_000):  # far later than the ceiling: the spin stops there
        est.observe(500e-6)
    assert est.spin_s == 50e-6
    for _ in range(50_000):
        est.observe(0.0)
    assert est.spin_s == pytest.approx(max(FLOOR_S, MARGIN_S))  # the margin above a zero overshoot


def test_no_spin_stays_no_spin_and_bad_arguments_are_named() -> None:
    est = SpinEstimate(0.0)
    est.observe(30e-6)
    assert est.spin_s == 0.0
    with pytest.raises(ValueError, match="ceiling_s"):
        SpinEstimate(-1e-6)
    with pytest.raises(ValueError, match="quantile"):
        SpinEstimate(50e-6, quantile=1.0)
