"""Per-joint CiA 402 configuration shared by the host drive and the emulated drive.

Pure data (no bus): virtual_bus may import it, as it imports the codecs.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from drivers.errors import ConfigurationError
from drivers.scaling import JointScaling

#: The EDS of the hil CST drive (host and emulator read the same file).
DEFAULT_EDS_PATH = Path(__file__).resolve().parents[2] / "configs" / "eds" / "hil_cia402.eds"


@dataclass(frozen=True, slots=True)
class Cia402Joint:
    """One joint driven by a CiA 402 drive in cyclic synchronous torque.

    rpdo_watchdog_ms: RPDO1 deadline (0x1400:5 event timer, CiA 301 RPDO timeout): no RPDO1
        for this long while OPERATION ENABLED -> the drive faults (EMCY 0x8250). 0 = off.
        Start cycling promptly after start(): the watchdog runs from the last enable frame.
    heartbeat_consumer_ms: the drive's heartbeat consumer time for the host's heartbeat
        (0x1016:1); the host then produces its heartbeat, on the clock the drive's timers run on
        (drivers/cia402/heartbeat.py: the wall, or the loop's cycles in lockstep). 0 = off (the
        default). The host's consumer of the drive's own heartbeat is per bus (Cia402Bus).
    max_torque_permille: 0x6072, per mille of rated torque; the host saturates commands to it
        and writes it to the drive. None = int16 range only, 0x6072 not written.
    abort_connection_option: 0x6007, the drive's reaction to losing the host's heartbeat or
        leaving OPERATIONAL (0 none, 1 fault, 2 disable voltage, 3 quick stop).
    """

    name: str
    node_id: int
    scaling: JointScaling = JointScaling()
    rpdo_watchdog_ms: int = 100
    heartbeat_consumer_ms: int = 0
    max_torque_permille: int | None = None
    abort_connection_option: int = 1

    def __post_init__(self) -> None:
        if not self.name:
            raise ConfigurationError("Cia402Joint.name must not be empty")
        if not (isinstance(self.node_id, int) and 1 <= self.node_id <= 127):
            raise ConfigurationError(f"joint {self.name!r}: node_id must be 1..127, got {self.node_id!r}")
        if not 0 <= self.rpdo_watchdog_ms <= 0xFFFF:
            raise ConfigurationError(
                f"joint {self.name!r}: rpdo_watchdog_ms must be 0..65535, got {self.rpdo_watchdog_ms}"
            )
        if not 0 <= self.heartbeat_consumer_ms <= 0xFFFF:
            raise ConfigurationError(
                f"joint {self.name!r}: heartbeat_consumer_ms must be 0..65535, got {self.heartbeat_consumer_ms}"
            )
        if self.max_torque_permille is not None and not 0 < self.max_torque_permille <= 0x7FFF:
            raise ConfigurationError(
                f"joint {self.name!r}: max_torque_permille must be 1..32767, got {self.max_torque_permille}"
            )
        if self.abort_connection_option not in (0, 1, 2, 3):
            raise ConfigurationError(
                f"joint {self.name!r}: abort_connection_option (0x6007) must be 0..3, "
                f"got {self.abort_connection_option}"
            )

    @property
    def rated_torque_mnm(self) -> int:
        """0x6076 as the drive stores it (mN·m, motor side)."""
        return int(round(self.scaling.rated_torque_nm * 1000.0))


def check_joints(joints: "list[Cia402Joint] | tuple[Cia402Joint, ...]") -> None:
    """Unique names and node ids on one bus."""
    if not joints:
        raise ConfigurationError("a CiA 402 bus needs at least one joint")
    seen_names: set[str] = set()
    seen_ids: dict[int, str] = {}
    for joint in joints:
        if joint.name in seen_names:
            raise ConfigurationError(f"joint name {joint.name!r} used twice on one bus")
        if joint.node_id in seen_ids:
            raise ConfigurationError(
                f"node id {joint.node_id} used by joints {seen_ids[joint.node_id]!r} and {joint.name!r}"
            )
        seen_names.add(joint.name)
        seen_ids[joint.node_id] = joint.name
