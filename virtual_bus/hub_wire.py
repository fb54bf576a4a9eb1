"""The hub's wire model without its sockets: arbitration order, what a frame costs the wire,
the records of frames waiting for or occupying it, and client filters.

Pure (bytes and numbers in, numbers out), so virtual_bus.hub only adds the clock and the I/O.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from virtual_bus import timing as _timing
from virtual_bus import wire
from virtual_bus.errors import WireDecodeError

if TYPE_CHECKING:
    from virtual_bus.hub_sockets import Client

# (arbitration key, bits, duration s, arbitration id, extended) of an accepted frame
FrameInfo = tuple[int, int, float, int, bool]


def arbitration_key(arb_id: int, extended: bool, remote: bool) -> int:
    """Integer whose order is the CAN arbitration order (the bits after SOF, dominant = 0)."""
    if extended:
        return ((arb_id >> 18) << 21) | (3 << 19) | ((arb_id & 0x3FFFF) << 1) | int(remote)
    return (arb_id << 21) | (int(remote) << 20)


def ready_arrival(arrival: float, ready: float, dur: float) -> tuple[float, bool]:
    """A frame's arrival on the wire model given the time its sender had it ready (bus clock):
    that time, but never after the frame reached the hub, nor more than the frame's own duration
    before it -- its end, and so its delivery, is never before the hub had it; and whether the
    sender was late (ready earlier than that)."""
    earliest = arrival - dur
    if ready < earliest:
        return earliest, True
    return (ready if ready < arrival else arrival), False


class FrameTimes:
    """Bits and wire time of each kind of frame at the hub's bitrates (cached: few kinds recur)."""

    def __init__(self, *, fd: bool, bitrate: int, data_bitrate: int | None, worst: bool) -> None:
        self.fd, self.bitrate, self.data_bitrate, self.worst = fd, bitrate, data_bitrate, worst
        self._cache: dict[tuple[bool, bool, int, bool], tuple[int, float]] = {}

    def classify(self, data: bytes) -> FrameInfo | Literal[False]:
        """(arbitration key, bits, duration, id, extended) of a client's frame; False if the hub
        refuses it (malformed, an error frame, FD on a classic hub)."""
        try:
            f = wire.decode(data)
            if f.is_error_frame:
                raise WireDecodeError("can_id: CAN_ERR_FLAG set: error frames come from the bus")
            if f.is_fd and not self.fd:
                raise WireDecodeError("size: a canfd_frame on a classic (non-FD) hub")
        except WireDecodeError:
            return False
        length = f.dlc if f.is_fd else (0 if f.is_remote_frame else min(f.dlc, 8))
        bits, dur = self.frame_time(f.is_fd, f.is_extended_id, length, f.bitrate_switch)
        key = arbitration_key(f.arbitration_id, f.is_extended_id, f.is_remote_frame)
        return key, bits, dur, f.arbitration_id, f.is_extended_id

    def frame_time(self, fd: bool, ext: bool, length: int, brs: bool) -> tuple[int, float]:
        k = (fd, ext, length, brs)
        hit = self._cache.get(k)
        if hit is None:
            arb, data = _timing.phase_bits(fd, ext, length, self.worst)
            dur = _timing.duration_s(fd, ext, length, brs, self.bitrate, self.data_bitrate,
                                     self.worst)
            hit = self._cache[k] = (arb + data, dur)
        return hit


class Pending:
    """A frame in a sender's TX FIFO or on the wire (src None: the babbling node's)."""

    __slots__ = ("raw", "key", "arrival", "bits", "dur", "src", "arb_id", "extended", "error", "ready")

    def __init__(self, raw: bytes, key: int, arrival: float, bits: int, dur: float,
                 src: Client | None, arb_id: int, extended: bool) -> None:
        self.raw, self.key, self.arrival, self.bits, self.dur = raw, key, arrival, bits, dur
        self.src, self.arb_id, self.extended = src, arb_id, extended
        self.error = False
        #: when its sender had it ready (bus clock): its arrival, unless it came late with a ready time
        self.ready = arrival


class Dropped(Pending):
    """A frame that occupied the wire but reaches no receiver (fault)."""

    __slots__ = ()

    def __init__(self, p: Pending) -> None:
        super().__init__(p.raw, p.key, p.arrival, p.bits, p.dur, p.src, p.arb_id, p.extended)


class Corrupted(Pending):
    """A frame receivers get with a flipped payload bit (fault); the sender's echo is intact."""

    __slots__ = ("corrupted",)

    def __init__(self, p: Pending, corrupted: bytes) -> None:
        super().__init__(p.raw, p.key, p.arrival, p.bits, p.dur, p.src, p.arb_id, p.extended)
        self.corrupted = corrupted


def parse_filters(raw: object) -> list[tuple[int, int, bool | None]] | None:
    """A hello's or filters op's filter list as (can_id, can_mask, extended or None = either)."""
    if not raw:
        return None
    if not isinstance(raw, list):
        raise ValueError("filters: must be a list of {can_id, can_mask, extended?}")
    return [(int(f["can_id"]), int(f["can_mask"]),
             None if f.get("extended") is None else bool(f["extended"])) for f in raw]
