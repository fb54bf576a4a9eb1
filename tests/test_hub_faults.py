"""The hub's fault injection: parsing, seeded drops and bursts, bus errors, corruption, bus-off,
babbling, delay spikes. Assertions are on the hub's own timestamps and counters."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Iterator

import can
import pytest

from virtual_bus import faults as F
from virtual_bus.bus import HubBus
from virtual_bus.errors import FaultSpecError
from virtual_bus.faults import FaultConfig
from virtual_bus.hub import Hub, read_hub_stats

from _hub_rig import drain, hub_clients, open_bus, recv_n, std


@pytest.fixture
def sock(tmp_path: Path) -> str:
    return str(tmp_path / "h.sock")


@pytest.fixture
def buses() -> Iterator[list[HubBus]]:
    yield from hub_clients()


def test_fault_spec_parsing() -> None:
    cfg = FaultConfig.parse(["drop:0.01", "burst:0.001,20;delay:0.01,0.002", "corrupt:0.001",
                             "errors:0.001 babble:0x001,5000", "busoff:3.0", "seed:7"])
    assert cfg == FaultConfig(seed=7, drop_rate=0.01, burst_start=0.001, burst_length=20,
                              delay_rate=0.01, delay_s=0.002, corrupt_rate=0.001,
                              error_frame_rate=0.001, babble_id=1, babble_rate_hz=5000,
                              bus_off_at_s=3.0)
    assert cfg.active and not FaultConfig(seed=3).active


@pytest.mark.parametrize(("spec", "named"), [
    ("drop:1.5", "drop_rate"), ("drop", "drop:rate"), ("drop:x", "rate 'x'"),
    ("burst:0.1", "length"), ("burst:0.1,0", "length"), ("delay:0.1,-1", "delay_s"),
    ("babble:0x40000000,10", "babble_id"), ("babble:1,0", "babble_rate_hz"),
    ("busoff:-1", "bus_off_at_s"), ("flood:1", "unknown kind"),
])
def test_fault_spec_errors_name_the_field(spec: str, named: str) -> None:
    with pytest.raises(FaultSpecError, match=named):
        FaultConfig.parse(spec)


def _send_and_count(sock: str, buses: list[HubBus], n: int, chunk: int = 50) -> list[can.Message]:
    tx = open_bus(buses, sock, receive_own_messages=True)
    rx = open_bus(buses, sock)
    got: list[can.Message] = []
    for start in range(0, n, chunk):
        for i in range(start, min(n, start + chunk)):
            tx.send(std(0x100, 8))
        recv_n(tx, min(chunk, n - start))  # own echoes arrive for dropped frames too
        read_hub_stats(sock)  # barrier: the hub finished handing out this chunk
        got += drain(rx)
    return got


def test_seeded_drop_rate_within_binomial_bounds(sock: str, buses: list[HubBus]) -> None:
    n, p = 2000, 0.1
    with Hub(sock, timing="virtual", faults=FaultConfig(seed=11, drop_rate=p)) as hub:
        got = _send_and_count(sock, buses, n)
        stats = hub.stats()
    dropped = n - len(got)
    sd = math.sqrt(n * p * (1 - p))
    assert abs(dropped - n * p) < 5 * sd
    assert stats["drops"]["fault"] == dropped == stats["faults"]["dropped"]
    assert stats["frames"] == n  # dropped frames still occupied the wire


def test_seeded_faults_are_reproducible(tmp_path: Path, buses: list[HubBus]) -> None:
    results = []
    for run in range(2):
        path = str(tmp_path / f"r{run}.sock")
        cfg = FaultConfig.parse("drop:0.2 seed:5")
        with Hub(path, timing="virtual", faults=cfg):
            results.append([m.timestamp for m in _send_and_count(path, buses, 200)])
    assert results[0] == results[1] and 100 < len(results[0]) < 200


def test_burst_loss_drops_consecutive_frames(sock: str, buses: list[HubBus]) -> None:
    with Hub(sock, timing="virtual", faults=FaultConfig(seed=1, burst_start=0.01,
                                                         burst_length=20)) as hub:
        got = _send_and_count(sock, buses, 1000)
        stats = hub.stats()
    lost = stats["faults"]["burst_dropped"]
    assert lost == 1000 - len(got) and lost >= 20
    gaps = [round((b.timestamp - a.timestamp) / 111e-6) - 1 for a, b in zip(got, got[1:])]
    assert max(gaps) >= 20


def test_bus_errors_make_error_frames_and_retransmit(sock: str, buses: list[HubBus]) -> None:
    with Hub(sock, timing="virtual", faults=FaultConfig(seed=2, error_frame_rate=0.05)) as hub:
        tx = open_bus(buses, sock, receive_own_messages=True)
        rx = open_bus(buses, sock)
        for i in range(200):
            tx.send(std(0x100, 8, ))
            recv_n(tx, 1)
        read_hub_stats(sock)
        got = drain(rx)
        stats = hub.stats()
    errors = [m for m in got if m.is_error_frame]
    data = [m for m in got if not m.is_error_frame]
    assert len(data) == 200  # every frame arrives in the end: the controller retransmits
    assert len(errors) == stats["faults"]["bus_errors"] == stats["retransmissions"] > 0
    assert all(m.arbitration_id & (F.CAN_ERR_PROT | F.CAN_ERR_BUSERROR) for m in errors)
    assert errors[0].data[2] == F.CAN_ERR_PROT_STUFF


def test_corrupt_flips_one_payload_bit_for_receivers(sock: str, buses: list[HubBus]) -> None:
    with Hub(sock, timing="virtual", faults=FaultConfig(seed=3, corrupt_rate=0.2)) as hub:
        tx = open_bus(buses, sock, receive_own_messages=True)
        rx = open_bus(buses, sock)
        bad = 0
        for i in range(100):
            tx.send(std(0x100, 8))
            assert recv_n(tx, 1)[0].data == bytes(8)  # the sender's echo is intact
            m = recv_n(rx, 1)[0]
            flipped = sum(bin(b).count("1") for b in m.data)
            assert flipped in (0, 1)
            bad += flipped
        assert bad == hub.stats()["faults"]["corrupted"] > 0


def test_bus_off_sends_busoff_error_frame_then_silence(sock: str, buses: list[HubBus]) -> None:
    with Hub(sock, timing="virtual", faults=FaultConfig(bus_off_at_s=0.001)):
        tx, rx = open_bus(buses, sock), open_bus(buses, sock)
        for _ in range(20):
            tx.send(std(0x100))
        got = recv_n(rx, 11)
        assert [m.is_error_frame for m in got] == [False] * 10 + [True]
        assert got[-1].arbitration_id & F.CAN_ERR_BUSOFF
        assert rx.state == can.BusState.ERROR
        tx.send(std(0x101))
        stats = read_hub_stats(sock)
        assert drain(rx) == []
    assert stats["bus_off"] and stats["drops"]["busoff"] == 11


def test_bus_off_in_realtime_fires_on_its_own(sock: str, buses: list[HubBus]) -> None:
    with Hub(sock, faults=FaultConfig(bus_off_at_s=0.05)):
        rx = open_bus(buses, sock)
        msg = rx.recv(5.0)
        assert msg is not None and msg.is_error_frame and msg.arbitration_id == F.CAN_ERR_BUSOFF


def test_babbling_node_delays_lower_priority_traffic(sock: str, buses: list[HubBus]) -> None:
    cfg = FaultConfig(babble_id=0x001, babble_rate_hz=5000)
    with Hub(sock, faults=cfg) as hub:
        tx, rx = open_bus(buses, sock), open_bus(buses, sock, can_filters=None)
        for _ in range(20):
            tx.send(std(0x100))
        got: list[can.Message] = []
        while sum(m.arbitration_id == 0x100 for m in got) < 20:
            got += recv_n(rx, 1)
        stats = hub.stats()
    ours = [m for m in got if m.arbitration_id == 0x100]
    first, last = ours[0].timestamp, ours[-1].timestamp
    babble_between = [m for m in got if m.arbitration_id == 0x001 and first < m.timestamp < last]
    # the babbler (55 % load, top priority) wins every slot it is due for: our 20 frames,
    # queued together, now need about twice their own wire time
    assert len(babble_between) >= 10
    assert last - first >= (19 + len(babble_between)) * 111e-6 - 1e-6
    assert stats["faults"]["babble_frames"] >= len(babble_between)


def test_delay_spike_holds_the_wire(sock: str, buses: list[HubBus]) -> None:
    with Hub(sock, timing="virtual", faults=FaultConfig(seed=4, delay_rate=0.1,
                                                         delay_s=0.002)) as hub:
        got = _send_and_count(sock, buses, 200)
        spikes = hub.stats()["faults"]["delay_spikes"]
    assert len(got) == 200 and spikes > 0
    assert got[-1].timestamp == pytest.approx(200 * 111e-6 + spikes * 0.002)
