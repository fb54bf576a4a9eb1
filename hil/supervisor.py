"""Safety checks between the controller and the drives: limits, NaN guard, lost feedback.

Pure logic: it is told the measured state and the requested torque and answers with the
torque to send and, if the robot must stop, why. The runtime carries out the stop.
"""
from __future__ import annotations

import enum
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

FLAG_SOFT_START = 0x01
FLAG_TORQUE_LIMITED = 0x02
FLAG_STOPPING = 0x04
FLAG_HELD = 0x08  # feedback missing: the last command was held, the controller not stepped

#: at most this many periods of integration in one controller step after a stall: a step on a
#: long dt kicks integrators (ISMC's I, ismc_plus's z) by the whole gap at once
MAX_STEP_PERIODS = 2


def behind_schedule(last_overran: bool, before_overran: bool) -> bool:
    """Whether the next deadline finds the loop behind: its last two cycles overran, so the
    wire's backlog is not draining by itself; the MIT buses then hold back commands to motors
    that still owe their last answer (drivers.mit.accounting), a CiA 402 bus that cycle's
    RPDOs (Cia402Bus.send_torques). The loop and replay both decide with this function."""
    return last_overran and before_overran


def controller_step(missing: int, k: int, last_step_k: int, period_s: float, prev_k: int = -1) -> float | None:
    """The dt for the controller at slot k, or None to hold the last command instead.

    Missing feedback means stale q/dq: stepping on them integrates an error that is not there
    (and, at the first cycle, zeros). So does feedback read right after a stall: what a cycle
    reads answers the frames of the cycle before it (slot `prev_k`; the previous SYNC, or the
    previous commands), so after more than MAX_STEP_PERIODS lost slots it is the arm as it was
    before the stall, set against the reference of now. The loop and replay both decide with
    this function.
    """
    if missing or (prev_k >= 0 and k - prev_k > MAX_STEP_PERIODS):
        return None
    if last_step_k < 0:
        return period_s
    return min(k - last_step_k, MAX_STEP_PERIODS) * period_s


class StaleHold:
    """The command while feedback is stale and the controller is not stepped.

    Holding the last command is right for a lost frame or two. Held longer, whatever in it is
    not gravity (the feedback terms of a moving arm) keeps accelerating the joint, and a light
    joint swings out within a few cycles (measured: a 6-DOF wrist at 2.4 rad/s after 15 held
    cycles). So after ``hold_cycles`` the command decays, with a time constant of
    ``decay_cycles``, toward the model's gravity torque g(q) at the last measured position,
    which holds a still arm; the supervisor stops the robot after missing_frame_limit cycles.
    Before the first step there is nothing to hold: zero. The loop and replay both use it.
    """

    def __init__(self, n_joints: int, gravity: Callable[[np.ndarray], np.ndarray] | None, *,
                 hold_cycles: int, decay_cycles: float) -> None:
        self._gravity = gravity
        self.hold_cycles = hold_cycles
        self.decay_cycles = decay_cycles
        self._last = np.zeros(n_joints)
        self._stepped = False
        self._stale = 0
        self._g: np.ndarray | None = None

    def stepped(self, tau: np.ndarray) -> None:
        """The controller stepped on fresh feedback and commanded ``tau``."""
        self._last = tau
        self._stepped = True
        self._stale = 0
        self._g = None

    def torque(self, q: np.ndarray) -> np.ndarray:
        """The command for one more cycle of stale feedback (q: the last measured position)."""
        self._stale += 1
        if self._stale <= self.hold_cycles or not self._stepped or self._gravity is None:
            return self._last
        if self._g is None:  # once per stale stretch: the position it started from
            self._g = np.asarray(self._gravity(q), dtype=float)
        weight = math.exp(-(self._stale - self.hold_cycles) / self.decay_cycles)
        return self._g + weight * (self._last - self._g)


class StopReason(enum.IntEnum):
    """Why the supervisor stopped the robot; the value is the process exit code."""

    NONE = 0
    NON_FINITE = 10
    POSITION_LIMIT = 11
    VELOCITY_LIMIT = 12
    FEEDBACK_LOST = 13
    DRIVE_FAULT = 14
    BUS_ERROR = 15


@dataclass(frozen=True)
class JointLimits:
    torque: np.ndarray
    velocity: np.ndarray
    position_min: np.ndarray
    position_max: np.ndarray


class Supervisor:
    """Checks every cycle; the common case (all within limits) is a few float comparisons.

    The fast paths compare plain floats (a NaN fails every comparison, so it falls through to
    the exact numpy checks, which name the reason in their order of precedence).
    """

    def __init__(self, limits: JointLimits, *, missing_frame_limit: int, joint_names: tuple[str, ...]) -> None:
        self.limits = limits
        self.missing_frame_limit = missing_frame_limit
        self.joint_names = joint_names
        self._missing_streak = 0
        self.reason = StopReason.NONE
        self.detail = ""
        self.torque_limited_cycles = 0
        self._bounds = tuple(zip(limits.position_min.tolist(), limits.position_max.tolist(),
                                 limits.velocity.tolist()))
        self._torque = tuple(limits.torque.tolist())

    def _stop(self, reason: StopReason, detail: str) -> StopReason:
        if self.reason is StopReason.NONE:
            self.reason, self.detail = reason, detail
        return self.reason

    def check_feedback(self, q: np.ndarray, dq: np.ndarray, missing: int,
                       who: Callable[[], Sequence[str]] | None = None) -> StopReason:
        """Called every cycle after the feedback arrived (or did not); `who` names the silent
        joints, asked only when they stop the robot."""
        self._missing_streak = self._missing_streak + 1 if missing else 0
        if self._missing_streak >= self.missing_frame_limit:
            names = list(who()) if who is not None else []
            return self._stop(StopReason.FEEDBACK_LOST,
                              f"no feedback from {', '.join(names) if names else f'{missing} joint(s)'} "
                              f"for {self._missing_streak} consecutive cycles")
        for (lo, hi, vmax), x, v in zip(self._bounds, q.tolist(), dq.tolist()):
            if not (lo <= x <= hi and -vmax <= v <= vmax):
                return self._check_state(q, dq)
        return StopReason.NONE

    def _check_state(self, q: np.ndarray, dq: np.ndarray) -> StopReason:
        """Which limit a state breaks, in order of precedence (NONE if none after all)."""
        if not (np.isfinite(q).all() and np.isfinite(dq).all()):
            return self._stop(StopReason.NON_FINITE, "non-finite joint feedback")
        lo, hi = self.limits.position_min, self.limits.position_max
        out = (q < lo) | (q > hi)
        if out.any():
            i = int(np.argmax(out))
            return self._stop(StopReason.POSITION_LIMIT,
                              f"{self.joint_names[i]} at {q[i]:.3f} rad outside [{lo[i]}, {hi[i]}]")
        fast = np.abs(dq) > self.limits.velocity
        if fast.any():
            i = int(np.argmax(fast))
            return self._stop(StopReason.VELOCITY_LIMIT,
                              f"{self.joint_names[i]} at {dq[i]:.3f} rad/s beyond ±{self.limits.velocity[i]}")
        return StopReason.NONE

    def limit_torque(self, requested: np.ndarray, out: np.ndarray) -> int:
        """Write the torque to send into `out`; returns supervisor flags for the record."""
        for x, limit in zip(requested.tolist(), self._torque):
            if not -limit <= x <= limit:
                break
        else:
            out[:] = requested
            return 0
        if not np.isfinite(requested).all():
            out[:] = 0.0
            self._stop(StopReason.NON_FINITE, "controller produced a non-finite torque")
            return FLAG_STOPPING
        np.clip(requested, -self.limits.torque, self.limits.torque, out=out)
        if (out != requested).any():
            self.torque_limited_cycles += 1
            return FLAG_TORQUE_LIMITED
        return 0

    def drive_fault(self, detail: str) -> StopReason:
        return self._stop(StopReason.DRIVE_FAULT, detail)

    def bus_error(self, detail: str) -> StopReason:
        return self._stop(StopReason.BUS_ERROR, detail)
