"""CiA 402 over real python-can virtual buses: emulated drive, host Cia402Bus, canopen master."""
from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path
from typing import Callable, Iterator

import can
import canopen
import numpy as np
import pytest

from drivers.base import DriveLifecycle
from drivers.cia402 import DEFAULT_EDS_PATH, Cia402Bus, Cia402Joint
from drivers.cia402 import codec
from drivers.cia402.codec import NmtCommand, NmtState
from drivers.cia402.statemachine import State402, decode_state
from drivers.errors import ConfigurationError, DriveError, DriveTimeoutError
from drivers.scaling import JointScaling
from virtual_bus.cia402_device import Cia402DeviceGroup

S = State402
SCALINGS = [
    JointScaling(gear_ratio=100.0, counts_per_rev=4096, rated_torque_nm=0.5),
    JointScaling(gear_ratio=50.0, counts_per_rev=16384, rated_torque_nm=1.2),
    JointScaling(gear_ratio=9.0, counts_per_rev=1 << 17, rated_torque_nm=0.25),
]


def make_joints(node_ids=(1, 2, 3), **kw) -> list[Cia402Joint]:
    return [Cia402Joint(f"j{i}", n, SCALINGS[i % 3], **kw) for i, n in enumerate(node_ids)]


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """(host side, device side) of one fresh virtual channel."""
    channel = f"cia402-{uuid.uuid4().hex}"
    host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    device = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    yield host, device
    host.shutdown()
    device.shutdown()


def msg(can_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


class DeviceRunner:
    """Pumps the device bus in a thread: SYNC -> set_state(plant(k)) + on_sync, else handle."""

    def __init__(self, group: Cia402DeviceGroup, bus: can.BusABC, plant: Callable[[int], tuple]) -> None:
        self.group, self.bus, self.plant = group, bus, plant
        self.cond = threading.Condition()
        self.syncs = 0
        self.last_state: tuple[np.ndarray, np.ndarray] | None = None
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> "DeviceRunner":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        assert not self._thread.is_alive()
        if self.error is not None and exc[0] is None:
            raise self.error

    def _run(self) -> None:
        try:
            next_poll = time.monotonic()
            while not self._stop.is_set():
                frame = self.bus.recv(min(max(next_poll - time.monotonic(), 0.0), 0.01))
                now = time.monotonic()
                with self.cond:
                    if frame is not None:
                        if self.group.is_sync(frame):
                            self.syncs += 1
                            self.last_state = self.plant(self.syncs)
                            self.group.set_state(*self.last_state)
                            self.group.on_sync(now)
                        else:
                            self.group.handle(frame, now)
                    next_poll = self.group.poll(now)
                    self.cond.notify_all()
        except BaseException as err:  # surfaced in wait_for / __exit__
            self.error = err

    def wait_for(self, predicate: Callable[[Cia402DeviceGroup], bool], timeout: float = 2.0) -> None:
        with self.cond:
            ok = self.cond.wait_for(lambda: self.error is not None or predicate(self.group), timeout)
        if self.error is not None:
            raise self.error
        assert ok, "condition on the emulated drives not reached in time"


def plant_formula(k: int) -> tuple[np.ndarray, np.ndarray]:
    q = np.array([0.3 * np.sin(0.01 * k), -1.0 + 0.001 * k, 2.5])
    dq = np.array([0.003 * np.cos(0.01 * k), 0.1, -0.7])
    return q, dq


# --- emulated drive, stepped by hand on the caller's clock ----------------------------------


class Stepper:
    """Feeds every frame the 'host' bus sent to the group, on an explicit clock."""

    def __init__(self, host: can.BusABC, device: can.BusABC, group: Cia402DeviceGroup) -> None:
        self.host, self.device, self.group = host, device, group
        self.now = 0.0

    def send(self, can_id: int, data: bytes = b"") -> None:
        self.host.send(msg(can_id, data))
        while (frame := self.device.recv(0.0)) is not None:
            if self.group.is_sync(frame):
                self.group.on_sync(self.now)
            else:
                self.group.handle(frame, self.now)

    def replies(self) -> list[can.Message]:
        out = []
        while (frame := self.host.recv(0.0)) is not None:
            out.append(frame)
        return out

    def statusword(self, node: int) -> int:
        self.replies()
        self.send(0x600 + node, bytes.fromhex("4041600000000000"))  # SDO expedited upload 0x6041:00
        (reply,) = [r for r in self.replies() if r.arbitration_id == 0x580 + node]
        assert reply.data[:4] == bytes.fromhex("4b416000")  # 2-byte expedited upload response
        return int.from_bytes(reply.data[4:6], "little")

    def write(self, node: int, index: int, sub: int, data: bytes) -> bytes:
        command = {1: 0x2F, 2: 0x2B, 4: 0x23}[len(data)]
        self.replies()
        self.send(0x600 + node, bytes([command]) + index.to_bytes(2, "little") + bytes([sub]) + data.ljust(4, b"\0"))
        (reply,) = [r for r in self.replies() if r.arbitration_id == 0x580 + node]
        return bytes(reply.data)

    def command(self, node: int, controlword: int, torque: int = 0) -> None:
        self.send(0x200 + node, codec.encode_rpdo1(controlword, torque))
        self.send(0x080)


def test_emulated_drive_state_machine_over_the_bus(buses) -> None:
    host, device = buses
    group = Cia402DeviceGroup(device, make_joints((4,)))
    step = Stepper(host, device, group)
    assert [(r.arbitration_id, bytes(r.data)) for r in step.replies()] == [(0x704, b"\x00")]  # boot-up
    assert step.write(4, 0x6060, 0, b"\x0a") == bytes.fromhex("6060600000000000")  # CST, SDO ack
    step.send(0x000, codec.encode_nmt(NmtCommand.START, 4))
    assert group.nmt_state_of(0) == NmtState.OPERATIONAL
    assert step.statusword(4) == 0x0640
    expected = [(0x06, 0x0631, S.READY_TO_SWITCH_ON), (0x07, 0x0633, S.SWITCHED_ON), (0x0F, 0x0637, S.OPERATION_ENABLED)]
    for controlword, statusword, state in expected:
        step.command(4, controlword, 200)
        assert step.statusword(4) == statusword and decode_state(statusword) == state
    step.command(4, 0x0F, 200)
    assert group.torques()[0] == SCALINGS[0].permille_to_torque(200)
    step.command(4, 0x02)  # quick stop
    assert decode_state(step.statusword(4)) == S.QUICK_STOP_ACTIVE and group.torques()[0] == 0.0
    step.command(4, 0x00)
    assert decode_state(step.statusword(4)) == S.SWITCH_ON_DISABLED
    for controlword in (0x06, 0x07, 0x0F):
        step.command(4, controlword, 100)
    assert group.state_of("j0") == S.OPERATION_ENABLED
    step.replies()
    group.inject_fault("j0", 0x2310)
    emcy = [codec.decode_emcy(r.arbitration_id, r.data) for r in step.replies() if r.arbitration_id == 0x84]
    assert [(e.code, e.register) for e in emcy] == [(0x2310, 0x03)]
    assert step.statusword(4) == 0x0608 and group.torques()[0] == 0.0
    step.command(4, 0x0F)  # not a fault reset
    assert group.state_of(0) == S.FAULT
    step.replies()
    step.command(4, 0x80)  # rising edge of bit 7
    resets = [codec.decode_emcy(r.arbitration_id, r.data) for r in step.replies() if r.arbitration_id == 0x84]
    assert [e.code for e in resets] == [0x0000]  # error reset
    assert decode_state(step.statusword(4)) == S.SWITCH_ON_DISABLED
    step.command(4, 0x80)
    assert group.state_of(0) == S.SWITCH_ON_DISABLED


def test_rpdo_watchdog_trips_on_the_callers_clock(buses) -> None:
    host, device = buses
    group = Cia402DeviceGroup(device, make_joints((2,)))
    step = Stepper(host, device, group)
    step.write(2, 0x6060, 0, b"\x0a")
    assert step.write(2, 0x1400, 5, (50).to_bytes(2, "little"))[0] == 0x60  # RPDO1 deadline 50 ms
    step.send(0x000, codec.encode_nmt(NmtCommand.START, 2))
    for controlword in (0x06, 0x07, 0x0F, 0x0F):
        step.command(2, controlword, 400)
    assert group.torques()[0] == SCALINGS[0].permille_to_torque(400) != 0.0
    step.replies()
    step.now = 1.0
    step.command(2, 0x0F, 400)  # last RPDO at t = 1.0
    assert group.poll(1.049) <= 1.05
    assert group.state_of(0) == S.OPERATION_ENABLED
    group.poll(1.05)
    assert group.state_of(0) == S.FAULT
    assert group.torques()[0] == 0.0
    emcy = [codec.decode_emcy(r.arbitration_id, r.data) for r in step.replies() if r.arbitration_id == 0x82]
    assert [(e.code, e.text) for e in emcy] == [(0x8250, "RPDO timeout")]
    assert step.statusword(2) == 0x0608
    assert step.write(2, 0x603F, 0, b"\0\0")[0] == 0x80  # read-only error code: SDO abort
    step.command(2, 0x00)
    step.command(2, 0x80)
    assert group.state_of(0) == S.SWITCH_ON_DISABLED
    resets = [codec.decode_emcy(r.arbitration_id, r.data) for r in step.replies() if r.arbitration_id == 0x82]
    assert [e.code for e in resets] == [0]


def test_tpdos_follow_the_mapping_in_the_od(buses) -> None:
    host, device = buses
    group = Cia402DeviceGroup(device, make_joints((6,)))
    step = Stepper(host, device, group)
    # remap TPDO1 to statusword + position (disable, write entries, count, enable)
    assert step.write(6, 0x1800, 1, (0x80000186).to_bytes(4, "little"))[0] == 0x60
    assert step.write(6, 0x1A00, 1, (0x60410010).to_bytes(4, "little"))[0] == 0x60
    assert step.write(6, 0x1A00, 2, (0x60640020).to_bytes(4, "little"))[0] == 0x60
    assert step.write(6, 0x1A00, 0, b"\x02")[0] == 0x60
    assert step.write(6, 0x1A00, 3, (0x606C0020).to_bytes(4, "little"))[0] == 0x60  # not counted yet
    abort = step.write(6, 0x1A00, 0, b"\x03")  # 16 + 32 + 32 bits > 64: PDO length exceeded
    assert abort[0] == 0x80 and int.from_bytes(abort[4:], "little") == 0x06040042
    for bad in (0x60760020, 0x60410020):  # not PDO-mappable; wrong length for a u16
        abort = step.write(6, 0x1A00, 1, bad.to_bytes(4, "little"))
        assert abort[0] == 0x80 and int.from_bytes(abort[4:], "little") == 0x06040041
    abort = step.write(6, 0x1A00, 1, (0x20000010).to_bytes(4, "little"))
    assert int.from_bytes(abort[4:], "little") == 0x06020000  # no such object
    step.write(6, 0x1800, 1, (0x186).to_bytes(4, "little"))
    group.set_state(np.array([0.25]), np.array([0.0]))
    step.send(0x000, codec.encode_nmt(NmtCommand.START, 6))
    step.replies()
    step.send(0x080)
    (tpdo1,) = [r for r in step.replies() if r.arbitration_id == 0x186]
    counts = SCALINGS[0].rad_to_counts(0.25)
    assert bytes(tpdo1.data) == (0x0640).to_bytes(2, "little") + counts.to_bytes(4, "little", signed=True)


# --- host Cia402Bus against three emulated drives ---------------------------------------------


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


def test_canopen_master_configures_and_enables_emulated_drive(buses) -> None:
    host, device = buses
    joint = make_joints((5,))[0]
    group = Cia402DeviceGroup(device, [joint])
    network = canopen.Network(host)
    network.connect()  # re-uses the given bus, starts canopen's Notifier
    node = canopen.BaseNode402(5, str(DEFAULT_EDS_PATH))
    network.add_node(node)
    try:
        with DeviceRunner(group, device, plant_formula) as runner:
            assert node.sdo[0x1000].raw == 0x00020192
            assert node.sdo[0x6076].raw == joint.rated_torque_mnm
            node.sdo[0x6060].raw = 10
            node.nmt.state = "PRE-OPERATIONAL"
            node.tpdo.read()
            node.rpdo.read()
            assert [v.index for v in node.tpdo[1]] == [0x6064, 0x606C]
            assert [v.index for v in node.rpdo[1]] == [0x6040, 0x6071]
            node.tpdo[2].clear()  # a master that maps differently gets what it mapped
            node.tpdo[2].add_variable(0x6041)
            node.tpdo[2].add_variable(0x6061)
            node.tpdo[2].trans_type = 1
            node.tpdo.save()
            node.rpdo[1].trans_type = 255  # event-driven: acts on reception
            node.rpdo[1].event_timer = 0  # no RPDO deadline: canopen sends controlwords only on change
            node.rpdo.save()
            node.setup_402_state_machine(read_pdos=True)
            node.nmt.state = "OPERATIONAL"
            network.sync.start(0.002)
            node.state = "OPERATION ENABLED"
            assert node.state == "OPERATION ENABLED"
            runner.wait_for(lambda g: g.state_of(0) == S.OPERATION_ENABLED)
            node.tpdo[1].wait_for_reception(1.0)
            with runner.cond:
                q_true = runner.last_state[0][0]
            assert abs(node.tpdo[1]["Position actual value"].raw - joint.scaling.rad_to_counts(q_true)) <= 2000
            assert node.tpdo[2]["Modes of operation display"].raw == 10
            node.state = "SWITCH ON DISABLED"
            runner.wait_for(lambda g: g.state_of(0) == S.SWITCH_ON_DISABLED)
            network.sync.stop()
    finally:
        network.sync.stop()
        if network.notifier is not None:
            network.notifier.stop(1.0)


def test_heartbeat_consumer_trips_on_the_callers_clock(buses) -> None:
    host, device = buses
    group = Cia402DeviceGroup(device, make_joints((7,)))
    step = Stepper(host, device, group)
    step.write(7, 0x6060, 0, b"\x0a")
    step.write(7, 0x1400, 5, b"\0\0")  # RPDO deadline off: only the heartbeat consumer acts
    step.write(7, 0x1016, 1, ((127 << 16) | 100).to_bytes(4, "little"))  # master 127, 100 ms
    step.send(0x000, codec.encode_nmt(NmtCommand.START, 7))
    for controlword in (0x06, 0x07, 0x0F):
        step.command(7, controlword, 100)
    step.replies()
    group.poll(0.5)  # not armed before the first master heartbeat
    assert group.state_of(0) == S.OPERATION_ENABLED
    step.now = 1.0
    step.send(0x77F, codec.encode_heartbeat(NmtState.OPERATIONAL))
    group.poll(1.099)
    assert group.state_of(0) == S.OPERATION_ENABLED
    group.poll(1.1)
    assert group.state_of(0) == S.FAULT and group.torques()[0] == 0.0
    emcy = [codec.decode_emcy(r.arbitration_id, r.data) for r in step.replies() if r.arbitration_id == 0x87]
    assert [e.code for e in emcy] == [0x8130]


def test_heartbeat_production_follows_0x1017_on_the_callers_clock(buses) -> None:
    host, device = buses
    group = Cia402DeviceGroup(device, make_joints((8,)))
    step = Stepper(host, device, group)
    step.replies()
    step.write(8, 0x1017, 0, (20).to_bytes(2, "little"))
    beats = []
    for now in (0.0, 0.01, 0.02, 0.03, 0.04, 0.05):
        group.poll(now)
        beats += [(now, bytes(r.data)) for r in step.replies() if r.arbitration_id == 0x708]
    assert beats == [(0.0, b"\x7f"), (0.02, b"\x7f"), (0.04, b"\x7f")]  # PRE-OPERATIONAL every 20 ms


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
