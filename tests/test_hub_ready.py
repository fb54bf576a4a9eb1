"""Ready times (wire.TX_TRAILER): an emulated drive tells the hub when the drive it models had
its answer ready, so the answer's place on the wire is the model's and not the plant process's
wake-up; the hub bounds what it believes (virtual_bus.hub_wire.ready_arrival).

Slow bit rates give every answer a frame time of milliseconds, far longer than any thread here
takes to answer, so the assertions are on the hub's own timestamps, exact to a double's epoch
resolution, never on how fast anything ran.
"""
from __future__ import annotations

import math
import socket
import time
from pathlib import Path
from typing import Iterator

import can
import pytest

from drivers.mit import MitSpecial, encode_command, model, special_frame
from drivers.mit.models import MitMotor
from virtual_bus import mit_rows, timing, wire
from virtual_bus.bus import HubBus
from virtual_bus.errors import VirtualBusError
from virtual_bus.hub import Hub, read_hub_stats
from virtual_bus.mit_device import MitDeviceGroup

from _hub_rig import hub_clients, open_bus, recv_n, std

BITRATE = 20_000  # an 8-byte frame takes 5.55 ms
EPOCH_RESOLUTION = 1e-6  # epoch seconds in a double: ~0.24 µs, and two of them added


@pytest.fixture
def buses() -> Iterator[list[HubBus]]:
    yield from hub_clients()


def past(t: float) -> None:
    """Return once the wall clock (the hub's stamps' clock) has passed `t`: an answer sent
    before its own ready time goes out at its arrival (no launch times), so a test of the ready
    time sends after it. A spin of at most the few tens of µs asked for, not a wait for an event."""
    while time.time() <= t:
        pass


def request_answer(sock: str, buses: list[HubBus], ready_after: float | None
                   ) -> tuple[can.Message, can.Message, dict, float, float]:
    """A requests, B answers (with a ready time `ready_after` the request's end, or none), and a
    monitor sees both; returns the monitor's request and answer, B's hub stats, and the wall
    time just before B's send and just after the monitor had the answer."""
    a, b, mon = (open_bus(buses, sock, name=n) for n in ("a", "b", "monitor"))
    a.send(std(0x100))
    request = recv_n(b, 1)[0]
    sent_at = time.time()
    if ready_after is None:
        b.send(std(0x101))
    else:
        if ready_after < 1.0:  # a ready time the answer is meant to be sent after
            past(request.timestamp + ready_after)
        b.send(std(0x101), ready_at=request.timestamp + ready_after)
    seen = recv_n(mon, 2)
    received_at = time.time()
    stats = {c["name"]: c for c in read_hub_stats(sock)["clients"]}
    return seen[0], seen[1], stats["b"], sent_at, received_at


def test_an_answer_starts_when_its_sender_had_it_ready(sock_dir: Path, buses: list[HubBus]) -> None:
    sock = str(sock_dir / "h.sock")
    with Hub(sock, bitrate=BITRATE):
        request, answer, b, _, _ = request_answer(sock, buses, 100e-6)
    frame_time = timing.frame_duration_s(answer, BITRATE)
    assert answer.timestamp - request.timestamp == pytest.approx(100e-6 + frame_time, abs=EPOCH_RESOLUTION)
    assert (b["ready_stamped"], b["ready_late"]) == (1, 0)


def test_without_a_ready_time_the_answer_waits_for_its_sender(sock_dir: Path, buses: list[HubBus]) -> None:
    sock = str(sock_dir / "h.sock")
    with Hub(sock, bitrate=BITRATE):
        request, answer, b, _, _ = request_answer(sock, buses, None)
    frame_time = timing.frame_duration_s(answer, BITRATE)
    # a thread's turnaround is at least a wake-up and two system calls: never zero
    assert answer.timestamp - request.timestamp > frame_time + 1e-6
    assert (b["ready_stamped"], b["ready_late"]) == (0, 0)


def test_a_ready_time_is_believed_only_a_frame_time_back(sock_dir: Path, buses: list[HubBus]) -> None:
    sock = str(sock_dir / "h.sock")
    with Hub(sock, bitrate=BITRATE):
        _, answer, b, sent_at, _ = request_answer(sock, buses, -1.0)  # before the request even began
    # started at the latest a frame time before the hub had it: delivered no earlier than then
    assert answer.timestamp >= sent_at - EPOCH_RESOLUTION
    assert (b["ready_stamped"], b["ready_late"]) == (1, 1)
    # within a frame time of the wire going idle: it started there, the wire never idled for it
    assert (b["ready_idle"], b["ready_idle_s"]) == (0, 0.0)


def test_a_late_answer_on_an_idle_wire_counts_the_wire_time_it_cost(sock_dir: Path, buses: list[HubBus]) -> None:
    """Ready at the request's end but sent three frame times later: the wire idled from the end
    of the request to the answer's start, a frame time before the hub had it."""
    sock = str(sock_dir / "h.sock")
    with Hub(sock, bitrate=BITRATE):
        a, b, mon = (open_bus(buses, sock, name=n) for n in ("a", "b", "monitor"))
        a.send(std(0x100))
        request = recv_n(b, 1)[0]
        frame_time = timing.frame_duration_s(request, BITRATE)
        past(request.timestamp + 3 * frame_time)
        b.send(std(0x101), ready_at=request.timestamp)
        answer = recv_n(mon, 2)[1]
        stats = {c["name"]: c for c in read_hub_stats(sock)["clients"]}["b"]
    assert (stats["ready_stamped"], stats["ready_late"], stats["ready_idle"]) == (1, 1, 1)
    idle = answer.timestamp - timing.frame_duration_s(answer, BITRATE) - request.timestamp
    assert idle > frame_time
    assert stats["ready_idle_s"] == pytest.approx(idle, abs=EPOCH_RESOLUTION)


def test_a_ready_time_ahead_of_the_frame_is_its_arrival(sock_dir: Path, buses: list[HubBus]) -> None:
    sock = str(sock_dir / "h.sock")
    with Hub(sock, bitrate=BITRATE):
        _, answer, b, _, received_at = request_answer(sock, buses, 3600.0)  # no launch times: not held back
    assert answer.timestamp <= received_at + EPOCH_RESOLUTION
    assert (b["ready_stamped"], b["ready_late"]) == (1, 0)


def test_a_non_finite_ready_time_is_a_malformed_frame(sock_dir: Path, buses: list[HubBus]) -> None:
    sock = str(sock_dir / "h.sock")
    with Hub(sock, bitrate=1_000_000) as hub:
        mon = open_bus(buses, sock, name="monitor")
        raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            raw.connect(sock)
            raw.send(wire.encode_control({"op": "hello", "role": "bus", "name": "raw"}))
            frame = wire.pack(std(0x123))
            for bad in (math.nan, math.inf, -math.inf):
                raw.send(frame + wire.TX_TRAILER.pack(bad))
            raw.send(frame + wire.TX_TRAILER.pack(time.time()))  # then a good one: the hub goes on
            got = recv_n(mon, 1)
        finally:
            raw.close()
        stats = hub.stats()
    assert got[0].arbitration_id == 0x123
    assert stats["malformed"] == 3 and stats["frames"] == 1


def test_virtual_timing_ignores_ready_times(sock_dir: Path, buses: list[HubBus]) -> None:
    sock = str(sock_dir / "h.sock")
    with Hub(sock, timing="virtual"):
        request, answer, b, _, _ = request_answer(sock, buses, 100e-6)
    frame_time = timing.frame_duration_s(answer, 1_000_000)
    # the bus clock advances only by occupancy: the answer follows the request's end at once
    assert answer.timestamp - request.timestamp == pytest.approx(frame_time, abs=1e-9)
    assert b["ready_stamped"] == 0


def test_control_messages_never_take_the_size_of_a_stamped_frame() -> None:
    sizes = {len(wire.encode_control({"op": "x" * k})) for k in range(120)}
    assert not sizes & wire.CLIENT_FRAME_SIZES
    assert {wire.TX_CAN_SIZE, wire.TX_CANFD_SIZE} <= wire.CLIENT_FRAME_SIZES


@pytest.mark.parametrize("native", [False, pytest.param(True, marks=pytest.mark.skipif(
    not mit_rows.built(), reason="virtual_bus._mit_native is not built"))])
def test_emulated_mit_motors_answer_their_turnaround_after_the_command(sock_dir: Path, buses: list[HubBus],
                                                                       native: bool) -> None:
    sock = str(sock_dir / "h.sock")
    motor = MitMotor("j1", 1, model("AK80-9").ranges)
    delay = 40e-6
    with Hub(sock, bitrate=BITRATE):
        host, dev = open_bus(buses, sock, name="host"), open_bus(buses, sock, name="plant")
        group = MitDeviceGroup(dev, [motor], native=native, answer_delay_s=delay)
        assert group.answer_delay_s == delay
        for data in (special_frame(MitSpecial.ENTER_MOTOR_MODE), encode_command(0.1, 0.0, 5.0, 0.5, 0.2, motor.ranges)):
            host.send(can.Message(arbitration_id=1, data=data, is_extended_id=False))
            command = recv_n(dev, 1)[0]
            past(command.timestamp + delay)
            group.handle(command, time.monotonic())
            reply = recv_n(host, 1)[0]
            assert reply.timestamp - command.timestamp == pytest.approx(
                delay + timing.frame_duration_s(reply, BITRATE), abs=EPOCH_RESOLUTION)
        assert group.counters.compiled == (1 if native else 0)


def test_on_a_bus_without_ready_times_the_motors_answer_plainly() -> None:
    bus = can.Bus(interface="virtual", channel=f"ready-{time.monotonic_ns()}")
    try:
        group = MitDeviceGroup(bus, [MitMotor("j1", 1, model("AK80-9").ranges)], answer_delay_s=40e-6)
        assert group.answer_delay_s is None
    finally:
        bus.shutdown()


def test_a_negative_turnaround_is_refused() -> None:
    bus = can.Bus(interface="virtual", channel=f"ready-{time.monotonic_ns()}")
    try:
        with pytest.raises(VirtualBusError, match="answer_delay_s must be finite and >= 0"):
            MitDeviceGroup(bus, [MitMotor("j1", 1, model("AK80-9").ranges)], answer_delay_s=-1e-6)
    finally:
        bus.shutdown()


def test_emulated_cia402_drives_answer_a_sync_their_turnaround_after_it(sock_dir: Path, buses: list[HubBus]) -> None:
    sock = str(sock_dir / "h.sock")
    from hil.buses import cia402_joints, group_joints
    from hil.config import load_config
    from tests.conftest import CONFIGS
    from virtual_bus.cia402_device import Cia402DeviceGroup

    joints = cia402_joints(group_joints(load_config(CONFIGS / "arm3dof.toml"))[0])
    delay = 60e-6
    with Hub(sock, bitrate=BITRATE):
        host, dev = open_bus(buses, sock, name="host"), open_bus(buses, sock, name="plant")
        group = Cia402DeviceGroup(dev, joints, answer_delay_s=delay)
        host.send(can.Message(arbitration_id=0x000, data=bytes((0x01, 0)), is_extended_id=False))  # NMT start all
        group.handle(recv_n(dev, 1)[0], time.monotonic())
        assert {m.arbitration_id for m in recv_n(host, len(joints))} == {0x700 + j.node_id for j in joints}  # operational
        host.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        sync = recv_n(dev, 1)[0]
        past(sync.timestamp + delay)
        group.on_sync(time.monotonic(), None, b"", sync.timestamp)
        tpdos = recv_n(host, len(joints))
        stats = {c["name"]: c for c in read_hub_stats(sock)["clients"]}["plant"]
    assert [m.arbitration_id for m in tpdos] == [0x180 + j.node_id for j in joints]
    # the first ready its turnaround after the SYNC, the others back to back behind it
    ends = [sync.timestamp + delay + (k + 1) * timing.frame_duration_s(tpdos[0], BITRATE) for k in range(len(joints))]
    assert [m.timestamp for m in tpdos] == pytest.approx(ends, abs=EPOCH_RESOLUTION)
    assert stats["ready_stamped"] == len(joints)  # the TPDOs; heartbeats carry none
