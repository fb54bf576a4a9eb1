"""Rigid-body model of an arm, built by Pinocchio from a URDF.

The controller's estimates M̂, Ĉ, ĝ and the plant emulator's true dynamics come from the same
class, built from different URDFs or with ``mass_scale`` (the controller's model mismatch).
Gravity is Pinocchio's world gravity (0, 0, -9.81); each URDF orients its base so that this is
the physical direction (see configs/urdf/paper2dof.urdf).

Each instance owns one ``pinocchio.Data``: evaluation is cheap (no allocation beyond the
returned arrays) but not thread-safe; use :meth:`RobotModel.copy` to get one per thread.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from controller.errors import ModelError

# Joint types whose configuration is one angle/offset (nq == nv == 1): all the control law
# and the drives understand. Continuous URDF joints (cos/sin, nq = 2) are rejected.
_ONE_DOF_JOINTS = frozenset(
    {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned",
     "JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}
)


class Dynamics(NamedTuple):
    """M(q), C(q, dq) (Christoffel form) and g(q) at one state."""

    M: np.ndarray
    C: np.ndarray
    g: np.ndarray


def _pinocchio_message(err: Exception) -> str:
    """The 'message:' line of a Pinocchio exception (its full text is a C++ signature dump)."""
    text = str(err)
    lines = [ln.strip() for ln in text.splitlines()]
    for i, line in enumerate(lines):
        if line == "message:" and i + 1 < len(lines):
            return lines[i + 1]
    return lines[0] if lines else type(err).__name__


class RobotModel:
    """Joint-space dynamics M q̈ + C q̇ + g = τ of a fixed-base arm of 1-DoF joints."""

    __slots__ = ("_model", "_data", "_source", "_mass_scale")

    def __init__(self, model: pin.Model, *, source: str, mass_scale: tuple[float, ...]) -> None:
        """Wrap an already-built Pinocchio model; use :meth:`from_urdf` instead."""
        self._model = model
        self._data = model.createData()
        self._source = source
        self._mass_scale = mass_scale

    @classmethod
    def from_urdf(cls, path: str | Path, *, mass_scale: Sequence[float] | None = None) -> RobotModel:
        """Build from a URDF; ``mass_scale`` scales each moving link's mass and inertia.

        :raises ModelError: file missing/unparsable, a joint that is not 1-DoF, or a bad scale.
        """
        source = str(path)
        if not Path(source).is_file():
            raise ModelError(f"URDF {source}: file not found")
        try:
            model = pin.buildModelFromUrdf(source)
        except (ValueError, RuntimeError) as err:
            raise ModelError(f"URDF {source}: cannot be parsed ({_pinocchio_message(err)})") from err
        n_links = model.njoints - 1
        if n_links < 1:
            raise ModelError(f"URDF {source}: no moving joint")
        for joint_id in range(1, model.njoints):
            kind = model.joints[joint_id].shortname()
            if kind not in _ONE_DOF_JOINTS:
                raise ModelError(
                    f"URDF {source}: joint {model.names[joint_id]!r} is {kind}; only 1-DoF "
                    "revolute/prismatic joints are supported (use 'revolute', not 'continuous')"
                )
        scale = cls._check_mass_scale(source, mass_scale, n_links)
        for joint_id, factor in enumerate(scale, start=1):
            if factor != 1.0:
                inertia = model.inertias[joint_id]
                model.inertias[joint_id] = pin.Inertia(
                    inertia.mass * factor, inertia.lever.copy(), inertia.inertia * factor
                )
        return cls(model, source=source, mass_scale=scale)

    @staticmethod
    def _check_mass_scale(source: str, mass_scale: Sequence[float] | None, n_links: int) -> tuple[float, ...]:
        if mass_scale is None:
            return (1.0,) * n_links
        scale = tuple(float(x) for x in mass_scale)
        if len(scale) != n_links:
            raise ModelError(f"URDF {source}: mass_scale has {len(scale)} factors, the model has {n_links} moving links")
        for i, factor in enumerate(scale):
            if not (np.isfinite(factor) and factor > 0.0):
                raise ModelError(f"URDF {source}: mass_scale[{i}] must be finite and > 0, got {factor}")
        return scale

    def copy(self) -> RobotModel:
        """Same model, own Pinocchio Data (for use from another thread)."""
        return RobotModel(self._model, source=self._source, mass_scale=self._mass_scale)

    # --- description -------------------------------------------------------------------------

    @property
    def source(self) -> str:
        """Path of the URDF this model was built from."""
        return self._source

    @property
    def mass_scale(self) -> tuple[float, ...]:
        """Per-link mass/inertia factors applied to the URDF (1.0 = as written)."""
        return self._mass_scale

    @property
    def n_joints(self) -> int:
        return self._model.nv

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self._model.names[1:])

    @property
    def position_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) [rad or m] from the URDF."""
        return self._model.lowerPositionLimit.copy(), self._model.upperPositionLimit.copy()

    @property
    def velocity_limits(self) -> np.ndarray:
        return self._model.velocityLimit.copy()

    @property
    def effort_limits(self) -> np.ndarray:
        return self._model.effortLimit.copy()

    @property
    def pinocchio_model(self) -> pin.Model:
        """The underlying model (read-only use: the plant's integrator calls pin.aba on it)."""
        return self._model

    @property
    def pinocchio_data(self) -> pin.Data:
        """This instance's workspace; shared with every method of this instance."""
        return self._data

    def __repr__(self) -> str:
        return f"RobotModel({self._source!r}, n_joints={self.n_joints}, mass_scale={self._mass_scale})"

    # --- dynamics (hot path: one Pinocchio call each, results are fresh arrays) ----------------

    def _error(self, what: str, err: Exception) -> ModelError:
        return ModelError(f"model {self._source}: {what}: {_pinocchio_message(err)}")

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q), symmetric positive definite (n×n)."""
        try:
            return pin.crba(self._model, self._data, q)
        except (ValueError, TypeError, RuntimeError) as err:
            raise self._error("mass_matrix", err) from err

    def coriolis_matrix(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """C(q, dq) in Christoffel form: Ṁ − 2C is skew-symmetric."""
        try:
            return pin.computeCoriolisMatrix(self._model, self._data, q, dq)
        except (ValueError, TypeError, RuntimeError) as err:
            raise self._error("coriolis_matrix", err) from err

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """g(q): joint torques that hold the arm still against gravity."""
        try:
            return pin.computeGeneralizedGravity(self._model, self._data, q)
        except (ValueError, TypeError, RuntimeError) as err:
            raise self._error("gravity", err) from err

    def dynamics(self, q: np.ndarray, dq: np.ndarray) -> Dynamics:
        """(M, C, g) at one state in three Pinocchio calls (the controller's per-tick cost)."""
        model, data = self._model, self._data
        try:
            return Dynamics(
                pin.crba(model, data, q),
                pin.computeCoriolisMatrix(model, data, q, dq),
                pin.computeGeneralizedGravity(model, data, q),
            )
        except (ValueError, TypeError, RuntimeError) as err:
            raise self._error("dynamics", err) from err

    def forward_dynamics(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """q̈ = M⁻¹(τ − C q̇ − g) by the articulated-body algorithm."""
        try:
            return pin.aba(self._model, self._data, q, dq, tau)
        except (ValueError, TypeError, RuntimeError) as err:
            raise self._error("forward_dynamics", err) from err

    def inverse_dynamics(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        """τ = M q̈ + C q̇ + g by recursive Newton–Euler."""
        try:
            return pin.rnea(self._model, self._data, q, dq, ddq)
        except (ValueError, TypeError, RuntimeError) as err:
            raise self._error("inverse_dynamics", err) from err

    def kinetic_energy(self, q: np.ndarray, dq: np.ndarray) -> float:
        """½ q̇ᵀ M q̇ [J]."""
        try:
            return float(pin.computeKineticEnergy(self._model, self._data, q, dq))
        except (ValueError, TypeError, RuntimeError) as err:
            raise self._error("kinetic_energy", err) from err

    def potential_energy(self, q: np.ndarray) -> float:
        """Gravitational potential energy [J] (zero at the world origin's height)."""
        try:
            return float(pin.computePotentialEnergy(self._model, self._data, q))
        except (ValueError, TypeError, RuntimeError) as err:
            raise self._error("potential_energy", err) from err
