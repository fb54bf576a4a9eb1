"""Frame bit lengths against the kernel's published table and FIELD_NOTES §5."""
from __future__ import annotations

import can
import pytest

from virtual_bus import timing, wire


def _msg(n: int, *, ext: bool = False, fd: bool = False, brs: bool = False,
         rtr: bool = False) -> can.Message:
    if rtr:
        return can.Message(arbitration_id=1, is_extended_id=ext, is_remote_frame=True, dlc=n)
    return can.Message(arbitration_id=1, is_extended_id=ext, is_fd=fd, bitrate_switch=brs,
                       data=bytes(n))


@pytest.mark.parametrize(
    ("n", "ext", "fd", "nominal", "worst"),
    [
        (8, False, False, 111, 135),  # kernel table, classic SFF
        (8, True, False, 131, 160),  # kernel table, classic EFF
        (64, False, True, 579, 712),  # kernel table, CAN FD SFF 64 B
        (0, False, False, 47, 55),  # SYNC (FIELD_NOTES §5)
        (6, False, False, 95, 115),  # MIT reply
        (4, False, False, 79, 95),  # 4-byte PDO
    ],
)
def test_frame_bits_published_table(n: int, ext: bool, fd: bool, nominal: int, worst: int) -> None:
    msg = _msg(n, ext=ext, fd=fd)
    assert timing.frame_bits(msg) == nominal
    assert timing.frame_bits(msg, worst_case=True) == worst


def test_frame_bits_accepts_decoded_wire_frames() -> None:
    frame = wire.decode(wire.pack(_msg(8)))
    assert timing.frame_bits(frame) == 111


def test_remote_frame_has_no_data_field() -> None:
    assert timing.frame_bits(_msg(8, rtr=True)) == 47


def test_classic_duration_at_1mbit() -> None:
    assert timing.frame_duration_s(_msg(8), 1_000_000) == pytest.approx(111e-6)
    assert timing.frame_duration_s(_msg(8), 500_000, worst_case=True) == pytest.approx(270e-6)


@pytest.mark.parametrize(
    ("n", "nominal_us", "worst_us"),
    [(8, 49.2, 56.6), (16, 62.0, 72.6), (64, 139.8, 169.6)],  # FIELD_NOTES: ≈49/57, 62/73, 140/170
)
def test_fd_brs_duration_two_phases(n: int, nominal_us: float, worst_us: float) -> None:
    msg = _msg(n, fd=True, brs=True)
    assert timing.frame_duration_s(msg, 1e6, 5e6) * 1e6 == pytest.approx(nominal_us, abs=0.05)
    assert timing.frame_duration_s(msg, 1e6, 5e6, True) * 1e6 == pytest.approx(worst_us, abs=0.05)


def test_fd_phase_split_keeps_kernel_totals() -> None:
    for n in wire.CANFD_LENGTHS:
        for ext in (False, True):
            for worst in (False, True):
                arb, data = timing.phase_bits(True, ext, n, worst)
                header = timing.CANFD_HEADER_EFF_BITS if ext else timing.CANFD_HEADER_SFF_BITS
                crc = timing.CANFD_CRC17_FIELD_BITS if n <= 16 else timing.CANFD_CRC21_FIELD_BITS
                stuffed = header + 8 * n
                if worst:
                    stuffed = timing.stuffed_worst(stuffed)
                assert arb + data == stuffed + crc + 9 + 3
                assert arb >= header - 5 + 13  # SOF..BRS + CRC delimiter..IFS at nominal rate


def test_fd_without_brs_runs_at_nominal_rate() -> None:
    msg = _msg(64, fd=True)
    assert timing.frame_duration_s(msg, 1e6, 5e6) == pytest.approx(579e-6)


def test_bad_bitrate_is_named() -> None:
    with pytest.raises(ValueError, match="bitrate"):
        timing.frame_duration_s(_msg(8), 0)
