"""The compiled plant loops (virtual_bus._arm_native) against Pinocchio and the Python loops.

Its model is rebuilt from a description of the Python one, so the first thing checked is that
its ABA is Pinocchio's, bit for bit, on every shipped URDF and on the joint kinds and armature
the shipped ones do not use. Then whole holds: the same numbers as the Python loops to
rounding, across the disturbance's step; and the errors a caller can make.
"""
from __future__ import annotations

import os
import shutil
import sysconfig
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from controller.model import RobotModel
from virtual_bus import arm_native
from virtual_bus.arm import ArmPlant
from virtual_bus.disturbance import ScenarioDisturbance
from virtual_bus.errors import PlantError

URDF = Path(__file__).resolve().parent.parent / "configs" / "urdf"

built = pytest.mark.skipif(
    not arm_native.available(), reason="virtual_bus._arm_native is not built (no C++17 compiler at install)")

def test_the_compiled_loops_are_built_wherever_a_compiler_is() -> None:
    """The extension is optional (setup.py), so a broken build would otherwise pass unnoticed:
    every other test here would skip and the plant would quietly run its Python loops."""
    if os.environ.get("HIL_BUILD_NATIVE", "1").strip() == "0":
        pytest.skip("HIL_BUILD_NATIVE=0: built without the compiled loops on purpose")
    compiler = (sysconfig.get_config_var("CXX") or "c++").split()[0]
    headers = Path(sysconfig.get_paths()["include"]) / "Python.h"
    if shutil.which(compiler) is None or not headers.is_file():
        pytest.skip(f"no C++ compiler ({compiler}) or Python headers here: the Python loops are expected")
    assert arm_native.available(), (
        f"{compiler} and {headers} are here but virtual_bus._arm_native was not built: "
        "`uv sync --reinstall-package hil -v` shows the compiler's error")


UNALIGNED_URDF = """<?xml version="1.0"?>
<robot name="mixed">
  <link name="base"/>
  <link name="l1"><inertial><origin xyz="0.1 0.02 0.3" rpy="0.1 0.2 0.3"/><mass value="1.3"/>
    <inertia ixx="0.02" ixy="0.001" ixz="0.002" iyy="0.03" iyz="0.003" izz="0.015"/></inertial></link>
  <link name="l2"><inertial><origin xyz="0.0 0.1 0.2"/><mass value="0.8"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.012" iyz="0" izz="0.008"/></inertial></link>
  <link name="l3"><inertial><origin xyz="0.05 0 0.1"/><mass value="0.5"/>
    <inertia ixx="0.004" ixy="0" ixz="0" iyy="0.005" iyz="0" izz="0.003"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><origin xyz="0 0 0.1" rpy="0.3 0 0"/>
    <axis xyz="0 0.6 0.8"/><limit lower="-3" upper="3" effort="50" velocity="10"/></joint>
  <joint name="j2" type="prismatic"><parent link="l1"/><child link="l2"/><origin xyz="0.2 0 0.3" rpy="0 0.4 0.1"/>
    <axis xyz="1 0 0"/><limit lower="-0.5" upper="0.5" effort="50" velocity="1"/></joint>
  <joint name="j3" type="prismatic"><parent link="l2"/><child link="l3"/><origin xyz="0 0.1 0.2"/>
    <axis xyz="0.6 0 0.8"/><limit lower="-0.5" upper="0.5" effort="50" velocity="1"/></joint>
</robot>
"""


def _native_aba_matches(model: pin.Model, samples: int = 100) -> None:
    module = arm_native.native_module()
    handle = arm_native.native_model(model, module)
    data = model.createData()
    rng = np.random.default_rng(7)
    out = np.empty(model.nv)
    for _ in range(samples):
        q, v, tau = rng.uniform(-2, 2, model.nq), rng.uniform(-5, 5, model.nv), rng.uniform(-10, 10, model.nv)
        module.aba(handle, q, v, tau, out)
        np.testing.assert_array_equal(out, pin.aba(model, data, q, v, tau))


@built
@pytest.mark.parametrize("urdf", sorted(p.name for p in URDF.glob("*.urdf")))
def test_native_aba_is_pinocchios_bit_for_bit_on_every_shipped_urdf(urdf: str) -> None:
    _native_aba_matches(RobotModel.from_urdf(URDF / urdf).pinocchio_model)


@built
def test_native_aba_covers_unaligned_axes_prismatic_joints_armature_and_gravity(tmp_path: Path) -> None:
    path = tmp_path / "mixed.urdf"
    path.write_text(UNALIGNED_URDF)
    model = RobotModel.from_urdf(path, mass_scale=[1.0, 1.5, 0.7]).pinocchio_model.copy()
    kinds = arm_native.describe(model)[0].split(",")
    assert kinds == ["JointModelRevoluteUnaligned", "JointModelPX", "JointModelPrismaticUnaligned"]
    model.armature[:] = [0.05, 0.2, 0.01]
    model.gravity = pin.Motion(np.array([0.3, -0.2, -9.7]), np.zeros(3))
    _native_aba_matches(model)


@built
@pytest.mark.parametrize("method", ["rk4", "ab4"])
def test_native_holds_give_the_python_loops_numbers_to_rounding(method: str) -> None:
    """2 s of 1 ms holds under a varying torque, across ISMC.md's step at 5 s."""
    model = RobotModel.from_urdf(URDF / "arm3dof_load.urdf")
    d = ScenarioDisturbance.ismc(3)
    native = ArmPlant(model, [0.1, 0.4, -0.3], [0.5, -1.0, 2.0], disturbance=d, t0=4.0, method=method, native=True)
    python = ArmPlant(model, [0.1, 0.4, -0.3], [0.5, -1.0, 2.0], disturbance=d, t0=4.0, method=method, native=False)
    assert (native.backend, python.backend) == ("native", "python")
    for k in range(2000):
        tau = np.array([np.sin(0.01 * k), 5.0 + np.cos(0.003 * k), 2.0])
        native.advance_to(4.0 + (k + 1) * 1e-3, tau)
        python.advance_to(4.0 + (k + 1) * 1e-3, tau)
    assert np.abs(native.dq - [0.5, -1.0, 2.0]).max() > 0.5  # it moved
    # roundoff apart (measured ~2e-11 relative after 2000 holds at up to 15 rad/s)
    np.testing.assert_allclose(native.q, python.q, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(native.dq, python.dq, rtol=1e-9, atol=1e-12)


@built
def test_no_disturbance_and_odd_durations_match_too() -> None:
    """Sub-step counts 1..13 (the realtime emulator's variable holds) without a disturbance."""
    model = RobotModel.from_urdf(URDF / "paper2dof.urdf")
    a = ArmPlant(model, [0.3, 0.5], [1.0, -2.0], native=True)
    b = ArmPlant(model, [0.3, 0.5], [1.0, -2.0], native=False)
    for k in range(60):
        duration = 1e-4 * (1 + (k * 7) % 13) - 3e-6
        for plant in (a, b):
            plant.advance([0.5, -0.2], duration, method="ab4" if k % 2 else "rk4")
    np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.dq, b.dq, rtol=0, atol=1e-11)


@built
@pytest.mark.parametrize("disturbed", [False, True])
def test_native_prediction_gives_the_python_formula_numbers_to_rounding(disturbed: bool) -> None:
    """The realtime MIT answers' prediction (ArmPlant.predicted), across the disturbance's step
    at 5 s, over spans up to a round's."""
    model = RobotModel.from_urdf(URDF / "arm3dof_load.urdf")
    d = ScenarioDisturbance.ismc(3) if disturbed else None
    native = ArmPlant(model, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], disturbance=d, native=True)
    python = ArmPlant(model, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], disturbance=d, native=False)
    rng = np.random.default_rng(3)
    moved = 0.0
    for _ in range(200):
        q, dq, tau = rng.uniform(-2, 2, 3), rng.uniform(-8, 8, 3), rng.uniform(-30, 30, 3)
        t, span = 5.0 + rng.uniform(-1e-3, 1e-3), rng.uniform(1e-5, 8e-4)
        (qn, dqn), (qp, dqp) = native.predicted(t, q, dq, span, tau), python.predicted(t, q, dq, span, tau)
        np.testing.assert_allclose(qn, qp, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(dqn, dqp, rtol=1e-12, atol=1e-12)
        moved = max(moved, float(np.abs(dqn - dq).max()))
    assert moved > 1e-3  # the accelerations count
    with pytest.raises(PlantError, match="prediction .* refused.*span"):
        native.predicted(5.0, q, dq, float("nan"), tau)


@built
def test_other_disturbances_use_the_python_loops_and_the_switch_is_honoured(monkeypatch: pytest.MonkeyPatch) -> None:
    model = RobotModel.from_urdf(URDF / "paper2dof.urdf")
    assert ArmPlant(model, [0.0, 0.0], [0.0, 0.0], disturbance=lambda t: np.zeros(2)).backend == "python"
    with pytest.raises(PlantError, match="ScenarioDisturbance"):
        ArmPlant(model, [0.0, 0.0], [0.0, 0.0], disturbance=lambda t: np.zeros(2), native=True)
    monkeypatch.setenv("HIL_PLANT_NATIVE", "0")
    assert ArmPlant(model, [0.0, 0.0], [0.0, 0.0]).backend == "python"
    assert ArmPlant(model, [0.0, 0.0], [0.0, 0.0], native=True).backend == "native"  # asked for explicitly
    monkeypatch.setattr(arm_native, "_native", None)  # as on a machine without a compiler
    with pytest.raises(PlantError, match="not built.*C\\+\\+17 compiler"):
        ArmPlant(model, [0.0, 0.0], [0.0, 0.0], native=True)


@built
def test_bad_arguments_are_named() -> None:
    module = arm_native.native_module()
    handle = arm_native.native_model(RobotModel.from_urdf(URDF / "paper2dof.urdf").pinocchio_model, module)
    q, out = np.zeros(2), np.zeros((2, 2))
    with pytest.raises(ValueError, match="q must have 2 values, got 3"):
        module.rk4(handle, np.zeros(3), q, q, 0.0, 1e-4, 10, out)
    with pytest.raises(ValueError, match="tau must be float64"):
        module.rk4(handle, q, q, np.zeros(2, dtype=np.float32), 0.0, 1e-4, 10, out)
    with pytest.raises(ValueError, match="out must have 4 values"):
        module.ab4(handle, q, q, q, 0.0, 1e-4, 10, np.zeros(3))
    with pytest.raises(ValueError, match="need h > 0 and n_sub >= 1"):
        module.rk4(handle, q, q, q, 0.0, 1e-4, 0, out)
    with pytest.raises(ValueError, match="t0 must be finite"):
        module.rk4(handle, q, q, q, float("nan"), 1e-4, 10, out)
    with pytest.raises(ValueError, match="C-contiguous"):
        module.rk4(handle, np.zeros(4)[::2], q, q, 0.0, 1e-4, 10, out)
    with pytest.raises(ValueError, match="PyCapsule"):  # not a model handle
        module.rk4(object(), q, q, q, 0.0, 1e-4, 10, out)
    with pytest.raises(ValueError, match="unsupported joint type"):
        module.model("JointModelSpherical", np.zeros(30), np.zeros(6))
    with pytest.raises(ValueError, match="parent"):
        module.model("JointModelRZ,JointModelRZ", np.r_[np.zeros(30), [5.0], np.zeros(29)], np.zeros(6))


@built
def test_a_non_finite_hold_is_refused_and_keeps_the_state() -> None:
    model = RobotModel.from_urdf(URDF / "paper2dof.urdf")
    plant = ArmPlant(model, [0.3, 0.5], [0.0, 0.0], native=True)
    with pytest.raises(PlantError, match="non-finite"):
        plant.advance([1e300, -1e300], 1e-3)
    np.testing.assert_array_equal(plant.q, [0.3, 0.5])
    plant.advance([0.0, 0.0], 1e-3)
    assert np.all(np.isfinite(plant.q))
