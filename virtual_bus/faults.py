"""Fault injection for the hub: what a bad wire, a bad node or a bad host does to traffic.

Every kind draws from its own RNG seeded from ``(seed, kind)``, and every enabled kind draws
once per frame whatever the others decide, so a run is reproducible and enabling one fault
does not shift another's sequence.

Semantics (all decided when a frame starts on the wire):

- ``drop:P``            the frame occupies the wire but reaches no receiver (the sender's own
                        echo still arrives: from its side the frame went out).
- ``burst:P,N``         with probability P a burst starts: this frame and the next N-1 are lost.
- ``delay:P,S``         a delay spike: the wire stays idle S seconds before the frame (a stalled
                        transmitter / host hiccup); order is kept, everything behind waits.
- ``corrupt:P``         one payload bit is flipped in what receivers get (the sender's echo is
                        intact). A real bus's CRC would catch this; it models a corrupting
                        gateway/firmware and exercises decoders and plausibility checks. Frames
                        without data are left alone (counted as ``corrupt_skipped``).
- ``errors:P``          a bus error destroys the frame at a random bit: an error frame
                        (CAN_ERR_PROT | CAN_ERR_BUSERROR, stuff error in the data field) goes to
                        every client and the sender's controller retransmits automatically.
- ``babble:ID,HZ[,START[,DURATION]]``  a virtual node floods ID (8 bytes 0xFF) at HZ from START
                        seconds of bus time, for DURATION seconds (default: forever).
- ``busoff:T``          at T seconds of bus time the bus goes bus-off: every client gets one
                        error frame CAN_ERR_BUSOFF, then the hub is silent (frames discarded).
- ``seed:N``            the seed of all RNGs (default 0).
"""
from __future__ import annotations

import random
from dataclasses import dataclass, fields, replace
from typing import Iterable

from virtual_bus import wire
from virtual_bus.errors import FaultSpecError

# linux/can/error.h (error class in can_id, details in data[])
CAN_ERR_DLC = 8
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
CAN_ERR_PROT_STUFF = 0x04  # data[2]: protocol violation type
CAN_ERR_PROT_LOC_DATA = 0x0A  # data[3]: protocol violation location

BUS_ERROR_FRAME = wire.pack_raw(
    wire.CAN_ERR_FLAG | CAN_ERR_PROT | CAN_ERR_BUSERROR,
    bytes((0, 0, CAN_ERR_PROT_STUFF, CAN_ERR_PROT_LOC_DATA, 0, 0, 0, 0)))
BUS_OFF_FRAME = wire.pack_raw(wire.CAN_ERR_FLAG | CAN_ERR_BUSOFF, bytes(CAN_ERR_DLC))


def _probability(name: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise FaultSpecError(f"{name}: {value} is not a probability in [0, 1]")


@dataclass(frozen=True)
class FaultConfig:
    """What to inject; all off by default. Times are seconds of bus time since the hub started."""

    seed: int = 0
    drop_rate: float = 0.0
    burst_start: float = 0.0
    burst_length: int = 0
    delay_rate: float = 0.0
    delay_s: float = 0.0
    corrupt_rate: float = 0.0
    error_frame_rate: float = 0.0
    babble_id: int | None = None
    babble_rate_hz: float = 0.0
    babble_start_s: float = 0.0
    babble_duration_s: float | None = None
    bus_off_at_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("drop_rate", "burst_start", "delay_rate", "corrupt_rate", "error_frame_rate"):
            _probability(name, getattr(self, name))
        if self.burst_start and self.burst_length < 1:
            raise FaultSpecError(f"burst_length: {self.burst_length} must be >= 1 with burst_start")
        if self.burst_length < 0:
            raise FaultSpecError(f"burst_length: {self.burst_length} must be >= 0")
        if self.delay_s < 0 or (self.delay_rate and self.delay_s == 0):
            raise FaultSpecError(f"delay_s: {self.delay_s} must be > 0 with delay_rate")
        if self.babble_id is not None:
            if not 0 <= self.babble_id <= wire.CAN_EFF_MASK:
                raise FaultSpecError(f"babble_id: 0x{self.babble_id:X} is not a CAN id")
            if not self.babble_rate_hz > 0:
                raise FaultSpecError(f"babble_rate_hz: {self.babble_rate_hz} must be > 0")
            if self.babble_start_s < 0:
                raise FaultSpecError(f"babble_start_s: {self.babble_start_s} must be >= 0")
            if self.babble_duration_s is not None and self.babble_duration_s <= 0:
                raise FaultSpecError(f"babble_duration_s: {self.babble_duration_s} must be > 0")
        if self.bus_off_at_s is not None and self.bus_off_at_s < 0:
            raise FaultSpecError(f"bus_off_at_s: {self.bus_off_at_s} must be >= 0")

    @property
    def active(self) -> bool:
        """True if any fault is enabled."""
        return self != FaultConfig(seed=self.seed)

    def to_dict(self) -> dict:
        """Plain dict (for the stats JSON)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def parse(cls, specs: str | Iterable[str], *, base: FaultConfig | None = None) -> FaultConfig:
        """FaultConfig from ``KIND[:ARGS]`` specs (several per string, separated by ';' or spaces)."""
        if isinstance(specs, str):
            specs = [specs]
        changes: dict[str, object] = {}
        for text in specs:
            for spec in text.replace(";", " ").split():
                changes.update(parse_fault_spec(spec))
        try:
            return replace(base or cls(), **changes)
        except TypeError as err:  # pragma: no cover - parse_fault_spec only emits known fields
            raise FaultSpecError(str(err)) from err


def _numbers(kind: str, args: str, names: tuple[str, ...], required: int) -> list[float]:
    parts = [p.strip() for p in args.split(",")] if args else []
    usage = f"{kind}:{','.join(names)}"
    if not required <= len(parts) <= len(names):
        raise FaultSpecError(f"fault {kind!r}: expected {usage}, got {args!r}")
    values = []
    for name, part in zip(names, parts):
        try:
            values.append(float(int(part, 0)) if part.lower().startswith("0x") else float(part))
        except ValueError:
            raise FaultSpecError(f"fault {kind!r}: {name} {part!r} is not a number ({usage})") from None
    return values


def parse_fault_spec(spec: str) -> dict[str, object]:
    """The FaultConfig fields one ``KIND[:ARGS]`` spec sets; FaultSpecError naming what is wrong."""
    kind, _, args = spec.strip().partition(":")
    kind = kind.lower()
    if kind == "drop":
        (p,) = _numbers(kind, args, ("rate",), 1)
        out: dict[str, object] = {"drop_rate": p}
    elif kind == "burst":
        p, n = _numbers(kind, args, ("start_probability", "length"), 2)
        if n != int(n) or n < 1:
            raise FaultSpecError(f"fault 'burst': length {n} must be a whole number >= 1")
        out = {"burst_start": p, "burst_length": int(n)}
    elif kind == "delay":
        p, d = _numbers(kind, args, ("probability", "seconds"), 2)
        out = {"delay_rate": p, "delay_s": d}
    elif kind == "corrupt":
        (p,) = _numbers(kind, args, ("rate",), 1)
        out = {"corrupt_rate": p}
    elif kind in ("errors", "error"):
        (p,) = _numbers(kind, args, ("rate",), 1)
        out = {"error_frame_rate": p}
    elif kind == "babble":
        vals = _numbers(kind, args, ("id", "rate_hz", "start_s", "duration_s"), 2)
        if vals[0] != int(vals[0]):
            raise FaultSpecError(f"fault 'babble': id {args.split(',')[0]!r} must be an integer")
        out = {"babble_id": int(vals[0]), "babble_rate_hz": vals[1]}
        if len(vals) > 2:
            out["babble_start_s"] = vals[2]
        if len(vals) > 3:
            out["babble_duration_s"] = vals[3]
    elif kind == "busoff":
        (t,) = _numbers(kind, args, ("at_seconds",), 1)
        out = {"bus_off_at_s": t}
    elif kind == "seed":
        (s,) = _numbers(kind, args, ("seed",), 1)
        out = {"seed": int(s)}
    else:
        raise FaultSpecError(
            f"fault {spec!r}: unknown kind {kind!r} "
            "(drop, burst, delay, corrupt, errors, babble, busoff, seed)")
    FaultConfig(**out)  # type: ignore[arg-type]  # validate this spec on its own, named
    return out


class Outcome:
    """What happens to a frame that starts on the wire."""

    DELIVER = 0
    DROP = 1
    CORRUPT = 2
    ERROR = 3


class FaultInjector:
    """The per-run state of a FaultConfig: RNGs, burst state, counters (used by the hub only)."""

    def __init__(self, config: FaultConfig) -> None:
        self.config = config
        self._rng = {k: random.Random(f"{config.seed}:{k}")
                     for k in ("drop", "burst", "delay", "corrupt", "errors")}
        self._burst_left = 0
        self.counts = {"dropped": 0, "burst_dropped": 0, "delay_spikes": 0, "corrupted": 0,
                       "corrupt_skipped": 0, "bus_errors": 0, "babble_frames": 0}
        c = config
        self.babble_raw: bytes | None = None
        if c.babble_id is not None:
            can_id = c.babble_id | (wire.CAN_EFF_FLAG if c.babble_id > wire.CAN_SFF_MASK else 0)
            self.babble_raw = wire.pack_raw(can_id, b"\xff" * 8)
        self.babble_end = (None if c.babble_duration_s is None
                           else c.babble_start_s + c.babble_duration_s)

    def outcome(self) -> int:
        """Decide the fate of the frame starting now (draws every enabled RNG once)."""
        c, rng = self.config, self._rng
        burst = c.burst_start and rng["burst"].random() < c.burst_start
        drop = c.drop_rate and rng["drop"].random() < c.drop_rate
        error = c.error_frame_rate and rng["errors"].random() < c.error_frame_rate
        corrupt = c.corrupt_rate and rng["corrupt"].random() < c.corrupt_rate
        if self._burst_left:
            self._burst_left -= 1
            self.counts["burst_dropped"] += 1
            return Outcome.DROP
        if burst:
            self._burst_left = c.burst_length - 1
            self.counts["burst_dropped"] += 1
            return Outcome.DROP
        if drop:
            self.counts["dropped"] += 1
            return Outcome.DROP
        if error:
            self.counts["bus_errors"] += 1
            return Outcome.ERROR
        if corrupt:
            return Outcome.CORRUPT
        return Outcome.DELIVER

    def delay(self) -> float:
        """Seconds of delay spike before the next frame (0.0 almost always)."""
        c = self.config
        if c.delay_rate and self._rng["delay"].random() < c.delay_rate:
            self.counts["delay_spikes"] += 1
            return c.delay_s
        return 0.0

    def error_bit(self, frame_bits: int) -> int:
        """Bit position at which a bus error destroys a frame of `frame_bits` bits."""
        return self._rng["errors"].randint(1, max(1, frame_bits - 1))

    def corrupt(self, raw: bytes) -> bytes:
        """raw with one payload bit flipped (raw itself if the frame carries no data)."""
        length = raw[4] if not (wire.HEADER.unpack_from(raw)[0] & wire.CAN_RTR_FLAG) else 0
        if length == 0:
            self.counts["corrupt_skipped"] += 1
            return raw
        bit = self._rng["corrupt"].randrange(8 * length)
        out = bytearray(raw)
        out[8 + bit // 8] ^= 1 << (bit % 8)
        self.counts["corrupted"] += 1
        return bytes(out)
