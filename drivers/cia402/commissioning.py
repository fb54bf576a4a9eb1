"""SDO access to one joint's drive, by index or name: start-up and commissioning, never the
cyclic path (an SDO round trip takes milliseconds and waits for its answer)."""
from __future__ import annotations

from typing import Sequence

from drivers.cia402.host_canopen import DriveSdo
from drivers.errors import DriveError


class SdoAccess:
    """Cia402Bus's object reads and writes (its ``_sdo`` clients, one per joint, in joint order)."""

    name: str
    joint_names: tuple[str, ...]
    _sdo: Sequence[DriveSdo]

    def read_object(self, joint: int | str, index: int, subindex: int = 0) -> int:
        """SDO upload of one object of `joint`'s drive."""
        return self._sdo[self._index(joint)].read(index, subindex)

    def write_object(self, joint: int | str, index: int, subindex: int, value: int) -> None:
        """SDO download of one object of `joint`'s drive."""
        self._sdo[self._index(joint)].write(index, subindex, value)

    def _index(self, joint: int | str) -> int:
        if isinstance(joint, int) and 0 <= joint < len(self.joint_names):
            return joint
        if joint in self.joint_names:
            return self.joint_names.index(joint)  # type: ignore[arg-type]
        raise DriveError(f"bus {self.name}: no joint {joint!r} (have {self.joint_names})")
