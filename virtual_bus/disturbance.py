"""ISMC.md's disturbance D(t), a sine per joint plus a torque step, as the plant applies it.

Evaluated at every RK4 stage instant of a hold in one vectorised call
(:meth:`ScenarioDisturbance.inputs_into`), so the plant's inner loop sees only τ − D rows.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from virtual_bus.errors import PlantError


@dataclass(frozen=True)
class ScenarioDisturbance:
    """D_i(t) = amplitude·sin((omega0 + omega_step·i)·t + phase_step·i) + step_torque·[t ≥ step_time_s].

    ISMC.md's disturbance: amplitude 1, omega0 2, omega_step 0.5, phase_step 1, step 0.5 N·m at 5 s.
    """

    amplitude: float
    omega0: float
    omega_step: float
    phase_step: float
    step_torque: float
    step_time_s: float
    n_joints: int

    def __post_init__(self) -> None:
        for name in ("amplitude", "omega0", "omega_step", "phase_step", "step_torque", "step_time_s"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise PlantError(f"disturbance {name} must be finite, got {value}")
        if self.n_joints < 1:
            raise PlantError(f"disturbance n_joints must be >= 1, got {self.n_joints}")
        index = np.arange(self.n_joints, dtype=float)
        object.__setattr__(self, "_omega", self.omega0 + self.omega_step * index)
        object.__setattr__(self, "_phase", self.phase_step * index)

    @classmethod
    def ismc(cls, n_joints: int) -> ScenarioDisturbance:
        """The disturbance of ISMC.md's scenarios."""
        return cls(1.0, 2.0, 0.5, 1.0, 0.5, 5.0, n_joints)

    def rates_and_phases(self) -> tuple[np.ndarray, np.ndarray]:
        """(ω_i, φ_i) per joint: D_i(t) = amplitude·sin(ω_i·t + φ_i) + step (copies)."""
        return self._omega.copy(), self._phase.copy()

    def __call__(self, t: float) -> np.ndarray:
        """D(t) [N·m] per joint."""
        step = self.step_torque if t >= self.step_time_s else 0.0
        return self.amplitude * np.sin(self._omega * t + self._phase) + step

    def sample(self, times: np.ndarray) -> np.ndarray:
        """D at many instants at once: shape (len(times), n_joints)."""
        times = np.asarray(times, dtype=float)[:, None]
        step = np.where(times >= self.step_time_s, self.step_torque, 0.0)
        return self.amplitude * np.sin(times * self._omega + self._phase) + step

    def inputs_into(self, tau: np.ndarray, times: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out[k] = τ − D(times[k])``, bit for bit ``tau - self.sample(times)``, in place.

        The plant's hot path (one call per advance): the same operations in the same order as
        :meth:`sample`, without its temporaries. Finite times give finite values (the
        parameters are checked finite), so the caller need not check them again.
        """
        np.multiply(times[:, None], self._omega, out=out)
        out += self._phase
        np.sin(out, out=out)
        np.multiply(self.amplitude, out, out=out)
        if times[-1] >= self.step_time_s:  # times ascend: the step is on for some or all of them
            if times[0] >= self.step_time_s:
                out += self.step_torque
            else:
                out += np.where(times[:, None] >= self.step_time_s, self.step_torque, 0.0)
        return np.subtract(tau, out, out=out)
