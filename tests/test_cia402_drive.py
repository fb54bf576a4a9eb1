"""The host's Cia402Bus against the emulated CiA 402 drives over real python-can virtual buses:
start-up, cycling, faults, SDO and mapping errors, heartbeats (the drives alone: test_cia402_device)."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Iterator

import can
import numpy as np
import pytest

from drivers.base import DriveLifecycle
from drivers.cia402 import DEFAULT_EDS_PATH, Cia402Bus
from drivers.cia402.codec import NmtState
from drivers.errors import ConfigurationError, DriveError, DriveTimeoutError
from virtual_bus.cia402_device import Cia402DeviceGroup

from _cia402_rig import S, SCALINGS, DeviceRunner, make_joints, plant_formula, virtual_pair


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    yield from virtual_pair()


def test_host_starts_enables_and_cycles_three_drives(buses) -> None:
    host, device = buses
    joints = make_joints()
    group = Cia402DeviceGroup(device, joints)
    frames: list[tuple[int, bool]] = []
    bus = Cia402Bus(host, joints, name="test", frame_sink=lambda m, tx: frames.append((m.arbitration_id, tx)))
    q, dq, tau = np.zeros(3), np.zeros(3), np.zeros(3)
    command = np.array([0.8, -1.5, 3.0])
    with DeviceRunner(group, device, plant_formula) as runner:
        bus.start(timeout=3.0)
        assert [s.lifecycle for s in bus.statuses()] == [DriveLifecycle.ACTIVE] * 3
        assert [s.state for s in bus.statuses()] == ["OPERATION ENABLED"] * 3
        for cycle in range(25):
            bus.begin_cycle()
            assert bus.collect(time.monotonic() + 1.0) == 0
            bus.feedback(q, dq, tau)
            with runner.cond:
                q_true, dq_true = runner.last_state
            for i, s in enumerate(SCALINGS):
                assert q[i] == s.counts_to_rad(s.rad_to_counts(q_true[i]))
                assert dq[i] == s.counts_to_rad(s.rad_to_counts(dq_true[i]))
            bus.send_torques(command)
        expected = np.array([s.permille_to_torque(s.torque_to_permille(t)) for s, t in zip(SCALINGS, command)])
        runner.wait_for(lambda g: np.array_equal(g.torques(), expected))
        for _ in range(10):  # a TPDO2 (every 10th SYNC) with the applied torque
            bus.begin_cycle()
            bus.collect(time.monotonic() + 1.0)
            bus.send_torques(command)
        bus.feedback(q, dq, tau)
        assert np.array_equal(tau, expected)
        assert bus.counters.missing == 0 and bus.counters.malformed == 0 and bus.counters.unknown == 0
        bus.stop()
        sent = bus.counters.frames_tx
        bus.stop()
        assert bus.counters.frames_tx == sent  # idempotent
        runner.wait_for(
            lambda g: all(g.state_of(i) == S.SWITCH_ON_DISABLED and g.nmt_state_of(i) == NmtState.PRE_OPERATIONAL
                          for i in range(3))
        )
        assert group.torques().tolist() == [0.0, 0.0, 0.0]
    assert [s.lifecycle for s in bus.statuses()] == [DriveLifecycle.FINALIZED] * 3
    assert (0x080, True) in frames and (0x201, True) in frames and (0x181, False) in frames
    assert (0x581, False) in frames  # SDO responses recorded too


def test_configure_leaves_the_drives_disabled_until_start(buses) -> None:
    """configure() does the SDO set-up only: the drives stay pre-operational and switched off
    (a host with several buses configures all of them before it enables any)."""
    host, device = buses
    joints = make_joints()
    group = Cia402DeviceGroup(device, joints)
    bus = Cia402Bus(host, joints, name="test")
    with DeviceRunner(group, device, plant_formula) as runner:
        bus.configure(timeout=3.0)
        assert [s.lifecycle for s in bus.statuses()] == [DriveLifecycle.INACTIVE] * 3
        with runner.cond:
            assert all(group.nmt_state_of(i) == NmtState.PRE_OPERATIONAL for i in range(3))
            assert all(group.state_of(i) != S.OPERATION_ENABLED for i in range(3))
        with pytest.raises(DriveError, match="configure"):
            bus.configure()
        bus.start(timeout=3.0)
        assert [s.state for s in bus.statuses()] == ["OPERATION ENABLED"] * 3
        with pytest.raises(DriveError, match="twice"):
            bus.start()
        bus.stop()


def test_host_reports_drive_fault_from_emcy_and_statusword(buses) -> None:
    host, device = buses
    joints = make_joints((1, 2))
    group = Cia402DeviceGroup(device, joints)
    bus = Cia402Bus(host, joints)
    with DeviceRunner(group, device, plant_formula) as runner:
        bus.start(timeout=3.0)
        with runner.cond:
            group.inject_fault("j1", 0x4210)
        for _ in range(12):
            bus.begin_cycle()
            bus.collect(time.monotonic() + 1.0)
            bus.send_torques([0.1, 0.1])
        status = bus.statuses()[1]
        assert status.fault and status.lifecycle == DriveLifecycle.FAULT and status.state == "FAULT"
        assert status.last_error_code == 0x4210 and "temperature" in status.fault_text
        assert bus.statuses()[0].lifecycle == DriveLifecycle.ACTIVE
        assert bus.counters.emcy == 1
        bus.stop()


def _eds_variant(tmp_path: Path, edit: Callable[[str], str]) -> str:
    path = tmp_path / "variant.eds"
    path.write_text(edit(DEFAULT_EDS_PATH.read_text()))
    return str(path)


def _drop_section(text: str, section: str) -> str:
    blocks = text.split("\n[")
    return "\n[".join(b for b in blocks if not b.startswith(section + "]"))


def test_sdo_abort_names_node_object_and_code(buses, tmp_path) -> None:
    host, device = buses
    joints = make_joints((1, 2), max_torque_permille=2000)
    device_eds = _eds_variant(tmp_path, lambda t: _drop_section(t, "6072"))  # drive without 0x6072
    group = Cia402DeviceGroup(device, joints, eds_path=device_eds)
    bus = Cia402Bus(host, joints)
    with DeviceRunner(group, device, plant_formula):
        with pytest.raises(ConfigurationError) as info:
            bus.start(timeout=3.0)
    text = str(info.value)
    assert "node 1 (j0)" in text and "0x6072:00" in text and "0x06020000" in text and "does not exist" in text


def test_mapping_that_does_not_read_back_is_a_configuration_error(buses, tmp_path) -> None:
    host, device = buses
    joints = make_joints((3,))

    def read_only_tpdo2_type(text: str) -> str:  # canopen skips non-writable entries silently
        head, _, tail = text.partition("[1801sub2]")
        block, sep, rest = tail.partition("\n[")
        return head + "[1801sub2]" + block.replace("AccessType=rw", "AccessType=ro").replace(
            "DefaultValue=10", "DefaultValue=255") + sep + rest

    eds = _eds_variant(tmp_path, read_only_tpdo2_type)
    group = Cia402DeviceGroup(device, joints, eds_path=eds)
    bus = Cia402Bus(host, joints, eds_path=eds)
    with DeviceRunner(group, device, plant_formula):
        with pytest.raises(ConfigurationError, match=r"node 3 \(j0\): TPDO2 .*0x1801/0x1A01.* type 255"):
            bus.start(timeout=3.0)


def test_missing_drive_times_out_naming_node_and_object(buses) -> None:
    host, _device = buses
    bus = Cia402Bus(host, make_joints((9,)), sdo_timeout=0.05)
    with pytest.raises(DriveTimeoutError, match=r"node 9 \(j0\): no SDO response for object 0x1000:00"):
        bus.start(timeout=1.0)


# --- an independent CANopen master: canopen's own BaseNode402 ---------------------------------


def test_host_heartbeat_keeps_the_drive_consumer_fed(buses) -> None:
    host, device = buses
    joints = make_joints((1,), heartbeat_consumer_ms=300, rpdo_watchdog_ms=0)
    group = Cia402DeviceGroup(device, joints)
    frames: list[int] = []
    bus = Cia402Bus(host, joints, heartbeat_ms=50, frame_sink=lambda m, tx: tx and frames.append(m.arbitration_id))
    with DeviceRunner(group, device, plant_formula) as runner:
        bus.start(timeout=3.0)
        assert 0x77F in frames  # the host's own heartbeat (master node 127)
        assert bus.read_object(0, 0x1016, 1) == (127 << 16) | 300
        # the host goes silent: the drive's heartbeat consumer faults it (0x6007 = 1)
        runner.wait_for(lambda g: g.state_of(0) == S.FAULT, timeout=3.0)
        assert group.torques()[0] == 0.0
        bus.stop()
