"""Computed-torque PD baseline (ISMC.md): τ = M̂(q̈_d − Kd ė − Kp e) + Ĉ q̇ + ĝ, Kp = ωn², Kd = 2ωn.

Critically damped error dynamics ë + 2ωn ė + ωn² e = 0 on a perfect model; no robust term,
so model error and D(t) show up directly as tracking error.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.base import ControlState, Measurement, Reference
from controller.model import RobotModel
from controller.params import VectorLike, check_dt, vector
from controller.sliding import BoundController

CTPD_KEYS = {"omega_n": "omega_n"}


@dataclass(frozen=True, eq=False)
class CTPDParams:
    """Closed-loop natural frequency ωn [rad/s] per joint."""

    omega_n: VectorLike = 10.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "omega_n", vector("omega_n", self.omega_n, gt=0.0))


class ComputedTorquePD(BoundController):
    """``ctpd``."""

    PARAM_KEYS = CTPD_KEYS

    def __init__(self, model: RobotModel, params: CTPDParams, dt: float, *, name: str = "ctpd") -> None:
        self._bind(model, params, dt, CTPD_KEYS, name)
        self._kp = self.params.omega_n**2
        self._kd = 2.0 * self.params.omega_n

    def initial_state(self) -> ControlState:
        n = self.n_joints
        nan = np.full(n, np.nan)
        return ControlState(e=np.zeros(n), s=nan, k=nan, integral=nan)

    def step(self, state: ControlState, measurement: Measurement, reference: Reference, dt: float) -> tuple[np.ndarray, ControlState]:
        check_dt(dt)
        q, dq = measurement.q, measurement.dq
        e = q - reference.q
        de = dq - reference.dq
        M, C, g = self.model.dynamics(q, dq)
        tau = M @ (reference.ddq - self._kd * de - self._kp * e) + C @ dq + g
        return tau, ControlState(e=e, s=state.s, k=state.k, integral=state.integral)
