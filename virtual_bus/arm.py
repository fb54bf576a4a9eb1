"""The emulated arm: M q̈ + C q̇ + g + D(t) = τ integrated by RK4 on Pinocchio's ABA.

Both the plant emulator (behind the virtual drives) and the offline simulator advance an
:class:`ArmPlant` by one control period at a time with the torque held (zero-order hold), in
sub-steps of at most ``substep_s`` (0.1 ms by default, ISMC.md). The disturbance enters as
τ − D(t), evaluated at each RK4 stage time; a :class:`ScenarioDisturbance` is sampled for a
whole interval in one vectorised call so the inner loop is only four ABA calls and a few
array operations per sub-step.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pinocchio as pin

from controller.model import RobotModel
from virtual_bus.errors import PlantError

Disturbance = Callable[[float], np.ndarray]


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

    def __call__(self, t: float) -> np.ndarray:
        """D(t) [N·m] per joint."""
        step = self.step_torque if t >= self.step_time_s else 0.0
        return self.amplitude * np.sin(self._omega * t + self._phase) + step

    def sample(self, times: np.ndarray) -> np.ndarray:
        """D at many instants at once: shape (len(times), n_joints)."""
        times = np.asarray(times, dtype=float)[:, None]
        step = np.where(times >= self.step_time_s, self.step_torque, 0.0)
        return self.amplitude * np.sin(times * self._omega + self._phase) + step


@lru_cache(maxsize=8)
def _rk4_coefficients(h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Stage and update rows of classical RK4 for q̈ = f(q, q̇) over the basis [q, v, a1..a4].

    With the velocity stages substituted (V1 = v, V2 = v + h/2 a1, V3 = v + h/2 a2, V4 = v + h a3):
    Q2 = q + h/2 v,  Q3 = q + h/2 v + h²/4 a1,  Q4 = q + h v + h²/2 a2,
    q+ = q + h v + h²/6 (a1 + a2 + a3),  v+ = v + h/6 (a1 + 2 a2 + 2 a3 + a4).
    """
    hh, h2_4, h2_2, h2_6, h6 = 0.5 * h, 0.25 * h * h, 0.5 * h * h, h * h / 6.0, h / 6.0
    c2 = np.array([[1.0, hh, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, hh, 0.0, 0.0, 0.0]])
    c3 = np.array([[1.0, hh, h2_4, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, hh, 0.0, 0.0]])
    c4 = np.array([[1.0, h, 0.0, h2_2, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, h, 0.0]])
    cf = np.array([[1.0, h, h2_6, h2_6, h2_6, 0.0], [0.0, 1.0, h6, 2.0 * h6, 2.0 * h6, h6]])
    for c in (c2, c3, c4, cf):
        c.setflags(write=False)
    return c2, c3, c4, cf


def _as_vector(name: str, value: Sequence[float] | np.ndarray, n: int) -> np.ndarray:
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.size != n:
        raise PlantError(f"{name} must have {n} values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise PlantError(f"{name} must be finite, got {arr.tolist()}")
    return arr


class ArmPlant:
    """State (t, q, dq) of the true arm and its integrator.

    ``model`` is the plant's truth (for example arm3dof_load.urdf), not the controller's
    estimate; the plant uses its Pinocchio model and data directly, so give it its own
    RobotModel instance.
    """

    def __init__(
        self,
        model: RobotModel,
        q0: Sequence[float] | np.ndarray,
        dq0: Sequence[float] | np.ndarray,
        *,
        substep_s: float = 1e-4,
        disturbance: Disturbance | None = None,
        t0: float = 0.0,
    ) -> None:
        if not (math.isfinite(substep_s) and substep_s > 0.0):
            raise PlantError(f"substep_s must be finite and > 0, got {substep_s}")
        if not math.isfinite(t0):
            raise PlantError(f"t0 must be finite, got {t0}")
        self.model = model
        self.n_joints = model.n_joints
        self.substep_s = float(substep_s)
        self.disturbance = disturbance
        self._pin_model = model.pinocchio_model
        self._pin_data = model.pinocchio_model.createData()
        self._q = _as_vector("q0", q0, self.n_joints)
        self._dq = _as_vector("dq0", dq0, self.n_joints)
        self._t = float(t0)
        n = self.n_joints
        # Preallocated RK4 workspace.
        self._buffers = (np.zeros((6, n)), np.zeros((2, n)), np.zeros((2, n)), np.zeros((2, n)), np.zeros((2, n)))
        basis, s2, s3, s4, _ = self._buffers
        self._views = (basis[0], basis[1], s2[0], s2[1], s3[0], s3[1], s4[0], s4[1], basis[0:2])

    @property
    def t(self) -> float:
        """Plant time [s]."""
        return self._t

    @property
    def q(self) -> np.ndarray:
        """Joint positions [rad] (a copy)."""
        return self._q.copy()

    @property
    def dq(self) -> np.ndarray:
        """Joint velocities [rad/s] (a copy)."""
        return self._dq.copy()

    def reset(self, q: Sequence[float] | np.ndarray, dq: Sequence[float] | np.ndarray, t: float | None = None) -> None:
        """Put the arm in a new state (same model and disturbance)."""
        self._q = _as_vector("q", q, self.n_joints)
        self._dq = _as_vector("dq", dq, self.n_joints)
        if t is not None:
            if not math.isfinite(t):
                raise PlantError(f"t must be finite, got {t}")
            self._t = float(t)

    def disturbance_at(self, t: float) -> np.ndarray:
        """D(t) as the plant applies it (zeros without a disturbance)."""
        if self.disturbance is None:
            return np.zeros(self.n_joints)
        return np.asarray(self.disturbance(t), dtype=float)

    def advance_to(self, t_target: float, tau: Sequence[float] | np.ndarray) -> None:
        """Hold τ from the current time until ``t_target``.

        :raises PlantError: t_target before the current time, or as :meth:`advance`.
        """
        duration = t_target - self._t
        if not (math.isfinite(duration) and duration >= -1e-12):
            raise PlantError(f"t_target {t_target} is before the plant time {self._t}")
        self.advance(tau, max(duration, 0.0))
        self._t = float(t_target)

    def advance(self, tau: Sequence[float] | np.ndarray, duration: float) -> None:
        """Hold τ [N·m] for ``duration`` [s]: ceil(duration/substep_s) equal RK4 sub-steps.

        The state is committed only if it stays finite.
        :raises PlantError: non-finite or wrong-size τ, negative duration, non-finite result.
        """
        tau = _as_vector("tau", tau, self.n_joints)
        if not (math.isfinite(duration) and duration >= 0.0):
            raise PlantError(f"duration must be finite and >= 0, got {duration}")
        if duration == 0.0:
            return
        n_sub = max(1, math.ceil(duration / self.substep_s - 1e-9))
        h = duration / n_sub
        inputs = self._stage_inputs(tau, h, n_sub)
        q, dq = self._integrate(self._q, self._dq, tau, inputs, h, n_sub)
        if not np.isfinite(self._buffers[0][0:2]).all():
            raise PlantError(
                f"plant state became non-finite between t={self._t:.6f} s and t={self._t + duration:.6f} s "
                f"(q={q.tolist()}, dq={dq.tolist()}, tau={tau.tolist()})"
            )
        self._q, self._dq = q, dq
        self._t += duration

    def _stage_inputs(self, tau: np.ndarray, h: float, n_sub: int) -> np.ndarray | None:
        """τ − D at the 2·n_sub + 1 half-step instants, or None when there is no disturbance."""
        if self.disturbance is None:
            return None
        times = self._t + 0.5 * h * np.arange(2 * n_sub + 1)
        sample = getattr(self.disturbance, "sample", None)
        if sample is not None:
            d = np.asarray(sample(times), dtype=float)
        else:
            d = np.array([self.disturbance(float(t)) for t in times], dtype=float)
        if d.shape != (times.size, self.n_joints) or not np.all(np.isfinite(d)):
            raise PlantError(f"disturbance must give {self.n_joints} finite values per instant, got shape {d.shape}")
        return tau - d

    def _integrate(
        self, q: np.ndarray, v: np.ndarray, tau: np.ndarray, inputs: np.ndarray | None, h: float, n_sub: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Classical RK4 on (q, q̇), with every stage state one small matrix product.

        The basis B = [q, v, a1, a2, a3, a4] (rows; a_k the stage accelerations from ABA) makes
        each RK4 stage a fixed linear combination (see :func:`_rk4_coefficients`), so a
        sub-step costs four ABA calls and four 2×6 @ 6×n products instead of ~25 array ops.
        """
        aba, model, data, dot = pin.aba, self._pin_model, self._pin_data, np.dot
        c2, c3, c4, cf = _rk4_coefficients(h)
        basis, s2, s3, s4, sf = self._buffers
        basis[0] = q
        basis[1] = v
        basis[2:] = 0.0  # a failed (non-finite) advance must not leak NaN through 0·NaN
        bq, bv, s2q, s2v, s3q, s3v, s4q, s4v, state = self._views
        rows = [tau] * (2 * n_sub + 1) if inputs is None else list(inputs)
        try:
            for k in range(0, 2 * n_sub, 2):
                u0, um, u1 = rows[k], rows[k + 1], rows[k + 2]
                basis[2] = aba(model, data, bq, bv, u0)
                dot(c2, basis, out=s2)
                basis[3] = aba(model, data, s2q, s2v, um)
                dot(c3, basis, out=s3)
                basis[4] = aba(model, data, s3q, s3v, um)
                dot(c4, basis, out=s4)
                basis[5] = aba(model, data, s4q, s4v, u1)
                dot(cf, basis, out=sf)
                state[...] = sf
        except (ValueError, RuntimeError) as err:
            raise PlantError(f"ABA failed at t={self._t:.6f} s: {err}") from err
        return basis[0].copy(), basis[1].copy()

    def energy(self) -> float:
        """Kinetic + gravitational potential energy of the current state [J]."""
        m = self.model
        return m.kinetic_energy(self._q, self._dq) + m.potential_energy(self._q)
