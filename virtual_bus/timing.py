"""How long a frame occupies the wire (pure).

Bit counts follow Linux ``include/linux/can/length.h`` (``can_frame_bits()``, V. Mailhol 2023):
the header, data and (classic) CRC field are bit-stuffed -- none at nominal, ``n + (n-1)//4``
in the worst case -- then the CRC delimiter/ACK/EOF footer (9) and intermission (3) follow.
CAN FD's CRC field (stuff count + CRC + fixed stuff bits + delimiter: 28 bits for <= 16 bytes,
33 above) is not dynamically stuffed. Published totals: classic SFF 8 B 111/135, EFF 8 B
131/160, FD SFF 64 B 579/712 (nominal/worst).

With bit-rate switching the frame has two phases (CiA's arbitration/data phase):
nominal rate for SOF..BRS and CRC delimiter..IFS, data rate for ESI, DLC, data and the CRC
field proper. Worst-case stuff bits are split so that the arbitration-phase part is
``(arb_header - 1) // 4`` and the total equals the kernel's.
"""
from __future__ import annotations

from functools import lru_cache
from typing import Protocol

CAN_HEADER_SFF_BITS = 19  # SOF, id 11, RTR, IDE, r0, DLC 4
CAN_HEADER_EFF_BITS = 39  # SOF, id 11, SRR, IDE, id 18, RTR, r1, r0, DLC 4
CANFD_HEADER_SFF_BITS = 22  # SOF, id 11, RRS, IDE, FDF, res, BRS, ESI, DLC 4
CANFD_HEADER_EFF_BITS = 41  # SOF, id 11, SRR, IDE, id 18, RRS, FDF, res, BRS, ESI, DLC 4
CAN_CRC_FIELD_BITS = 16  # CRC 15 + delimiter
CANFD_CRC17_FIELD_BITS = 28  # stuff count 4 + CRC 17 + fixed stuff 6 + delimiter
CANFD_CRC21_FIELD_BITS = 33  # stuff count 4 + CRC 21 + fixed stuff 7 + delimiter
CAN_FOOTER_BITS = 9  # ACK slot + ACK delimiter + EOF 7
CAN_INTERMISSION_BITS = 3
#: Data-phase bits at the start of an FD header (ESI + DLC) and the nominal-rate tail.
CANFD_DATA_PHASE_HEADER_BITS = 5
CANFD_NOMINAL_TAIL_BITS = 1 + CAN_FOOTER_BITS + CAN_INTERMISSION_BITS  # CRC delim .. IFS
#: An error frame: error flag 6 (+ up to 6 superposed), delimiter 8, intermission 3.
ERROR_FRAME_BITS = 6 + 8 + CAN_INTERMISSION_BITS
ERROR_FRAME_BITS_WORST = ERROR_FRAME_BITS + 6


class FrameLike(Protocol):
    """Anything with the fields of a can.Message that decide its length on the wire."""

    is_extended_id: bool
    is_remote_frame: bool
    is_error_frame: bool
    is_fd: bool
    bitrate_switch: bool
    dlc: int
    data: bytes | bytearray


def stuffed_worst(bits: int) -> int:
    """Worst-case length of `bits` bits after bit stuffing (one stuff bit per 4 after the first 5)."""
    return bits + (bits - 1) // 4 if bits > 0 else 0


def _payload_len(frame: FrameLike) -> int:
    if frame.is_fd:
        return len(frame.data)
    if frame.is_remote_frame:
        return 0  # a remote frame has no data field whatever its DLC
    return min(frame.dlc, 8)


@lru_cache(maxsize=512)
def phase_bits(fd: bool, extended: bool, length: int, worst_case: bool = False) -> tuple[int, int]:
    """(arbitration-phase bits, data-phase bits) of a data frame with `length` payload bytes.

    For classic CAN everything is "arbitration phase" (one rate): (total, 0).
    """
    data_bits = 8 * length
    if not fd:
        stuffed = CAN_HEADER_EFF_BITS if extended else CAN_HEADER_SFF_BITS
        stuffed += data_bits + CAN_CRC_FIELD_BITS
        if worst_case:
            stuffed = stuffed_worst(stuffed)
        return stuffed + CAN_FOOTER_BITS + CAN_INTERMISSION_BITS, 0
    header = CANFD_HEADER_EFF_BITS if extended else CANFD_HEADER_SFF_BITS
    crc_field = CANFD_CRC17_FIELD_BITS if length <= 16 else CANFD_CRC21_FIELD_BITS
    arb_header = header - CANFD_DATA_PHASE_HEADER_BITS  # SOF .. BRS
    arb = arb_header + CANFD_NOMINAL_TAIL_BITS
    data = CANFD_DATA_PHASE_HEADER_BITS + data_bits + crc_field - 1  # CRC delimiter is nominal
    if worst_case:
        total_stuff = stuffed_worst(header + data_bits) - (header + data_bits)
        arb_stuff = (arb_header - 1) // 4
        arb += arb_stuff
        data += total_stuff - arb_stuff
    return arb, data


def frame_bits(msg_or_fields: FrameLike, *, worst_case: bool = False) -> int:
    """Bits the frame occupies on the wire, intermission included (the kernel's count)."""
    if msg_or_fields.is_error_frame:
        return ERROR_FRAME_BITS_WORST if worst_case else ERROR_FRAME_BITS
    arb, data = phase_bits(msg_or_fields.is_fd, msg_or_fields.is_extended_id,
                           _payload_len(msg_or_fields), worst_case)
    return arb + data


def duration_s(fd: bool, extended: bool, length: int, brs: bool, bitrate: float,
               data_bitrate: float | None = None, worst_case: bool = False) -> float:
    """Frame time from its wire-relevant fields (what the hub caches per frame kind)."""
    arb, data = phase_bits(fd, extended, length, worst_case)
    if fd and brs and data_bitrate:
        return arb / bitrate + data / data_bitrate
    return (arb + data) / bitrate


def frame_duration_s(msg: FrameLike, bitrate: float, data_bitrate: float | None = None,
                     worst_case: bool = False) -> float:
    """Seconds the frame occupies a bus at `bitrate` (and `data_bitrate` for FD with BRS).

    Without BRS (or without a data bitrate) an FD frame runs entirely at the nominal rate.
    """
    if bitrate <= 0:
        raise ValueError(f"bitrate: {bitrate} must be > 0")
    if data_bitrate is not None and data_bitrate <= 0:
        raise ValueError(f"data_bitrate: {data_bitrate} must be > 0")
    if msg.is_error_frame:
        return frame_bits(msg, worst_case=worst_case) / bitrate
    return duration_s(msg.is_fd, msg.is_extended_id, _payload_len(msg), msg.bitrate_switch,
                      bitrate, data_bitrate, worst_case)
