"""Helpers shared by the recording/telemetry/sink tests: synthetic cycle and frame records."""
from __future__ import annotations

import socket

import numpy as np

from hil.record import FRAME_DTYPE, JOINT_FIELDS, cycle_dtype, frame_row

T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 1_000_000


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_cycles(n_cycles: int, n_joints: int, start: int = 0) -> np.ndarray:
    """Deterministic, distinct values per (seq, joint, field) so mix-ups are caught."""
    rec = np.zeros(n_cycles, dtype=cycle_dtype(n_joints))
    seq = np.arange(start, start + n_cycles)
    rec["seq"] = seq
    rec["stamp_ns"] = T0_NS + seq * PERIOD_NS
    rec["t"] = seq * 1e-3
    rec["late_ns"] = (seq * 37) % 900
    rec["io_ns"] = 100_000 + seq % 17
    rec["compute_ns"] = 40_000 + seq % 13
    rec["missing"] = (seq % 50 == 7)
    rec["overrun"] = (seq % 70 == 3)
    rec["flags"] = seq % 4
    for f, name in enumerate(JOINT_FIELDS):
        rec[name] = np.sin(seq[:, None] * 0.01 + np.arange(n_joints)[None, :] + f) * (f + 1) / 3.0
    return rec


def make_frames(cycles: np.ndarray, n_joints: int, n_buses: int = 2) -> np.ndarray:
    """One SYNC (tx), one reply (rx) and one torque command (tx) per joint per cycle."""
    per = 1 + 2 * n_joints
    out = np.zeros(len(cycles) * per, dtype=FRAME_DTYPE)
    i = 0
    for rec in cycles:
        seq = int(rec["seq"])
        stamp = int(rec["stamp_ns"])
        frame_row(out, i, stamp_ns=stamp, cycle=seq, bus=0, tx=True, can_id=0x80, data=b"")
        i += 1
        for j in range(n_joints):
            payload = bytes((seq + j + k) & 0xFF for k in range(8))
            frame_row(out, i, stamp_ns=stamp + 10_000 + j, cycle=seq, bus=j % n_buses, tx=False,
                      can_id=0x180 + j + 1, data=payload)
            i += 1
            ext = (j % 2 == 1)
            frame_row(out, i, stamp_ns=stamp + 50_000 + j, cycle=seq, bus=j % n_buses, tx=True,
                      can_id=(0x1F000 + j) if ext else (0x200 + j + 1), data=payload[: 2 + j % 6],
                      flags=1 if ext else 0)
            i += 1
    return out
