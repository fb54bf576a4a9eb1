"""SocketCAN binary layout: golden bytes, strict decoding, hypothesis round trips."""
from __future__ import annotations

import can
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame
from hypothesis import given
from hypothesis import strategies as st

from virtual_bus import wire
from virtual_bus.errors import VirtualBusError, WireDecodeError, WireEncodeError


def test_golden_standard_frame() -> None:
    msg = can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x11\x22\x33")
    assert wire.pack(msg) == bytes.fromhex("23010000" "03000000" "1122330000000000")


def test_golden_extended_remote_frame() -> None:
    msg = can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, is_remote_frame=True, dlc=4)
    assert wire.pack(msg) == bytes.fromhex("f0debcda" "04000000" "0000000000000000")


def test_golden_fd_frame_with_brs_is_padded_to_next_length() -> None:
    msg = can.Message(arbitration_id=0x7FF, is_extended_id=False, is_fd=True,
                      bitrate_switch=True, data=bytes(range(9)))
    raw = wire.pack(msg)
    assert len(raw) == 72
    assert raw[:8] == bytes.fromhex("ff070000" "0c050000")  # len 12, flags BRS|FDF
    assert raw[8:20] == bytes(range(9)) + b"\0\0\0"
    assert raw[20:] == bytes(52)


def test_golden_error_frame() -> None:
    raw = wire.pack_raw(wire.CAN_ERR_FLAG | 0x40, bytes(8))
    frame = wire.decode(raw)
    assert frame.is_error_frame and frame.arbitration_id == 0x40 and frame.dlc == 8


def test_len8_dlc_round_trip() -> None:
    msg = can.Message(arbitration_id=0x10, is_extended_id=False, dlc=13, data=bytes(8))
    raw = wire.pack(msg)
    assert raw[7] == 13
    assert wire.unpack(raw).dlc == 13


@pytest.mark.parametrize("fd", [False, True])
def test_matches_python_can_socketcan_layout(fd: bool) -> None:
    msg = can.Message(arbitration_id=0x1234567, is_extended_id=True, is_fd=fd,
                      data=bytes(range(8)), bitrate_switch=fd)
    theirs = build_can_frame(msg)
    ours = wire.pack(msg)
    # python-can writes the dlc into len8_dlc / res1 (byte 7); the kernel ignores it there
    assert ours[:7] == theirs[:7] and ours[8:] == theirs[8:]
    assert wire.unpack(theirs).data == msg.data


@pytest.mark.parametrize(
    ("raw", "field"),
    [
        (bytes(15), "size"),
        (bytes(73), "size"),
        (bytes.fromhex("23010000" "09000000") + bytes(8), "len"),
        (bytes.fromhex("23010000" "08000005") + bytes(8), "len8_dlc"),
        (bytes.fromhex("00080000" "01000000") + bytes(8), "can_id"),  # 0x800 without EFF
        (bytes.fromhex("01000060" "00000000") + bytes(8), "can_id"),  # RTR and ERR
        (bytes.fromhex("23010000" "0d040000") + bytes(64), "len"),  # 13 is no FD length
        (bytes.fromhex("23010000" "08100000") + bytes(64), "flags"),
        (bytes.fromhex("23010040" "08040000") + bytes(64), "can_id"),  # RTR on FD
    ],
)
def test_strict_decoding_names_the_field(raw: bytes, field: str) -> None:
    with pytest.raises(WireDecodeError, match=field) as info:
        wire.decode(raw)
    assert isinstance(info.value, VirtualBusError) and isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    ("msg", "field"),
    [
        (can.Message(arbitration_id=0x800, is_extended_id=False), "arbitration_id"),
        (can.Message(arbitration_id=0x2000_0000, is_extended_id=True), "arbitration_id"),
        (can.Message(arbitration_id=1, is_extended_id=False, data=bytes(9)), "data"),
        (can.Message(arbitration_id=1, is_fd=True, data=bytes(65)), "data"),
        (can.Message(arbitration_id=1, is_fd=True, is_remote_frame=True), "is_remote_frame"),
    ],
)
def test_encoding_errors_name_the_field(msg: can.Message, field: str) -> None:
    with pytest.raises(WireEncodeError, match=field):
        wire.pack(msg)


@st.composite
def messages(draw: st.DrawFn) -> can.Message:
    fd = draw(st.booleans())
    extended = draw(st.booleans())
    arb = draw(st.integers(0, wire.CAN_EFF_MASK if extended else wire.CAN_SFF_MASK))
    if fd:
        length = draw(st.sampled_from(wire.CANFD_LENGTHS))
        return can.Message(arbitration_id=arb, is_extended_id=extended, is_fd=True,
                           bitrate_switch=draw(st.booleans()),
                           error_state_indicator=draw(st.booleans()),
                           data=draw(st.binary(min_size=length, max_size=length)))
    if draw(st.booleans()):
        return can.Message(arbitration_id=arb, is_extended_id=extended, is_remote_frame=True,
                           dlc=draw(st.integers(0, 8)))
    return can.Message(arbitration_id=arb, is_extended_id=extended,
                       data=draw(st.binary(max_size=8)))


@given(messages())
def test_round_trip(msg: can.Message) -> None:
    raw = wire.pack(msg)
    assert len(raw) == (72 if msg.is_fd else 16)
    back = wire.unpack(raw, timestamp=msg.timestamp)
    assert back.equals(msg, timestamp_delta=None, check_channel=False, check_direction=False)


@given(st.binary(min_size=16, max_size=16) | st.binary(min_size=72, max_size=72))
def test_decode_never_fails_other_than_wire_decode_error(raw: bytes) -> None:
    try:
        frame = wire.decode(raw)
    except WireDecodeError:
        return
    # whatever decodes re-encodes to the same header fields and payload
    assert frame.is_fd == (len(raw) == 72)
    assert wire.decode(wire.pack(wire.to_message(frame))) == frame


def test_decoded_corner_cases_re_encode() -> None:
    for raw in (
        bytes.fromhex("ffffff3f" "08000000") + bytes(8),  # error frame, all class bits
        bytes.fromhex("01000040" "0800000d") + bytes(8),  # remote frame with raw DLC 13
    ):
        frame = wire.decode(raw)
        assert wire.decode(wire.pack(wire.to_message(frame))) == frame


@st.composite
def any_messages(draw: st.DrawFn) -> can.Message:
    """Also FD payloads of any size (padded on the wire) and classic raw DLCs 9..15."""
    if draw(st.booleans()):
        extended = draw(st.booleans())
        return can.Message(arbitration_id=draw(st.integers(0, wire.CAN_EFF_MASK if extended
                                                           else wire.CAN_SFF_MASK)),
                           is_extended_id=extended, is_fd=True, bitrate_switch=draw(st.booleans()),
                           error_state_indicator=draw(st.booleans()),
                           data=draw(st.binary(max_size=64)))
    if draw(st.booleans()):
        return can.Message(arbitration_id=draw(st.integers(0, 0x7FF)), is_extended_id=False,
                           dlc=draw(st.integers(9, 15)), data=draw(st.binary(min_size=8, max_size=8)))
    return draw(messages())


def _reference_datagram(msg: can.Message) -> bytes:
    """The SocketCAN layout field by field (linux/can.h), independent of wire.pack_into."""
    can_id = msg.arbitration_id | (wire.CAN_EFF_FLAG if msg.is_extended_id else 0)
    if msg.is_remote_frame:
        can_id |= wire.CAN_RTR_FLAG
    data = bytes(msg.data)
    if msg.is_fd:
        length = next(n for n in wire.CANFD_LENGTHS if n >= len(data))
        flags = wire.CANFD_FDF | (wire.CANFD_BRS if msg.bitrate_switch else 0) \
            | (wire.CANFD_ESI if msg.error_state_indicator else 0)
        return can_id.to_bytes(4, "little") + bytes([length, flags, 0, 0]) + data.ljust(64, b"\0")
    if msg.is_remote_frame:
        length, last, data = min(msg.dlc, 8), msg.dlc if msg.dlc > 8 else 0, b""
    else:
        length, last = len(data), msg.dlc if msg.dlc > 8 else 0
    return can_id.to_bytes(4, "little") + bytes([length, 0, 0, last]) + data.ljust(8, b"\0")


@given(any_messages(), st.integers(0, 255))
def test_pack_into_a_reused_buffer_writes_the_whole_datagram(msg: can.Message, junk: int) -> None:
    buf = bytearray([junk]) * 72  # what the previous frame left in HubBus's TX buffer
    n = wire.pack_into(buf, msg)
    assert bytes(buf[:n]) == _reference_datagram(msg) == wire.pack(msg)


def test_pack_into_takes_data_that_is_only_bytes_like_on_conversion() -> None:
    msg = can.Message(arbitration_id=0x12, is_extended_id=False, data=b"\x01\x02")
    msg.data = [1, 2]  # type: ignore[assignment]
    assert wire.pack(msg) == bytes.fromhex("12000000" "02000000" "0102000000000000")
