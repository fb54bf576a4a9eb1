"""Invariants of the laws for any finite input (hypothesis) and the Lyapunov decrease."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.base import Measurement, Reference
from controller.model import RobotModel
from controller.registry import CONTROLLERS, make_controller
from controller.sliding import stable_phi
from virtual_bus.arm import ArmPlant

URDF = Path(__file__).resolve().parent.parent / "configs" / "urdf"
MODEL = RobotModel.from_urdf(URDF / "arm3dof.urdf", mass_scale=[0.8, 1.2, 0.8])
DT = 1e-3
finite = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False)
vec3 = st.lists(finite, min_size=3, max_size=3).map(np.array)
CTL = {name: make_controller(name, MODEL, DT, {}) for name in CONTROLLERS}


@st.composite
def samples(draw: st.DrawFn) -> tuple[Measurement, Reference]:
    return Measurement(draw(vec3), draw(vec3)), Reference(draw(vec3), draw(vec3), draw(vec3))


@settings(max_examples=60, deadline=None)
@given(st.lists(samples(), min_size=1, max_size=30), st.floats(min_value=1e-4, max_value=1e-2))
def test_ismc_gain_stays_in_k0_kmax(sequence: list[tuple[Measurement, Reference]], dt: float) -> None:
    for name in ("ismc", "ismc_sgn"):
        ctl = CTL[name]
        state = ctl.initial_state()
        for meas, ref in sequence:
            _, state = ctl.step(state, meas, ref, dt)
            assert np.all(state.k >= ctl.params.K0) and np.all(state.k <= ctl.params.K_max)
            assert np.all(state.integral >= ctl.params.I_min) and np.all(state.integral <= ctl.params.I_max)


@settings(max_examples=60, deadline=None)
@given(st.lists(samples(), min_size=1, max_size=20))
def test_every_controller_gives_finite_torque(sequence: list[tuple[Measurement, Reference]]) -> None:
    for name, ctl in CTL.items():
        state = ctl.initial_state()
        for meas, ref in sequence:
            tau, state = ctl.step(state, meas, ref, DT)
            assert tau.shape == (3,) and np.all(np.isfinite(tau)), name
            assert np.all(np.isfinite(state.e)), name


@settings(max_examples=100, deadline=None)
@given(samples(), st.integers(min_value=0, max_value=2), st.floats(min_value=-1e-7, max_value=1e-7))
def test_sat_laws_are_continuous(sample: tuple[Measurement, Reference], joint: int, nudge: float) -> None:
    """A tiny change of q_d moves the torque of a sat law a tiny amount (sgn laws may jump).

    ISMC's gain itself jumps where |e_i| crosses δ_i (term A has sgn(|e| − δ): 0, e^δ, 2e^δ),
    so for ismc the check excludes nudges that cross that band edge.
    """
    meas, ref = sample
    moved = Reference(ref.q + np.eye(3)[joint] * nudge, ref.dq, ref.ddq)
    for name in ("ismc", "blsmc"):
        ctl = CTL[name]
        if name == "ismc":
            band = [np.sign(np.abs(meas.q - r.q) - ctl.params.delta) for r in (ref, moved)]
            if not np.array_equal(band[0], band[1]) or np.any(band[0] == 0):
                continue
        a, _ = ctl.step(ctl.initial_state(), meas, ref, DT)
        b, _ = ctl.step(ctl.initial_state(), meas, moved, DT)
        # Lipschitz: |dτ| <= (|M̂|·λ² + |Ĉ|·λ + K·λ/φ + boost slope) |dq_d|, far below 1e-3 here.
        assert np.abs(a - b).max() < 1e-3, name


def test_ismc_gain_jumps_at_the_error_band_edge() -> None:
    """The paper's term A is discontinuous at |e| = δ: K jumps by 2·e^δ across it."""
    ctl = CTL["ismc"]
    meas = Measurement(np.zeros(3), np.zeros(3))
    inside = Reference(np.full(3, 0.01 - 1e-9), np.zeros(3), np.zeros(3))
    outside = Reference(np.full(3, 0.01 + 1e-9), np.zeros(3), np.zeros(3))
    _, a = ctl.step(ctl.initial_state(), meas, inside, DT)
    _, b = ctl.step(ctl.initial_state(), meas, outside, DT)
    np.testing.assert_allclose(b.k - a.k, 2.0 * np.exp(0.01), rtol=1e-6)


def test_sgn_law_does_jump() -> None:
    """The continuity check above can fail: with sgn the same nudge across S = 0 jumps by 2K."""
    ctl = CTL["smc"]
    q = np.array([0.1, -0.5, 0.9])
    meas = Measurement(q, np.zeros(3))
    below = Reference(q - 1e-9, np.zeros(3), np.zeros(3))
    above = Reference(q + 1e-9, np.zeros(3), np.zeros(3))
    a, _ = ctl.step(ctl.initial_state(), meas, below, DT)
    b, _ = ctl.step(ctl.initial_state(), meas, above, DT)
    np.testing.assert_allclose(np.abs(a - b), 100.0, rtol=1e-6)


@pytest.mark.parametrize("name", ["ismc", "ismc_sgn", "smc", "blsmc", "plestan"])
def test_lyapunov_decreases_outside_the_layer_on_the_nominal_plant(name: str) -> None:
    """V = ½ SᵀM S falls at every tick while every |S_i| is outside the layer (exact model, no D).

    Continuous time gives V̇ = −Σ K_i S_i sw(S_i) (Ṁ − 2C skew). Sampling adds a band
    |S| ≲ dt·λ_max(M⁻¹)·K_max where a held sgn can overshoot; that band is stable_phi(K_max)
    (margin 2), so "outside the layer" means outside it. 5 kHz keeps the band narrow.
    """
    dt = 2e-4
    model = RobotModel.from_urdf(URDF / "paper2dof.urdf")
    ctl = make_controller(name, model, dt, {})
    layer = stable_phi(model, 50.0, dt)
    q_d = np.array([0.3, -0.4])
    ref = Reference(q_d, np.zeros(2), np.zeros(2))
    plant = ArmPlant(RobotModel.from_urdf(URDF / "paper2dof.urdf"), q_d + [1.5, -1.5], [0.0, 0.0])
    state = ctl.initial_state()
    checked, v_prev, outside_prev, v0 = 0, None, False, None
    for _ in range(3000):
        q, dq = plant.q, plant.dq
        s = dq + ctl.params.lam * (q - q_d)
        v = 0.5 * s @ model.mass_matrix(q) @ s
        v0 = v if v0 is None else v0
        outside = bool(np.all(np.abs(s) > layer))
        if v_prev is not None and outside_prev:
            assert v < v_prev, (name, v, v_prev, s)
            checked += 1
        tau, state = ctl.step(state, Measurement(q, dq), ref, dt)
        plant.advance(tau, dt)
        v_prev, outside_prev = v, outside
    assert checked > 20  # the check really ran
    assert v < 1e-2 * v0  # and the arm reached the surface
