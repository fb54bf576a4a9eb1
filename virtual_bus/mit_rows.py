"""The emulated MIT motors' state rows, shared by MitDeviceGroup's Python way and its compiled
way (virtual_bus/_mit_native.cpp, and the plant's serving loop, virtual_bus/_mit_server.hpp).

One float64 row per motor (STATE_COLUMNS) and one of constants (CONST_COLUMNS): the column
orders here are the C++ enums' in virtual_bus/_mit_motors.hpp, checked when the module loads.
"""
from __future__ import annotations

import os
from types import ModuleType
from typing import TYPE_CHECKING, Sequence

import numpy as np

from drivers.mit.codec import ReplyFlavour, encode_reply

if TYPE_CHECKING:
    from drivers.mit.models import MitMotor

try:
    from virtual_bus import _mit_native
except ImportError:  # not built (no compiler when the package was installed): the Python way
    _mit_native = None

#: Per motor, the group's state (one row of MitDeviceGroup's state array; the compiled per-frame
#: path, virtual_bus/_mit_native.cpp, reads and writes the same rows): motor mode, fault code,
#: watchdog tripped, commanded since the last completed round (flags as 0.0 / 1.0), the command
#: applied (motor side), the device time of the last command or motor-mode entry (0: neither),
#: the motor-side position that reads as 0 after SET_ZERO, and the motor-side state of the last
#: ``set_state``.
STATE_COLUMNS = ("motor_mode", "fault", "tripped", "in_round", "p_des", "v_des", "kp", "kd", "t_ff",
                 "last_cmd", "zero_offset", "p_raw", "v")
MODE, FAULT, TRIPPED, IN_ROUND, P_DES, V_DES, KP, KD, T_FF, LAST_CMD, ZERO, P_RAW, V = range(len(STATE_COLUMNS))
CMD = slice(P_DES, T_FF + 1)
#: Per motor, what the compiled path needs of its configuration (read-only)
CONST_COLUMNS = ("motor_id", "master_id", "direction", "gear_ratio", "p_lo", "p_hi", "v_lo", "v_hi", "t_lo", "t_hi",
                 "kp_lo", "kp_hi", "kd_lo", "kd_hi", "reply_length", "flavour", "temp_byte_6", "temp_byte_7")
if _mit_native is not None and (_mit_native.NC, _mit_native.NF) != (len(CONST_COLUMNS), len(STATE_COLUMNS)):
    _mit_native = None  # built from another version of these columns: the Python way until rebuilt

#: _mit_native.command's flag: the frame completed a command round
ROUND_COMPLETE = 0x10000


def constants(motors: Sequence[MitMotor], reply_length: int, flavour: ReplyFlavour, temperature_c: float, *,
              temperature_bytes: bool) -> np.ndarray:
    """CONST_COLUMNS of every motor, for the compiled way; with `temperature_bytes`, an 8-byte
    reply's temperature bytes as the codec writes them (else 0: the Python way writes its own)."""
    rows = []
    for m in motors:
        r = m.ranges
        b6 = b7 = 0
        if temperature_bytes and reply_length == 8:
            b6, b7 = encode_reply(m.motor_id, 0.0, 0.0, 0.0, r, temperature=temperature_c, error=0, length=8,
                                  flavour=flavour, temperature_driver=temperature_c)[6:8]
        rows.append([m.motor_id, m.master_id, m.direction, m.gear_ratio, r.p_min, r.p_max, r.v_min, r.v_max,
                     r.t_min, r.t_max, r.kp_min, r.kp_max, r.kd_min, r.kd_max, reply_length,
                     int(flavour is ReplyFlavour.DAMIAO), b6, b7])
    return np.ascontiguousarray(rows, dtype=float)


def compiled_module() -> ModuleType | None:
    """The compiled module when it is built (for these columns) and HIL_PLANT_NATIVE is not 0."""
    if os.environ.get("HIL_PLANT_NATIVE", "1").strip() == "0":
        return None
    return _mit_native


def built() -> bool:
    """Whether the compiled module is built for these columns (whatever HIL_PLANT_NATIVE says)."""
    return _mit_native is not None


def vector(x: Sequence[float] | np.ndarray) -> np.ndarray:
    """x as the contiguous float64 vector the compiled module reads (no copy when it is one)."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.flags.c_contiguous:
        return x
    return np.ascontiguousarray(x, dtype=float)
