"""Validation and broadcasting of per-joint controller parameters, and the switching functions.

Every parameter is a per-joint vector; a scalar is broadcast once the model's joint count is
known (:func:`broadcast`). Error messages use the public parameter names (the override keys
of :mod:`controller.registry`, e.g. ``lambda``), so a user sees the name they typed.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from enum import StrEnum
from typing import Any, TypeVar

import numpy as np

from controller.errors import ParameterError

VectorLike = float | Sequence[float] | np.ndarray

P = TypeVar("P")


class Switching(StrEnum):
    """The discontinuous part of a sliding-mode law."""

    SAT = "sat"  # sat(S/φ) = clip(S/φ, −1, 1): boundary layer of half-width φ
    SGN = "sgn"  # sgn(S), sgn(0) = 0


class IntegralMode(StrEnum):
    """How ISMC reads I = ∫(|S| − ψ) dt (ISMC.md safeguards 1-3)."""

    CLAMP = "clamp"  # running integral clamped to [I_min, I_max] at every tick
    WINDOW = "window"  # integral over the last window_s seconds, then clamped


def vector(key: str, value: VectorLike, *, gt: float | None = None, ge: float | None = None) -> np.ndarray:
    """A read-only 1-D float vector, finite and bounded below; ``key`` names it in errors."""
    try:
        arr = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as err:
        raise ParameterError(f"{key} must be a number or a list of numbers, got {value!r}") from err
    if arr.size == 0:
        raise ParameterError(f"{key} must have at least one value, got none")
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{key} must be finite, got {_show(arr)}")
    if gt is not None and not np.all(arr > gt):
        raise ParameterError(f"{key} must be > {gt:g}, got {_show(arr)}")
    if ge is not None and not np.all(arr >= ge):
        raise ParameterError(f"{key} must be >= {ge:g}, got {_show(arr)}")
    arr.setflags(write=False)
    return arr


def resolve_ismc_gains(params: Any) -> None:
    """The checks and defaults ISMC and its successors share, written onto a frozen params
    dataclass: lambda, K0, delta, K_max > K0, psi = lambda·delta, I_min < I_max = ln K_max."""
    def put(name: str, value: Any) -> None:
        object.__setattr__(params, name, value)

    put("lam", vector("lambda", params.lam, gt=0.0))
    put("K0", vector("K0", params.K0, gt=0.0))
    put("delta", vector("delta", params.delta, gt=0.0))
    put("K_max", vector("K_max", params.K_max, gt=0.0))
    if not np.all(params.K_max > params.K0):
        raise ParameterError(f"K_max must be > K0, got K_max={params.K_max.tolist()}, K0={params.K0.tolist()}")
    put("psi", params.lam * params.delta if params.psi is None else vector("psi", params.psi, gt=0.0))
    put("I_min", vector("I_min", params.I_min))
    put("I_max", np.log(params.K_max) if params.I_max is None else vector("I_max", params.I_max))
    if not np.all(params.I_max > params.I_min):
        raise ParameterError(f"I_max must be > I_min, got I_max={params.I_max.tolist()}, I_min={params.I_min.tolist()}")


def positive_scalar(key: str, value: float) -> float:
    """A finite float > 0."""
    try:
        x = float(value)
    except (TypeError, ValueError) as err:
        raise ParameterError(f"{key} must be a number, got {value!r}") from err
    if not (math.isfinite(x) and x > 0.0):
        raise ParameterError(f"{key} must be finite and > 0, got {x:g}")
    return x


def choice(key: str, value: Any, enum: type[StrEnum]) -> Any:
    """A member of ``enum`` from itself or its string value."""
    try:
        return enum(value)
    except ValueError as err:
        allowed = ", ".join(repr(m.value) for m in enum)  # type: ignore[attr-defined]
        raise ParameterError(f"{key} must be one of {allowed}, got {value!r}") from err


def _show(arr: np.ndarray) -> str:
    return f"{arr[0]:g}" if arr.size == 1 else "[" + ", ".join(f"{x:g}" for x in arr) + "]"


def broadcast(params: P, n_joints: int, keys: dict[str, str]) -> P:
    """A copy of a params dataclass with every vector field of size 1 expanded to n_joints.

    ``keys`` maps field names to public names for the error message.
    :raises ParameterError: a vector whose size is neither 1 nor n_joints.
    """
    changes: dict[str, np.ndarray] = {}
    for field in dataclasses.fields(params):  # type: ignore[arg-type]
        value = getattr(params, field.name)
        if not isinstance(value, np.ndarray):
            continue
        if value.size == n_joints:
            continue
        if value.size != 1:
            key = keys.get(field.name, field.name)
            raise ParameterError(f"{key} has {value.size} values; the model has {n_joints} joints (give 1 or {n_joints})")
        full = np.full(n_joints, value[0])
        full.setflags(write=False)
        changes[field.name] = full
    return dataclasses.replace(params, **changes) if changes else params  # type: ignore[type-var]


def sgn(x: np.ndarray) -> np.ndarray:
    """Sign with sgn(0) = 0 (ISMC.md safeguard 6)."""
    return np.sign(x)


def sat(x: np.ndarray) -> np.ndarray:
    """clip(x, −1, 1) (as maximum then minimum: np.clip's numbers without its Python wrapper)."""
    out = np.maximum(x, -1.0)
    return np.minimum(out, 1.0, out=out)


def clip(x: np.ndarray, lower: np.ndarray | float, upper: np.ndarray | float) -> np.ndarray:
    """np.clip(x, lower, upper) for lower <= upper, bit for bit, at a third of its cost on
    small vectors (np.clip goes through a Python-level wrapper; this is two ufunc calls)."""
    out = np.maximum(x, lower)
    return np.minimum(out, upper, out=out)


def switch(s: np.ndarray, phi: np.ndarray, mode: Switching) -> np.ndarray:
    """sw(S): sat(S/φ) or sgn(S)."""
    if mode is Switching.SAT:
        out = s / phi
        np.maximum(out, -1.0, out=out)
        return np.minimum(out, 1.0, out=out)
    return np.sign(s)


def check_dt(dt: float) -> None:
    """A step period must be finite and > 0 (cheap: on every tick)."""
    if not (dt > 0.0 and math.isfinite(dt)):
        raise ParameterError(f"dt must be finite and > 0, got {dt!r}")


def to_json(params: Any, keys: dict[str, str]) -> dict[str, object]:
    """Public name -> JSON value (lists per joint, strings for modes) of a params dataclass."""
    out: dict[str, object] = {}
    for name, key in keys.items():
        value = getattr(params, name)
        if isinstance(value, np.ndarray):
            out[key] = [float(x) for x in value]
        elif isinstance(value, StrEnum):
            out[key] = value.value
        elif value is None:
            out[key] = None
        else:
            out[key] = float(value)
    return out
