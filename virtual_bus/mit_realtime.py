"""Realtime MIT in the plant emulator: answer a command first, from the arm predicted to its arrival.

MIT motors have no SYNC: each applies a command when it arrives and answers at once with the
arm's state at that instant; the commands of one cycle arrive a frame time apart. In realtime
the arm is integrated to each frame's arrival on the torques that held until it, exactly as
if it were integrated first, but not on the way from a frame to its answer: the answer reports
the arm predicted to the arrival (accelerations from the dynamics at both ends of the span,
taken to vary linearly: within a quarter of the replies' velocity resolution of the exact
state, tests/test_mit_realtime.py), and the exact integration of the round's spans follows
once the round is complete, while the controller computes. While no frame comes the arm is
kept within MIT_CATCH_UP_S of the wall clock; a frame that finds it further behind than
MIT_PREDICT_MAX_S, a special frame (it may enable or disable a drive), or a drive fault or
disturbance step due in the span is answered after integrating. (Integrating first put
~0.1-0.3 ms of plant work per frame, on a loaded host, between each command and its answer,
and the round's three in a row: the last reply of a 1 kHz cycle came close to the cycle's end,
often after it.)

This module is the logic of that path (the prediction, and what makes a frame wait for the
exact integration); virtual_bus/emulator_mit.py sequences it with the drives and the plant.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Sequence

import can
import numpy as np

from drivers.errors import ProtocolDecodeError
from drivers.mit.codec import classify

if TYPE_CHECKING:
    from virtual_bus.arm import ArmPlant
    from virtual_bus.emulator_types import DriveFaultEvent

#: Realtime MIT: a frame that finds the arm integrated to within this of its arrival is answered
#: from the arm predicted to that instant, before the integration catches up (module doc).
#: A round's three spans since the last catch-up take up to ~0.5 ms.
MIT_PREDICT_MAX_S = 0.8e-3
#: Realtime MIT: while no frame comes, the arm is integrated to the wall clock this long after
#: the last frame and then as often, so that a frame's span is short (the prediction's error
#: grows as its cube: over 0.4 ms it stays under a quarter of the velocity resolution).
MIT_CATCH_UP_S = 0.4e-3


def predicted(plant: ArmPlant, braked: np.ndarray, t: float, q: np.ndarray, dq: np.ndarray, span: float,
              tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The arm `span` after state (t, q, dq) on `tau` (`braked` joints stay where they are
    held): the accelerations at both ends (the far one at the Taylor-predicted state), taken
    to vary linearly over the span; velocity error O(span³) (ArmPlant.predicted: compiled
    where the plant's holds are, two ABA calls and no NumPy in between)."""
    q_next, dq_next = plant.predicted(t, q, dq, span, tau)
    if braked.any():
        q_next[braked] = q[braked]
        dq_next[braked] = 0.0
    return q_next, dq_next


def event_within(plant: ArmPlant, faults: Sequence[DriveFaultEvent], span: float) -> bool:
    """A drive fault (`faults`: the pending ones, soonest first) or a disturbance step due in
    the next `span` of plant time? Then the frame waits for the exact integration."""
    t1 = plant.t + span
    if faults and faults[0].at_s <= t1:
        return True
    step = getattr(plant.disturbance, "step_time_s", None)
    return step is not None and plant.t < step <= t1


def next_event_t(plant: ArmPlant, faults: Sequence[DriveFaultEvent]) -> float:
    """Plant time of the next drive fault (`faults`: pending, soonest first) or disturbance step
    after plant.t (inf: none): a frame at or after it waits for the exact integration, as
    event_within says for one span."""
    t = faults[0].at_s if faults else math.inf
    step = getattr(plant.disturbance, "step_time_s", None)
    if step is not None and step > plant.t:
        t = min(t, step)
    return t


def is_special(msg: can.Message) -> bool:
    """An MIT special frame (enter/exit motor mode, set zero, clear error), or anything but a
    plain command (drivers.mit.codec.classify, as the motor decides): it may enable or disable a
    drive, so the arm is made exact first."""
    try:
        return classify(msg.data, can_id=msg.arbitration_id) is not None
    except ProtocolDecodeError:
        return True
