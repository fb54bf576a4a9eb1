"""SocketCAN binary frame layout <-> can.Message (pure; no sockets, no clock).

The userspace bus carries frames exactly as a kernel CAN_RAW socket does, so a trace or a
test vector is byte-identical whichever bus produced it:

    struct can_frame   (16 B): u32 can_id | u8 len | u8 __pad | u8 __res0 | u8 len8_dlc | u8 data[8]
    struct canfd_frame (72 B): u32 can_id | u8 len | u8 flags | u8 __res0 | u8 __res1 | u8 data[64]

can_id carries the EFF/RTR/ERR flags in its top three bits (native byte order, as in the
kernel; this machine is little-endian). The datagram size tells classic from FD, as on a
kernel socket. Reserved bytes are written as zero and ignored on receive, like the kernel;
everything else is decoded strictly: a wrong size, len > 8 on a classic frame, a length that
is not a CAN FD length, unknown FD flag bits or an id that does not fit its format raise
:class:`WireDecodeError` naming the field.

Hub -> client datagrams append a 16-byte :data:`RX_TRAILER` (delivery timestamp, flags,
per-client sequence number): the role SO_TIMESTAMPNS and MSG_DONTROUTE play on a kernel socket.
Client -> hub frames may append an 8-byte :data:`TX_TRAILER`: when the frame was ready for the
wire, in the hub's clock (an emulated drive's modelled answer time, not its process's wake-up;
the hub bounds it: virtual_bus.hub).
"""
from __future__ import annotations

import json
import struct
from typing import NamedTuple

import can

from virtual_bus.errors import WireDecodeError, WireEncodeError

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_SFF_MASK = 0x000007FF
CAN_EFF_MASK = 0x1FFFFFFF

CANFD_BRS = 0x01
CANFD_ESI = 0x02
CANFD_FDF = 0x04
_CANFD_KNOWN_FLAGS = CANFD_BRS | CANFD_ESI | CANFD_FDF

CAN_MTU = 16
CANFD_MTU = 72
CAN_MAX_DLEN = 8
CANFD_MAX_DLEN = 64
CAN_MAX_RAW_DLC = 15
#: Valid CAN FD payload lengths, indexed by DLC code (ISO 11898-1).
CANFD_LENGTHS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_CANFD_LENGTH_SET = frozenset(CANFD_LENGTHS)

#: can_id u32, len u8, pad/flags u8, res0 u8, len8_dlc/res1 u8 -- the shared 8-byte header.
HEADER = struct.Struct("=IBBBB")

#: Hub -> client metadata after the frame: delivery timestamp (s, hub clock), flags, sequence.
RX_TRAILER = struct.Struct("<dII")
RX_FLAG_ECHO = 0x1  # the receiver sent this frame itself (receive_own_messages): is_rx False
RX_CAN_SIZE = CAN_MTU + RX_TRAILER.size
RX_CANFD_SIZE = CANFD_MTU + RX_TRAILER.size
#: Client -> hub metadata after a frame (optional): the time (s, the hub clock of RX_TRAILER's
#: stamps) at which the sender had the frame ready -- the role of SO_TXTIME's launch time, told
#: after the fact by an emulated node whose process woke up later than the node it models would.
TX_TRAILER = struct.Struct("<d")
TX_CAN_SIZE = CAN_MTU + TX_TRAILER.size
TX_CANFD_SIZE = CANFD_MTU + TX_TRAILER.size


class Frame(NamedTuple):
    """A decoded frame, without python-can objects (what the hub needs to arbitrate and time)."""

    can_id: int  # raw can_id including EFF/RTR/ERR flags
    arbitration_id: int
    is_extended_id: bool
    is_remote_frame: bool
    is_error_frame: bool
    is_fd: bool
    bitrate_switch: bool
    error_state_indicator: bool
    dlc: int  # classic: DLC code 0..15 (9..15 only as len8_dlc); FD: payload length in bytes
    data: bytes


def fd_padded_length(n: int) -> int:
    """Smallest CAN FD payload length >= n (the kernel pads FD frames to the next valid size)."""
    for length in CANFD_LENGTHS:
        if length >= n:
            return length
    raise WireEncodeError(f"data: {n} bytes exceed the CAN FD maximum of {CANFD_MAX_DLEN}")


def compose_can_id(arbitration_id: int, *, extended: bool, remote: bool = False,
                   error: bool = False) -> int:
    """The raw u32 can_id with flags; checks the id fits its format."""
    # error frames carry class bits (linux/can/error.h) in the id field, not an identifier
    limit = CAN_EFF_MASK if extended or error else CAN_SFF_MASK
    if not 0 <= arbitration_id <= limit:
        fmt = "extended (29-bit)" if extended else "standard (11-bit)"
        raise WireEncodeError(f"arbitration_id: 0x{arbitration_id:X} does not fit a {fmt} id")
    can_id = arbitration_id
    if extended:
        can_id |= CAN_EFF_FLAG
    if remote:
        can_id |= CAN_RTR_FLAG
    if error:
        can_id |= CAN_ERR_FLAG
    return can_id


#: A whole datagram in one pack: header + zero-padded payload (classic 16 B, FD 72 B).
CLASSIC_FRAME = struct.Struct(f"=IBBBB{CAN_MAX_DLEN}s")
FD_FRAME = struct.Struct(f"=IBBBB{CANFD_MAX_DLEN}s")
#: FD payload length for each byte count 0..64 (the kernel pads to the next valid length).
_FD_PADDED = tuple(next(length for length in CANFD_LENGTHS if length >= n)
                   for n in range(CANFD_MAX_DLEN + 1))


def pack_into(buf: bytearray | memoryview, msg: can.Message) -> int:
    """Write msg into buf (>= 72 bytes) in SocketCAN layout; return the datagram size (16 or 72).

    Used on the per-frame send path with one preallocated buffer: one struct pack (header and
    zero-padded payload, so nothing stale leaks onto the wire) and no allocation.
    """
    remote = msg.is_remote_frame
    error = msg.is_error_frame
    extended = msg.is_extended_id
    arbitration_id = msg.arbitration_id
    if error:
        if remote:
            raise WireEncodeError("flags: a frame cannot be both a remote and an error frame")
        can_id = arbitration_id | CAN_ERR_FLAG
        limit = CAN_EFF_MASK  # error frames carry class bits (linux/can/error.h) in the id
    else:
        can_id = arbitration_id | CAN_RTR_FLAG if remote else arbitration_id
        limit = CAN_EFF_MASK if extended else CAN_SFF_MASK
    if not 0 <= arbitration_id <= limit:
        compose_can_id(arbitration_id, extended=extended, remote=remote, error=error)  # raises
    if extended:
        can_id |= CAN_EFF_FLAG
    data = msg.data
    n = len(data)
    if msg.is_fd:
        if remote:
            raise WireEncodeError("is_remote_frame: CAN FD has no remote frames")
        if n > CANFD_MAX_DLEN:
            fd_padded_length(n)  # raises, naming the size
        flags = CANFD_FDF
        if msg.bitrate_switch:
            flags |= CANFD_BRS
        if msg.error_state_indicator:
            flags |= CANFD_ESI
        _pack_payload(FD_FRAME, buf, can_id, _FD_PADDED[n], flags, 0, data)
        return CANFD_MTU
    if n > CAN_MAX_DLEN:
        raise WireEncodeError(f"data: {n} bytes on a classic CAN frame (max 8; set is_fd for FD)")
    len8_dlc = 0
    dlc = msg.dlc
    if remote:
        length = dlc
        if CAN_MAX_DLEN < length <= CAN_MAX_RAW_DLC:
            length, len8_dlc = CAN_MAX_DLEN, dlc
        elif not 0 <= length <= CAN_MAX_DLEN:
            raise WireEncodeError(f"dlc: remote frame requests {length} bytes (0..15)")
        data = b""
    else:
        length = n
        if dlc > CAN_MAX_DLEN:
            if n != CAN_MAX_DLEN or dlc > CAN_MAX_RAW_DLC:
                raise WireEncodeError(
                    f"dlc: {dlc} with {n} data bytes (DLC 9..15 needs exactly 8 bytes)")
            len8_dlc = dlc
    _pack_payload(CLASSIC_FRAME, buf, can_id, length, 0, len8_dlc, data)
    return CAN_MTU


def _pack_payload(st: struct.Struct, buf: bytearray | memoryview, can_id: int, length: int,
                  flags: int, last: int, data: object) -> None:
    try:
        st.pack_into(buf, 0, can_id, length, flags, 0, last, data)
    except struct.error:  # data given as something bytes-like only on conversion (ints, list)
        st.pack_into(buf, 0, can_id, length, flags, 0, last, bytes(data))  # type: ignore[call-overload]


def pack(msg: can.Message) -> bytes:
    """msg as one SocketCAN datagram (16 bytes classic, 72 bytes FD)."""
    buf = bytearray(CANFD_MTU)
    size = pack_into(buf, msg)
    return bytes(buf[:size])


def pack_raw(can_id: int, data: bytes = b"", *, fd: bool = False, flags: int = 0) -> bytes:
    """A datagram from a raw can_id (flags included) -- for frames the hub itself generates."""
    if fd:
        length = fd_padded_length(len(data))
        return HEADER.pack(can_id, length, flags | CANFD_FDF, 0, 0) + bytes(data).ljust(64, b"\0")
    if len(data) > CAN_MAX_DLEN:
        raise WireEncodeError(f"data: {len(data)} bytes on a classic CAN frame (max 8)")
    return HEADER.pack(can_id, len(data), 0, 0, 0) + bytes(data).ljust(8, b"\0")


def _check_id(can_id: int) -> tuple[int, bool]:
    extended = bool(can_id & CAN_EFF_FLAG)
    if extended:
        return can_id & CAN_EFF_MASK, True
    if can_id & CAN_EFF_MASK & ~CAN_SFF_MASK and not can_id & CAN_ERR_FLAG:
        raise WireDecodeError(
            f"can_id: 0x{can_id:08X} has bits above 0x7FF set without CAN_EFF_FLAG")
    # error frames carry their class bits (up to 0x1FFFFFFF) in the id field
    mask = CAN_EFF_MASK if can_id & CAN_ERR_FLAG else CAN_SFF_MASK
    return can_id & mask, False


def decode(buf: bytes | bytearray | memoryview, size: int | None = None) -> Frame:
    """Decode one datagram (its first `size` bytes; default all) strictly into a :class:`Frame`."""
    if size is None:
        size = len(buf)
    if size != CAN_MTU and size != CANFD_MTU:
        raise WireDecodeError(
            f"size: {size} bytes is neither a can_frame ({CAN_MTU}) nor a canfd_frame ({CANFD_MTU})")
    can_id, length, flags, _res0, last = HEADER.unpack_from(buf, 0)
    arbitration_id, extended = _check_id(can_id)
    remote = bool(can_id & CAN_RTR_FLAG)
    error = bool(can_id & CAN_ERR_FLAG)
    if remote and error:
        raise WireDecodeError(f"can_id: 0x{can_id:08X} sets both CAN_RTR_FLAG and CAN_ERR_FLAG")
    if size == CANFD_MTU:
        if length not in _CANFD_LENGTH_SET:
            raise WireDecodeError(f"len: {length} is not a CAN FD length {CANFD_LENGTHS}")
        if flags & ~_CANFD_KNOWN_FLAGS:
            raise WireDecodeError(f"flags: 0x{flags:02X} has bits other than BRS/ESI/FDF")
        if remote:
            raise WireDecodeError("can_id: CAN_RTR_FLAG on a CAN FD frame (FD has no remote frames)")
        return Frame(can_id, arbitration_id, extended, False, error, True,
                     bool(flags & CANFD_BRS), bool(flags & CANFD_ESI), length,
                     bytes(buf[8:8 + length]))
    if length > CAN_MAX_DLEN:
        raise WireDecodeError(f"len: {length} on a classic can_frame (max 8)")
    dlc = length
    # len8_dlc: 9..15 with 8 bytes is a raw DLC; python-can's socketcan helper writes the dlc
    # itself there (== len), which is harmless; anything else is garbage.
    if last:
        if length == CAN_MAX_DLEN and CAN_MAX_DLEN < last <= CAN_MAX_RAW_DLC:
            dlc = last
        elif last != length:
            raise WireDecodeError(f"len8_dlc: {last} with len {length} (only 9..15 at len 8)")
    data = b"" if remote else bytes(buf[8:8 + length])
    return Frame(can_id, arbitration_id, extended, remote, error, False, False, False, dlc, data)


def to_message(frame: Frame, timestamp: float = 0.0, *, is_rx: bool = True,
               channel: str | None = None) -> can.Message:
    """A can.Message from a decoded Frame (as python-can's socketcan backend builds it)."""
    return can.Message(
        timestamp=timestamp, arbitration_id=frame.arbitration_id,
        is_extended_id=frame.is_extended_id, is_remote_frame=frame.is_remote_frame,
        is_error_frame=frame.is_error_frame, channel=channel, dlc=frame.dlc,
        data=frame.data, is_fd=frame.is_fd, is_rx=is_rx,
        bitrate_switch=frame.bitrate_switch, error_state_indicator=frame.error_state_indicator,
    )


def unpack(buf: bytes | bytearray | memoryview, timestamp: float = 0.0) -> can.Message:
    """Decode one SocketCAN datagram into a can.Message (strict, see :func:`decode`)."""
    return to_message(decode(buf), timestamp)


# --- control datagrams (hub <-> client, in-band) ---------------------------------------------
# b"HILc" + a UTF-8 JSON object. Never 16/72/32/88 bytes long (padded with JSON whitespace if
# need be), so the datagram size alone tells a control message from a frame.
CONTROL_MAGIC = b"HILc"
#: client -> hub datagrams that are frames: bare, or followed by their ready time
CLIENT_FRAME_SIZES = frozenset((CAN_MTU, CANFD_MTU, TX_CAN_SIZE, TX_CANFD_SIZE))
_FRAME_SIZES = CLIENT_FRAME_SIZES | {RX_CAN_SIZE, RX_CANFD_SIZE}  # never the size of a control message


def encode_control(obj: dict) -> bytes:
    """A control datagram carrying obj (JSON-serialisable dict)."""
    raw = CONTROL_MAGIC + json.dumps(obj, separators=(",", ":")).encode()
    while len(raw) in _FRAME_SIZES:
        raw += b" "
    return raw


def decode_control(buf: bytes | bytearray | memoryview) -> dict:
    """The dict inside a control datagram; WireDecodeError if it is not one."""
    raw = bytes(buf)
    if len(raw) in _FRAME_SIZES or not raw.startswith(CONTROL_MAGIC):
        raise WireDecodeError(f"control: {len(raw)}-byte datagram is not a HILc control message")
    try:
        obj = json.loads(raw[len(CONTROL_MAGIC):])
    except (ValueError, RecursionError) as err:  # RecursionError: nesting deeper than json's limit
        raise WireDecodeError(f"control: payload is not JSON ({err})") from err
    if not isinstance(obj, dict) or not isinstance(obj.get("op"), str):
        raise WireDecodeError("control: payload is not a JSON object with a string 'op'")
    return obj
