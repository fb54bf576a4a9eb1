"""Joint-side SI units <-> drive units, from the gear ratio, encoder and rated torque.

Why here: every protocol needs the same conversions, and they must be pure and exact so that
the emulated drive and the host drive agree to the count.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.errors import ConfigurationError


@dataclass(frozen=True, slots=True)
class JointScaling:
    """How one joint's drive counts map to SI at the joint (output side of the gear).

    gear_ratio: motor revolutions per joint revolution (> 0).
    counts_per_rev: encoder counts per motor revolution (> 0).
    rated_torque_nm: motor rated torque (CiA 402 object 0x6076, in N·m, > 0); target and
        actual torque (0x6071 / 0x6077) are per mille of it, on the motor side.
    """

    gear_ratio: float = 1.0
    counts_per_rev: int = 16384
    rated_torque_nm: float = 1.0

    def __post_init__(self) -> None:
        if not (self.gear_ratio > 0 and math.isfinite(self.gear_ratio)):
            raise ConfigurationError(f"gear_ratio must be a finite number > 0, got {self.gear_ratio!r}")
        if not (isinstance(self.counts_per_rev, int) and self.counts_per_rev > 0):
            raise ConfigurationError(f"counts_per_rev must be an integer > 0, got {self.counts_per_rev!r}")
        if not (self.rated_torque_nm > 0 and math.isfinite(self.rated_torque_nm)):
            raise ConfigurationError(f"rated_torque_nm must be a finite number > 0, got {self.rated_torque_nm!r}")

    @property
    def counts_per_rad(self) -> float:
        """Encoder counts per joint radian."""
        return self.counts_per_rev * self.gear_ratio / (2.0 * math.pi)

    def rad_to_counts(self, angle_rad: float) -> int:
        """Joint angle -> nearest encoder count (what an encoder reading would show)."""
        return int(round(angle_rad * self.counts_per_rad))

    def counts_to_rad(self, counts: int) -> float:
        return counts / self.counts_per_rad

    def torque_to_permille(self, torque_nm: float) -> int:
        """Joint torque -> per mille of motor rated torque, rounded, saturated to int16."""
        permille = torque_nm / self.gear_ratio / self.rated_torque_nm * 1000.0
        if not math.isfinite(permille):
            return 0
        return max(-32768, min(32767, int(round(permille))))

    def permille_to_torque(self, permille: int) -> float:
        return permille / 1000.0 * self.rated_torque_nm * self.gear_ratio

    @property
    def max_torque_nm(self) -> float:
        """Largest joint torque the int16 per-mille field can carry."""
        return 32767 / 1000.0 * self.rated_torque_nm * self.gear_ratio
