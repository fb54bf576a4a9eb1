"""MIT mini-cheetah motor protocol codec (Ben Katz firmware, CubeMars AK "MIT mode", Damiao DM-J).

Pure functions of bytes: no bus, no clock. Bit layouts and scaling follow FIELD_NOTES §1b
(bgkatz/motorcontrol can.c ``pack_reply`` / ``unpack_cmd``, math_ops.c ``float_to_uint``).

Clamping policy (decided here, used by host and emulated device alike):

- ``float_to_uint`` / ``uint_to_float`` are the firmware functions, bit for bit: float32
  arithmetic and truncation toward zero. Like the firmware they do not clamp; unlike the
  firmware they refuse (``ValueError``) an input outside [lo, hi], because an out-of-range
  value would silently wrap into a neighbouring bit field.
- The frame encoders clamp every field to its range first. ``encode_command_checked`` returns
  which fields were clamped (``Clamped`` flags) so that a driver can count saturation;
  ``encode_command`` is the same without the report. Non-finite inputs raise
  ``MitEncodeError``: a NaN torque is a bug upstream, never something to put on the wire.

Because of truncation the codes are biased down by up to one step: τ = 0 on ±18 N·m encodes
to 2047 and decodes to −0.0044 N·m; p = 0 on ±12.5 rad decodes to −0.00019 rad.
"""
from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass
from typing import NamedTuple

from drivers.errors import DriveError, ProtocolDecodeError

COMMAND_DLC = 8
REPLY_DLCS = (6, 8)
P_BITS, V_BITS, KP_BITS, KD_BITS, T_BITS = 16, 12, 12, 12, 12

_F32 = struct.Struct("<f")


def _f32(x: float) -> float:
    """Round a double to the nearest float32 (double-then-round is exact for + - * /)."""
    return _F32.unpack(_F32.pack(x))[0]


class MitEncodeError(DriveError, ValueError):
    """A value that cannot be put into an MIT frame (NaN/inf, id out of range)."""


@dataclass(frozen=True, slots=True)
class MitRanges:
    """Scaling ranges of one motor's firmware (at the motor output, SI units).

    They must match what is flashed in the motor (Katz: flash config; Damiao: registers
    21/22/23 PMAX/VMAX/TMAX); a mismatch scales every value wrongly without any error.
    """

    p_min: float
    p_max: float
    v_min: float
    v_max: float
    t_min: float
    t_max: float
    kp_min: float = 0.0
    kp_max: float = 500.0
    kd_min: float = 0.0
    kd_max: float = 5.0

    def __post_init__(self) -> None:
        for name in ("p", "v", "t", "kp", "kd"):
            lo, hi = getattr(self, f"{name}_min"), getattr(self, f"{name}_max")
            if not (isinstance(lo, (int, float)) and isinstance(hi, (int, float))):
                raise MitEncodeError(f"MitRanges.{name}: min/max must be numbers, got {lo!r}, {hi!r}")
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise MitEncodeError(f"MitRanges.{name}: need finite {name}_min < {name}_max, got [{lo!r}, {hi!r}]")

    @classmethod
    def symmetric(cls, p_max: float, v_max: float, t_max: float, kp_max: float = 500.0, kd_max: float = 5.0) -> MitRanges:
        """The usual firmware form: P, V, T in ±max, KP in 0..kp_max, KD in 0..kd_max."""
        return cls(-p_max, p_max, -v_max, v_max, -t_max, t_max, 0.0, kp_max, 0.0, kd_max)

    def step(self, field: str) -> float:
        """One quantization step of a field ('p', 'v', 't', 'kp', 'kd')."""
        bits = {"p": P_BITS, "v": V_BITS, "t": T_BITS, "kp": KP_BITS, "kd": KD_BITS}[field]
        return (getattr(self, f"{field}_max") - getattr(self, f"{field}_min")) / ((1 << bits) - 1)


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """Katz ``float_to_uint``: ``(int)((x - lo) * ((1<<bits)-1) / (hi - lo))`` in float32.

    :raises ValueError: x outside [lo, hi] or not finite (the caller clamps).
    """
    if not lo <= x <= hi:
        raise ValueError(f"float_to_uint: {x!r} outside [{lo!r}, {hi!r}] (clamp first)")
    span = _f32(_f32(hi) - _f32(lo))
    scaled = _f32(_f32(_f32(x) - _f32(lo)) * float((1 << bits) - 1))
    return min(int(_f32(scaled / span)), (1 << bits) - 1)


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    """Katz ``uint_to_float``: ``u * (hi - lo) / ((1<<bits)-1) + lo`` in float32."""
    span = _f32(_f32(hi) - _f32(lo))
    return _f32(_f32(_f32(float(u) * span) / float((1 << bits) - 1)) + _f32(lo))


def _clamp(x: float, lo: float, hi: float, what: str) -> tuple[float, bool]:
    if not math.isfinite(x):
        raise MitEncodeError(f"MIT {what} = {x!r} is not finite")
    if x < lo:
        return lo, True
    if x > hi:
        return hi, True
    return x, False


# ----------------------------------------------------------------------------- special frames


class MitSpecial(enum.IntEnum):
    """Special 8-byte frames ``FF FF FF FF FF FF FF xx``; the value is the last byte."""

    CLEAR_ERROR = 0xFB  # Damiao only
    ENTER_MOTOR_MODE = 0xFC
    EXIT_MOTOR_MODE = 0xFD
    SET_ZERO = 0xFE


_SPECIAL_PREFIX = b"\xff" * 7


def special_frame(kind: MitSpecial) -> bytes:
    """The 8 data bytes of a special frame."""
    return _SPECIAL_PREFIX + bytes((MitSpecial(kind),))


def _id_text(can_id: int | None) -> str:
    return "" if can_id is None else f" on id 0x{can_id:03X}"


def classify(data: bytes | bytearray, *, can_id: int | None = None) -> MitSpecial | None:
    """What a frame sent to a motor is: a special frame, or None for a command frame.

    Like the firmware (it compares all 8 bytes), a command whose fields happen to pack to
    ``FF..FC`` (p, v, kp, kd at max and t_ff code 0xFFC) is taken as the special frame.

    :raises ProtocolDecodeError: DLC is not 8.
    """
    if len(data) != COMMAND_DLC:
        raise ProtocolDecodeError(f"MIT frame{_id_text(can_id)}: DLC {len(data)}, expected {COMMAND_DLC}")
    if data[:7] == _SPECIAL_PREFIX and data[7] in _SPECIAL_VALUES:
        return MitSpecial(data[7])
    return None


_SPECIAL_VALUES = frozenset(int(k) for k in MitSpecial)


# ----------------------------------------------------------------------------- commands


class MitCommand(NamedTuple):
    """One decoded command (motor side, SI)."""

    p_des: float
    v_des: float
    kp: float
    kd: float
    t_ff: float


class Clamped(enum.IntFlag):
    """Which command fields were saturated to their range by the encoder."""

    NONE = 0
    P = 1
    V = 2
    KP = 4
    KD = 8
    T = 16


def pack_command_uints(p: int, v: int, kp: int, kd: int, t: int) -> bytes:
    """Bit packing of ``unpack_cmd``: p16 v12 kp12 kd12 t12, big-endian."""
    return bytes((
        p >> 8, p & 0xFF,
        v >> 4, ((v & 0xF) << 4) | (kp >> 8),
        kp & 0xFF, kd >> 4,
        ((kd & 0xF) << 4) | (t >> 8), t & 0xFF,
    ))


def unpack_command_uints(data: bytes | bytearray) -> tuple[int, int, int, int, int]:
    """Inverse of ``pack_command_uints`` (8 bytes, unchecked)."""
    p = (data[0] << 8) | data[1]
    v = (data[2] << 4) | (data[3] >> 4)
    kp = ((data[3] & 0xF) << 8) | data[4]
    kd = (data[5] << 4) | (data[6] >> 4)
    t = ((data[6] & 0xF) << 8) | data[7]
    return p, v, kp, kd, t


def encode_command_checked(
    p_des: float, v_des: float, kp: float, kd: float, t_ff: float, ranges: MitRanges
) -> tuple[bytes, Clamped]:
    """Command frame data (8 bytes) and the fields that had to be clamped.

    :raises MitEncodeError: a value is NaN or infinite.
    """
    r = ranges
    p, cp = _clamp(p_des, r.p_min, r.p_max, "p_des")
    v, cv = _clamp(v_des, r.v_min, r.v_max, "v_des")
    k_p, ckp = _clamp(kp, r.kp_min, r.kp_max, "kp")
    k_d, ckd = _clamp(kd, r.kd_min, r.kd_max, "kd")
    t, ct = _clamp(t_ff, r.t_min, r.t_max, "t_ff")
    flags = Clamped.NONE
    if cp:
        flags |= Clamped.P
    if cv:
        flags |= Clamped.V
    if ckp:
        flags |= Clamped.KP
    if ckd:
        flags |= Clamped.KD
    if ct:
        flags |= Clamped.T
    data = pack_command_uints(
        float_to_uint(p, r.p_min, r.p_max, P_BITS),
        float_to_uint(v, r.v_min, r.v_max, V_BITS),
        float_to_uint(k_p, r.kp_min, r.kp_max, KP_BITS),
        float_to_uint(k_d, r.kd_min, r.kd_max, KD_BITS),
        float_to_uint(t, r.t_min, r.t_max, T_BITS),
    )
    return data, flags


def encode_command(p_des: float, v_des: float, kp: float, kd: float, t_ff: float, ranges: MitRanges) -> bytes:
    """Command frame data (8 bytes); out-of-range values are clamped (see module doc)."""
    return encode_command_checked(p_des, v_des, kp, kd, t_ff, ranges)[0]


def decode_command(data: bytes | bytearray, ranges: MitRanges, *, can_id: int | None = None) -> MitCommand:
    """Decode a command frame as the firmware does (device side).

    :raises ProtocolDecodeError: DLC is not 8, or the frame is a special frame.
    """
    kind = classify(data, can_id=can_id)
    if kind is not None:
        raise ProtocolDecodeError(f"MIT frame{_id_text(can_id)} is the special frame {kind.name}, not a command")
    p, v, kp, kd, t = unpack_command_uints(data)
    r = ranges
    return MitCommand(
        uint_to_float(p, r.p_min, r.p_max, P_BITS),
        uint_to_float(v, r.v_min, r.v_max, V_BITS),
        uint_to_float(kp, r.kp_min, r.kp_max, KP_BITS),
        uint_to_float(kd, r.kd_min, r.kd_max, KD_BITS),
        uint_to_float(t, r.t_min, r.t_max, T_BITS),
    )


# ----------------------------------------------------------------------------- replies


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
    pu = float_to_uint(_clamp(p, r.p_min, r.p_max, "position")[0], r.p_min, r.p_max, P_BITS)
    vu = float_to_uint(_clamp(v, r.v_min, r.v_max, "velocity")[0], r.v_min, r.v_max, V_BITS)
    tu = float_to_uint(_clamp(t, r.t_min, r.t_max, "torque")[0], r.t_min, r.t_max, T_BITS)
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
        raise ProtocolDecodeError(f"MIT reply{_id_text(can_id)}: DLC {n}, expected 6 or 8")
    r = ranges
    pu = (data[1] << 8) | data[2]
    vu = (data[3] << 4) | (data[4] >> 4)
    tu = ((data[4] & 0xF) << 8) | data[5]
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
