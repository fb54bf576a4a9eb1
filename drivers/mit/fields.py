"""MIT protocol fields: the motors' scaling ranges and the firmware's float <-> uint codecs.

Pure functions of numbers: no bus, no clock. Scaling follows FIELD_NOTES §1b (bgkatz/motorcontrol
math_ops.c ``float_to_uint``); the frame layouts built on it are in drivers.mit.codec (commands,
special frames) and drivers.mit.reply (replies).

``float_to_uint`` / ``uint_to_float`` are the firmware functions, bit for bit: float32 arithmetic
and truncation toward zero. Like the firmware they do not clamp; unlike the firmware they refuse
(``ValueError``) an input outside [lo, hi], because an out-of-range value would silently wrap
into a neighbouring bit field. The frame encoders clamp first (``clamp``).

Because of truncation the codes are biased down by up to one step: τ = 0 on ±18 N·m encodes
to 2047 and decodes to −0.0044 N·m; p = 0 on ±12.5 rad decodes to −0.00019 rad.
"""
from __future__ import annotations

import bisect
import math
import struct
import threading
from dataclasses import dataclass
from typing import Callable, NamedTuple

from drivers.errors import DriveError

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

    Afterwards the frame functions (``encode_command``, ``decode_command``, ``encode_reply``,
    ``decode_reply``) use them for these ranges: same results, less CPU.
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


#: The RangesCodec that ``prepare`` built for these ranges, or None: how the frame functions pick
#: the tables (the dict's own ``get``, so no extra call on their path).
prepared: Callable[[MitRanges], RangesCodec | None] = _PREPARED.get


def clamp(x: float, lo: float, hi: float, what: str) -> tuple[float, bool]:
    """x clamped to [lo, hi] and whether it had to be (the frame encoders' policy).

    :raises MitEncodeError: x is NaN or infinite.
    """
    if not math.isfinite(x):
        raise MitEncodeError(f"MIT {what} = {x!r} is not finite")
    if x < lo:
        return lo, True
    if x > hi:
        return hi, True
    return x, False


def id_text(can_id: int | None) -> str:
    """The " on id 0x..." of the frame decoders' error messages (empty without an id)."""
    return "" if can_id is None else f" on id 0x{can_id:03X}"
