"""MIT motor replies: the 6- or 8-byte frames a motor answers every frame with, in two flavours.

Pure functions of bytes: no bus, no clock. Layout follows FIELD_NOTES §1b (bgkatz/motorcontrol
can.c ``pack_reply``); bytes 0, 6 and 7 differ between CubeMars and Damiao (``ReplyFlavour``).
The encoder clamps position, velocity and torque to their range (drivers.mit.fields.clamp), as
the command encoders do; a non-finite value raises ``MitEncodeError``.
"""
from __future__ import annotations

import enum
import math
from typing import NamedTuple

from drivers.errors import ProtocolDecodeError
from drivers.mit.fields import (
    P_BITS,
    T_BITS,
    V_BITS,
    MitEncodeError,
    MitRanges,
    clamp,
    float_to_uint,
    id_text,
    prepared,
    uint_to_float,
)

REPLY_DLCS = (6, 8)


class ReplyFlavour(enum.Enum):
    """How bytes 0, 6 and 7 of a reply are laid out (bytes 1-5 are the same everywhere).

    CUBEMARS: byte0 = motor id; 8-byte replies add byte6 = motor temperature (°C, int8) and
        byte7 = error code (CubeMars AK manual v1.0.8 p.49). The 6-byte Katz reply is this
        flavour without bytes 6-7.
    DAMIAO: byte0 = error/state nibble << 4 | motor id & 0xF [UNVERIFIED layout, Damiao
        manuals]; byte6 = T_MOS (°C, uint8), byte7 = T_rotor (°C, uint8) (openarm_can).
    """

    CUBEMARS = "cubemars"
    DAMIAO = "damiao"


class MitReply(NamedTuple):
    """One decoded reply (motor side, SI). temperature: motor/rotor °C; error: raw code."""

    motor_id: int
    position: float
    velocity: float
    torque: float
    temperature: float | None
    error: int | None
    temperature_driver: float | None = None  # Damiao T_MOS


#: CubeMars AK error codes (byte7 of 8-byte replies), AK manual v1.0.8 p.49 [UNVERIFIED here].
CUBEMARS_ERRORS: dict[int, str] = {
    0: "no fault",
    1: "motor over-temperature",
    2: "over-current",
    3: "over-voltage",
    4: "under-voltage",
    5: "encoder fault",
    6: "MOSFET over-temperature",
    7: "motor stall",
}

#: Damiao state nibble (byte0 high nibble); 0/1 are states, 8.. are faults [UNVERIFIED].
DAMIAO_STATES: dict[int, str] = {
    0: "disabled",
    1: "enabled",
    8: "over-voltage",
    9: "under-voltage",
    0xA: "over-current",
    0xB: "MOS over-temperature",
    0xC: "rotor over-temperature",
    0xD: "communication lost",
    0xE: "overload",
}


def reply_error_is_fault(error: int | None, flavour: ReplyFlavour) -> bool:
    """Whether a reply's error field means a fault (Damiao states 0/1 are not faults)."""
    if error is None:
        return False
    return error >= 8 if flavour is ReplyFlavour.DAMIAO else error != 0


def reply_error_text(error: int | None, flavour: ReplyFlavour) -> str:
    table = DAMIAO_STATES if flavour is ReplyFlavour.DAMIAO else CUBEMARS_ERRORS
    if error is None:
        return ""
    return table.get(error, f"unknown code 0x{error:02X}")


def _byte(x: float | int | None, lo: int, hi: int, what: str) -> int:
    if x is None:
        return 0
    if not math.isfinite(x):
        raise MitEncodeError(f"MIT reply {what} = {x!r} is not finite")
    return int(max(lo, min(hi, round(x))))


def encode_reply(
    motor_id: int,
    p: float,
    v: float,
    t: float,
    ranges: MitRanges,
    *,
    temperature: float | None = None,
    error: int | None = None,
    length: int = 6,
    flavour: ReplyFlavour = ReplyFlavour.CUBEMARS,
    temperature_driver: float | None = None,
) -> bytes:
    """Reply frame data (6 or 8 bytes), as a motor sends it; values are clamped to range.

    For DAMIAO, byte0 carries ``error`` (the state nibble) in its high nibble and only the low
    nibble of motor_id; temperature is T_rotor, temperature_driver T_MOS.

    :raises MitEncodeError: bad length, id or code, or a non-finite value.
    """
    if length not in REPLY_DLCS:
        raise MitEncodeError(f"MIT reply length must be 6 or 8, got {length!r}")
    if not 0 <= motor_id <= 0xFF:
        raise MitEncodeError(f"MIT reply motor_id 0x{motor_id:X} does not fit a byte")
    r = ranges
    rc = prepared(r)
    if rc is not None:
        pu = rc.p.encode(clamp(p, r.p_min, r.p_max, "position")[0])
        vu = rc.v.encode(clamp(v, r.v_min, r.v_max, "velocity")[0])
        tu = rc.t.encode(clamp(t, r.t_min, r.t_max, "torque")[0])
    else:
        pu = float_to_uint(clamp(p, r.p_min, r.p_max, "position")[0], r.p_min, r.p_max, P_BITS)
        vu = float_to_uint(clamp(v, r.v_min, r.v_max, "velocity")[0], r.v_min, r.v_max, V_BITS)
        tu = float_to_uint(clamp(t, r.t_min, r.t_max, "torque")[0], r.t_min, r.t_max, T_BITS)
    if flavour is ReplyFlavour.DAMIAO:
        code = 0 if error is None else error
        if not 0 <= code <= 0xF:
            raise MitEncodeError(f"Damiao state/error nibble must be 0..15, got {code!r}")
        b0 = (code << 4) | (motor_id & 0xF)
    else:
        b0 = motor_id
    body = bytes((b0, pu >> 8, pu & 0xFF, vu >> 4, ((vu & 0xF) << 4) | (tu >> 8), tu & 0xFF))
    if length == 6:
        return body
    if flavour is ReplyFlavour.DAMIAO:
        return body + bytes((_byte(temperature_driver, 0, 255, "T_MOS"), _byte(temperature, 0, 255, "T_rotor")))
    code = 0 if error is None else error
    if not 0 <= code <= 0xFF:
        raise MitEncodeError(f"CubeMars error code must be 0..255, got {code!r}")
    return body + bytes((_byte(temperature, -128, 127, "temperature") & 0xFF, code))


def decode_reply(
    data: bytes | bytearray,
    ranges: MitRanges,
    *,
    flavour: ReplyFlavour = ReplyFlavour.CUBEMARS,
    can_id: int | None = None,
) -> MitReply:
    """Decode a 6- or 8-byte reply (host side).

    A 6-byte reply has no temperature; its error is None (CUBEMARS) or the state nibble
    (DAMIAO, which carries it in byte0).

    :raises ProtocolDecodeError: DLC is neither 6 nor 8.
    """
    n = len(data)
    if n not in REPLY_DLCS:
        raise ProtocolDecodeError(f"MIT reply{id_text(can_id)}: DLC {n}, expected 6 or 8")
    r = ranges
    pu = (data[1] << 8) | data[2]
    vu = (data[3] << 4) | (data[4] >> 4)
    tu = ((data[4] & 0xF) << 8) | data[5]
    rc = prepared(r)
    if rc is not None:
        position, velocity, torque = rc.p.decode_table[pu], rc.v.decode_table[vu], rc.t.decode_table[tu]
    else:
        position = uint_to_float(pu, r.p_min, r.p_max, P_BITS)
        velocity = uint_to_float(vu, r.v_min, r.v_max, V_BITS)
        torque = uint_to_float(tu, r.t_min, r.t_max, T_BITS)
    if flavour is ReplyFlavour.DAMIAO:
        motor_id, error = data[0] & 0xF, data[0] >> 4
        if n == 8:
            return MitReply(motor_id, position, velocity, torque, float(data[7]), error, float(data[6]))
        return MitReply(motor_id, position, velocity, torque, None, error)
    if n == 8:
        temp = data[6] - 256 if data[6] >= 128 else data[6]
        return MitReply(data[0], position, velocity, torque, float(temp), data[7])
    return MitReply(data[0], position, velocity, torque, None, None)
