"""Reference trajectories with analytic derivatives (the law needs q̈_d, not a finite difference)."""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from controller.base import Reference
from controller.errors import ParameterError

ArrayLike = float | Sequence[float] | np.ndarray


def _per_joint(name: str, value: ArrayLike, n: int) -> np.ndarray:
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.size == 1 and n > 1:
        arr = np.full(n, arr[0])
    if arr.size != n:
        raise ParameterError(f"{name} must have 1 or {n} values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name} must be finite, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Sinusoid:
    """q_d = offset + amplitude·sin(omega·t + phase), per joint (a cosine is phase = π/2).

    paper2dof: offset 0, amplitude 10, omega 1, phase (π/2, 0) gives 10·[cos t, sin t].
    """

    offset: np.ndarray
    amplitude: np.ndarray
    omega: np.ndarray
    phase: np.ndarray

    def __init__(self, offset: ArrayLike, amplitude: ArrayLike, omega: ArrayLike, phase: ArrayLike = 0.0) -> None:
        sizes = [np.size(v) for v in (offset, amplitude, omega, phase)]
        n = max(sizes)
        object.__setattr__(self, "offset", _per_joint("offset", offset, n))
        object.__setattr__(self, "amplitude", _per_joint("amplitude", amplitude, n))
        object.__setattr__(self, "omega", _per_joint("omega", omega, n))
        object.__setattr__(self, "phase", _per_joint("phase", phase, n))
        aw = self.amplitude * self.omega  # the products at() needs, once (same values)
        object.__setattr__(self, "_aw", aw)
        object.__setattr__(self, "_neg_aw_omega", -aw * self.omega)

    @property
    def n_joints(self) -> int:
        return int(self.offset.size)

    def at(self, t: float) -> Reference:
        """Position, velocity and acceleration at time t [s]."""
        if not math.isfinite(t):
            raise ParameterError(f"t must be finite, got {t}")
        arg = self.omega * t
        arg += self.phase
        s = np.sin(arg)
        return Reference(q=self.offset + self.amplitude * s, dq=self._aw * np.cos(arg, out=arg), ddq=self._neg_aw_omega * s)

    def table(self, times: np.ndarray) -> list[Reference]:
        """``[self.at(t) for t in times]`` computed in one vectorised pass (the same element-wise
        operations, so the same numbers): the offline simulator's whole reference at once."""
        times = np.asarray(times, dtype=float)
        if not np.all(np.isfinite(times)):
            raise ParameterError("times must be finite")
        arg = self.omega * times[:, None] + self.phase
        s = np.sin(arg)
        q = self.offset + self.amplitude * s
        dq = self._aw * np.cos(arg)
        ddq = self._neg_aw_omega * s
        return [Reference(q=q[k], dq=dq[k], ddq=ddq[k]) for k in range(times.size)]

    def to_dict(self) -> dict[str, list[float]]:
        """JSON-serialisable description (for run records)."""
        return {k: getattr(self, k).tolist() for k in ("offset", "amplitude", "omega", "phase")}
