"""The hub as a wire model: arbitration, bit time, load accounting, robustness (its fault
injection: test_hub_faults.py).

The hub runs as a thread here (and as a process in test_hubbus.py). Assertions are on the
hub's own timestamps and counters, never on wall-clock performance.
"""
from __future__ import annotations

import socket
import time
from pathlib import Path
from typing import Iterator

import can
import pytest

from virtual_bus import timing, wire
from virtual_bus.bus import HubBus
from virtual_bus.errors import HubError
from virtual_bus.hub import Hub, arbitration_key, read_hub_stats

from _hub_rig import drain, hub_clients, open_bus, recv_n, std


@pytest.fixture
def sock(tmp_path: Path) -> str:
    return str(tmp_path / "h.sock")


@pytest.fixture
def buses() -> Iterator[list[HubBus]]:
    yield from hub_clients()



# --- arbitration and bit time ----------------------------------------------------------------
def test_arbitration_key_order() -> None:
    std_data = arbitration_key(0x100, False, False)
    std_rtr = arbitration_key(0x100, False, True)
    ext = arbitration_key(0x100 << 18, True, False)
    ext_rtr = arbitration_key(0x100 << 18, True, True)
    assert std_data < std_rtr < ext < ext_rtr < arbitration_key(0x101, False, False)
    assert arbitration_key(0x0FF << 18 | 0x3FFFF, True, True) < std_data


def test_arbitration_lowest_id_first_and_per_client_fifo(sock: str, buses: list[HubBus]) -> None:
    # 5 kbit/s: the blocker occupies the wire ~22 ms while everybody queues behind it
    with Hub(sock, bitrate=5_000) as hub:
        a, b, c = (open_bus(buses, sock) for _ in range(3))
        mon = open_bus(buses, sock)
        a.send(std(0x7FF))
        a.send(std(0x200))
        a.send(std(0x080))  # behind a's own 0x200: a controller sends its queue in order
        b.send(std(0x100))
        b.send(std(0x300, 2))
        c.send(std(0x150, 0))
        got = recv_n(mon, 6)
        assert [m.arbitration_id for m in got] == [0x7FF, 0x100, 0x150, 0x200, 0x080, 0x300]
        # back to back: each delivery is one frame time after the previous one (to the
        # resolution of an epoch timestamp in a double, ~0.25 µs)
        for prev, cur in zip(got, got[1:]):
            assert cur.timestamp - prev.timestamp == pytest.approx(
                timing.frame_duration_s(cur, 5_000), abs=1e-6)
        stats = hub.stats()
    assert stats["frames"] == 6
    assert stats["bits"] == sum(timing.frame_bits(m) for m in got)


def test_standard_beats_extended_at_equal_base_id(sock: str, buses: list[HubBus]) -> None:
    with Hub(sock, bitrate=5_000):
        a, b, c, d = (open_bus(buses, sock) for _ in range(4))
        mon = open_bus(buses, sock)
        a.send(std(0x7FF))
        b.send(can.Message(arbitration_id=0x100 << 18, is_extended_id=True, data=bytes(1)))
        c.send(can.Message(arbitration_id=0x100, is_extended_id=False, is_remote_frame=True, dlc=1))
        d.send(std(0x100, 1))
        got = recv_n(mon, 4)
    assert [(m.arbitration_id, m.is_extended_id, m.is_remote_frame) for m in got] == [
        (0x7FF, False, False), (0x100, False, False), (0x100, False, True),
        (0x100 << 18, True, False)]


def test_realtime_hub_learns_its_spin_from_its_own_sleeps(sock: str, buses: list[HubBus]) -> None:
    """The spin before each end of frame starts at spin_s and moves with what the hub's own
    sleeps overshoot (virtual_bus.spin), never above spin_s; virtual timing does not spin."""
    ceiling = 200e-6  # above any wake-up this machine makes: the learnt spin comes down from it
    with Hub(sock, bitrate=125_000, spin_s=ceiling) as hub:
        assert hub.stats()["spin_us"] == pytest.approx(ceiling * 1e6)
        tx, rx = open_bus(buses, sock), open_bus(buses, sock)
        for _ in range(400):  # 400 sleeps towards an end of frame, one frame at a time
            tx.send(std(0x123, 8))
            recv_n(rx, 1)
        learnt = hub.stats()["spin_us"]
    assert 0 < learnt < ceiling * 1e6
    with Hub(str(Path(sock).with_suffix(".v")), timing="virtual") as virtual:
        assert virtual.stats()["spin_us"] is None


def test_virtual_timing_load_accounting_is_exact(sock: str, buses: list[HubBus]) -> None:
    frames = [std(0x080, 0), std(0x201, 4), std(0x181, 8),
              can.Message(arbitration_id=0x1234567, is_extended_id=True, data=bytes(8))] * 25
    with Hub(sock, timing="virtual", bitrate=500_000) as hub:
        tx, rx = open_bus(buses, sock), open_bus(buses, sock)
        for m in frames:
            tx.send(m)
        got = recv_n(rx, len(frames))
    stats = hub.stats()  # after stop: exact (a receiver can hold a frame before the hub counts it)
    expected_t = 0.0
    for sent, m in zip(frames, got):
        assert m.arbitration_id == sent.arbitration_id
        expected_t += timing.frame_duration_s(sent, 500_000)
        assert m.timestamp == pytest.approx(expected_t, abs=1e-12)
    bits = sum(timing.frame_bits(m) for m in frames)
    assert bits == 25 * (47 + 79 + 111 + 131)
    assert stats["bits"] == bits and stats["frames"] == len(frames)
    assert stats["busy_s"] == pytest.approx(bits / 500_000, abs=1e-12)
    assert stats["clock_s"] == pytest.approx(bits / 500_000, abs=1e-12)
    assert stats["load"] == pytest.approx(1.0)
    per = {c["id"]: c for c in stats["clients"]}
    assert per[tx.client_id]["tx"] == len(frames) and per[rx.client_id]["rx"] == len(frames)


def test_worst_case_stuffing_option(sock: str, buses: list[HubBus]) -> None:
    with Hub(sock, timing="virtual", stuffing="worst"):
        tx, rx = open_bus(buses, sock), open_bus(buses, sock)
        tx.send(std(0x10))
        assert recv_n(rx, 1)[0].timestamp == pytest.approx(135e-6)


def test_fd_frames_use_two_bit_rates(sock: str, buses: list[HubBus]) -> None:
    with Hub(sock, timing="virtual", data_bitrate=5_000_000):
        tx, rx = open_bus(buses, sock, fd=True), open_bus(buses, sock, fd=True)
        classic = open_bus(buses, sock)  # no FD: like a socket without CAN_RAW_FD_FRAMES
        msg = can.Message(arbitration_id=0x10, is_extended_id=False, is_fd=True,
                          bitrate_switch=True, data=bytes(range(64)))
        tx.send(msg)
        tx.send(std(0x11))
        got = recv_n(rx, 2)
        assert got[0].is_fd and got[0].bitrate_switch and got[0].data == msg.data
        assert got[0].timestamp == pytest.approx(139.8e-6)
        assert got[1].timestamp - got[0].timestamp == pytest.approx(111e-6)
        assert [m.arbitration_id for m in recv_n(classic, 1)] == [0x11]


# --- robustness ------------------------------------------------------------------------------
def test_disconnecting_client_is_removed_cleanly(sock: str, buses: list[HubBus]) -> None:
    with Hub(sock, timing="virtual"):
        a, b = open_bus(buses, sock, name="stays"), open_bus(buses, sock)
        leaver = HubBus(sock, name="leaves")
        leaver.send(std(0x42))
        assert recv_n(a, 1)[0].arbitration_id == 0x42
        leaver.shutdown()
        a.send(std(0x43))
        assert recv_n(b, 2)[-1].arbitration_id == 0x43
        stats = read_hub_stats(sock)
    gone = [c for c in stats["clients"] if c["name"] == "leaves"]
    assert gone and not gone[0]["connected"] and gone[0]["tx"] == 1


def test_raw_client_vanishing_with_queued_frames(sock: str, buses: list[HubBus]) -> None:
    with Hub(sock, bitrate=5_000) as hub:
        mon = open_bus(buses, sock)
        raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        raw.connect(sock)
        for arb in (0x7F0, 0x7F1, 0x7F2):
            raw.send(wire.pack(std(arb)))
        assert recv_n(mon, 1)[0].arbitration_id == 0x7F0
        raw.close()  # mid-run, with frames still queued: they go out, as from a kernel queue
        open_bus(buses, sock).send(std(0x001))
        later = recv_n(mon, 3)
        stats = hub.stats()
    assert sorted(m.arbitration_id for m in later) == [0x001, 0x7F1, 0x7F2]
    assert stats["frames"] == 4 and stats["drops"]["tx_discarded"] == 0
    assert [c["connected"] for c in stats["clients"]][1] is False


def test_full_receiver_drops_without_stalling_the_wire(sock: str, buses: list[HubBus]) -> None:
    with Hub(sock, timing="virtual", rx_buffer_bytes=32_768):
        tx = open_bus(buses, sock, receive_own_messages=True)
        reader = open_bus(buses, sock)
        lazy = open_bus(buses, sock, name="lazy")  # never reads
        n = 0
        for _chunk in range(20):
            for _ in range(10):
                tx.send(std(0x100 + n % 16))
                n += 1
            recv_n(tx, 10)  # echoes: the wire went on
            assert len(recv_n(reader, 10)) == 10
        stats = read_hub_stats(sock)
        lazy_stats = next(c for c in stats["clients"] if c["name"] == "lazy")
        assert lazy_stats["rx_drops"] > 0 and lazy_stats["rx"] + lazy_stats["rx_drops"] == n
        assert stats["drops"]["rx_overflow"] == lazy_stats["rx_drops"]
        assert stats["frames"] == n
        assert len(drain(lazy)) == lazy_stats["rx"]
        # the lazy node learns how much it lost from the sequence numbers of what follows
        tx.send(std(0x7FF))
        assert recv_n(lazy, 1)[0].arbitration_id == 0x7FF
        assert lazy.hub_drops == lazy_stats["rx_drops"]


def test_malformed_datagrams_are_counted_not_fatal(sock: str, buses: list[HubBus]) -> None:
    with Hub(sock, timing="virtual") as hub:
        mon = open_bus(buses, sock)
        raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        raw.connect(sock)
        raw.send(bytes.fromhex("23010000" "09000000") + bytes(8))  # len 9 on classic
        raw.send(wire.pack(std(0x5)))
        assert recv_n(mon, 1)[0].arbitration_id == 0x5
        raw.close()
        assert hub.stats()["malformed"] == 1


def test_second_hub_on_same_path_is_refused(sock: str) -> None:
    with Hub(sock, timing="virtual"):
        with pytest.raises(HubError, match="already listening"):
            Hub(sock).open()


def test_bad_hub_parameters_are_named(sock: str) -> None:
    with pytest.raises(HubError, match="timing"):
        Hub(sock, timing="lockstep")
    with pytest.raises(HubError, match="bitrate"):
        Hub(sock, bitrate=0)


# --- faults ----------------------------------------------------------------------------------
def test_frame_kinds_are_judged_alike_from_the_cache(sock: str, buses: list[HubBus]) -> None:
    """The hub decodes each kind of header once: a repeated malformed header, an FD frame on a
    classic hub and a refused error frame still count every time; frames of one kind with
    different payloads keep their payloads; a full cache starts over without a miscount."""
    import virtual_bus.hub as hub_mod

    with Hub(sock, timing="virtual") as hub:
        mon = open_bus(buses, sock)
        raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        raw.connect(sock)
        bad = bytes.fromhex("23010000" "09000000") + bytes(8)  # len 9 on classic
        fd = wire.pack(can.Message(arbitration_id=0x5, is_extended_id=False, is_fd=True, data=b"x"))
        err = wire.pack_raw(wire.CAN_ERR_FLAG | 0x40, bytes(8))
        for _ in range(3):
            for frame in (bad, fd, err):
                raw.send(frame)
            raw.send(wire.pack(std(0x5)))
        got = recv_n(mon, 3)
        assert [bytes(m.data) for m in got] == [bytes(8)] * 3
        n_kinds = hub_mod._KIND_CACHE_MAX + 10  # more kinds than the cache holds
        for k in range(n_kinds):
            raw.send(wire.pack(can.Message(arbitration_id=k & 0x7FF, is_extended_id=k > 0x7FF,
                                           data=bytes([k & 0xFF, k >> 8]))))
            if k % 32 == 31:
                got += recv_n(mon, 32)  # the client's TX FIFO is 64 deep: let it drain
        raw.send(bad)
        raw.send(wire.pack(std(0x6, 1)))
        got += recv_n(mon, n_kinds - len(got) + 3 + 1)
        raw.close()
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got[3:-1]] == [
            (k & 0x7FF, k > 0x7FF, bytes([k & 0xFF, k >> 8])) for k in range(n_kinds)]
        assert got[-1].arbitration_id == 0x6 and bytes(got[-1].data) == b"\0"
        assert hub.stats()["malformed"] == 10
        assert len(hub._kinds) <= hub_mod._KIND_CACHE_MAX


def test_receiver_gone_while_the_hub_spins_to_the_end_of_frame(sock: str, buses: list[HubBus]) -> None:
    """A frame completed in the hub's final spin (no socket looked at meanwhile) to a receiver
    that closed during it: the receiver is dropped and the hub carries on."""
    # a ~100 ms frame, spun through entirely: long enough that this thread sees it in flight
    # even when the machine is busy (at 5 kbit/s, 22 ms, it once went by unseen)
    with Hub(sock, bitrate=1_000, spin_s=0.5) as hub:
        tx, mon = open_bus(buses, sock), open_bus(buses, sock)
        gone = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        gone.connect(sock)
        gone.send(wire.encode_control({"op": "hello", "role": "bus", "name": "gone"}))
        assert wire.decode_control(gone.recv(4096))["op"] == "welcome"
        tx.send(std(0x10))
        deadline = time.monotonic() + 5.0
        while hub._inflight is None and time.monotonic() < deadline:
            pass  # the hub thread has read the frame and started it: it spins now
        assert hub._inflight is not None
        gone.close()
        tx.send(std(0x11))
        assert [m.arbitration_id for m in recv_n(mon, 2)] == [0x10, 0x11]
        names = {c["name"]: c for c in hub.stats()["clients"]}
        assert not names["gone"]["connected"]
