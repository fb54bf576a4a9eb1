"""ismc_plus: parameters, one step by hand, invariants, and what it is for (payload, no runaway)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.base import Measurement, Reference
from controller.errors import ParameterError
from controller.ismc_plus import ISMCPlus, ISMCPlusParams
from controller.model import RobotModel
from controller.registry import allowed_keys, make_controller, params_dict
from hil.scenario import load_scenario
from hil.sim import SimOptions, run_sim

DT = 1e-3


@pytest.fixture(scope="module")
def model() -> RobotModel:
    s = load_scenario("arm3dof")
    return RobotModel.from_urdf(s.model_urdf, mass_scale=s.model_mass_scale)


def test_registered_with_its_keys(model):
    assert set(allowed_keys("ismc_plus")) >= {"lambda", "K0", "delta", "psi", "K_max", "omega_s", "omega_i", "z_max"}
    p = params_dict(make_controller("ismc_plus", model, DT, {"omega_s": 300.0}))
    assert p["omega_s"] == [300.0] * 3 and p["psi"] == pytest.approx([0.05] * 3) and p["I_max"] == pytest.approx([np.log(50)] * 3)
    assert params_dict(make_controller("ismc_plus", model, DT))["omega_s"] == pytest.approx([400.0] * 3)  # 0.4/dt


@pytest.mark.parametrize("kwargs, needle", [
    ({"lam": 0.0}, "lambda must be > 0"), ({"K0": 60.0}, "K_max must be > K0"), ({"omega_s": -1.0}, "omega_s must be > 0"),
    ({"omega_i": -1.0}, "omega_i must be >= 0"), ({"z_max": -1.0}, "z_max must be >= 0"),
    ({"I_min": 5.0}, "I_max must be > I_min"),
])
def test_parameter_errors_name_the_parameter(kwargs, needle):
    with pytest.raises(ParameterError, match=needle):
        ISMCPlusParams(**kwargs)


def test_omega_s_bounded_by_the_sampling_rate(model):
    with pytest.raises(ParameterError, match="omega_s must be < 1/dt = 1000"):
        ISMCPlus(model, ISMCPlusParams(omega_s=1000.0), DT)


def test_one_step_by_hand(model):
    ctrl = ISMCPlus(model, ISMCPlusParams(), DT)
    q, dq = np.array([0.1, -0.3, 0.9]), np.array([0.2, 0.0, -0.1])
    ref = Reference(q=np.array([0.1, -0.3, 0.895]), dq=np.array([0.2, 0.01, -0.1]), ddq=np.array([0.0, 1.0, 0.5]))
    tau, st1 = ctrl.step(ctrl.initial_state(), Measurement(q, dq), ref, DT)
    lam, e, de = 5.0, q - ref.q, dq - ref.dq
    s = de + lam * e
    M, C, g = model.dynamics(q, dq)
    tau_eq = M @ (ref.ddq - lam * de) + C @ (ref.dq - lam * e) + g
    integral = np.clip((np.abs(s) - 0.05) * DT, -2.0, np.log(50.0))
    K = np.minimum((1 + np.sign(np.abs(e) - 0.01)) * np.exp(np.abs(e)) + 5.0 + np.exp(integral), 50.0)
    lin = M @ (400.0 * s)
    z = np.where(np.abs(lin) < K, 50.0 * lin * DT, 0.0)
    np.testing.assert_allclose(st1.k, K)
    np.testing.assert_allclose(st1.z, z)
    np.testing.assert_allclose(tau, tau_eq - np.clip(lin, -K, K) - z)


def test_integrator_frozen_while_saturated(model):
    ctrl = ISMCPlus(model, ISMCPlusParams(), DT)
    q = np.array([0.0, -0.4, 0.8])
    ref = Reference(q=q - 1.0, dq=np.zeros(3), ddq=np.zeros(3))  # 1 rad error: |τ_lin| >> K on every joint
    _, st1 = ctrl.step(ctrl.initial_state(), Measurement(q, np.zeros(3)), ref, DT)
    np.testing.assert_array_equal(st1.z, np.zeros(3))


finite = st.floats(-1e6, 1e6, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(q=st.lists(st.floats(-3, 3), min_size=3, max_size=3), dq=st.lists(finite, min_size=3, max_size=3),
       qd=st.lists(finite, min_size=3, max_size=3), z0=st.lists(finite, min_size=3, max_size=3))
def test_gain_and_integrator_stay_bounded(model, q, dq, qd, z0):
    ctrl = ISMCPlus(model, ISMCPlusParams(), DT)
    state = ctrl.initial_state()
    state = type(state)(e=state.e, s=state.s, k=state.k, integral=state.integral, z=np.clip(np.array(z0), -20, 20))
    tau, st1 = ctrl.step(state, Measurement(np.array(q), np.array(dq) * 1e-3), Reference(np.array(qd), np.zeros(3), np.zeros(3)), DT)
    assert np.all(np.isfinite(tau))
    assert np.all(st1.k >= 5.0) and np.all(st1.k <= 50.0)
    assert np.all(np.abs(st1.z) <= 20.0)


def test_unknown_payload_no_steady_error_and_no_gain_runaway():
    """The reason the variant exists: on arm3dof_load the paper's ismc keeps ~0.1-0.4 rad of error
    with K at K_max; ismc_plus tracks and K comes back down to its floor region."""
    opts = SimOptions(duration_s=3.0)
    plus = run_sim("arm3dof_load", "ismc_plus", {}, opts).metrics
    paper = run_sim("arm3dof_load", "ismc", {}, opts).metrics
    assert max(plus["rms_err_ss"]) < 0.01 < max(paper["rms_err_ss"])
    assert plus["settle_time"] < 1.0
    assert max(plus["K_mean_last"]) < 15.0 and max(paper["K_mean_last"]) == pytest.approx(50.0)
    assert max(plus["tv_per_s"]) < 10.0


@pytest.mark.parametrize("extra", [{}, {"velocity_filter_hz": [40.0, 0.0, 80.0]}])
def test_fast_step_is_the_reference_statement_bit_for_bit(model: RobotModel, extra: dict) -> None:
    """step() is sliding_terms + adaptive_gain + np.clip written out without wrappers: the
    same numbers, tick after tick, through saturation, the integrator's clamp and back."""
    ctrl = make_controller("ismc_plus", model, DT, {"z_max": 0.5, **extra})
    rng = np.random.default_rng(7)
    fast = slow = ctrl.initial_state()
    clamped = boosted = False
    for k in range(400):
        scale = 2.0 if k % 50 < 5 else 0.02  # bursts of large errors: saturated joints, K boosted
        q = rng.uniform(-2.0, 2.0, 3)
        meas = Measurement(q, rng.uniform(-1.0, 1.0, 3))
        ref = Reference(q + rng.normal(0.0, scale, 3), meas.dq + rng.normal(0.0, scale, 3), rng.uniform(-1.0, 1.0, 3))
        tau_f, fast = ctrl.step(fast, meas, ref, DT)
        tau_s, slow = ctrl._step_reference(slow, meas, ref, DT)
        np.testing.assert_array_equal(tau_f, tau_s)
        for name in ("e", "s", "k", "integral", "z", "dq_f"):
            np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name))
        clamped |= bool(np.any(np.abs(fast.z) == 0.5))
        boosted |= bool(np.any(fast.k == 50.0))
    assert clamped and boosted  # the clamps were exercised, not only the linear regime


@pytest.mark.parametrize("d", [1, 2, 3, 4])
def test_delay_margin_is_the_stability_limit_of_the_delayed_layer(d: int) -> None:
    """x_{k+1} = x_k - a x_{k-d} decays just below delay_margin(d) and grows just above it."""
    from controller.ismc_plus import delay_margin

    def peak_after(a: float, steps: int = 4000) -> float:
        x = [1.0] * (d + 1)
        for _ in range(steps):
            x.append(x[-1] - a * x[-1 - d])
        return max(abs(v) for v in x[-200:])

    limit = delay_margin(d)
    assert peak_after(0.97 * limit) < 1e-3 and peak_after(1.03 * limit) > 1e3


def test_default_bandwidth_follows_the_loops_delay(model: RobotModel) -> None:
    from controller.ismc_plus import DEFAULT_OMEGA_S_DT, delay_margin

    one = make_controller("ismc_plus", model, 1e-3, {})
    two = make_controller("ismc_plus", model, 1e-3, {"delay_periods": 2})
    assert np.allclose(one.params.omega_s, DEFAULT_OMEGA_S_DT / 1e-3)
    assert np.allclose(two.params.omega_s, DEFAULT_OMEGA_S_DT * delay_margin(2) / 1e-3)
    given = make_controller("ismc_plus", model, 1e-3, {"delay_periods": 2, "omega_s": 300.0})
    assert np.allclose(given.params.omega_s, 300.0)  # an explicit omega_s wins
    for bad in (0, 1.5, True, "2"):
        with pytest.raises(ParameterError, match="delay_periods"):
            make_controller("ismc_plus", model, 1e-3, {"delay_periods": bad})


def test_velocity_filter_is_a_first_order_low_pass_started_at_the_first_sample(model: RobotModel) -> None:
    fc = np.array([40.0, 0.0, 80.0])
    ctrl = make_controller("ismc_plus", model, DT, {"velocity_filter_hz": fc.tolist()})
    assert params_dict(ctrl)["velocity_filter_hz"] == fc.tolist()
    q, ref = np.zeros(3), Reference(np.zeros(3), np.zeros(3), np.zeros(3))
    _, state = ctrl.step(ctrl.initial_state(), Measurement(q, np.array([1.0, 1.0, 1.0])), ref, DT)
    np.testing.assert_array_equal(state.dq_f, [1.0, 1.0, 1.0])  # the first sample itself, no start-up lag
    _, state = ctrl.step(state, Measurement(q, np.zeros(3)), ref, DT)
    alpha = 1.0 - np.exp(-2.0 * np.pi * fc * DT)
    np.testing.assert_allclose(state.dq_f, [1.0 - alpha[0], 0.0, 1.0 - alpha[2]], rtol=1e-12)  # joint 2: off
    _, later = ctrl.step(state, Measurement(q, np.zeros(3)), ref, 3 * DT)  # a skipped slot: dt of three periods
    np.testing.assert_allclose(later.dq_f[0], state.dq_f[0] * np.exp(-2.0 * np.pi * 40.0 * 3 * DT), rtol=1e-12)
    off = make_controller("ismc_plus", model, DT)
    assert params_dict(off)["velocity_filter_hz"] == [0.0] * 3
    assert off.step(off.initial_state(), Measurement(q, np.ones(3)), ref, DT)[1].dq_f.size == 0
    with pytest.raises(ParameterError, match="velocity_filter_hz must be >= 0"):
        ISMCPlusParams(velocity_filter_hz=-1.0)


def test_velocity_filter_cuts_the_chatter_of_a_coarse_velocity():
    """MIT-like resolution (12-bit velocity, 16-bit position, 12-bit torque at the joint of an
    AK80-9 behind 4:1) and the overlapped schedule's two periods of delay: 40 Hz on q̇ cuts the
    torque's total variation by a third or more and keeps the tracking error."""
    opts = SimOptions(duration_s=3.0, delay_periods=2, q_quantum=9.54e-5, dq_quantum=0.0061, tau_quantum=0.0352,
                      integrator="ab4")
    raw = run_sim("arm3dof", "ismc_plus", {}, opts).metrics
    filtered = run_sim("arm3dof", "ismc_plus", {"velocity_filter_hz": 40.0}, opts).metrics
    assert sum(filtered["tv_per_s"]) < 0.67 * sum(raw["tv_per_s"]), (raw["tv_per_s"], filtered["tv_per_s"])
    assert max(filtered["rms_err_ss"]) < 1.3 * max(raw["rms_err_ss"]) < 0.01
