"""``ismc_plus``: the paper's adaptive gain, with a boundary layer that the sampled loop can
afford and integral action against an unknown payload. A project variant, not the paper's law.

Why (evidence in docs/controllers.md): at 1 kHz the sampled-data rule (ISMC.md safeguard 5)
forces the paper's layer φ to 3.4 rad/s on paper2dof and 20 rad/s on arm3dof, because one
scalar φ must cover the smallest eigenvalue of M̂ for every joint. Inside so wide a layer the
law is a weak proportional loop on S, and an unknown 1 kg payload leaves a steady error of
0.1-0.4 rad while the integral I runs K up to K_max. Two changes, everything else as ISMC:

1. The linear part of the layer goes through M̂ (per-joint bandwidth ω_s in 1/s instead of
   K/φ in N·m·s/rad), and K is where it saturates:

       τ_lin = M̂ (ω_s ∘ S),   τ_sw = clip(τ_lin, −K, K)

   Inside the layer the nominal loop is Ṡ = −ω_s S for every joint at once, and the sampled
   loop is stable while dt·ω_s·λ_max(M⁻¹M̂) < 2 (< 1 with a one-period delay); the default
   ω_s = 0.4/dt leaves a factor 2.5 for model error with a one-period delay (the scenarios'
   mismatch gives λ_max(M⁻¹M̂) ≤ 1.2). Outside the layer it is the paper's ±K. (With
   sat(S/φ), φ_i = K_i/(M̂_ii ω_s) would be the diagonal version of the same idea.)
2. A conditional integrator (Seshagiri & Khalil, Automatica 41(1), 2005): z integrates the
   layer's linear torque at rate ω_i while that joint is not saturated, clipped to ±z_max:

       z ← clip(z + ω_i ∘ τ_lin · dt, −z_max, z_max)   (joints with |τ_lin| < K only)
       τ = M̂ q̈_r + Ĉ q̇_r + ĝ − τ_sw − z

   Inside the layer this is a PI loop on S (s² + ω_s s + ω_s ω_i: well damped for
   ω_i ≤ ω_s/4; defaults 50 and 400), so a constant unknown torque (the payload's gravity)
   leaves no steady error, |S| falls below ψ and the paper's integral I winds K back down to its floor K0 + exp(I_min)
   instead of running it to K_max.

K is the paper's eq. 15 with the same clamps (controller.ismc.adaptive_gain).

3. Optional (``velocity_filter_hz``, off by default): a first-order low-pass on the measured
   q̇ in front of the law, dq_f ← dq_f + α (q̇ − dq_f), α = 1 − exp(−2π f_c dt), started at the
   first sample. For drives whose velocity is coarse: an MIT motor's 12-bit velocity makes each
   count ω_s·M̂_ii·0.006 rad/s of torque, so the command dithers; 40 Hz halves the torque's
   total variation on arm3dof at the same accuracy (docs/controllers.md), 20 Hz is too much lag
   for the default ω_s. The filtered velocity feeds S, τ_eq and Ĉ alike.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from controller.base import ControlState, Measurement, Reference
from controller.errors import ParameterError
from controller.ismc import adaptive_gain
from controller.model import RobotModel
from controller.params import VectorLike, broadcast, check_dt, positive_scalar, resolve_ismc_gains, vector
from controller.sliding import sliding_terms

ISMC_PLUS_KEYS = {
    "lam": "lambda", "K0": "K0", "delta": "delta", "psi": "psi", "K_max": "K_max", "I_min": "I_min",
    "I_max": "I_max", "omega_s": "omega_s", "omega_i": "omega_i", "z_max": "z_max",
    "delay_periods": "delay_periods", "velocity_filter_hz": "velocity_filter_hz",
}

#: Default layer bandwidth as a share of the sampling rate with a one-period delay: dt·ω_s = 0.4
#: (400 1/s at 1 kHz); scaled by :func:`delay_margin` for longer delays.
DEFAULT_OMEGA_S_DT = 0.4


def delay_margin(delay_periods: int) -> float:
    """Stability limit of the sampled layer with this delay, relative to a one-period delay.

    Inside the layer x_{k+1} = x_k − a·x_{k−d} (a = dt·ω_s·λ(M⁻¹M̂), d the delay in periods)
    is stable for a < 2 sin(π / (2(2d + 1))): 2 for d = 0, 1 for d = 1, 0.618 for d = 2 (the
    overlapped I/O schedule), 0.445 for d = 3. The default ω_s keeps the margin it has at d = 1.
    """
    return 2.0 * math.sin(math.pi / (2 * (2 * delay_periods + 1)))


@dataclass(frozen=True, eq=False)
class ISMCPlusParams:
    """ISMC's gain parameters plus ω_s [1/s] (None: 0.4/dt with a one-period delay, see
    :func:`delay_margin`), ω_i [1/s] (0: no integral), z_max [N·m], and the loop's delay."""

    lam: VectorLike = 5.0
    K0: VectorLike = 5.0
    delta: VectorLike = 0.01
    psi: VectorLike | None = None
    K_max: VectorLike = 50.0
    I_min: VectorLike = -2.0
    I_max: VectorLike | None = None
    omega_s: VectorLike | None = None
    omega_i: VectorLike = 50.0
    z_max: VectorLike = 20.0
    #: the loop's delay from sample to actuation [periods]: 1 sequential, 2 overlapped (hil.config
    #: sets it from io_schedule); only the default ω_s depends on it
    delay_periods: int = 1
    #: cut-off of the low-pass on the measured velocity [Hz] per joint (0: none, the default)
    velocity_filter_hz: VectorLike = 0.0

    def __post_init__(self) -> None:
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (frozen init)
        d = self.delay_periods  # an int, or an integral float (as the recorded parameters carry it)
        if isinstance(d, bool) or not isinstance(d, (int, float)) or d not in range(1, 11):
            raise ParameterError(f"delay_periods must be an integer 1..10, got {d!r}")
        put("delay_periods", int(self.delay_periods))
        resolve_ismc_gains(self)
        put("omega_s", None if self.omega_s is None else vector("omega_s", self.omega_s, gt=0.0))
        put("omega_i", vector("omega_i", self.omega_i, ge=0.0))
        put("z_max", vector("z_max", self.z_max, ge=0.0))
        put("velocity_filter_hz", vector("velocity_filter_hz", self.velocity_filter_hz, ge=0.0))


@dataclass(frozen=True, eq=False)
class ISMCPlusState(ControlState):
    """ControlState (integral = the paper's I) plus z, the integrator's torque [N·m], and dq_f,
    the filtered velocity [rad/s] (empty before the first sample or without the filter)."""

    z: np.ndarray = field(default_factory=lambda: np.zeros(0))
    dq_f: np.ndarray = field(default_factory=lambda: np.zeros(0))


class ISMCPlus:
    """``ismc_plus``."""

    PARAM_KEYS = ISMC_PLUS_KEYS

    def __init__(self, model: RobotModel, params: ISMCPlusParams, dt: float, *, name: str = "ismc_plus") -> None:
        """``dt`` is the design period: it sets the default ω_s and bounds any ω_s given."""
        dt = positive_scalar("dt", dt)
        params = broadcast(params, model.n_joints, ISMC_PLUS_KEYS)
        if params.omega_s is None:
            omega_s = np.full(model.n_joints, DEFAULT_OMEGA_S_DT * delay_margin(params.delay_periods) / dt)
            omega_s.setflags(write=False)
            params = dataclasses.replace(params, omega_s=omega_s)
        if not np.all(params.omega_s * dt < 1.0):
            raise ParameterError(
                f"omega_s must be < 1/dt = {1.0 / dt:g} 1/s (sampled loop with a one-period delay), "
                f"got {params.omega_s.tolist()}"
            )
        self.name = name
        self.model = model
        self.params = params
        self.dt = dt
        self.n_joints = model.n_joints
        self._consts = (params.lam, params.psi, params.I_min, params.I_max, params.delta, params.K0, params.K_max,
                        np.log(params.K_max), params.omega_s, params.omega_i, params.z_max, -params.z_max)
        self._filtered = bool(np.any(params.velocity_filter_hz > 0.0))
        self._alpha = self._filter_gain(dt)

    def _filter_gain(self, dt: float) -> np.ndarray:
        """α per joint for a step of dt (1 where the filter is off: the sample itself)."""
        fc = self.params.velocity_filter_hz
        return np.where(fc > 0.0, -np.expm1(-2.0 * math.pi * fc * dt), 1.0)

    def filtered_velocity(self, state: ISMCPlusState, dq: np.ndarray, dt: float) -> np.ndarray:
        """The low-passed velocity after this sample (the sample itself at the first one)."""
        if state.dq_f.size == 0:
            return dq.copy()
        alpha = self._alpha if dt == self.dt else self._filter_gain(dt)
        return state.dq_f + alpha * (dq - state.dq_f)

    def initial_state(self) -> ISMCPlusState:
        n = self.n_joints
        return ISMCPlusState(e=np.zeros(n), s=np.zeros(n), k=np.full(n, np.nan), integral=np.zeros(n), z=np.zeros(n))

    def step(self, state: ISMCPlusState, measurement: Measurement, reference: Reference,
             dt: float) -> tuple[np.ndarray, ISMCPlusState]:
        # The law of sliding_terms + adaptive_gain written out with the fewest NumPy calls and
        # no Python-level wrappers (np.clip = maximum then minimum): the same element-wise
        # operations in the same order, so the same numbers (tests/test_ismc_plus.py checks it
        # against _step_reference below).
        check_dt(dt)
        lam, psi, I_min, I_max, delta, K0, K_max, log_K_max, omega_s, omega_i, z_max, neg_z_max = self._consts
        absolute, maximum, minimum = np.abs, np.maximum, np.minimum
        q, dq = measurement.q, measurement.dq
        dq_f = state.dq_f
        if self._filtered:
            dq = dq_f = self.filtered_velocity(state, dq, dt)
        e = q - reference.q
        de = dq - reference.dq
        M, C, g = self.model.dynamics(q, dq)
        lam_e = lam * e
        s = de + lam_e
        tau = M @ (reference.ddq - lam * de)  # τ_eq = M̂ q̈_r + Ĉ q̇_r + ĝ
        tau += C @ (reference.dq - lam_e)
        tau += g
        integral = absolute(s)  # I ← clip(I + (|S| − ψ)·dt, I_min, I_max)
        integral -= psi
        integral *= dt
        integral += state.integral
        maximum(integral, I_min, out=integral)
        minimum(integral, I_max, out=integral)
        abs_e = absolute(e)  # K = min((1 + sgn(|e| − δ))·exp(min(|e|, ln K_max)) + K0 + exp(I), K_max)
        gain = abs_e - delta
        np.sign(gain, out=gain)
        gain += 1.0
        minimum(abs_e, log_K_max, out=abs_e)
        gain *= np.exp(abs_e, out=abs_e)
        gain += K0
        gain += np.exp(integral)
        minimum(gain, K_max, out=gain)
        tau_lin = M @ (omega_s * s)
        linear = absolute(tau_lin) < gain
        step = omega_i * tau_lin
        step *= dt
        z = np.where(linear, step, 0.0)  # z ← clip(z + ω_i τ_lin dt on unsaturated joints, ±z_max)
        z += state.z
        maximum(z, neg_z_max, out=z)
        minimum(z, z_max, out=z)
        maximum(tau_lin, -gain, out=tau_lin)  # τ_sw = clip(τ_lin, −K, K)
        minimum(tau_lin, gain, out=tau_lin)
        tau -= tau_lin
        tau -= z
        return tau, ISMCPlusState(e=e, s=s, k=gain, integral=integral, z=z, dq_f=dq_f)

    def _step_reference(self, state: ISMCPlusState, measurement: Measurement, reference: Reference,
                        dt: float) -> tuple[np.ndarray, ISMCPlusState]:
        """The law as first written (sliding_terms, adaptive_gain, np.clip): the readable
        statement :meth:`step` must reproduce bit for bit."""
        check_dt(dt)
        p = self.params
        dq_f = state.dq_f
        if self._filtered:
            dq_f = self.filtered_velocity(state, measurement.dq, dt)
            measurement = Measurement(measurement.q, dq_f)
        terms = sliding_terms(self.model, measurement, reference, p.lam)
        integral = np.clip(state.integral + (np.abs(terms.s) - p.psi) * dt, p.I_min, p.I_max)
        gain = adaptive_gain(np.abs(terms.e), integral, p.delta, p.K0, p.K_max)
        tau_lin = terms.M @ (p.omega_s * terms.s)
        linear = np.abs(tau_lin) < gain
        z = np.clip(state.z + np.where(linear, p.omega_i * tau_lin * dt, 0.0), -p.z_max, p.z_max)
        tau = terms.tau_eq - np.clip(tau_lin, -gain, gain) - z
        return tau, ISMCPlusState(e=terms.e, s=terms.s, k=gain, integral=integral, z=z, dq_f=dq_f)
