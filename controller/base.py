"""Types every controller shares: what it measures, what it tracks, what it keeps.

A controller is frozen parameters + a model; its only method that matters is the pure
``step(state, measurement, reference, dt) -> (torque, new_state)``: no clock, no I/O, no
hidden members, so the offline simulator, the HIL loop and log replay give identical torques.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, TypeVar

import numpy as np


@dataclass(frozen=True, slots=True)
class Measurement:
    """Joint positions [rad] and velocities [rad/s] at the sample instant."""

    q: np.ndarray
    dq: np.ndarray


@dataclass(frozen=True, slots=True)
class Reference:
    """Desired position, velocity and acceleration per joint."""

    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray


@dataclass(frozen=True, slots=True)
class ControlState:
    """State every controller exposes, so telemetry can log the same fields for all.

    e: tracking error q - q_d; s: sliding variable (NaN where the law has none);
    k: switching gain in use (NaN where none); integral: the integral term I (NaN where none).
    Controllers with more state subclass this (frozen too).
    """

    e: np.ndarray
    s: np.ndarray
    k: np.ndarray
    integral: np.ndarray


StateT = TypeVar("StateT", bound=ControlState)


class Controller(Protocol[StateT]):
    """A joint-torque controller with frozen parameters and explicit state."""

    name: str
    n_joints: int

    def initial_state(self) -> StateT:
        """State before the first sample."""

    def step(self, state: StateT, measurement: Measurement, reference: Reference, dt: float) -> tuple[np.ndarray, StateT]:
        """One control tick: torque [N·m] per joint and the state after this tick."""
