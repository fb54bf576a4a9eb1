"""Fixed-layout records the loop hands to the telemetry/recording side.

The loop fills one preallocated numpy structured row per cycle and a few frame rows; the
consumer (another thread or process) turns them into Zenoh puts and MCAP messages. Fixed
layout means no allocation on the hot path and a byte-exact copy across a ring or shared memory.
"""
from __future__ import annotations

import numpy as np

#: Largest CAN FD payload; classic frames use the first dlc bytes.
MAX_FRAME_DATA = 64

FRAME_FLAG_EXTENDED = 0x01
FRAME_FLAG_FD = 0x02
FRAME_FLAG_BRS = 0x04
FRAME_FLAG_ERROR = 0x08
FRAME_FLAG_REMOTE = 0x10

#: One raw CAN frame as seen by the controller. stamp_ns: unix time ns; bus: index into the
#: config's bus list; tx: 1 = sent by the controller, 0 = received; cycle: the loop cycle.
FRAME_DTYPE = np.dtype(
    [
        ("stamp_ns", "<i8"),
        ("cycle", "<u8"),
        ("bus", "u1"),
        ("tx", "u1"),
        ("flags", "u1"),
        ("dlc", "u1"),
        ("can_id", "<u4"),
        ("data", "u1", (MAX_FRAME_DATA,)),
    ]
)

#: Per-joint vector fields of a cycle record, in order.
JOINT_FIELDS = (
    "q",  # measured position [rad]
    "dq",  # measured velocity [rad/s]
    "tau_meas",  # torque actual reported by the drive [N·m] (NaN if the protocol has none this cycle)
    "q_d",
    "dq_d",
    "ddq_d",
    "e",  # q - q_d
    "s",  # sliding variable
    "k",  # switching gain
    "integral",  # ISMC integral term I
    "tau_ctrl",  # what the controller asked for [N·m]
    "tau_cmd",  # what was sent after the supervisor (limits, soft start) [N·m]
)


def cycle_dtype(n_joints: int) -> np.dtype:
    """Layout of one cycle record for an arm of n_joints."""
    scalar = [
        ("seq", "<u8"),  # cycle number, contiguous from 0
        ("stamp_ns", "<i8"),  # unix time ns at the cycle's deadline (log time)
        ("t", "<f8"),  # seconds since the run's start, on the loop's clock (sim time in lockstep)
        ("late_ns", "<i8"),  # wake-up lateness against the absolute deadline
        ("io_ns", "<i8"),  # time spent sending/receiving frames this cycle
        ("compute_ns", "<i8"),  # controller + supervisor time
        ("missing", "<u2"),  # joints without fresh feedback by the deadline
        ("overrun", "u1"),  # 1 if the cycle finished after the next deadline
        ("flags", "u1"),  # supervisor flags (bit 0 soft start, bit 1 limit hit, bit 2 stopping)
    ]
    vectors = [(name, "<f8", (n_joints,)) for name in JOINT_FIELDS]
    return np.dtype(scalar + vectors)


def frame_row(out: np.ndarray, index: int, *, stamp_ns: int, cycle: int, bus: int, tx: bool,
              can_id: int, data: bytes | bytearray | memoryview, flags: int = 0) -> None:
    """Fill row `index` of a FRAME_DTYPE array in place (no allocation)."""
    row = out[index]
    row["stamp_ns"] = stamp_ns
    row["cycle"] = cycle
    row["bus"] = bus
    row["tx"] = 1 if tx else 0
    row["flags"] = flags
    n = len(data)
    row["dlc"] = n
    row["can_id"] = can_id
    row["data"][:n] = np.frombuffer(bytes(data), dtype=np.uint8)
    row["data"][n:] = 0
