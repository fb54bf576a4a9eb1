"""Closed-form dynamics of the paper2dof arm (planar 2R, gravity −y of the plane), for tests.

Derivation (Lagrange; link i mass m_i, length l_i, COM at c_i = l_i/2, inertia J_i about its
COM about z; angles q1 from +x, q2 relative):
  M11 = m1 c1² + J1 + m2 (l1² + c2² + 2 l1 c2 cos q2) + J2
  M12 = M21 = m2 (c2² + l1 c2 cos q2) + J2,   M22 = m2 c2² + J2
  h = −m2 l1 c2 sin q2
  C (Christoffel) = [[h q̇2, h (q̇1 + q̇2)], [−h q̇1, 0]]
  g1 = (m1 c1 + m2 l1) g0 cos q1 + m2 c2 g0 cos(q1 + q2),  g2 = m2 c2 g0 cos(q1 + q2)
Written independently of Pinocchio so that tests compare two derivations.
"""
from __future__ import annotations

import numpy as np

G0 = 9.81
L1 = 0.3
C1 = C2 = 0.15


def params(scale: tuple[float, float] = (1.0, 1.0)) -> tuple[float, float, float, float]:
    """(m1, J1, m2, J2) with each link's mass and inertia scaled."""
    return 2.0 * scale[0], 0.02 * scale[0], 2.0 * scale[1], 0.02 * scale[1]


def mass_matrix(q: np.ndarray, scale: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    m1, j1, m2, j2 = params(scale)
    c = np.cos(q[1])
    m11 = m1 * C1**2 + j1 + m2 * (L1**2 + C2**2 + 2 * L1 * C2 * c) + j2
    m12 = m2 * (C2**2 + L1 * C2 * c) + j2
    m22 = m2 * C2**2 + j2
    return np.array([[m11, m12], [m12, m22]])


def coriolis_matrix(q: np.ndarray, dq: np.ndarray, scale: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    _, _, m2, _ = params(scale)
    h = -m2 * L1 * C2 * np.sin(q[1])
    return np.array([[h * dq[1], h * (dq[0] + dq[1])], [-h * dq[0], 0.0]])


def gravity(q: np.ndarray, scale: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    m1, _, m2, _ = params(scale)
    c12 = np.cos(q[0] + q[1])
    return np.array([(m1 * C1 + m2 * L1) * G0 * np.cos(q[0]) + m2 * C2 * G0 * c12, m2 * C2 * G0 * c12])


def energy(q: np.ndarray, dq: np.ndarray) -> float:
    """Kinetic + potential energy (height = y in the plane, zero at the base)."""
    m1, _, m2, _ = params()
    potential = G0 * (m1 * C1 * np.sin(q[0]) + m2 * (L1 * np.sin(q[0]) + C2 * np.sin(q[0] + q[1])))
    return 0.5 * dq @ mass_matrix(q) @ dq + potential
