"""MIT mini-cheetah motor protocol codec (Ben Katz firmware, CubeMars AK "MIT mode", Damiao DM-J).

Pure functions of bytes: no bus, no clock. Bit layouts and scaling follow FIELD_NOTES §1b
(bgkatz/motorcontrol can.c ``pack_reply`` / ``unpack_cmd``, math_ops.c ``float_to_uint``).
This module holds the frames a motor is sent (commands, special frames) and is the one place
to import the protocol from: it re-exports the fields (drivers.mit.fields: ranges, the firmware
float <-> uint functions and their precomputed tables) and the replies (drivers.mit.reply).

Clamping policy (decided here, used by host and emulated device alike): ``float_to_uint`` /
``uint_to_float`` are the firmware functions bit for bit and refuse an input outside [lo, hi]
(see drivers.mit.fields); the frame encoders clamp every field to its range first.
``encode_command_checked`` returns which fields were clamped (``Clamped`` flags) so that a
driver can count saturation; ``encode_command`` is the same without the report. Non-finite
inputs raise ``MitEncodeError``: a NaN torque is a bug upstream, never something to put on the wire.
"""
from __future__ import annotations

import enum
from typing import NamedTuple

from drivers.errors import ProtocolDecodeError
from drivers.mit.fields import KD_BITS, KP_BITS, P_BITS, T_BITS, V_BITS, FieldCodec, MitEncodeError, MitRanges, RangesCodec
from drivers.mit.fields import clamp, field_codec, float_to_uint, id_text, prepare, prepared, uint_to_float
from drivers.mit.reply import CUBEMARS_ERRORS, DAMIAO_STATES, REPLY_DLCS, MitReply, ReplyFlavour, decode_reply, encode_reply
from drivers.mit.reply import reply_error_is_fault, reply_error_text

__all__ = [
    # fields
    "KD_BITS", "KP_BITS", "P_BITS", "T_BITS", "V_BITS", "FieldCodec", "MitEncodeError", "MitRanges", "RangesCodec",
    "field_codec", "float_to_uint", "prepare", "uint_to_float",
    # commands and special frames (this module)
    "COMMAND_DLC", "Clamped", "MitCommand", "MitSpecial", "classify", "decode_command", "encode_command",
    "encode_command_checked", "pack_command_uints", "special_frame", "unpack_command_uints",
    # replies
    "CUBEMARS_ERRORS", "DAMIAO_STATES", "REPLY_DLCS", "MitReply", "ReplyFlavour", "decode_reply", "encode_reply",
    "reply_error_is_fault", "reply_error_text",
]

COMMAND_DLC = 8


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


def classify(data: bytes | bytearray, *, can_id: int | None = None) -> MitSpecial | None:
    """What a frame sent to a motor is: a special frame, or None for a command frame.

    Like the firmware (it compares all 8 bytes), a command whose fields happen to pack to
    ``FF..FC`` (p, v, kp, kd at max and t_ff code 0xFFC) is taken as the special frame.

    :raises ProtocolDecodeError: DLC is not 8.
    """
    if len(data) != COMMAND_DLC:
        raise ProtocolDecodeError(f"MIT frame{id_text(can_id)}: DLC {len(data)}, expected {COMMAND_DLC}")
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
    p, cp = clamp(p_des, r.p_min, r.p_max, "p_des")
    v, cv = clamp(v_des, r.v_min, r.v_max, "v_des")
    k_p, ckp = clamp(kp, r.kp_min, r.kp_max, "kp")
    k_d, ckd = clamp(kd, r.kd_min, r.kd_max, "kd")
    t, ct = clamp(t_ff, r.t_min, r.t_max, "t_ff")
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
    rc = prepared(r)
    if rc is not None:
        data = pack_command_uints(rc.p.encode(p), rc.v.encode(v), rc.kp.encode(k_p), rc.kd.encode(k_d), rc.t.encode(t))
        return data, flags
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
        raise ProtocolDecodeError(f"MIT frame{id_text(can_id)} is the special frame {kind.name}, not a command")
    p, v, kp, kd, t = unpack_command_uints(data)
    r = ranges
    rc = prepared(r)
    if rc is not None:
        return MitCommand(rc.p.decode_table[p], rc.v.decode_table[v], rc.kp.decode_table[kp], rc.kd.decode_table[kd],
                          rc.t.decode_table[t])
    return MitCommand(
        uint_to_float(p, r.p_min, r.p_max, P_BITS),
        uint_to_float(v, r.v_min, r.v_max, V_BITS),
        uint_to_float(kp, r.kp_min, r.kp_max, KP_BITS),
        uint_to_float(kd, r.kd_min, r.kd_max, KD_BITS),
        uint_to_float(t, r.t_min, r.t_max, T_BITS),
    )
