"""RobotModel against closed-form dynamics, Pinocchio identities and bad inputs; Sinusoid."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import _analytic2dof as ana
from controller.errors import ModelError, ParameterError
from controller.model import RobotModel
from controller.trajectory import Sinusoid

URDF = Path(__file__).resolve().parent.parent / "configs" / "urdf"
RNG = np.random.default_rng(7)
STATES = [(RNG.uniform(-4, 4, 2), RNG.uniform(-10, 10, 2)) for _ in range(25)]


@pytest.fixture(scope="module")
def paper() -> RobotModel:
    return RobotModel.from_urdf(URDF / "paper2dof.urdf")


@pytest.mark.parametrize("q,dq", STATES)
def test_paper2dof_matches_closed_form(paper: RobotModel, q: np.ndarray, dq: np.ndarray) -> None:
    M, C, g = paper.dynamics(q, dq)
    np.testing.assert_allclose(M, ana.mass_matrix(q), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(C, ana.coriolis_matrix(q, dq), rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(g, ana.gravity(q), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(paper.mass_matrix(q), M)
    np.testing.assert_array_equal(paper.coriolis_matrix(q, dq), C)
    np.testing.assert_array_equal(paper.gravity(q), g)


def test_gravity_acts_along_minus_y_of_the_plane(paper: RobotModel) -> None:
    # Arm horizontal along +x: holding it needs +(m1 c1 + m2 l1 + m2 c2) g0 at joint 1.
    np.testing.assert_allclose(paper.gravity(np.zeros(2)), [(0.3 + 0.6 + 0.3) * 9.81, 0.3 * 9.81], rtol=1e-12)
    # Arm straight up (q1 = pi/2): no gravity torque.
    np.testing.assert_allclose(paper.gravity(np.array([np.pi / 2, 0.0])), [0.0, 0.0], atol=1e-12)


def test_mass_scale_scales_each_link(paper: RobotModel) -> None:
    scaled = RobotModel.from_urdf(URDF / "paper2dof.urdf", mass_scale=[0.8, 1.2])
    q, dq = np.array([0.3, -1.1]), np.array([2.0, -0.5])
    M, C, g = scaled.dynamics(q, dq)
    np.testing.assert_allclose(M, ana.mass_matrix(q, (0.8, 1.2)), rtol=1e-12)
    np.testing.assert_allclose(C, ana.coriolis_matrix(q, dq, (0.8, 1.2)), rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(g, ana.gravity(q, (0.8, 1.2)), rtol=1e-12)
    assert scaled.mass_scale == (0.8, 1.2)
    # The unscaled model is unaffected (no shared Pinocchio model).
    np.testing.assert_allclose(paper.mass_matrix(q), ana.mass_matrix(q), rtol=1e-12)


def test_arm3dof_matches_hand_values() -> None:
    arm = RobotModel.from_urdf(URDF / "arm3dof.urdf")
    load = RobotModel.from_urdf(URDF / "arm3dof_load.urdf")
    q0 = np.zeros(3)
    # Arm stretched along +x: gravity torques about the pitch axes (RY positive lowers the arm).
    g2 = -(1.5 * 0.15 + 1.0 * 0.425) * 9.81
    g3 = -(1.0 * 0.125) * 9.81
    np.testing.assert_allclose(arm.gravity(q0), [0.0, g2, g3], atol=1e-12)
    np.testing.assert_allclose(load.gravity(q0), [0.0, g2 - 0.55 * 9.81, g3 - 0.25 * 9.81], atol=1e-12)
    M = arm.mass_matrix(q0)
    m11 = 2e-3 + (1.125e-2 + 1.5 * 0.15**2) + (5.2e-3 + 1.0 * 0.425**2)
    m33 = 5.2e-3 + 1.0 * 0.125**2
    m23 = m33 + 1.0 * 0.3 * 0.125
    np.testing.assert_allclose([M[0, 0], M[2, 2], M[1, 2], M[0, 1]], [m11, m33, m23, 0.0], atol=1e-12)
    assert arm.n_joints == 3 and arm.joint_names == ("joint1", "joint2", "joint3")
    lower, upper = arm.position_limits
    np.testing.assert_allclose(upper, np.pi) and np.testing.assert_allclose(lower, -np.pi)
    np.testing.assert_allclose(arm.effort_limits, 80.0)
    np.testing.assert_allclose(arm.velocity_limits, 10.0)


@pytest.mark.parametrize("urdf,scale", [("paper2dof.urdf", None), ("arm3dof_load.urdf", [0.8, 1.2, 0.8])])
def test_mdot_minus_2c_is_skew_along_a_trajectory(urdf: str, scale: list[float] | None) -> None:
    from virtual_bus.arm import ArmPlant

    model = RobotModel.from_urdf(URDF / urdf, mass_scale=scale)
    n = model.n_joints
    plant = ArmPlant(model, np.linspace(0.2, 0.9, n), np.linspace(1.5, -2.0, n))
    h = 1e-4
    for _ in range(5):
        plant.advance(np.zeros(n), 0.05)
        q_prev, before = plant.q, plant.dq
        plant.advance(np.zeros(n), h)
        q, dq = plant.q, plant.dq
        plant.advance(np.zeros(n), h)
        q_next = plant.q
        m_dot = (model.mass_matrix(q_next) - model.mass_matrix(q_prev)) / (2 * h)
        N = m_dot - 2 * model.coriolis_matrix(q, dq)
        scale_ = np.abs(m_dot).max() + 1e-9
        assert np.abs(N + N.T).max() < 2e-5 * max(scale_, 1.0), (N, before)  # O(h²) central difference
        # A matrix that is not skew (C without the factor 2) must fail the same check.
        wrong = m_dot - model.coriolis_matrix(q, dq)
        assert np.abs(wrong + wrong.T).max() > 1e-3 * scale_


def test_forward_and_inverse_dynamics_agree(paper: RobotModel) -> None:
    q, dq, ddq = np.array([0.4, -0.7]), np.array([1.0, 2.0]), np.array([-3.0, 5.0])
    tau = paper.inverse_dynamics(q, dq, ddq)
    M, C, g = ana.mass_matrix(q), ana.coriolis_matrix(q, dq), ana.gravity(q)
    np.testing.assert_allclose(tau, M @ ddq + C @ dq + g, rtol=1e-12)
    np.testing.assert_allclose(paper.forward_dynamics(q, dq, tau), ddq, rtol=1e-10)


def test_energy_matches_closed_form(paper: RobotModel) -> None:
    q, dq = np.array([0.4, -0.7]), np.array([1.0, 2.0])
    # Pinocchio's potential is zero at the base height too: the two must agree exactly.
    assert paper.kinetic_energy(q, dq) + paper.potential_energy(q) == pytest.approx(ana.energy(q, dq), rel=1e-12)


def test_copy_has_its_own_workspace(paper: RobotModel) -> None:
    other = paper.copy()
    assert other.pinocchio_data is not paper.pinocchio_data
    np.testing.assert_array_equal(other.gravity(np.ones(2)), paper.gravity(np.ones(2)))


def test_errors_name_the_file(tmp_path: Path, paper: RobotModel) -> None:
    with pytest.raises(ModelError, match="nope.urdf: file not found"):
        RobotModel.from_urdf(tmp_path / "nope.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_text('<robot name="x"><link name="a"/><joint')
    with pytest.raises(ModelError, match="bad.urdf: cannot be parsed"):
        RobotModel.from_urdf(bad)
    cont = tmp_path / "cont.urdf"
    cont.write_text(
        '<robot name="c"><link name="a"/><link name="b"><inertial><mass value="1"/>'
        '<inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>'
        '<joint name="j" type="continuous"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/></joint></robot>'
    )
    with pytest.raises(ModelError, match="cont.urdf: joint 'j'.*continuous"):
        RobotModel.from_urdf(cont)
    with pytest.raises(ModelError, match="paper2dof.urdf: mass_scale has 3 factors, the model has 2"):
        RobotModel.from_urdf(URDF / "paper2dof.urdf", mass_scale=[1, 1, 1])
    with pytest.raises(ModelError, match=r"mass_scale\[1\] must be finite and > 0, got -1"):
        RobotModel.from_urdf(URDF / "paper2dof.urdf", mass_scale=[1, -1])
    with pytest.raises(ModelError, match="paper2dof.urdf: gravity: wrong argument size: expected 2, got 3"):
        paper.gravity(np.zeros(3))
    with pytest.raises(ModelError, match="forward_dynamics"):
        paper.forward_dynamics(np.zeros(2), np.zeros(2), np.zeros(5))


def test_sinusoid_derivatives_are_analytic() -> None:
    ref = Sinusoid([0.0, -0.4, 0.8], [1.0, 0.4, 0.4], [0.5, 1.0, 1.0], [0.0, 0.0, np.pi / 2])
    for t in (0.0, 0.7, 3.3):
        r = ref.at(t)
        np.testing.assert_allclose(r.q, [np.sin(0.5 * t), -0.4 + 0.4 * np.sin(t), 0.8 + 0.4 * np.cos(t)], atol=1e-15)
        h = 1e-5
        np.testing.assert_allclose(r.dq, (ref.at(t + h).q - ref.at(t - h).q) / (2 * h), atol=1e-8)
        np.testing.assert_allclose(r.ddq, (ref.at(t + h).dq - ref.at(t - h).dq) / (2 * h), atol=1e-8)
    paper = Sinusoid(0.0, 10.0, 1.0, [np.pi / 2, 0.0]).at(0.0)
    np.testing.assert_allclose(paper.q, [10.0, 0.0], atol=1e-14)
    np.testing.assert_allclose(paper.dq, [0.0, 10.0], atol=1e-14)


def test_sinusoid_rejects_bad_parameters() -> None:
    with pytest.raises(ParameterError, match="omega must have 1 or 3 values, got 2"):
        Sinusoid([0, 0, 0], 1.0, [1.0, 2.0])
    with pytest.raises(ParameterError, match="amplitude must be finite"):
        Sinusoid(0.0, float("nan"), 1.0)
