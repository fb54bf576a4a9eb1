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

    @property
    def n_joints(self) -> int:
        return int(self.offset.size)

    def at(self, t: float) -> Reference:
        """Position, velocity and acceleration at time t [s]."""
        if not math.isfinite(t):
            raise ParameterError(f"t must be finite, got {t}")
        arg = self.omega * t + self.phase
        s, c = np.sin(arg), np.cos(arg)
        aw = self.amplitude * self.omega
        return Reference(q=self.offset + self.amplitude * s, dq=aw * c, ddq=-aw * self.omega * s)

    def to_dict(self) -> dict[str, list[float]]:
        """JSON-serialisable description (for run records)."""
        return {k: getattr(self, k).tolist() for k in ("offset", "amplitude", "omega", "phase")}
