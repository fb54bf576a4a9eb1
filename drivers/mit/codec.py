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

import bisect
import enum
import math
import struct
import threading
from dataclasses import dataclass
from typing import NamedTuple

from drivers.errors import DriveError, ProtocolDecodeError

COMMAND_DLC = 8
REPLY_DLCS = (6, 8)
P_BITS, V_BITS, KP_BITS, KD_BITS, T_BITS = 16, 12, 12, 12, 12

_F32 = struct.Struct("<f")
_F32_PACK, _F32_UNPACK = _F32.pack, _F32.unpack


def _f32(x: float) -> float:
    """Round a double to the nearest float32 (double-then-round is exact for + - * /)."""
    return _F32_UNPACK(_F32_PACK(x))[0]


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


# ----------------------------------------------------------------------------- precomputed fields

_F32_U32 = struct.Struct("<I")
_INF = math.inf


def _ord32(v: float) -> int:
    """Order-preserving integer of a float32 value (-0.0 and +0.0 both map to 0)."""
    b = _F32_U32.unpack(_F32.pack(v))[0]
    return b if b < 0x80000000 else -(b & 0x7FFFFFFF)


def _from_ord32(o: int) -> float:
    return _F32.unpack(_F32_U32.pack(o if o >= 0 else (-o) | 0x80000000))[0]


class FieldCodec:
    """``float_to_uint`` / ``uint_to_float`` of one field (lo, hi, bits), precomputed.

    Bit-identical to the two functions by construction:

    - ``decode_table[u]`` is ``uint_to_float(u, lo, hi, bits)`` for every code u (built with it).
    - ``float_to_uint`` is monotone non-decreasing in x (float32 rounding, subtracting a
      constant, multiplying and dividing by positive constants and truncation all are), so it
      is fully described by ``thresholds[c]``: the smallest double in [lo, hi] that encodes to
      a code >= c. Each threshold is checked with ``float_to_uint`` itself at the threshold and
      at the next double below it; then ``bisect_right(thresholds, x) - 1`` is
      ``float_to_uint(x)`` for every x in [lo, hi]. Thresholds are built on request
      (``with_thresholds``) for fields of at most ``THRESHOLD_MAX_BITS`` bits (build time);
      otherwise ``encode`` runs the firmware arithmetic with its constant sub-expressions
      (float32 lo and span) computed once.
    """

    THRESHOLD_MAX_BITS = 12

    __slots__ = ("lo", "hi", "bits", "max_code", "decode_table", "thresholds", "_lo32", "_span", "_scale")

    def __init__(self, lo: float, hi: float, bits: int) -> None:
        self.lo, self.hi, self.bits = lo, hi, bits
        self.max_code = (1 << bits) - 1
        self._lo32 = _f32(lo)
        self._span = _f32(_f32(hi) - self._lo32)  # float_to_uint's and uint_to_float's span
        self._scale = float(self.max_code)
        if not self._span > 0.0:
            raise ValueError(f"FieldCodec: [{lo!r}, {hi!r}] is empty in float32")
        self.decode_table: tuple[float, ...] = tuple(uint_to_float(u, lo, hi, bits) for u in range(1 << bits))
        self.thresholds: list[float] | None = None

    def with_thresholds(self) -> FieldCodec:
        """Build the encode thresholds (once; ~50 ms for 12 bits, not done for wider fields)."""
        if self.thresholds is None and self.bits <= self.THRESHOLD_MAX_BITS:
            self.thresholds = self._build_thresholds()
        return self

    def _code32(self, v: float) -> int:
        """float_to_uint's arithmetic for a float32 value v (no range check)."""
        return min(int(_f32(_f32(_f32(v - self._lo32) * self._scale) / self._span)), self.max_code)

    def _build_thresholds(self) -> list[float] | None:
        lo, hi, bits, top = self.lo, self.hi, self.bits, self.max_code
        o_lo, o_hi = _ord32(_f32(lo)), _ord32(_f32(hi))
        code = self._code32
        out = [-_INF]
        prev_o = o_lo
        for c in range(1, top + 1):
            if code(_from_ord32(o_hi)) < c:  # never reached: larger codes neither
                out.extend([_INF] * (top + 1 - c))
                break
            # smallest float32 (as ordinal) v in [o_lo, o_hi] with code(v) >= c, bracketed near
            # the linear estimate, else between the previous threshold and the top
            est = lo + c * (hi - lo) / top
            o_e = _ord32(_f32(min(max(est, lo), hi)))
            a, b = max(prev_o, o_e - 16) - 1, min(o_hi, o_e + 16)
            if not (a < prev_o or code(_from_ord32(a)) < c) or code(_from_ord32(b)) < c:
                a, b = prev_o - 1, o_hi
            while b - a > 1:  # invariant: code(a) < c (or a below the range), code(b) >= c
                mid = (a + b) // 2
                if code(_from_ord32(mid)) >= c:
                    b = mid
                else:
                    a = mid
            prev_o = b
            if b <= o_lo:
                out.append(-_INF)
                continue
            v, below = _from_ord32(b), _from_ord32(b - 1)
            t = (below + v) / 2.0  # exact in double; doubles >= t round to >= v (ties: see below)
            if _f32(t) < v:
                t = math.nextafter(t, _INF)
            out.append(t)
        # the proof: check every threshold with float_to_uint itself (monotone, see class doc).
        # Then for x in [lo, hi]: thresholds[c] <= x  <=>  float_to_uint(x) >= c, for every c.
        f_lo, f_hi = float_to_uint(lo, lo, hi, bits), float_to_uint(hi, lo, hi, bits)
        for c in range(1, top + 1):
            t = out[c]
            if t < out[c - 1]:
                return None
            if t <= lo:  # every x of the range reaches c
                good = f_lo >= c
            elif t > hi:  # no x of the range reaches c (+inf included)
                good = f_hi < c
            else:
                good = float_to_uint(t, lo, hi, bits) >= c and float_to_uint(math.nextafter(t, -_INF), lo, hi, bits) < c
            if not good:
                return None
        return out

    def encode(self, x: float) -> int:
        """``float_to_uint(x, lo, hi, bits)``, bit for bit (same ValueError outside [lo, hi])."""
        if not self.lo <= x <= self.hi:
            raise ValueError(f"float_to_uint: {x!r} outside [{self.lo!r}, {self.hi!r}] (clamp first)")
        th = self.thresholds
        if th is not None:
            return bisect.bisect_right(th, x) - 1
        return min(int(_f32(_f32(_f32(_f32(x) - self._lo32) * self._scale) / self._span)), self.max_code)

    def decode(self, u: int) -> float:
        """``uint_to_float(u, lo, hi, bits)`` for 0 <= u < 2**bits."""
        return self.decode_table[u]


class RangesCodec(NamedTuple):
    """The five FieldCodecs of one MitRanges (see ``prepare``)."""

    p: FieldCodec
    v: FieldCodec
    t: FieldCodec
    kp: FieldCodec
    kd: FieldCodec


_FIELD_CACHE: dict[tuple[float, float, int], FieldCodec] = {}
_PREPARED: dict[MitRanges, RangesCodec] = {}
_CACHE_LOCK = threading.Lock()
_CACHE_MAX = 64


def field_codec(lo: float, hi: float, bits: int) -> FieldCodec:
    """The FieldCodec of (lo, hi, bits), built once per process (a 16-bit field takes ~0.1 s)."""
    key = (lo, hi, bits)
    fc = _FIELD_CACHE.get(key)
    if fc is None:
        with _CACHE_LOCK:
            fc = _FIELD_CACHE.get(key)
            if fc is None:
                fc = FieldCodec(lo, hi, bits)
                if len(_FIELD_CACHE) >= _CACHE_MAX:
                    _FIELD_CACHE.pop(next(iter(_FIELD_CACHE)))
                _FIELD_CACHE[key] = fc
    return fc


def prepare(ranges: MitRanges) -> RangesCodec:
    """Precompute the decode tables of a motor's ranges (once per process; ~0.15 s).

    Afterwards the frame functions of this module (``encode_command``, ``decode_command``,
    ``encode_reply``, ``decode_reply``) use them for these ranges: same results, less CPU.
    Drive objects prepare their motors' ranges when they are built.
    """
    rc = _PREPARED.get(ranges)
    if rc is None:
        r = ranges
        rc = RangesCodec(
            field_codec(r.p_min, r.p_max, P_BITS), field_codec(r.v_min, r.v_max, V_BITS),
            field_codec(r.t_min, r.t_max, T_BITS), field_codec(r.kp_min, r.kp_max, KP_BITS),
            field_codec(r.kd_min, r.kd_max, KD_BITS))
        with _CACHE_LOCK:
            if len(_PREPARED) >= _CACHE_MAX:
                _PREPARED.pop(next(iter(_PREPARED)))
            _PREPARED[ranges] = rc
    return rc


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
    rc = _PREPARED.get(r)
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
        raise ProtocolDecodeError(f"MIT frame{_id_text(can_id)} is the special frame {kind.name}, not a command")
    p, v, kp, kd, t = unpack_command_uints(data)
    r = ranges
    rc = _PREPARED.get(r)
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
    rc = _PREPARED.get(r)
    if rc is not None:
        pu = rc.p.encode(_clamp(p, r.p_min, r.p_max, "position")[0])
        vu = rc.v.encode(_clamp(v, r.v_min, r.v_max, "velocity")[0])
        tu = rc.t.encode(_clamp(t, r.t_min, r.t_max, "torque")[0])
    else:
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
    rc = _PREPARED.get(r)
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
