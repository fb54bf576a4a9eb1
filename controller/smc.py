"""Fixed-gain sliding-mode baselines: ``smc`` (sgn, the paper's comparison) and ``blsmc`` (sat).

    τ = M̂ q̈_r + Ĉ q̇_r + ĝ − K ∘ sw(S),  K fixed (default 50 N·m, the paper's K_s = 50)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.base import ControlState, Measurement, Reference
from controller.model import RobotModel
from controller.params import Switching, VectorLike, check_dt, choice, vector
from controller.sliding import BoundController, sliding_terms, sliding_torque

SMC_KEYS = {"lam": "lambda", "K": "K", "phi": "phi", "switching": "switching"}


@dataclass(frozen=True, eq=False)
class SMCParams:
    """λ, fixed gain K, layer φ (None: stable_phi with K) and the switching function."""

    lam: VectorLike = 5.0
    K: VectorLike = 50.0
    phi: VectorLike | None = None
    switching: Switching | str = Switching.SGN

    def __post_init__(self) -> None:
        object.__setattr__(self, "lam", vector("lambda", self.lam, gt=0.0))
        object.__setattr__(self, "K", vector("K", self.K, gt=0.0))
        object.__setattr__(self, "phi", None if self.phi is None else vector("phi", self.phi, gt=0.0))
        object.__setattr__(self, "switching", choice("switching", self.switching, Switching))


class FixedGainSMC(BoundController):
    """Classic SMC with a constant switching gain."""

    PARAM_KEYS = SMC_KEYS

    def __init__(self, model: RobotModel, params: SMCParams, dt: float, *, name: str = "smc") -> None:
        self._bind(model, params, dt, SMC_KEYS, name, phi_gain="K")

    def initial_state(self) -> ControlState:
        n = self.n_joints
        return ControlState(e=np.zeros(n), s=np.zeros(n), k=self.params.K, integral=np.full(n, np.nan))

    def step(self, state: ControlState, measurement: Measurement, reference: Reference, dt: float) -> tuple[np.ndarray, ControlState]:
        check_dt(dt)
        p = self.params
        terms = sliding_terms(self.model, measurement, reference, p.lam)
        tau = sliding_torque(terms, p.K, p.phi, p.switching)
        return tau, ControlState(e=terms.e, s=terms.s, k=p.K, integral=state.integral)
