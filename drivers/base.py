"""What the control loop needs from the drives on one CAN bus, whatever the protocol.

The loop owns time: it calls begin_cycle / collect / send_torques once per period and passes
the deadline. A CyclicBus owns one injected python-can Bus and the drives on it. Start-up
(NMT, SDO, enable sequences) may block with timeouts; the cyclic methods never block past the
deadline they are given and never allocate more than a frame or two.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

import can
import numpy as np

#: Called for every frame the host sends (tx=True) or receives (tx=False), for recording.
FrameSink = Callable[[can.Message, bool], None]


class DriveLifecycle(enum.IntEnum):
    """ros2_control-style lifecycle of a drive as the host sees it."""

    UNCONFIGURED = 0
    INACTIVE = 1  # configured, telemetry readable, no torque
    ACTIVE = 2  # enabled, torque commands accepted
    FAULT = 3
    FINALIZED = 4


@dataclass(slots=True)
class DriveStatus:
    """Slow-changing status of one drive, for telemetry and the supervisor."""

    joint: str
    node_id: int
    lifecycle: DriveLifecycle = DriveLifecycle.UNCONFIGURED
    state: str = "UNKNOWN"  # protocol state name, e.g. "OPERATION ENABLED"
    fault: bool = False
    fault_text: str = ""
    last_error_code: int = 0


@dataclass(slots=True)
class BusCounters:
    """Frame accounting of one bus, as the host sees it."""

    frames_tx: int = 0
    frames_rx: int = 0
    malformed: int = 0  # frames with one of our ids but a wrong DLC / undecodable payload
    unknown: int = 0  # frames with ids nobody on this bus claims
    error_frames: int = 0
    missing: int = 0  # expected cyclic feedback frames that did not arrive by the deadline
    emcy: int = 0
    bus_off: bool = False  # set from a CAN_ERR_BUSOFF error frame; python-can's `state` never changes on SocketCAN
    controller_problems: int = 0  # CAN_ERR_CRTL frames (error passive, overflow)
    extra: dict[str, int] = field(default_factory=dict)

    def count_error_frame(self, msg: can.Message) -> None:
        """Account for one error frame (linux/can/error.h classes in the id)."""
        self.error_frames += 1
        error_class = msg.arbitration_id
        if error_class & CAN_ERR_BUSOFF:
            self.bus_off = True
        if error_class & CAN_ERR_RESTARTED:
            self.bus_off = False
        if error_class & CAN_ERR_CRTL:
            self.controller_problems += 1


# linux/can/error.h error classes (in the can_id of an error frame)
CAN_ERR_CRTL = 0x004
CAN_ERR_BUSOFF = 0x040
CAN_ERR_RESTARTED = 0x100


class CyclicBus(Protocol):
    """The drives of one protocol on one bus, run cyclically by the host."""

    name: str
    joint_names: tuple[str, ...]
    counters: BusCounters

    def start(self, timeout: float = 5.0) -> None:
        """Configure and enable every drive; raises DriveError naming the node on failure.

        A bus may also offer ``configure(timeout)`` (the slow part, drives left disabled): the
        host then configures every bus before it starts any (hil.service).
        """

    def begin_cycle(self) -> None:
        """Start a cycle (CiA 402: send SYNC; MIT: nothing)."""

    def collect(self, deadline: float) -> int:
        """Receive until every joint has fresh feedback or time.monotonic() >= deadline.

        Returns how many joints are still missing (0 = complete). Malformed and unknown
        frames are counted and ignored, never raised.
        """

    def missing_joints(self) -> tuple[str, ...]:
        """The joints whose feedback did not arrive by the last collect's deadline (for the
        message of a lost-feedback stop; cheap, no I/O)."""

    def feedback(self, position: np.ndarray, velocity: np.ndarray, torque: np.ndarray) -> None:
        """Write the latest joint-side feedback (rad, rad/s, N·m) into the given arrays."""

    def send_torques(self, torque: Sequence[float] | np.ndarray) -> None:
        """Send one torque command per joint (joint-side N·m, already limited by the caller)."""

    def statuses(self) -> list[DriveStatus]:
        """Current status per drive (cheap, no I/O)."""

    def stop(self) -> None:
        """Zero torque, disable every drive, leave the bus to its owner. Idempotent."""
