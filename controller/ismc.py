"""ISMC: the paper's exponential-integral adaptive gain with a boundary layer (ISMC.md).

Per joint i, at every tick (forward Euler, current sample included):

    I_i ← clip(I_i + (|S_i| − ψ_i)·dt, I_min_i, I_max_i)        ("clamp"), or the same
          integral over the last window_s seconds, then clipped   ("window")
    K_i = min((1 + sgn(|e_i| − δ_i))·exp(min(|e_i|, ln K_max_i)) + K0_i + exp(I_i), K_max_i)
    τ   = M̂ q̈_r + Ĉ q̇_r + ĝ − K ∘ sw(S)

The exponent guard ln K_max changes nothing (the boost alone already exceeds K_max there)
but keeps exp finite on diverging runs (safeguard 4). I starts at 0 (K(0) = A + K0 + 1).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controller.base import ControlState, Measurement, Reference
from controller.model import RobotModel
from controller.params import (IntegralMode, Switching, VectorLike, check_dt, choice, clip, positive_scalar,
                               resolve_ismc_gains, vector)
from controller.sliding import BoundController, sliding_terms, sliding_torque

# Field name -> public parameter name (override key).
ISMC_KEYS = {
    "lam": "lambda", "K0": "K0", "delta": "delta", "psi": "psi", "phi": "phi", "K_max": "K_max",
    "I_min": "I_min", "I_max": "I_max", "integral_mode": "integral_mode", "window_s": "window_s",
    "switching": "switching",
}


@dataclass(frozen=True, eq=False)
class ISMCParams:
    """ISMC parameters; ``None`` means the documented default (ψ = λδ, φ by stable_phi, I_max = ln K_max)."""

    lam: VectorLike = 5.0
    K0: VectorLike = 5.0
    delta: VectorLike = 0.01
    psi: VectorLike | None = None
    phi: VectorLike | None = None
    K_max: VectorLike = 50.0
    I_min: VectorLike = -2.0
    I_max: VectorLike | None = None
    integral_mode: IntegralMode | str = IntegralMode.CLAMP
    window_s: float = 1.0
    switching: Switching | str = Switching.SAT

    def __post_init__(self) -> None:
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (frozen init)
        resolve_ismc_gains(self)
        put("phi", None if self.phi is None else vector("phi", self.phi, gt=0.0))
        put("integral_mode", choice("integral_mode", self.integral_mode, IntegralMode))
        put("window_s", positive_scalar("window_s", self.window_s))
        put("switching", choice("switching", self.switching, Switching))


@dataclass(frozen=True, eq=False)
class ISMCState(ControlState):
    """ControlState plus the moving-window ring (shape (samples, n); empty in clamp mode)."""

    ring: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    ring_index: int = 0


class ISMC(BoundController):
    """The paper's controller (``ismc``; ``ismc_sgn`` is the same with switching sgn)."""

    PARAM_KEYS = ISMC_KEYS

    def __init__(self, model: RobotModel, params: ISMCParams, dt: float, *, name: str = "ismc") -> None:
        """``dt`` is the design period: it sets the default φ and the window length."""
        self._bind(model, params, dt, ISMC_KEYS, name, phi_gain="K_max")
        self._window_samples = max(1, round(self.params.window_s / self.dt))

    def initial_state(self) -> ISMCState:
        n = self.n_joints
        rows = self._window_samples if self.params.integral_mode is IntegralMode.WINDOW else 0
        return ISMCState(
            e=np.zeros(n), s=np.zeros(n), k=np.full(n, np.nan), integral=np.zeros(n), ring=np.zeros((rows, n)), ring_index=0
        )

    def step(self, state: ISMCState, measurement: Measurement, reference: Reference, dt: float) -> tuple[np.ndarray, ISMCState]:
        check_dt(dt)
        p = self.params
        terms = sliding_terms(self.model, measurement, reference, p.lam)
        increment = (np.abs(terms.s) - p.psi) * dt
        ring, index = state.ring, state.ring_index
        if p.integral_mode is IntegralMode.WINDOW:
            ring = ring.copy()  # the state is immutable: a new ring per tick
            ring[index] = increment
            index = (index + 1) % ring.shape[0]
            raw = ring.sum(axis=0)  # exact each tick: no add/subtract drift
        else:
            raw = state.integral + increment
        integral = clip(raw, p.I_min, p.I_max)
        gain = adaptive_gain(np.abs(terms.e), integral, p.delta, p.K0, p.K_max)
        tau = sliding_torque(terms, gain, p.phi, p.switching)
        return tau, ISMCState(e=terms.e, s=terms.s, k=gain, integral=integral, ring=ring, ring_index=index)


def adaptive_gain(abs_e: np.ndarray, integral: np.ndarray, delta: np.ndarray, K0: np.ndarray, K_max: np.ndarray) -> np.ndarray:
    """K = min((1 + sgn(|e| − δ))·exp(min(|e|, ln K_max)) + K0 + exp(I), K_max) (paper eq. 15)."""
    gain = abs_e - delta  # the same operations in the same order, in place
    np.sign(gain, out=gain)
    gain += 1.0
    gain *= np.exp(np.minimum(abs_e, np.log(K_max)))
    gain += K0
    gain += np.exp(integral)
    return np.minimum(gain, K_max, out=gain)
