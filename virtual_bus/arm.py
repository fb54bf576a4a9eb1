"""The emulated arm: M q̈ + C q̇ + g + D(t) = τ integrated by RK4 on Pinocchio's ABA.

Both the plant emulator (behind the virtual drives) and the offline simulator advance an
:class:`ArmPlant` by one control period at a time with the torque held (zero-order hold), in
sub-steps of at most ``substep_s`` (0.1 ms by default, ISMC.md). The disturbance enters as
τ − D(t), evaluated at each RK4 stage time; a :class:`ScenarioDisturbance`
(virtual_bus.disturbance) is sampled for a whole interval in one vectorised call so the inner
loop is only four ABA calls and a few array operations per sub-step. Where the compiled loops
are built (virtual_bus.arm_native) the sub-steps run there, on the same stage inputs.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import lru_cache
from itertools import cycle, islice
from types import ModuleType

import numpy as np
import pinocchio as pin

from controller.model import RobotModel
from virtual_bus import arm_native
from virtual_bus.disturbance import ScenarioDisturbance
from virtual_bus.errors import PlantError

Disturbance = Callable[[float], np.ndarray]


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


@lru_cache(maxsize=8)
def _ab4_coefficients(h: float) -> tuple[np.ndarray, ...]:
    """Update rows of 4-step Adams–Bashforth over the history [q, v, v_0..v_3, a_0..a_3], one
    per ring position: step k writes slot k mod 4 and uses weights 55, −59, 37, −9 (/24) on
    slots k, k−1, k−2, k−3 (mod 4). The rows give the increment of (q, v)."""
    w = (55.0, -59.0, 37.0, -9.0)
    out = []
    for slot in range(4):
        c = np.zeros((2, 10))
        for lag, weight in enumerate(w):
            j = (slot - lag) % 4
            c[0, 2 + j] = h * weight / 24.0
            c[1, 6 + j] = h * weight / 24.0
        c.setflags(write=False)
        out.append(c)
    return tuple(out)


#: Integration methods of :class:`ArmPlant` (``method=``).
INTEGRATORS = ("rk4", "ab4")

def _finite(arr: np.ndarray) -> bool:
    """np.isfinite(arr).all() for small arrays at a fifth of its cost (no Python-level wrapper)."""
    return all(map(math.isfinite, arr.ravel().tolist()))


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
    RobotModel instance. The compiled loops copy the model when the plant is built.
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
        method: str = "rk4",
        native: bool | None = None,
    ) -> None:
        """``method``: "rk4" (classical RK4, four ABA calls per sub-step) or "ab4" (see
        :meth:`_integrate_ab4`: RK4 start, then one ABA call per sub-step).
        ``native``: run the sub-steps in the compiled loops (virtual_bus.arm_native); None = when
        they are built and HIL_PLANT_NATIVE is not 0, True = required, False = Python.

        :raises PlantError: bad sub-step, t0, method; ``native=True`` without the compiled loops.
        """
        if not (math.isfinite(substep_s) and substep_s > 0.0):
            raise PlantError(f"substep_s must be finite and > 0, got {substep_s}")
        if not math.isfinite(t0):
            raise PlantError(f"t0 must be finite, got {t0}")
        self.model = model
        self.n_joints = model.n_joints
        self.substep_s = float(substep_s)
        self._disturbance = disturbance
        self._pin_model = model.pinocchio_model
        self._pin_data = model.pinocchio_model.createData()
        self._q = _as_vector("q0", q0, self.n_joints)
        self._dq = _as_vector("dq0", dq0, self.n_joints)
        self._t = float(t0)
        n = self.n_joints
        if method not in INTEGRATORS:
            raise PlantError(f"method must be one of {', '.join(INTEGRATORS)}, got {method!r}")
        self.method = method
        self._shape = (n,)
        # Preallocated workspace: two RK4 bases [q, v, a1..a4] used in turn, the stage states,
        # and the Adams–Bashforth history [q, v, v_0..v_3, a_0..a_3] (ring of four slots).
        self._bases = (np.zeros((6, n)), np.zeros((6, n)))
        self._stages = (np.zeros((2, n)), np.zeros((2, n)), np.zeros((2, n)))
        s2, s3, s4 = self._stages
        self._stage_views = (s2[0], s2[1], s3[0], s3[1], s4[0], s4[1])
        b0, b1 = self._bases
        self._sides = ((b0, b0[0], b0[1], b1[0:2]), (b1, b1[0], b1[1], b0[0:2]))
        hist = np.zeros((10, n))
        self._ab_views = (hist, [hist[2 + i] for i in range(4)], [hist[6 + i] for i in range(4)], hist[0:2], hist[0],
                          hist[1], np.zeros((2, n)))
        self._input_cache: dict[tuple[float, int], tuple[np.ndarray, np.ndarray, list]] = {}
        self._input_buf = np.empty((0, n))
        self._input_triples: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        module = arm_native.select(native, disturbance)
        self._native = module
        self._native_model = None if module is None else arm_native.native_model(self._pin_model, module, disturbance)
        self._native_out = np.zeros((2, n))

    @property
    def backend(self) -> str:
        """"native" (compiled sub-step loops) or "python"."""
        return "python" if self._native is None else "native"

    def native_loops(self) -> tuple[ModuleType | None, object | None]:
        """(the compiled module, its handle on this arm's model), or (None, None) on the Python
        loops: for compiled code that integrates this arm itself (virtual_bus/mit_server.py)."""
        return self._native, self._native_model

    @property
    def disturbance(self) -> Disturbance | None:
        """D(t) the plant subtracts from τ (fixed at construction: the compiled loops hold a copy)."""
        return self._disturbance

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
        if self._disturbance is None:
            return np.zeros(self.n_joints)
        return np.asarray(self._disturbance(t), dtype=float)

    def predicted(self, t: float, q: np.ndarray, dq: np.ndarray, span: float,
                  tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The arm `span` after state (t, q, dq) on `tau` held, not integrated: the accelerations
        at both ends (the far one at the Taylor-predicted state) taken to vary linearly; velocity
        error O(span³) (virtual_bus.mit_realtime). Two ABA calls, compiled where the holds are."""
        if self._native is not None:
            out = np.empty((2, self.n_joints))
            try:
                finite = self._native.predict(self._native_model, q, dq, tau, t, span, out)
            except ValueError as err:  # sizes, dtype, contiguity, a non-finite t or span
                raise PlantError(f"prediction at t={t:.6f} s + {span} s refused: {err}") from err
            if not finite:
                raise PlantError(f"predicted state non-finite at t={t:.6f} s + {span:.6f} s (tau={tau.tolist()})")
            return out[0], out[1]
        fd = self.model.forward_dynamics
        a0 = fd(q, dq, tau - self.disturbance_at(t))
        a1 = fd(q + span * (dq + (0.5 * span) * a0), dq + span * a0, tau - self.disturbance_at(t + span))
        return q + span * (dq + (span / 6.0) * (2.0 * a0 + a1)), dq + (0.5 * span) * (a0 + a1)

    def advance_to(self, t_target: float, tau: Sequence[float] | np.ndarray) -> None:
        """Hold τ from the current time until ``t_target``.

        :raises PlantError: t_target before the current time, or as :meth:`advance`.
        """
        duration = t_target - self._t
        if not (math.isfinite(duration) and duration >= -1e-12):
            raise PlantError(f"t_target {t_target} is before the plant time {self._t}")
        self.advance(tau, max(duration, 0.0))
        self._t = float(t_target)

    def advance(self, tau: Sequence[float] | np.ndarray, duration: float, *, method: str | None = None) -> None:
        """Hold τ [N·m] for ``duration`` [s]: ceil(duration/substep_s) equal sub-steps
        (classical RK4, or with ``method="ab4"`` RK4 for the first three and Adams–Bashforth
        for the rest, see :meth:`_integrate_ab4`). ``method`` overrides the plant's own for
        this call.

        The state is committed only if it stays finite.
        :raises PlantError: non-finite or wrong-size τ, negative duration, non-finite result.
        """
        if type(tau) is np.ndarray and tau.dtype == np.float64 and tau.shape == self._shape and _finite(tau):
            tau = tau.copy()  # the hot path (simulator, emulator): a finite float vector already
        else:
            tau = _as_vector("tau", tau, self.n_joints)
        if not (math.isfinite(duration) and duration >= 0.0):
            raise PlantError(f"duration must be finite and >= 0, got {duration}")
        if duration == 0.0:
            return
        n_sub = max(1, math.ceil(duration / self.substep_s - 1e-9))
        h = duration / n_sub
        if method is not None and method not in INTEGRATORS:
            raise PlantError(f"method must be one of {', '.join(INTEGRATORS)}, got {method!r}")
        ab4 = (method or self.method) == "ab4" and n_sub > 3
        if self._native is not None:
            final, finite = self._integrate_native(tau, h, n_sub, ab4)
        else:
            inputs = self._stage_inputs(tau, h, n_sub)
            if ab4:
                final = self._integrate_ab4(self._q, self._dq, tau, inputs, h, n_sub)
            else:
                final = self._integrate(self._q, self._dq, tau, inputs, h, n_sub)
            finite = _finite(final)
        if not finite:
            q, dq = final[0], final[1]
            raise PlantError(
                f"plant state became non-finite between t={self._t:.6f} s and t={self._t + duration:.6f} s "
                f"(q={q.tolist()}, dq={dq.tolist()}, tau={tau.tolist()})"
            )
        self._q, self._dq = final[0].copy(), final[1].copy()
        self._t += duration

    def _stage_inputs(self, tau: np.ndarray, h: float, n_sub: int) -> np.ndarray | None:
        """τ − D at the 2·n_sub + 1 half-step instants, or None when there is no disturbance.

        The result may be a reused buffer: valid until the next call.
        """
        if self.disturbance is None:
            return None
        key = (h, n_sub)
        entry = self._input_cache.get(key)
        if entry is None:  # a few keys in the simulator (t_target - t rounds to 2-3 values of h)
            buf = np.empty((2 * n_sub + 1, self.n_joints))
            entry = (0.5 * h * np.arange(2 * n_sub + 1), buf,
                     [(buf[2 * k], buf[2 * k + 1], buf[2 * k + 2]) for k in range(n_sub)])
            if len(self._input_cache) >= 8:  # the realtime emulator's durations vary: stay small
                del self._input_cache[next(iter(self._input_cache))]
            self._input_cache[key] = entry
        half_steps, self._input_buf, self._input_triples = entry
        times = self._t + half_steps
        if type(self.disturbance) is ScenarioDisturbance:  # known finite: no check, no temporaries
            return self.disturbance.inputs_into(tau, times, self._input_buf)
        sample = getattr(self.disturbance, "sample", None)
        if sample is not None:
            d = np.asarray(sample(times), dtype=float)
        else:
            d = np.array([self.disturbance(float(t)) for t in times], dtype=float)
        if d.shape != (times.size, self.n_joints) or not np.all(np.isfinite(d)):
            raise PlantError(f"disturbance must give {self.n_joints} finite values per instant, got shape {d.shape}")
        return tau - d

    def _triples(self, tau: np.ndarray, inputs: np.ndarray | None, n_sub: int) -> list[tuple[np.ndarray, ...]]:
        """(u at the start, middle and end of each sub-step): views made once per (h, n_sub)
        when ``inputs`` is the reused buffer of :meth:`_stage_inputs`."""
        if inputs is None:
            return [(tau, tau, tau)] * n_sub
        if inputs is self._input_buf:
            return self._input_triples
        return [(inputs[2 * k], inputs[2 * k + 1], inputs[2 * k + 2]) for k in range(n_sub)]

    def _integrate_native(self, tau: np.ndarray, h: float, n_sub: int, ab4: bool) -> tuple[np.ndarray, bool]:
        """The same sub-steps and stage inputs in the compiled loops; returns the final [q, v]
        (a reused buffer) and whether it is finite (checked there)."""
        run = self._native.ab4 if ab4 else self._native.rk4
        try:
            finite = run(self._native_model, self._q, self._dq, tau, self._t, h, n_sub, self._native_out)
        except ValueError as err:
            raise PlantError(f"ABA failed at t={self._t:.6f} s: {err}") from err
        return self._native_out, finite

    def _integrate(
        self, q: np.ndarray, v: np.ndarray, tau: np.ndarray, inputs: np.ndarray | None, h: float, n_sub: int
    ) -> np.ndarray:
        """Classical RK4 on (q, q̇), with every stage state one small matrix product.

        The basis B = [q, v, a1, a2, a3, a4] (rows; a_k the stage accelerations from ABA) makes
        each RK4 stage a fixed linear combination (see :func:`_rk4_coefficients`), so a
        sub-step costs four ABA calls and four 2×6 @ 6×n products instead of ~25 array ops.
        Two bases alternate: the update of one sub-step is written straight into the (q, v)
        rows of the other. Returns the final [q, v] (a view into the workspace).
        """
        aba, model, data, dot = pin.aba, self._pin_model, self._pin_data, np.dot
        c2, c3, c4, cf = _rk4_coefficients(h)
        (b0, b1), (s2, s3, s4) = self._bases, self._stages
        b0[0] = q
        b0[1] = v
        b0[2:] = 0.0  # a failed (non-finite) advance must not leak NaN through 0·NaN
        b1[2:] = 0.0
        s2q, s2v, s3q, s3v, s4q, s4v = self._stage_views
        sides = self._sides
        try:
            for (u0, um, u1), (basis, bq, bv, nxt) in zip(self._triples(tau, inputs, n_sub), cycle(sides)):
                basis[2] = aba(model, data, bq, bv, u0)
                dot(c2, basis, out=s2)
                basis[3] = aba(model, data, s2q, s2v, um)
                dot(c3, basis, out=s3)
                basis[4] = aba(model, data, s3q, s3v, um)
                dot(c4, basis, out=s4)
                basis[5] = aba(model, data, s4q, s4v, u1)
                dot(cf, basis, out=nxt)
        except (ValueError, RuntimeError) as err:
            raise PlantError(f"ABA failed at t={self._t:.6f} s: {err}") from err
        return sides[n_sub & 1][0][0:2]

    def _integrate_ab4(
        self, q: np.ndarray, v: np.ndarray, tau: np.ndarray, inputs: np.ndarray | None, h: float, n_sub: int
    ) -> np.ndarray:
        """RK4 for the first three sub-steps, then 4-step Adams–Bashforth (order 4) on (q, q̇).

        x_{n+1} = x_n + h/24·(55 f_n − 59 f_{n−1} + 37 f_{n−2} − 9 f_{n−3}),  f = (q̇, q̈),
        one ABA call per sub-step instead of four. The history is restarted in every call
        (the held torque changes between calls; f is smooth only within a hold), from the
        RK4 sub-steps' own first stages, so n_sub = 10 costs 3·4 + 7 = 19 ABA calls instead of
        40. Same sub-step h as RK4 (ISMC.md: ≤ 0.1 ms); its accuracy against RK4 is checked in
        tests/test_arm.py.
        """
        aba, model, data, dot = pin.aba, self._pin_model, self._pin_data, np.dot
        c2, c3, c4, cf = _rk4_coefficients(h)
        ab = _ab4_coefficients(h)
        (b0, b1), (s2, s3, s4) = self._bases, self._stages
        b0[0] = q
        b0[1] = v
        b0[2:] = 0.0
        b1[2:] = 0.0
        s2q, s2v, s3q, s3v, s4q, s4v = self._stage_views
        hist, hv, ha, hstate, hq, hv_now, out = self._ab_views
        sides = self._sides
        triples = self._triples(tau, inputs, n_sub)
        try:
            for (u0, um, u1), (basis, bq, bv, nxt), hv_k, ha_k in zip(triples[:3], sides * 2, hv, ha):
                a1 = basis[2] = aba(model, data, bq, bv, u0)
                hv_k[...] = bv
                ha_k[...] = a1
                dot(c2, basis, out=s2)
                basis[3] = aba(model, data, s2q, s2v, um)
                dot(c3, basis, out=s3)
                basis[4] = aba(model, data, s3q, s3v, um)
                dot(c4, basis, out=s4)
                basis[5] = aba(model, data, s4q, s4v, u1)
                dot(cf, basis, out=nxt)
            hstate[...] = sides[1][0][0:2]  # after three sub-steps the state is in basis 1
            slots = islice(cycle(zip(hv, ha, ab)), 3, None)  # ring slots 3, 0, 1, 2, 3, ...
            for (u0, _, _), (hv_k, ha_k, ab_k) in zip(triples[3:], slots):
                hv_k[...] = hv_now
                ha_k[...] = aba(model, data, hq, hv_now, u0)
                dot(ab_k, hist, out=out)
                hstate += out
        except (ValueError, RuntimeError) as err:
            raise PlantError(f"ABA failed at t={self._t:.6f} s: {err}") from err
        return hstate

    def energy(self) -> float:
        """Kinetic + gravitational potential energy of the current state [J]."""
        m = self.model
        return m.kinetic_energy(self._q, self._dq) + m.potential_energy(self._q)
