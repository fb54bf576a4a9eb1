"""The compiled sub-step loops of :class:`virtual_bus.arm.ArmPlant` (optional).

``virtual_bus/_arm_native.cpp`` runs the plant's RK4 and AB4 sub-steps on Pinocchio's ABA
without returning to Python between the calls: same sub-step, same stage inputs, same stages.
It is built with the package when a C++17 compiler is present (setup.py: an optional
extension) and rebuilds its Pinocchio model from :func:`describe`, so it needs no Pinocchio
library at run time. Without it the plant runs its Python loops; ``HIL_PLANT_NATIVE=0`` in the
environment asks for those even when it is built (for comparisons).

Results agree with the Python loops to rounding (~1e-16 relative per sub-step: the same
arithmetic summed in another order), not bit for bit; each backend alone is deterministic.
"""
from __future__ import annotations

import os
from types import ModuleType

import numpy as np
import pinocchio as pin

from virtual_bus.disturbance import ScenarioDisturbance
from virtual_bus.errors import PlantError

try:
    from virtual_bus import _arm_native as _native
except ImportError:  # not built (no compiler when the package was installed)
    _native = None

#: Values per joint in the description (see _arm_native.cpp).
PARAMS_PER_JOINT = 30


def native_module() -> ModuleType | None:
    """The compiled module when it is built and not switched off by ``HIL_PLANT_NATIVE=0``."""
    if os.environ.get("HIL_PLANT_NATIVE", "1").strip() == "0":
        return None
    return _native


def select(native: bool | None, disturbance: object | None) -> ModuleType | None:
    """The module a plant asking for ``native`` (None: where built and not switched off, True:
    required, False: never) with ``disturbance`` runs on; None = its Python loops.

    :raises PlantError: ``native=True`` where the module is not built, or with a disturbance it
        cannot evaluate (anything but a ScenarioDisturbance).
    """
    if native is False:
        return None
    if native and _native is None:
        raise PlantError("the compiled plant loops (virtual_bus._arm_native) are not built: "
                         "install a C++17 compiler and reinstall the package (uv sync --reinstall-package hil)")
    if disturbance is not None and type(disturbance) is not ScenarioDisturbance:
        if native:
            raise PlantError("the compiled plant loops take no disturbance but ScenarioDisturbance")
        return None  # any other callable is evaluated by the Python loops
    return _native if native else native_module()


def available() -> bool:
    """True when the compiled loops are built (whatever HIL_PLANT_NATIVE says)."""
    return _native is not None


def describe(model: pin.Model) -> tuple[str, np.ndarray, np.ndarray]:
    """(joint kinds, 30 numbers per joint, gravity): what the compiled module rebuilds the model
    from. Only the parts ABA reads: tree, joint types and axes, placements, the inertia each joint
    carries, armature, gravity."""
    kinds, rows = [], []
    for j in range(1, model.njoints):
        joint = model.joints[j]
        if joint.nq != 1 or joint.nv != 1:
            raise PlantError(f"joint {model.names[j]!r} ({joint.shortname()}) is not a 1-DoF joint")
        axis = np.asarray(getattr(joint.extract(), "axis", np.zeros(3)), dtype=float).reshape(3)  # unaligned kinds
        placement, inertia = model.jointPlacements[j], model.inertias[j]
        rows.append(np.concatenate([
            [float(model.parents[j])], placement.rotation.reshape(-1), placement.translation, axis,
            [inertia.mass], inertia.lever, inertia.inertia.reshape(-1), [float(model.armature[joint.idx_v])],
        ]))
        kinds.append(joint.shortname())
    gravity = np.concatenate([model.gravity.linear, model.gravity.angular])
    return ",".join(kinds), np.ascontiguousarray(np.concatenate(rows)), np.ascontiguousarray(gravity, dtype=float)


def native_model(model: pin.Model, module: ModuleType, disturbance: ScenarioDisturbance | None = None) -> object:
    """The compiled module's handle on ``model``, subtracting ``disturbance`` from τ.

    :raises PlantError: a joint it does not support (RobotModel accepts only those it does).
    """
    try:
        handle = module.model(*describe(model))
        if disturbance is not None:
            d = disturbance
            omega, phase = d.rates_and_phases()
            module.disturbance(handle, d.amplitude, omega, phase, d.step_torque, d.step_time_s)
    except ValueError as err:
        raise PlantError(f"compiled plant: {err}") from err
    return handle
