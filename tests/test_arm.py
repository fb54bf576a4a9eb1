"""ArmPlant: physics (energy, equilibrium, RK4 order), ZOH/sub-steps, disturbance, errors.

Every test runs on both backends: the Python sub-step loops and the compiled ones
(virtual_bus.arm_native; skipped where they are not built). tests/test_arm_native.py compares
the two directly.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import _analytic2dof as ana
from controller.model import RobotModel
from virtual_bus import arm_native
from virtual_bus.arm import ArmPlant
from virtual_bus.disturbance import ScenarioDisturbance
from virtual_bus.errors import PlantError, VirtualBusError

URDF = Path(__file__).resolve().parent.parent / "configs" / "urdf"


@pytest.fixture(autouse=True, params=["python", "native"])
def backend(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """The plants a test builds use this backend (HIL_PLANT_NATIVE, read at construction)."""
    if request.param == "native" and not arm_native.available():
        pytest.skip("virtual_bus._arm_native is not built (no C++17 compiler when the package was installed)")
    monkeypatch.setenv("HIL_PLANT_NATIVE", "1" if request.param == "native" else "0")
    return request.param


@pytest.fixture(scope="module")
def paper() -> RobotModel:
    return RobotModel.from_urdf(URDF / "paper2dof.urdf")


def test_free_double_pendulum_conserves_energy(paper: RobotModel) -> None:
    plant = ArmPlant(paper, [0.3, 0.5], [0.0, 0.0])
    e0 = ana.energy(plant.q, plant.dq)
    drift = 0.0
    for _ in range(200):  # 2 s of a chaotic swing, tau = 0
        plant.advance([0.0, 0.0], 0.01)
        drift = max(drift, abs(ana.energy(plant.q, plant.dq) - e0))
    assert np.abs(plant.dq).max() > 3.0  # it really moved
    assert drift < 1e-7 * abs(e0)
    assert plant.energy() == pytest.approx(ana.energy(plant.q, plant.dq), rel=1e-12)


def test_gravity_compensation_holds_the_arm_still(paper: RobotModel) -> None:
    q0 = np.array([0.7, -1.2])
    plant = ArmPlant(paper, q0, [0.0, 0.0])
    plant.advance(ana.gravity(q0), 1.0)
    np.testing.assert_allclose(plant.q, q0, atol=1e-9)
    np.testing.assert_allclose(plant.dq, 0.0, atol=1e-9)
    # 1 % less torque than gravity needs: the arm sags.
    plant.advance(0.99 * ana.gravity(q0), 0.5)
    assert np.abs(plant.q - q0).max() > 1e-3


def test_rk4_is_fourth_order(paper: RobotModel) -> None:
    def final(substep: float) -> np.ndarray:
        plant = ArmPlant(paper, [0.3, 0.5], [1.0, -2.0], substep_s=substep)
        plant.advance([1.0, 0.5], 0.2)
        return np.concatenate([plant.q, plant.dq])

    exact = final(1e-5)
    err_h, err_h2 = (np.abs(final(h) - exact).max() for h in (4e-3, 2e-3))
    assert 12.0 < err_h / err_h2 < 20.0  # 2^4 = 16


def test_duration_is_split_into_equal_substeps(paper: RobotModel) -> None:
    a = ArmPlant(paper, [0.3, 0.5], [1.0, -2.0], substep_s=1e-4)
    b = ArmPlant(paper, [0.3, 0.5], [1.0, -2.0], substep_s=1e-4)
    a.advance([1.0, 0.5], 1e-3)  # 10 sub-steps of 1e-4
    for _ in range(10):
        b.advance([1.0, 0.5], 1e-4)
    np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-14)
    np.testing.assert_allclose(a.dq, b.dq, rtol=0, atol=1e-13)
    c = ArmPlant(paper, [0.3, 0.5], [1.0, -2.0], substep_s=4.5e-4)  # 1 ms -> 3 steps of 1/3 ms
    d = ArmPlant(paper, [0.3, 0.5], [1.0, -2.0], substep_s=1e-3 / 3)
    c.advance([1.0, 0.5], 1e-3)
    d.advance([1.0, 0.5], 1e-3)
    np.testing.assert_array_equal(c.q, d.q)
    assert a.t == pytest.approx(1e-3) and c.t == pytest.approx(1e-3)


def test_zero_order_hold_differs_from_a_ramp(paper: RobotModel) -> None:
    """The torque is held over the whole duration, not interpolated."""
    held = ArmPlant(paper, [0.3, 0.5], [0.0, 0.0])
    held.advance([5.0, 0.0], 0.01)
    split = ArmPlant(paper, [0.3, 0.5], [0.0, 0.0])
    split.advance([5.0, 0.0], 0.005)
    split.advance([0.0, 0.0], 0.005)
    assert np.abs(held.q - split.q).max() > 1e-6


def test_scenario_disturbance_values() -> None:
    d = ScenarioDisturbance.ismc(3)
    for t in (0.0, 1.3, 4.999, 5.0, 7.2):
        step = 0.5 if t >= 5.0 else 0.0
        expected = [np.sin(2.0 * t) + step, np.sin(2.5 * t + 1.0) + step, np.sin(3.0 * t + 2.0) + step]
        np.testing.assert_allclose(d(t), expected, atol=1e-15)
    times = np.array([0.0, 1.3, 4.999, 5.0, 7.2])
    np.testing.assert_allclose(d.sample(times), np.array([d(t) for t in times]), atol=1e-15)


def test_disturbance_enters_as_minus_torque(paper: RobotModel) -> None:
    """M q̈ + C q̇ + g + D = τ: a constant D is the same as τ − D; a callable without sample() works."""
    const = np.array([0.7, -0.3])
    with_d = ArmPlant(paper, [0.3, 0.5], [1.0, 0.0], disturbance=lambda t: const)
    shifted = ArmPlant(paper, [0.3, 0.5], [1.0, 0.0])
    for _ in range(20):
        with_d.advance([2.0, 1.0], 1e-3)
        shifted.advance(np.array([2.0, 1.0]) - const, 1e-3)
    np.testing.assert_allclose(with_d.q, shifted.q, atol=1e-13)
    np.testing.assert_allclose(with_d.disturbance_at(0.3), const)


def test_time_varying_disturbance_is_sampled_at_stage_times(paper: RobotModel) -> None:
    """Sampled and per-call disturbances give the same trajectory."""
    d = ScenarioDisturbance(2.0, 30.0, 5.0, 1.0, 0.0, 5.0, 2)
    a = ArmPlant(paper, [0.3, 0.5], [0.0, 0.0], disturbance=d)
    b = ArmPlant(paper, [0.3, 0.5], [0.0, 0.0], disturbance=lambda t: d(t))
    for _ in range(50):
        a.advance([1.0, 0.0], 1e-3)
        b.advance([1.0, 0.0], 1e-3)
    np.testing.assert_allclose(a.q, b.q, atol=1e-14)


def test_advance_to_lands_on_the_target_time(paper: RobotModel) -> None:
    plant = ArmPlant(paper, [0.3, 0.5], [0.0, 0.0])
    for k in range(1, 101):
        plant.advance_to(k * 1e-3, [0.0, 0.0])
    assert plant.t == 0.1
    with pytest.raises(PlantError, match="before the plant time"):
        plant.advance_to(0.05, [0.0, 0.0])


def test_bad_inputs_raise_and_leave_the_state_alone(paper: RobotModel) -> None:
    plant = ArmPlant(paper, [0.3, 0.5], [0.0, 0.0])
    with pytest.raises(PlantError, match="tau must be finite"):
        plant.advance([np.nan, 0.0], 1e-3)
    with pytest.raises(PlantError, match="tau must have 2 values, got 3"):
        plant.advance([0.0, 0.0, 0.0], 1e-3)
    with pytest.raises(PlantError, match="duration must be finite and >= 0"):
        plant.advance([0.0, 0.0], -1e-3)
    with pytest.raises(PlantError, match="non-finite"):
        plant.advance([1e308, 1e308], 1e-3)
    assert isinstance(PlantError("x"), VirtualBusError)
    np.testing.assert_array_equal(plant.q, [0.3, 0.5])
    assert plant.t == 0.0
    plant.advance([0.0, 0.0], 1e-3)  # a failed advance leaves no NaN behind
    assert np.all(np.isfinite(plant.q))
    with pytest.raises(PlantError, match="substep_s"):
        ArmPlant(paper, [0.0, 0.0], [0.0, 0.0], substep_s=0.0)
    with pytest.raises(PlantError, match="q0 must have 2 values"):
        ArmPlant(paper, [0.0], [0.0, 0.0])


def test_state_attributes_are_copies(paper: RobotModel) -> None:
    plant = ArmPlant(paper, [0.3, 0.5], [0.0, 0.0])
    q = plant.q
    q[0] = 99.0
    assert plant.q[0] == 0.3


# --- the fast paths: same numbers as the plain code, and the Adams–Bashforth option -----------


def test_scenario_disturbance_inputs_into_is_tau_minus_sample_bit_for_bit() -> None:
    d = ScenarioDisturbance.ismc(3)
    tau = np.array([0.3, -1.2, 2.5])
    for t0 in (0.0, 4.9995, 5.0, 7.3):  # before, across and after the step at 5 s
        times = t0 + 0.5e-4 * np.arange(21)
        out = np.empty((21, 3))
        np.testing.assert_array_equal(d.inputs_into(tau, times, out), tau - d.sample(times))


def _fine_rk4(model: RobotModel, q, dq, tau, duration: float, t0: float, disturbance=None) -> ArmPlant:
    ref = ArmPlant(model, q, dq, substep_s=1e-6, disturbance=disturbance, t0=t0)
    ref.advance(tau, duration)
    return ref


@pytest.mark.parametrize("urdf, dist", [("paper2dof.urdf", None), ("arm3dof_load.urdf", ScenarioDisturbance.ismc(3))])
def test_ab4_matches_rk4_to_the_roundoff_scale_over_a_tick(urdf: str, dist: ScenarioDisturbance | None) -> None:
    """The "ab4" option (RK4 start, then 4-step Adams–Bashforth, same 0.1 ms sub-step, 19 ABA
    calls per 1 ms instead of 40) against RK4 at 1 µs as the reference, from fast states.
    RK4 at 0.1 ms sits at roundoff (measured <= 5e-14 rad, 5e-13 rad/s); ab4 stays within
    5e-12 rad and 1e-9 rad/s (measured 8e-13 rad, 2.6e-10 rad/s from random states at up to
    5 rad/s; ~1e-11 rad/s along the scenarios' runs), far below an encoder count (4e-5 rad)."""
    model = RobotModel.from_urdf(URDF / urdf)
    n = model.n_joints
    rng = np.random.default_rng(1)
    worst_rk4, worst_ab4 = np.zeros(2), np.zeros(2)
    for _ in range(20):
        q, dq = rng.uniform(-2.0, 2.0, n), rng.uniform(-5.0, 5.0, n)
        tau, t0 = rng.uniform(-5.0, 5.0, n), float(rng.uniform(0.0, 10.0))
        ref = _fine_rk4(model, q, dq, tau, 1e-3, t0, dist)
        for method, worst in (("rk4", worst_rk4), ("ab4", worst_ab4)):
            p = ArmPlant(model, q, dq, disturbance=dist, t0=t0, method=method)
            p.advance(tau, 1e-3)
            np.maximum(worst, [np.abs(p.q - ref.q).max(), np.abs(p.dq - ref.dq).max()], out=worst)
    assert worst_rk4[0] < 1e-13 and worst_rk4[1] < 1e-12
    assert worst_ab4[0] < 5e-12 and worst_ab4[1] < 1e-9
    # and it is really a 4th-order method, not RK4 under another name: at a 10x coarser
    # sub-step its error grows by ~1e4 (lower order would show ~1e2-1e3)
    q, dq, tau = np.array([0.3, 0.5] + [0.2] * (n - 2)), np.full(n, 3.0), np.full(n, 1.0)
    ref = _fine_rk4(model, q, dq, tau, 2e-2, 0.0, dist)
    errs = []
    for h in (1e-3, 1e-4 * 10 ** 0.5):
        p = ArmPlant(model, q, dq, substep_s=h, disturbance=dist, method="ab4")
        p.advance(tau, 2e-2)
        errs.append(np.abs(p.dq - ref.dq).max())
    assert 10 ** 1.5 < errs[0] / errs[1] < 10 ** 2.4  # h ratio 10^0.5: order 4 gives 10^2


def test_ab4_below_four_substeps_is_rk4_and_needs_a_known_method(paper: RobotModel) -> None:
    a = ArmPlant(paper, [0.3, 0.5], [1.0, -2.0], method="rk4")
    b = ArmPlant(paper, [0.3, 0.5], [1.0, -2.0], method="ab4")
    a.advance([1.0, 0.5], 3e-4)
    b.advance([1.0, 0.5], 3e-4)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.dq, b.dq)
    with pytest.raises(PlantError, match="method"):
        ArmPlant(paper, [0.0, 0.0], [0.0, 0.0], method="euler")


def test_advance_takes_another_method_for_one_call(paper: RobotModel) -> None:
    """The realtime emulator integrates a long catch-up with ab4 on an rk4 plant: that call is
    bit for bit an ab4 plant's, the next one is rk4 again, and an unknown method is refused."""
    rk4 = ArmPlant(paper, [0.3, 0.5], [1.0, -2.0])
    ab4 = ArmPlant(paper, [0.3, 0.5], [1.0, -2.0], method="ab4")
    ref = ArmPlant(paper, [0.3, 0.5], [1.0, -2.0])
    rk4.advance([1.0, 0.5], 0.02, method="ab4")
    ab4.advance([1.0, 0.5], 0.02)
    ref.advance([1.0, 0.5], 0.02)
    np.testing.assert_array_equal(rk4.q, ab4.q)
    np.testing.assert_array_equal(rk4.dq, ab4.dq)
    assert not np.array_equal(rk4.q, ref.q)  # a different integrator, within roundoff of it
    np.testing.assert_allclose(rk4.q, ref.q, atol=1e-9)
    ref.reset(rk4.q, rk4.dq)
    rk4.advance([0.2, 0.1], 1e-3)
    ref.advance([0.2, 0.1], 1e-3)
    np.testing.assert_array_equal(rk4.q, ref.q)
    with pytest.raises(PlantError, match="method"):
        rk4.advance([0.2, 0.1], 1e-3, method="euler")


def test_ab4_non_finite_result_raises_and_keeps_the_state(paper: RobotModel) -> None:
    plant = ArmPlant(paper, [0.3, 0.5], [0.0, 0.0], method="ab4")
    with pytest.raises(PlantError, match="non-finite"):
        plant.advance([1e300, 1e300], 1e-3)
    np.testing.assert_array_equal(plant.q, [0.3, 0.5])
    plant.advance([0.0, 0.0], 1e-3)  # a later advance is clean (no NaN leaks from the workspace)
    assert np.all(np.isfinite(plant.q))


def test_cached_input_buffers_give_the_generic_path_bit_for_bit(paper: RobotModel) -> None:
    """The ScenarioDisturbance fast path of the Python loops (input buffers cached per (h, n_sub),
    evicted past 8 keys) against the same disturbance as a plain callable (sampled instant by
    instant, which the compiled loops leave to the Python ones)."""
    d = ScenarioDisturbance.ismc(2)
    fast = ArmPlant(paper, [0.3, 0.5], [1.0, -2.0], disturbance=d, t0=4.99, native=False)
    slow = ArmPlant(paper, [0.3, 0.5], [1.0, -2.0], disturbance=lambda t: d(t), t0=4.99)
    for k in range(40):  # 13 distinct durations (> 8 cache entries), across the step at 5 s
        duration = 1e-3 * (1 + (k * 7) % 13) / 3
        for plant in (fast, slow):
            plant.advance([0.5, -0.2], duration)
        np.testing.assert_array_equal(fast.q, slow.q)
        np.testing.assert_array_equal(fast.dq, slow.dq)
    assert fast.t > 5.0 and fast.backend == slow.backend == "python"
