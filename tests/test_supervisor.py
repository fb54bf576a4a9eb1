"""The supervisor's per-cycle checks: the float fast paths decide exactly as the numpy checks.

The reference below is the supervisor's rule written out with numpy, in its order of
precedence (NaN, position, velocity; torque: NaN stops, else clip); hypothesis throws states
and torques at both, NaN, infinities and values exactly on the limits included.
"""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from hil.supervisor import FLAG_STOPPING, FLAG_TORQUE_LIMITED, JointLimits, StopReason, Supervisor

LIMITS = JointLimits(torque=np.array([40.0, 20.0, 5.0]), velocity=np.array([10.0, 8.0, 12.0]),
                     position_min=np.array([-3.0, -2.5, -1.0]), position_max=np.array([3.0, 2.5, 1.5]))
NAMES = ("joint1", "joint2", "joint3")

EDGES = [0.0, -3.0, 3.0, -2.5, 2.5, -1.0, 1.5, 10.0, -10.0, 8.0, -8.0, 12.0, 40.0, -40.0, 20.0, 5.0, -5.0,
         float("nan"), float("inf"), -float("inf")]
values = st.one_of(st.sampled_from(EDGES), st.floats(-50.0, 50.0), st.floats(allow_nan=True, allow_infinity=True))
triples = st.lists(values, min_size=3, max_size=3).map(lambda v: np.array(v, dtype=float))


def expected_state(q: np.ndarray, dq: np.ndarray) -> StopReason:
    if not (np.isfinite(q).all() and np.isfinite(dq).all()):
        return StopReason.NON_FINITE
    if ((q < LIMITS.position_min) | (q > LIMITS.position_max)).any():
        return StopReason.POSITION_LIMIT
    if (np.abs(dq) > LIMITS.velocity).any():
        return StopReason.VELOCITY_LIMIT
    return StopReason.NONE


@settings(max_examples=400, deadline=None)
@given(q=triples, dq=triples)
def test_state_checks_agree_with_the_numpy_rule(q: np.ndarray, dq: np.ndarray) -> None:
    sup = Supervisor(LIMITS, missing_frame_limit=20, joint_names=NAMES)
    assert sup.check_feedback(q, dq, 0) is expected_state(q, dq)
    assert sup.reason is expected_state(q, dq)


@settings(max_examples=400, deadline=None)
@given(tau=triples)
def test_torque_limit_agrees_with_clip(tau: np.ndarray) -> None:
    sup = Supervisor(LIMITS, missing_frame_limit=20, joint_names=NAMES)
    out = np.full(3, 123.0)
    flags = sup.limit_torque(tau, out)
    if not np.isfinite(tau).all():
        assert flags == FLAG_STOPPING and np.array_equal(out, np.zeros(3))
        assert sup.reason is StopReason.NON_FINITE
        return
    clipped = np.clip(tau, -LIMITS.torque, LIMITS.torque)
    assert np.array_equal(out, clipped)
    assert flags == (FLAG_TORQUE_LIMITED if (clipped != tau).any() else 0)
    assert sup.torque_limited_cycles == (1 if flags else 0)


def test_lost_feedback_wins_after_the_streak() -> None:
    sup = Supervisor(LIMITS, missing_frame_limit=3, joint_names=NAMES)
    q, dq = np.zeros(3), np.zeros(3)
    assert [sup.check_feedback(q, dq, 1) for _ in range(3)] == [StopReason.NONE, StopReason.NONE, StopReason.FEEDBACK_LOST]
    assert sup.detail == "no feedback from 1 joint(s) for 3 consecutive cycles"
    named = Supervisor(LIMITS, missing_frame_limit=1, joint_names=NAMES)
    assert named.check_feedback(q, dq, 1, lambda: ["joint2 (node 2) on can0"]) is StopReason.FEEDBACK_LOST
    assert named.detail == "no feedback from joint2 (node 2) on can0 for 1 consecutive cycles"


def test_stale_hold_holds_then_decays_toward_gravity() -> None:
    from hil.supervisor import StaleHold

    g = np.array([1.0, -2.0, 0.5])
    seen: list[np.ndarray] = []

    def gravity(q: np.ndarray) -> np.ndarray:
        seen.append(q.copy())
        return g

    hold = StaleHold(3, gravity, hold_cycles=2, decay_cycles=4.0)
    assert np.array_equal(hold.torque(np.zeros(3)), np.zeros(3))  # nothing stepped yet: zero, never g(0)
    assert not seen
    last = np.array([5.0, 5.0, -5.0])
    hold.stepped(last)
    q = np.array([0.1, 0.2, 0.3])
    out = [hold.torque(q) for _ in range(12)]
    assert all(np.array_equal(t, last) for t in out[:2])  # a lost frame or two: the last command
    dist = [float(np.max(np.abs(t - g))) for t in out[1:]]
    assert all(b < a for a, b in zip(dist, dist[1:]))  # then strictly toward g(q)
    assert np.allclose(out[2], g + np.exp(-1 / 4.0) * (last - g))
    assert len(seen) == 1 and np.array_equal(seen[0], q)  # g once per stale stretch
    hold.stepped(np.zeros(3))  # fresh feedback: the next stretch starts from the new command
    assert np.array_equal(hold.torque(q), np.zeros(3))


def test_the_controller_is_not_stepped_on_feedback_from_before_a_stall() -> None:
    """A cycle's feedback answers the previous cycle's frames: after more than MAX_STEP_PERIODS
    lost slots it shows the arm before the stall, so that cycle is held; the next one steps on a
    dt bounded at MAX_STEP_PERIODS periods, and a recording without the rule (prev_k = -1)
    keeps the old decision."""
    from hil.supervisor import MAX_STEP_PERIODS, controller_step

    dt = 1e-3
    assert controller_step(0, 10, 9, dt, 9) == dt
    assert controller_step(0, 11, 9, dt, 9) == 2 * dt  # one deadline missed: still fresh enough
    assert controller_step(0, 9 + MAX_STEP_PERIODS + 1, 9, dt, 9) is None
    assert controller_step(0, 70, 9, dt, 9) is None
    assert controller_step(0, 71, 9, dt, 70) == MAX_STEP_PERIODS * dt  # the cycle after it steps
    assert controller_step(0, 70, 9, dt) == MAX_STEP_PERIODS * dt  # no previous slot given: as before
    assert controller_step(2, 10, 9, dt, 9) is None  # missing feedback is held either way
