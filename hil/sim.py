"""Offline simulation: a scenario's arm under a named controller, without CAN.

The same :class:`virtual_bus.arm.ArmPlant` the plant emulator runs and the same controller
objects the HIL loop steps (built by :func:`controller.registry.make_controller`), joined by a
zero-order hold at the control rate: at tick k the controller sees (q, q̇) at t_k and its
torque is held over [t_k, t_k+1) while the plant integrates in sub-steps of at most 0.1 ms.

What the wire adds in the HIL loop can be switched on so the fidelity comparison is honest
(:class:`SimOptions`): a delay of whole periods between measurement and applied torque, and
quantization of positions, velocities and torques (encoder counts, PDO/MIT resolutions).
Everything is deterministic: the same inputs give bit-identical results.
"""
from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller.base import Measurement
from controller.errors import ControllerError
from controller.model import RobotModel
from controller.registry import make_controller, params_dict, with_loop_delay
from hil.errors import HilError
from hil.plant_main import build_plant, scenario_reference
from hil.scenario import Scenario, load_scenario
from virtual_bus.arm import INTEGRATORS
from virtual_bus.errors import VirtualBusError

Override = float | list[float] | str


class SimError(HilError):
    """A simulation cannot be set up: unknown controller, bad --set key or value, bad option."""

    exit_code = 2


@dataclass(frozen=True)
class SimOptions:
    """How the run departs from the ideal sampled loop (defaults: none of the wire's effects).

    delay_periods: torque computed at tick k is applied over tick k + delay_periods (zero before).
    q_quantum / dq_quantum / tau_quantum: measurement and command resolution [rad, rad/s, N·m]
      per joint or one for all (0 = none): values are rounded to the nearest multiple.
    torque_limit: applied torque is clipped to ±this [N·m] (None: the plant URDF's effort limits,
      what the drives would enforce).
    duration_s: None = the scenario's; substep_s: None = the scenario's plant sub-step.
    integrator: the plant's method (virtual_bus.arm.INTEGRATORS): "rk4" (ISMC.md's RK4 on ABA,
      the default and what the plant emulator runs) or "ab4" (same sub-step, RK4 start then
      Adams–Bashforth: 19 instead of 40 ABA calls per 1 ms tick; per-tick difference from RK4
      ~1e-11 rad/s; accuracy against RK4 in tests/test_arm.py and tests/test_sim.py).
    native: the plant's sub-steps in the compiled loops (virtual_bus.arm_native): None = where
      they are built, False = the Python loops (same numbers to rounding), True = required.
    """

    duration_s: float | None = None
    delay_periods: int = 0
    q_quantum: float | Sequence[float] = 0.0
    dq_quantum: float | Sequence[float] = 0.0
    tau_quantum: float | Sequence[float] = 0.0
    torque_limit: float | Sequence[float] | None = None
    substep_s: float | None = None
    integrator: str = "rk4"
    native: bool | None = None

    def __post_init__(self) -> None:
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise SimError(f"duration must be finite and > 0 s, got {self.duration_s}")
        if not (isinstance(self.delay_periods, int) and 0 <= self.delay_periods <= 100):
            raise SimError(f"delay_periods must be an integer in [0, 100], got {self.delay_periods!r}")
        if self.substep_s is not None and not (1e-6 <= self.substep_s <= 1e-4):
            raise SimError(f"substep_s must be in [1e-6, 1e-4] s (ISMC.md: plant step <= 0.1 ms), got {self.substep_s}")
        if self.integrator not in INTEGRATORS:
            raise SimError(f"integrator must be one of {', '.join(INTEGRATORS)}, got {self.integrator!r}")
        for name in ("q_quantum", "dq_quantum", "tau_quantum"):
            arr = np.asarray(getattr(self, name), dtype=float)
            if not (np.all(np.isfinite(arr)) and np.all(arr >= 0.0)):
                raise SimError(f"{name} must be finite and >= 0, got {getattr(self, name)!r}")

    def to_dict(self) -> dict[str, Any]:
        def plain(v: Any) -> Any:
            return v if v is None or isinstance(v, (int, float)) else [float(x) for x in v]

        return {"delay_periods": self.delay_periods, "q_quantum": plain(self.q_quantum),
                "dq_quantum": plain(self.dq_quantum), "tau_quantum": plain(self.tau_quantum),
                "torque_limit": plain(self.torque_limit)}


@dataclass(frozen=True, eq=False)
class SimResult:
    """Time series (one row per control tick) and the run's description.

    tau is the torque the controller commanded (after the torque limit, before delay and
    quantization): what the HIL loop records as tau_cmd and what the metrics judge.
    """

    scenario: str
    controller: str
    label: str
    params: dict[str, object]
    dt: float
    t: np.ndarray
    q: np.ndarray
    q_d: np.ndarray
    e: np.ndarray
    s: np.ndarray
    k: np.ndarray
    integral: np.ndarray
    tau: np.ndarray
    options: dict[str, Any]
    wall_s: float
    failure: str | None = None  # why the run stopped early (divergence), None if it completed
    metrics: dict[str, Any] = field(default_factory=dict)

    @property
    def n_joints(self) -> int:
        return int(self.q.shape[1])

    def to_json(self) -> dict[str, Any]:
        """The `hil sim --json` object."""
        return {
            "metrics": self.metrics, "params": self.params, "controller": self.controller, "label": self.label,
            "scenario": self.scenario,
            "sim": {"dt": self.dt, "duration_s": float(self.t[-1] + self.dt) if self.t.size else 0.0,
                    "ticks": int(self.t.size), **self.options},
            "failure": self.failure, "wall_s": self.wall_s,
        }


def json_safe(value: Any) -> Any:
    """NaN/inf -> None (strict JSON), recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


# --- --set parsing ---------------------------------------------------------------------------


def parse_value(text: str) -> Override:
    """'5' -> 5.0; '5,6,7' -> [5, 6, 7]; anything else (e.g. 'window') stays a string."""
    parts = [p.strip() for p in text.split(",")]
    try:
        numbers = [float(p) for p in parts]
    except ValueError:
        if len(parts) > 1:
            raise SimError(f"value {text!r} mixes numbers and words (per-joint values are comma-separated numbers)") from None
        return text.strip()
    return numbers[0] if len(numbers) == 1 else numbers


def parse_sets(items: Sequence[str]) -> dict[str, Override]:
    """['lambda=5', 'K0=5,6'] -> {'lambda': 5.0, 'K0': [5.0, 6.0]}.

    :raises SimError: an item without '=', an empty key or value, a key given twice.
    """
    out: dict[str, Override] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key or not value:
            raise SimError(f"--set {item!r}: expected key=value, e.g. lambda=5 or K0=5,5,3")
        if key in out:
            raise SimError(f"--set {key}: given twice")
        out[key] = parse_value(value)
    return out


# --- building and running --------------------------------------------------------------------


def controller_overrides(scenario: Scenario, name: str | None, sets: Mapping[str, Override]) -> tuple[str, dict[str, Override]]:
    """The controller name and its overrides: the scenario's [controller] params apply to the
    scenario's own controller only; --set values win over them."""
    chosen = name or scenario.controller
    base = dict(scenario.controller_params) if chosen == scenario.controller else {}
    return chosen, {**base, **dict(sets)}


def build_controller(scenario: Scenario, name: str, overrides: Mapping[str, Override]) -> Any:
    """The controller on the scenario's own model estimate (URDF + mass scale), for dt.

    :raises SimError: unknown controller, key it does not take, bad value (message from the registry).
    """
    try:
        model = RobotModel.from_urdf(scenario.model_urdf, mass_scale=scenario.model_mass_scale)
        return make_controller(name, model, scenario.dt, overrides)
    except ControllerError as err:
        raise SimError(str(err)) from err


def _per_joint(name: str, value: float | Sequence[float] | None, n: int) -> np.ndarray | None:
    if value is None:
        return None
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.full(n, arr[0])
    if arr.size != n:
        raise SimError(f"{name} has {arr.size} values; the scenario has {n} joints (give 1 or {n})")
    return arr


def _quantize(x: np.ndarray, quantum: np.ndarray | None) -> np.ndarray:
    if quantum is None:
        return x
    return np.where(quantum > 0.0, np.round(x / np.where(quantum > 0.0, quantum, 1.0)) * quantum, x)


def run_sim(scenario: Scenario | str, controller: str | None = None, overrides: Mapping[str, Override] | None = None,
            options: SimOptions | None = None, *, label: str | None = None, metrics: bool = True) -> SimResult:
    """Simulate ``scenario`` under ``controller`` (default: the scenario's) with ``overrides``.

    A run whose plant or controller stops producing finite numbers ends early with
    ``failure`` set; the series and metrics then cover what ran.
    :raises SimError: bad controller name, parameter, option or scenario.
    """
    s = load_scenario(scenario) if isinstance(scenario, str) else scenario
    opts = options or SimOptions()
    name, params_in = controller_overrides(s, controller, overrides or {})
    try:
        params_in = with_loop_delay(name, params_in, max(1, opts.delay_periods))  # as hil.config does
    except ControllerError:
        pass  # build_controller below names the unknown controller
    ctrl = build_controller(s, name, params_in)
    try:
        plant = build_plant(s, native=opts.native)
    except VirtualBusError as err:
        raise SimError(str(err)) from err
    if opts.substep_s is not None:
        plant.substep_s = float(opts.substep_s)
    plant.method = opts.integrator
    n, dt = s.n_joints, s.dt
    reference = scenario_reference(s)
    duration = opts.duration_s if opts.duration_s is not None else s.duration_s
    ticks = max(1, int(round(duration / dt)))
    limit = _per_joint("torque_limit", opts.torque_limit, n)
    if limit is None:
        limit = plant.model.effort_limits
    q_quantum = _per_joint("q_quantum", opts.q_quantum, n) if np.any(np.asarray(opts.q_quantum)) else None
    dq_quantum = _per_joint("dq_quantum", opts.dq_quantum, n) if np.any(np.asarray(opts.dq_quantum)) else None
    tau_quantum = _per_joint("tau_quantum", opts.tau_quantum, n) if np.any(np.asarray(opts.tau_quantum)) else None

    tau_rows = np.full((ticks, n), np.nan)
    measured, states = [], []  # per tick: fresh arrays (a controller's state is immutable), stacked once at the end
    t_axis = np.arange(ticks) * dt
    refs = reference.table(t_axis)  # the same numbers as reference.at(t) tick by tick
    neg_limit = -limit
    pending = [np.zeros(n)] * opts.delay_periods  # torques on their way to the drives
    state = ctrl.initial_state()
    step, advance_to, maximum, minimum = ctrl.step, plant.advance_to, np.maximum, np.minimum
    failure: str | None = None
    started = time.perf_counter()
    done = ticks
    for k in range(ticks):
        q, dq = plant.q, plant.dq
        ref = refs[k]
        meas = Measurement(q if q_quantum is None else _quantize(q, q_quantum),
                           dq if dq_quantum is None else _quantize(dq, dq_quantum))
        try:
            tau_ctrl, state = step(state, meas, ref, dt)
        except ControllerError as err:
            failure, done = f"controller failed at t={float(t_axis[k]):.4f} s: {err}", k
            break
        if not all(map(math.isfinite, tau_ctrl.tolist())):  # np.isfinite(...).all(), without its wrapper
            failure, done = f"controller torque became non-finite at t={float(t_axis[k]):.4f} s", k
            break
        tau_cmd = tau_rows[k]  # np.clip(tau_ctrl, -limit, limit), without its Python wrapper
        maximum(tau_ctrl, neg_limit, out=tau_cmd)
        minimum(tau_cmd, limit, out=tau_cmd)
        measured.append(q)
        states.append(state)
        if pending:
            pending.append(tau_cmd)
            tau_cmd = pending.pop(0)
        try:
            advance_to((k + 1) * dt, tau_cmd if tau_quantum is None else _quantize(tau_cmd, tau_quantum))
        except VirtualBusError as err:
            failure, done = f"plant diverged: {err}", k + 1
            break
    wall = time.perf_counter() - started
    series = _series(measured, states, refs[:done], tau_rows[:done], n)
    result = SimResult(
        scenario=s.name, controller=name, label=label or name, params=params_dict(ctrl), dt=dt, t=t_axis[:done],
        options={**opts.to_dict(), "substep_s": plant.substep_s, "integrator": plant.method,
                 "plant_backend": plant.backend, "torque_limit": [float(x) for x in limit]},
        wall_s=wall, failure=failure, **series,
    )
    if metrics:
        object.__setattr__(result, "metrics", sim_metrics(result, s.steady_after_s))
    return result


def _series(measured: list[np.ndarray], states: list[Any], refs: Sequence[Any], tau: np.ndarray,
            n: int) -> dict[str, np.ndarray]:
    """The run's per-tick rows as (ticks, n) arrays; a tick that failed before its state has NaN."""
    def stack(rows: list[np.ndarray]) -> np.ndarray:
        out = np.full((tau.shape[0], n), np.nan)
        if rows:
            out[:len(rows)] = rows
        return out

    return {"q": stack(measured), "q_d": stack([r.q for r in refs]), "e": stack([st.e for st in states]),
            "s": stack([st.s for st in states]), "k": stack([st.k for st in states]),
            "integral": stack([st.integral for st in states]), "tau": tau}


def sim_metrics(result: SimResult, steady_after_s: float) -> dict[str, Any]:
    """ISMC.md's metrics of a run (controller.metrics, the same function the demo uses)."""
    from controller.metrics import compute_metrics

    if result.t.size < 2:
        return {}
    return compute_metrics(result.t, result.e, result.tau, result.k, steady_after_s=steady_after_s)
