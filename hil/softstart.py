"""Soft start: from the arm's actual pose onto the trajectory, with no step in the reference.

q_r(t) = q0 + s(t)·(q_d(t) − q0), s a quintic smoothstep from 0 to 1 over T: q_r(0) = q0,
dq_r(0) = 0, ddq_r(0) = 0, and from T on q_r = q_d exactly. Pure: a function of t and q0.
"""
from __future__ import annotations

import numpy as np

from controller.base import Reference


def smoothstep(x: float) -> tuple[float, float, float]:
    """s, ds/dx, d²s/dx² of 10x³ − 15x⁴ + 6x⁵ on [0, 1] (0 and 1 outside)."""
    if x <= 0.0:
        return 0.0, 0.0, 0.0
    if x >= 1.0:
        return 1.0, 0.0, 0.0
    s = x * x * x * (10.0 + x * (-15.0 + 6.0 * x))
    ds = 30.0 * x * x * (1.0 - x) ** 2
    dds = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x)
    return s, ds, dds


def blend(ref: Reference, q0: np.ndarray, t: float, duration: float) -> Reference:
    """The soft-start reference at time t (ref itself once t >= duration)."""
    if duration <= 0.0 or t >= duration:
        return ref
    s, ds, dds = smoothstep(t / duration)
    ds /= duration
    dds /= duration * duration
    gap = ref.q - q0
    return Reference(q=q0 + s * gap, dq=s * ref.dq + ds * gap, ddq=s * ref.ddq + 2.0 * ds * ref.dq + dds * gap)
