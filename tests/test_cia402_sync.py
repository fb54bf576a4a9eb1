"""The SYNC counter and the TPDO2s it spreads: the host's producer and start values, the emulated
drives' schedule from 0x1019 and 0x1801:6, and both together over a real python-can bus."""
from __future__ import annotations

import math
import time
from typing import Iterator

import can
import numpy as np
import pytest

from drivers.cia402 import Cia402Bus
from drivers.cia402 import codec
from drivers.cia402.codec import NmtCommand
from drivers.cia402.sync import SyncProducer, check_sync_counter, tpdo2_start_values
from drivers.errors import ConfigurationError
from virtual_bus.cia402_device import Cia402DeviceGroup

from _cia402_rig import DeviceRunner, Stepper, make_joints, plant_formula, virtual_pair


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    yield from virtual_pair()


def test_the_producer_counts_from_1_to_the_overflow_value_and_wraps() -> None:
    producer = SyncProducer(10)
    assert [producer.next_payload() for _ in range(12)] == [bytes([c]) for c in (*range(1, 11), 1, 2)]
    plain = SyncProducer(0)
    assert {plain.next_payload() for _ in range(3)} == {b""}


@pytest.mark.parametrize("overflow", [1, 2, 5, 15, 245, 250])
def test_a_counter_out_of_step_with_the_tpdo2_period_is_refused(overflow: int) -> None:
    with pytest.raises(ConfigurationError, match=rf"bus can3: sync_counter must be 0 .* multiple of 10 .*got {overflow}"):
        check_sync_counter("can3", overflow)
    with pytest.raises(ConfigurationError):
        SyncProducer(overflow)


@pytest.mark.parametrize("overflow", [0, 10, 20, 240])
def test_counters_in_step_with_the_tpdo2_period_are_taken(overflow: int) -> None:
    check_sync_counter("can0", overflow)
    assert SyncProducer(overflow).overflow == overflow


@pytest.mark.parametrize("n", range(1, 13))
def test_start_values_spread_the_drives_over_the_period(n: int) -> None:
    starts = tpdo2_start_values(n)
    assert len(starts) == n and all(1 <= s <= 10 for s in starts)
    assert max(starts.count(s) for s in starts) == math.ceil(n / 10)
    assert tpdo2_start_values(3) == (1, 4, 7)


def _operational_stepper(host: can.BusABC, device: can.BusABC, overflow: int, starts: tuple[int, ...]) -> Stepper:
    group = Cia402DeviceGroup(device, make_joints((1, 2, 3)))
    step = Stepper(host, device, group)
    for node, start in zip((1, 2, 3), starts):
        assert step.write(node, 0x1019, 0, bytes([overflow]))[0] == 0x60
        assert step.write(node, 0x1801, 6, bytes([start]))[0] == 0x60
    group.set_state(np.zeros(3), np.zeros(3))
    step.send(0x000, codec.encode_nmt(NmtCommand.START, 0))
    step.replies()
    return step


def _tpdo2_after_each_sync(step: Stepper, payloads: list[bytes]) -> list[list[int]]:
    out = []
    for payload in payloads:
        step.send(0x080, payload)
        out.append(sorted(r.arbitration_id - 0x280 for r in step.replies() if 0x281 <= r.arbitration_id <= 0x283))
    return out


def test_emulated_drives_start_their_tpdo2_at_the_sync_whose_counter_is_their_start_value(buses) -> None:
    step = _operational_stepper(*buses, overflow=10, starts=(1, 4, 7))
    producer = SyncProducer(10)
    payloads = [producer.next_payload() for _ in range(35)]
    sent = _tpdo2_after_each_sync(step, payloads)
    expected = {1: [1], 4: [2], 7: [3]}
    assert sent == [expected.get(p[0], []) for p in payloads]


def test_without_a_counter_the_start_values_are_ignored(buses) -> None:
    step = _operational_stepper(*buses, overflow=0, starts=(1, 4, 7))
    sent = _tpdo2_after_each_sync(step, [b""] * 30)
    assert [k for k, ids in enumerate(sent, 1) if ids] == [10, 20, 30]  # all three, every 10th SYNC
    assert all(ids in ([], [1, 2, 3]) for ids in sent)


def test_the_drive_refuses_an_overflow_value_of_1(buses) -> None:
    host, device = buses
    step = Stepper(host, device, Cia402DeviceGroup(device, make_joints((1,))))
    for bad in (1, 241):
        abort = step.write(1, 0x1019, 0, bytes([bad]))
        assert abort[0] == 0x80 and int.from_bytes(abort[4:], "little") == 0x06090030  # value range exceeded


def test_the_host_sets_the_counter_and_the_drives_take_turns(buses) -> None:
    host, device = buses
    joints = make_joints()
    group = Cia402DeviceGroup(device, joints)
    frames: list[tuple[int, bool, bytes]] = []
    bus = Cia402Bus(host, joints, name="test", sync_counter=10,
                    frame_sink=lambda m, tx: frames.append((m.arbitration_id, tx, bytes(m.data))))
    with DeviceRunner(group, device, plant_formula) as runner:
        bus.start(timeout=3.0)
        for _ in range(30):
            bus.begin_cycle()
            assert bus.collect(time.monotonic() + 1.0) == 0
            with runner.cond:
                target = runner.syncs
            runner.wait_for(lambda g: runner.syncs >= target)  # this SYNC's TPDO2 is out, if any
            bus.send_torques(np.zeros(3))
        bus.begin_cycle()  # takes the last answers before its SYNC
        bus.stop()
    downloads = {(can_id - 0x600, data[1] | data[2] << 8, data[3]): data[4] for can_id, tx, data in frames
                 if tx and 0x601 <= can_id <= 0x603 and data[0] & 0xE0 == 0x20}
    assert [downloads[(n, 0x1019, 0)] for n in (1, 2, 3)] == [10, 10, 10]
    assert [downloads[(n, 0x1801, 6)] for n in (1, 2, 3)] == [1, 4, 7]
    syncs = [data for can_id, tx, data in frames if tx and can_id == 0x080]
    assert all(len(d) == 1 for d in syncs)
    assert [d[0] for d in syncs] == [(k % 10) + 1 for k in range(len(syncs))]
    counter, by_node = None, {1: [], 2: [], 3: []}
    for can_id, tx, data in frames:
        if tx and can_id == 0x080:
            counter = data[0]
        elif not tx and 0x281 <= can_id <= 0x283:
            by_node[can_id - 0x280].append(counter)
    assert {n: set(c) for n, c in by_node.items()} == {1: {1}, 2: {4}, 3: {7}}  # one drive per SYNC
    assert all(len(c) >= 2 for c in by_node.values())


def test_a_drive_without_the_counter_object_is_named(buses, tmp_path) -> None:
    from drivers.cia402 import DEFAULT_EDS_PATH

    host, device = buses
    blocks = DEFAULT_EDS_PATH.read_text().split("\n[")
    eds = tmp_path / "no1019.eds"
    eds.write_text("\n[".join(b for b in blocks if not b.startswith("1019]")))
    joints = make_joints((2,))
    group = Cia402DeviceGroup(device, joints, eds_path=str(eds))
    bus = Cia402Bus(host, joints, eds_path=str(eds), sync_counter=10)
    with DeviceRunner(group, device, plant_formula):
        with pytest.raises(ConfigurationError, match=r"node 2 \(j0\): its EDS has no 0x1019 .*sync_counter = 0"):
            bus.start(timeout=3.0)
