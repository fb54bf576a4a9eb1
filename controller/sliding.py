"""The sliding surface and the model-based part every sliding-mode law here shares.

    e = q − q_d,  ė = q̇ − q̇_d,  S = ė + λ e
    q̇_r = q̇_d − λ e,  q̈_r = q̈_d − λ ė
    τ_eq = M̂(q) q̈_r + Ĉ(q, q̇) q̇_r + ĝ(q)                                (ISMC.md, paper eq. 9)

A sliding-mode law is then τ = τ_eq − K ∘ sw(S) (:func:`sliding_torque`); super-twisting adds
its own term to τ_eq. Also here: the sampled-data boundary-layer rule (ISMC.md safeguard 5).
"""
from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np

from controller.base import Measurement, Reference
from controller.model import RobotModel
from controller.params import Switching, switch

# Configurations sampled to bound λ_max(M̂⁻¹) over the joint range.
_GRID_POINTS_PER_JOINT = 13
_MAX_GRID_SAMPLES = 4096
_RANDOM_SAMPLES = 4096


class SlidingTerms(NamedTuple):
    """Everything one tick of a sliding-mode law needs, computed once."""

    e: np.ndarray
    de: np.ndarray
    s: np.ndarray
    tau_eq: np.ndarray
    M: np.ndarray


def sliding_terms(model: RobotModel, measurement: Measurement, reference: Reference, lam: np.ndarray) -> SlidingTerms:
    """e, ė, S and τ_eq = M̂ q̈_r + Ĉ q̇_r + ĝ at one sample (three Pinocchio calls)."""
    q, dq = measurement.q, measurement.dq
    e = q - reference.q
    de = dq - reference.dq
    M, C, g = model.dynamics(q, dq)
    lam_e = lam * e
    tau_eq = M @ (reference.ddq - lam * de)  # in place below: the same sums in the same order
    tau_eq += C @ (reference.dq - lam_e)
    tau_eq += g
    return SlidingTerms(e=e, de=de, s=de + lam_e, tau_eq=tau_eq, M=M)


def sliding_torque(terms: SlidingTerms, gain: np.ndarray, phi: np.ndarray, mode: Switching) -> np.ndarray:
    """τ = τ_eq − K ∘ sw(S)."""
    sw = switch(terms.s, phi, mode)
    sw *= gain
    return np.subtract(terms.tau_eq, sw, out=sw)


def _sample_configurations(model: RobotModel) -> np.ndarray:
    """Deterministic configurations covering the joint range (joint 1 never changes M).

    Revolute joints enter M only through sines and cosines, so their range is cut to one turn.
    A full grid is used when it has at most 4096 points, otherwise 4096 seeded uniform draws.
    """
    lower, upper = model.position_limits
    lower = np.maximum(lower, -np.pi)
    upper = np.minimum(upper, np.pi)
    n = model.n_joints
    if n == 1:
        return np.zeros((1, 1))
    axes = [np.linspace(lower[j], upper[j], _GRID_POINTS_PER_JOINT) for j in range(1, n)]
    if _GRID_POINTS_PER_JOINT ** (n - 1) <= _MAX_GRID_SAMPLES:
        rest = np.array(list(itertools.product(*axes)))
    else:
        rng = np.random.default_rng(0)
        rest = rng.uniform(lower[1:], upper[1:], size=(_RANDOM_SAMPLES, n - 1))
    return np.column_stack([np.zeros(len(rest)), rest])


def inverse_mass_bound(model: RobotModel) -> float:
    """max over sampled configurations of λ_max(M̂(q)⁻¹) = 1 / λ_min(M̂(q)) [1/(kg·m²)]."""
    worst = 0.0
    for q in _sample_configurations(model):
        worst = max(worst, 1.0 / float(np.linalg.eigvalsh(model.mass_matrix(q))[0]))
    return worst


def _joint_scaled_bound(model: RobotModel) -> tuple[np.ndarray, float]:
    """w_i = max_q (M̂⁻¹)_ii and μ = max_q λ_max(W^-½ M̂⁻¹ W^-½) over the sampled configurations."""
    inverses = [np.linalg.inv(model.mass_matrix(q)) for q in _sample_configurations(model)]
    w = np.max([np.diag(m_inv) for m_inv in inverses], axis=0)
    scale = 1.0 / np.sqrt(w)
    mu = max(float(np.linalg.eigvalsh(scale[:, None] * m_inv * scale[None, :])[-1]) for m_inv in inverses)
    return w, mu


def stable_phi(
    model: RobotModel, K_max: np.ndarray | float, dt: float, margin: float = 2.0, *, per_joint: bool = False
) -> np.ndarray:
    """Boundary-layer width per joint from the sampled-data rule (ISMC.md safeguard 5).

    Inside the layer the sampled loop is S⁺ ≈ (I − dt·M⁻¹·diag(K/φ)) S, stable when every
    eigenvalue of dt·M⁻¹·diag(K/φ) is below 2.

    Default (the rule as ISMC.md writes it): λ_max(M⁻¹ diag(d)) ≤ λ_max(M⁻¹)·max(d), so
    φ_i = margin · dt · λ_max(M̂⁻¹) · K_max_i / 2 with λ_max(M̂⁻¹) the worst case over the
    sampled joint range. One stiff direction (e.g. the yaw of an arm pointing up) then widens
    every joint's layer.

    ``per_joint=True``: the same eigenvalue condition met exactly for every sampled
    configuration with a joint-wise scaling: φ_i = margin · dt · μ · w_i · K_max_i / 2 with
    w_i = max (M̂⁻¹)_ii and μ = max λ_max(W^-½ M̂⁻¹ W^-½) (≤ n); each joint's layer then
    follows its own worst inverse inertia.
    The margin also covers the gap between M̂ and the true M.
    """
    k = np.broadcast_to(np.asarray(K_max, dtype=float), (model.n_joints,))
    if per_joint:
        w, mu = _joint_scaled_bound(model)
        phi = margin * dt * mu * w * k / 2.0
    else:
        phi = margin * dt * inverse_mass_bound(model) * k / 2.0
    phi.setflags(write=False)
    return phi


class BoundController:
    """What every controller object holds: its name, model, design period and parameters
    broadcast to the model's joints (with φ resolved by the stability rule where it is None).

    Subclasses call ``_bind`` from ``__init__``; the maths stays in their ``step``.
    """

    name: str
    model: RobotModel
    params: object
    dt: float
    n_joints: int

    def _bind(self, model: RobotModel, params: object, dt: float, keys: dict[str, str], name: str,
              *, phi_gain: str | None = None) -> None:
        """phi_gain: the parameter whose value bounds the switching gain in the φ rule."""
        import dataclasses

        from controller.params import broadcast, positive_scalar

        dt = positive_scalar("dt", dt)
        params = broadcast(params, model.n_joints, keys)
        if phi_gain is not None and getattr(params, "phi") is None:
            params = dataclasses.replace(params, phi=stable_phi(model, getattr(params, phi_gain), dt))
        self.name = name
        self.model = model
        self.params = params
        self.dt = dt
        self.n_joints = model.n_joints
