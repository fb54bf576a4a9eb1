"""Super-twisting sliding-mode control on the same surface S (``sta``).

Form (Levant 1993; gain rule and this perturbed form as in Moreno & Osorio 2012):

    u   = −k1·|S|^½·sgn(S) + v,      v̇ = −k2·sgn(S)
    τ   = M̂ q̈_r + Ĉ q̇_r + ĝ + M̂ u

Applied through M̂, the nominal closed loop is the textbook STA Ṡ = u + ρ(t), with ρ the
model error and disturbance seen as an acceleration [rad/s²]; for |ρ̇| ≤ L the classic rule
k1 = 1.5·√L, k2 = 1.1·L gives finite-time S = Ṡ = 0 (continuous time). Defaults k1 = 30,
k2 = 440 are that rule with L = 400 rad/s³, a rough bound for the paper2dof scenario.
Discrete update (forward Euler, current sample, as ISMC's integral): v ← v − k2·sgn(S)·dt,
then u uses the new v. The state's ``integral`` holds v; ``k`` is NaN (no single gain).

References: A. Levant, "Sliding order and sliding accuracy in sliding mode control", Int. J.
Control 58(6), 1993; J. A. Moreno, M. Osorio, "Strict Lyapunov functions for the
super-twisting algorithm", IEEE Trans. Autom. Control 57(4), 2012.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.base import ControlState, Measurement, Reference
from controller.model import RobotModel
from controller.params import VectorLike, check_dt, vector
from controller.sliding import BoundController, sliding_terms

STA_KEYS = {"lam": "lambda", "k1": "k1", "k2": "k2"}


@dataclass(frozen=True, eq=False)
class STAParams:
    """Surface slope λ [1/s], gains k1 [rad^½/s^1.5] and k2 [rad/s³]."""

    lam: VectorLike = 5.0
    k1: VectorLike = 30.0
    k2: VectorLike = 440.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "lam", vector("lambda", self.lam, gt=0.0))
        object.__setattr__(self, "k1", vector("k1", self.k1, gt=0.0))
        object.__setattr__(self, "k2", vector("k2", self.k2, gt=0.0))


class SuperTwistingSMC(BoundController):
    """``sta``."""

    PARAM_KEYS = STA_KEYS

    def __init__(self, model: RobotModel, params: STAParams, dt: float, *, name: str = "sta") -> None:
        self._bind(model, params, dt, STA_KEYS, name)

    def initial_state(self) -> ControlState:
        n = self.n_joints
        return ControlState(e=np.zeros(n), s=np.zeros(n), k=np.full(n, np.nan), integral=np.zeros(n))

    def step(self, state: ControlState, measurement: Measurement, reference: Reference, dt: float) -> tuple[np.ndarray, ControlState]:
        check_dt(dt)
        p = self.params
        terms = sliding_terms(self.model, measurement, reference, p.lam)
        sign = np.sign(terms.s)
        v = state.integral - p.k2 * sign * dt
        u = -p.k1 * np.sqrt(np.abs(terms.s)) * sign + v
        tau = terms.tau_eq + terms.M @ u
        return tau, ControlState(e=terms.e, s=terms.s, k=state.k, integral=v)
