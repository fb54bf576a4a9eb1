"""Adaptive-gain SMC of Plestan et al. 2010 on the same surface and model part (``plestan``).

F. Plestan, Y. Shtessel, V. Brégeault, A. Poznyak, "New methodologies for adaptive sliding
mode control", Int. J. Control 83(9), 2010, first method (eq. 8 there):

    u = −K(t)·sgn(σ),   K̇ = K̄·|σ|·sgn(|σ| − ε)  if K > μ,   K̇ = μ  if K ≤ μ

Variant implemented here (documented choices):
- σ = S and u is added to the model-based part: τ = M̂ q̈_r + Ĉ q̇_r + ĝ − K ∘ sw(S);
- the μ branch is a floor: K ← clip(K + K̄·|S|·sgn(|S| − ε)·dt, K_min, K_max) (forward Euler,
  current sample), so K ∈ [K_min, K_max] always; K_max is the same safeguard as ISMC's, since
  at a finite rate with sgn |S| cannot stay below a band ~ dt·λ_max(M̂⁻¹)·K and ε smaller than
  that band would let K climb without end;
- sw = sgn (the paper's) by default, sat(S/φ) as an option (φ default: stable_phi with K_max).
Defaults: K̄ = 100, ε = 0.3 rad/s (about the sgn band dt·λ_max(M̂⁻¹)·K at K ≈ 5, 1 kHz, paper2dof), K_min = 1,
K_init = 5, K_max = 50 N·m.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.base import ControlState, Measurement, Reference
from controller.errors import ParameterError
from controller.model import RobotModel
from controller.params import Switching, VectorLike, check_dt, choice, vector
from controller.sliding import BoundController, sliding_terms, sliding_torque

PLESTAN_KEYS = {
    "lam": "lambda", "K_bar": "K_bar", "eps": "eps", "K_min": "K_min", "K_init": "K_init", "K_max": "K_max",
    "phi": "phi", "switching": "switching",
}


@dataclass(frozen=True, eq=False)
class PlestanParams:
    """λ, adaptation rate K̄, accuracy band ε, gain floor/start/ceiling, layer φ, switching."""

    lam: VectorLike = 5.0
    K_bar: VectorLike = 100.0
    eps: VectorLike = 0.3
    K_min: VectorLike = 1.0
    K_init: VectorLike = 5.0
    K_max: VectorLike = 50.0
    phi: VectorLike | None = None
    switching: Switching | str = Switching.SGN

    def __post_init__(self) -> None:
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (frozen init)
        put("lam", vector("lambda", self.lam, gt=0.0))
        put("K_bar", vector("K_bar", self.K_bar, gt=0.0))
        put("eps", vector("eps", self.eps, gt=0.0))
        put("K_min", vector("K_min", self.K_min, gt=0.0))
        put("K_init", vector("K_init", self.K_init, gt=0.0))
        put("K_max", vector("K_max", self.K_max, gt=0.0))
        if not (np.all(self.K_min <= self.K_init) and np.all(self.K_init <= self.K_max)):
            raise ParameterError(
                f"K_init must be in [K_min, K_max], got K_min={self.K_min.tolist()}, "
                f"K_init={self.K_init.tolist()}, K_max={self.K_max.tolist()}"
            )
        put("phi", None if self.phi is None else vector("phi", self.phi, gt=0.0))
        put("switching", choice("switching", self.switching, Switching))


class PlestanSMC(BoundController):
    """``plestan``."""

    PARAM_KEYS = PLESTAN_KEYS

    def __init__(self, model: RobotModel, params: PlestanParams, dt: float, *, name: str = "plestan") -> None:
        self._bind(model, params, dt, PLESTAN_KEYS, name, phi_gain="K_max")

    def initial_state(self) -> ControlState:
        n = self.n_joints
        return ControlState(e=np.zeros(n), s=np.zeros(n), k=self.params.K_init.copy(), integral=np.full(n, np.nan))

    def step(self, state: ControlState, measurement: Measurement, reference: Reference, dt: float) -> tuple[np.ndarray, ControlState]:
        check_dt(dt)
        p = self.params
        terms = sliding_terms(self.model, measurement, reference, p.lam)
        abs_s = np.abs(terms.s)
        gain = np.clip(state.k + p.K_bar * abs_s * np.sign(abs_s - p.eps) * dt, p.K_min, p.K_max)
        tau = sliding_torque(terms, gain, p.phi, p.switching)
        return tau, ControlState(e=terms.e, s=terms.s, k=gain, integral=state.integral)
