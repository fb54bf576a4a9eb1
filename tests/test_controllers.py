"""Each controller's step against torques computed by hand (closed-form 2R model), the
registry, parameter errors, determinism, and 2 s closed-loop regressions on paper2dof."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import _analytic2dof as ana
from controller.base import Measurement, Reference
from controller.errors import ParameterError
from controller.metrics import METRIC_KEYS, compute_metrics
from controller.model import RobotModel
from controller.registry import CONTROLLERS, allowed_keys, make_controller, params_dict
from controller.sliding import stable_phi
from controller.trajectory import Sinusoid
from virtual_bus.arm import ArmPlant
from virtual_bus.disturbance import ScenarioDisturbance

URDF = Path(__file__).resolve().parent.parent / "configs" / "urdf"
SCALE = (0.8, 1.2)
DT = 1e-3
MEAS = Measurement(q=np.array([0.4, -0.9]), dq=np.array([1.5, -0.5]))
REF = Reference(q=np.array([0.3, -1.0]), dq=np.array([1.0, 0.2]), ddq=np.array([-2.0, 3.0]))


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel.from_urdf(URDF / "paper2dof.urdf", mass_scale=SCALE)


def hand_equivalent(lam: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """e, S and τ_eq = M̂ q̈_r + Ĉ q̇_r + ĝ from the closed-form model."""
    e = MEAS.q - REF.q
    de = MEAS.dq - REF.dq
    s = de + lam * e
    M, C, g = ana.mass_matrix(MEAS.q, SCALE), ana.coriolis_matrix(MEAS.q, MEAS.dq, SCALE), ana.gravity(MEAS.q, SCALE)
    return e, s, M @ (REF.ddq - lam * de) + C @ (REF.dq - lam * e) + g


def test_ismc_step_by_hand(model: RobotModel) -> None:
    ctl = make_controller("ismc", model, DT, {"phi": 0.5})
    tau, state = ctl.step(ctl.initial_state(), MEAS, REF, DT)
    e, s, tau_eq = hand_equivalent(5.0)  # e = (0.1, 0.1), ė = (0.5, -0.7): S = (1.0, -0.2)
    np.testing.assert_allclose(s, [1.0, -0.2], atol=1e-15)
    psi = 5.0 * 0.01
    integral = np.array([(abs(s[0]) - psi) * DT, (abs(s[1]) - psi) * DT])
    gain = 2.0 * math.exp(0.1) + 5.0 + np.exp(integral)  # |e| = 0.1 > delta: boost 2 e^0.1
    switching = np.array([1.0, -0.4])  # sat(1.0/0.5) = 1, sat(-0.2/0.5) = -0.4
    np.testing.assert_allclose(tau, tau_eq - gain * switching, rtol=1e-12)
    np.testing.assert_allclose(state.integral, integral, rtol=1e-12)
    np.testing.assert_allclose(state.k, gain, rtol=1e-12)
    np.testing.assert_allclose(state.s, s, rtol=1e-12)
    # Second tick: the integral accumulates with the new sample.
    tau2, state2 = ctl.step(state, MEAS, REF, DT)
    np.testing.assert_allclose(state2.integral, 2 * integral, rtol=1e-12)


def test_ismc_inside_the_band_and_layer(model: RobotModel) -> None:
    """|e| < delta: no boost; |S| < phi: linear sat; I decays at psi·dt and is clamped at I_min."""
    ref = Reference(q=MEAS.q - np.array([0.002, -0.004]), dq=MEAS.dq - np.array([0.01, 0.0]), ddq=REF.ddq)
    ctl = make_controller("ismc", model, DT, {"phi": 0.5, "I_min": -0.0001})
    tau, state = ctl.step(ctl.initial_state(), MEAS, ref, DT)
    e = MEAS.q - ref.q
    s = np.array([0.01 + 5 * 0.002, 5 * -0.004])  # (0.02, -0.02)
    integral = np.maximum((np.abs(s) - 0.05) * DT, -0.0001)  # (-3e-5, -3e-5)
    gain = 5.0 + np.exp(integral)
    M, C, g = ana.mass_matrix(MEAS.q, SCALE), ana.coriolis_matrix(MEAS.q, MEAS.dq, SCALE), ana.gravity(MEAS.q, SCALE)
    tau_eq = M @ (ref.ddq - 5 * (MEAS.dq - ref.dq)) + C @ (ref.dq - 5 * e) + g
    np.testing.assert_allclose(tau, tau_eq - gain * s / 0.5, rtol=1e-12)
    for _ in range(10):
        _, state = ctl.step(state, MEAS, ref, DT)
    np.testing.assert_array_equal(state.integral, [-0.0001, -0.0001])


def test_ismc_gain_and_integral_are_clamped(model: RobotModel) -> None:
    ctl = make_controller("ismc", model, DT, {"phi": 0.5})
    far = Reference(q=MEAS.q - 3.0, dq=MEAS.dq, ddq=np.zeros(2))  # S = 15: I climbs at ~15/s
    state = ctl.initial_state()
    for _ in range(400):
        _, state = ctl.step(state, MEAS, far, DT)
    np.testing.assert_allclose(state.integral, math.log(50.0), rtol=1e-15)
    np.testing.assert_array_equal(state.k, [50.0, 50.0])


def test_ismc_window_mode_forgets(model: RobotModel) -> None:
    ctl = make_controller("ismc", model, DT, {"phi": 0.5, "integral_mode": "window", "window_s": 0.005})
    state = ctl.initial_state()
    assert state.ring.shape == (5, 2)
    far = Reference(q=MEAS.q - 1.0, dq=MEAS.dq, ddq=np.zeros(2))  # S = 5 exactly, |S| - psi = 4.95
    for _ in range(3):
        _, state = ctl.step(state, MEAS, far, DT)
    np.testing.assert_allclose(state.integral, 3 * 4.95 * DT, rtol=1e-12)
    near = Reference(q=MEAS.q, dq=MEAS.dq, ddq=np.zeros(2))  # S = 0: increment -psi·dt
    for _ in range(5):
        before = state
        _, state = ctl.step(state, MEAS, near, DT)
    np.testing.assert_allclose(state.integral, -5 * 0.05 * DT, rtol=1e-12)  # the 3 big ones left
    assert before.ring is not state.ring  # pure: a new ring each tick


def test_sgn_of_zero_is_zero(model: RobotModel) -> None:
    exact = Reference(q=MEAS.q.copy(), dq=MEAS.dq.copy(), ddq=REF.ddq)
    for name in ("smc", "ismc_sgn", "plestan"):
        ctl = make_controller(name, model, DT, {})
        tau, _ = ctl.step(ctl.initial_state(), MEAS, exact, DT)
        M, C, g = ana.mass_matrix(MEAS.q, SCALE), ana.coriolis_matrix(MEAS.q, MEAS.dq, SCALE), ana.gravity(MEAS.q, SCALE)
        np.testing.assert_allclose(tau, M @ exact.ddq + C @ exact.dq + g, rtol=1e-12, err_msg=name)


def test_fixed_gain_smc_and_blsmc_by_hand(model: RobotModel) -> None:
    e, s, tau_eq = hand_equivalent(5.0)
    smc = make_controller("smc", model, DT, {})
    tau, state = smc.step(smc.initial_state(), MEAS, REF, DT)
    np.testing.assert_allclose(tau, tau_eq - 50.0 * np.sign(s), rtol=1e-12)
    np.testing.assert_array_equal(state.k, [50.0, 50.0])
    blsmc = make_controller("blsmc", model, DT, {"phi": 2.0, "K": [40.0, 30.0], "lambda": 5.0})
    tau, _ = blsmc.step(blsmc.initial_state(), MEAS, REF, DT)
    np.testing.assert_allclose(tau, tau_eq - np.array([40.0, 30.0]) * np.clip(s / 2.0, -1, 1), rtol=1e-12)


def test_ctpd_by_hand(model: RobotModel) -> None:
    ctl = make_controller("ctpd", model, DT, {"omega_n": 4.0})
    tau, state = ctl.step(ctl.initial_state(), MEAS, REF, DT)
    e, de = MEAS.q - REF.q, MEAS.dq - REF.dq
    M, C, g = ana.mass_matrix(MEAS.q, SCALE), ana.coriolis_matrix(MEAS.q, MEAS.dq, SCALE), ana.gravity(MEAS.q, SCALE)
    np.testing.assert_allclose(tau, M @ (REF.ddq - 8.0 * de - 16.0 * e) + C @ MEAS.dq + g, rtol=1e-12)
    assert np.all(np.isnan(state.s)) and np.all(np.isnan(state.k))


def test_sta_by_hand(model: RobotModel) -> None:
    ctl = make_controller("sta", model, DT, {"k1": 3.0, "k2": 100.0})
    e, s, tau_eq = hand_equivalent(5.0)
    tau, state = ctl.step(ctl.initial_state(), MEAS, REF, DT)
    v = -100.0 * np.sign(s) * DT
    u = -3.0 * np.sqrt(np.abs(s)) * np.sign(s) + v
    np.testing.assert_allclose(tau, tau_eq + ana.mass_matrix(MEAS.q, SCALE) @ u, rtol=1e-12)
    np.testing.assert_allclose(state.integral, v, rtol=1e-12)


def test_plestan_by_hand(model: RobotModel) -> None:
    ctl = make_controller("plestan", model, DT, {"K_bar": 100.0, "eps": 0.8, "K_init": 5.0, "K_min": 1.0})
    e, s, tau_eq = hand_equivalent(5.0)  # |S| = (1.0, 0.2): joint 1 above eps, joint 2 below
    tau, state = ctl.step(ctl.initial_state(), MEAS, REF, DT)
    gain = np.array([5.0 + 100.0 * 1.0 * DT, 5.0 - 100.0 * 0.2 * DT])
    np.testing.assert_allclose(state.k, gain, rtol=1e-12)
    np.testing.assert_allclose(tau, tau_eq - gain * np.sign(s), rtol=1e-12)


def test_default_phi_follows_the_sampled_data_rule(model: RobotModel) -> None:
    ctl = make_controller("ismc", model, DT, {})
    # Worst λ_max(M̂⁻¹) of the 2R arm is at q2 = ±π (folded): compute it in closed form.
    worst = max(1.0 / np.linalg.eigvalsh(ana.mass_matrix(np.array([0.0, q2]), SCALE))[0] for q2 in np.linspace(-np.pi, np.pi, 721))
    np.testing.assert_allclose(ctl.params.phi, 2.0 * DT * worst * 50.0 / 2.0, rtol=1e-3)
    assert np.all(DT * worst * 50.0 / ctl.params.phi < 2.0)
    per_joint = stable_phi(model, 50.0, DT, per_joint=True)
    for q2 in np.linspace(-np.pi, np.pi, 37):
        m_inv = np.linalg.inv(ana.mass_matrix(np.array([0.0, q2]), SCALE))
        rho = np.abs(np.linalg.eigvals(DT * m_inv @ np.diag(50.0 / per_joint))).max()
        assert rho <= 1.0 + 1e-9  # 2 / margin


def test_parameter_errors_name_the_parameter(model: RobotModel) -> None:
    with pytest.raises(ParameterError, match="lambda must be > 0, got -1"):
        make_controller("ismc", model, DT, {"lambda": -1})
    with pytest.raises(ParameterError, match="K_max must be > K0"):
        make_controller("ismc", model, DT, {"K0": 60})
    with pytest.raises(ParameterError, match="delta has 3 values; the model has 2 joints"):
        make_controller("ismc", model, DT, {"delta": [0.1, 0.1, 0.1]})
    with pytest.raises(ParameterError, match="integral_mode must be one of 'clamp', 'window'"):
        make_controller("ismc", model, DT, {"integral_mode": "leaky"})
    with pytest.raises(ParameterError, match="omega_n must be > 0"):
        make_controller("ctpd", model, DT, {"omega_n": 0})
    with pytest.raises(ParameterError, match=r"does not take parameter 'omega_n'; allowed: lambda, K0"):
        make_controller("ismc", model, DT, {"omega_n": 3})
    with pytest.raises(ParameterError, match="'switching'"):  # pinned by the name
        make_controller("ismc", model, DT, {"switching": "sgn"})
    with pytest.raises(ParameterError, match="unknown controller 'pid'; known: ismc"):
        make_controller("pid", model, DT, {})
    with pytest.raises(ParameterError, match="dt must be finite and > 0"):
        ctl = make_controller("smc", model, DT, {})
        ctl.step(ctl.initial_state(), MEAS, REF, 0.0)
    with pytest.raises(ParameterError, match="K_init must be in"):
        make_controller("plestan", model, DT, {"K_init": 0.5})
    assert "K" in allowed_keys("smc") and "K" not in allowed_keys("ismc")


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_params_dict_round_trips_and_steps_are_deterministic(model: RobotModel, name: str) -> None:
    ctl = make_controller(name, model, DT, {})
    described = json.loads(json.dumps(params_dict(ctl)))
    again = make_controller(name, model, DT, {k: v for k, v in described.items() if k in allowed_keys(name)})
    assert params_dict(again) == described
    s1, s2 = ctl.initial_state(), again.initial_state()
    for k in range(20):
        ref = Sinusoid(0.0, 1.0, 1.0, [0.0, 1.0]).at(k * DT)
        t1, s1 = ctl.step(s1, MEAS, ref, DT)
        t2, s2 = again.step(s2, MEAS, ref, DT)
        assert t1.tobytes() == t2.tobytes()  # bit-identical


# --- closed loop -----------------------------------------------------------------------------

def run_paper2dof(name: str, seconds: float = 2.0) -> dict[str, object]:
    plant = RobotModel.from_urdf(URDF / "paper2dof.urdf")
    estimate = RobotModel.from_urdf(URDF / "paper2dof.urdf", mass_scale=SCALE)
    ref = Sinusoid(0.0, 10.0, 1.0, [np.pi / 2, 0.0])
    ctl = make_controller(name, estimate, DT, {})
    r0 = ref.at(0.0)
    arm = ArmPlant(plant, r0.q + 1.0, r0.dq, disturbance=ScenarioDisturbance.ismc(2))
    n = int(round(seconds / DT))
    e, u, k = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))
    state = ctl.initial_state()
    for i in range(n):
        tau, state = ctl.step(state, Measurement(arm.q, arm.dq), ref.at(i * DT), DT)
        arm.advance(tau, DT)
        e[i], u[i], k[i] = state.e, tau, state.k
    return compute_metrics(np.arange(n) * DT, e, u, k, steady_after_s=1.0)


# Recorded from a first run (2 s, steady window t > 1 s). rms tolerance 25 %, tv 30 %.
EXPECTED = {
    "ismc": {"rms": [0.0247, 0.0511], "tv": [43.6, 26.7], "settle": 1.51},
    "ismc_sgn": {"rms": [0.0035, 0.0032], "tv": [13239.0, 10685.0], "settle": 0.714},
    "smc": {"rms": [0.0059, 0.0147], "tv": [99423.0, 98659.0], "settle": 0.982},
    "blsmc": {"rms": [0.0033, 0.0113], "tv": [42.5, 26.3], "settle": 0.591},
    "ctpd": {"rms": [0.0187, 0.094], "tv": [44.7, 25.3], "settle": None},
    "sta": {"rms": [0.0026, 0.0023], "tv": [227.8, 122.6], "settle": 0.636},
    "plestan": {"rms": [0.0025, 0.0033], "tv": [56995.0, 25093.0], "settle": 0.641},
    # registry defaults; its integrator carries joint 1 14 % past the initial error on the way in
    "ismc_plus": {"rms": [0.00527, 0.00169], "tv": [42.6, 26.5], "settle": 0.784, "max_err": 1.14},
}


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_paper2dof_closed_loop_regression(name: str) -> None:
    m = run_paper2dof(name)
    assert tuple(m) == METRIC_KEYS
    expected = EXPECTED[name]
    # the initial error, except for laws that overshoot it on the way in (recorded per law)
    assert max(m["max_err"]) == pytest.approx(expected.get("max_err", 1.0), abs=0.05)
    if expected["rms"] is not None:
        np.testing.assert_allclose(m["rms_err_ss"], expected["rms"], rtol=0.25)
        np.testing.assert_allclose(m["tv_per_s"], expected["tv"], rtol=0.3)
    if expected["settle"] is not None:
        assert m["settle_time"] == pytest.approx(expected["settle"], abs=0.15)
    assert max(m["rms_err_ss"]) < 0.1  # every law tracks after 1 s


def test_ismc_gain_starts_high_and_decays() -> None:
    """K(0) = 2e + K0 + 1 (|e| = 1 > δ); the boost fades as |e| falls (ISMC.md term A)."""
    m = run_paper2dof("ismc", 1.0)
    np.testing.assert_allclose(m["K_start"], 2 * math.e + 5.0 + 1.0, rtol=1e-3)
    assert all(last < 0.9 * start for last, start in zip(m["K_mean_last"], m["K_start"]))
    sgn = run_paper2dof("ismc_sgn", 2.0)
    assert all(last < 0.7 * start for last, start in zip(sgn["K_mean_last"], sgn["K_start"]))


def test_clip_sat_and_switch_are_np_clip_bit_for_bit() -> None:
    from controller.params import clip, sat, switch, Switching

    rng = np.random.default_rng(3)
    x = np.concatenate([rng.normal(0.0, 2.0, 64), [0.0, -0.0, 1.0, -1.0, 1e300, -1e300]])
    lo, hi = -rng.uniform(0.1, 1.5, x.size), rng.uniform(0.1, 1.5, x.size)
    np.testing.assert_array_equal(clip(x, lo, hi), np.clip(x, lo, hi))
    np.testing.assert_array_equal(sat(x), np.clip(x, -1.0, 1.0))
    phi = rng.uniform(0.1, 2.0, x.size)
    np.testing.assert_array_equal(switch(x, phi, Switching.SAT), np.clip(x / phi, -1.0, 1.0))
    np.testing.assert_array_equal(switch(x, phi, Switching.SGN), np.sign(x))


def test_sinusoid_table_is_at_tick_by_tick() -> None:
    from controller.trajectory import Sinusoid

    ref = Sinusoid(offset=[0.0, -0.4, 0.8], amplitude=[1.0, 0.4, 0.4], omega=[0.5, 1.0, 1.0], phase=[0.0, 0.0, np.pi / 2])
    times = np.arange(5000) * 1e-3
    for k, r in enumerate(ref.table(times)):
        one = ref.at(float(times[k]))
        for name in ("q", "dq", "ddq"):
            np.testing.assert_array_equal(getattr(r, name), getattr(one, name))
