"""The emulated CiA 402 drives over real python-can virtual buses, stepped on the caller's clock
and configured by an independent master (the canopen package's BaseNode402)."""
from __future__ import annotations

from typing import Iterator

import can
import canopen
import numpy as np
import pytest

from drivers.cia402 import DEFAULT_EDS_PATH
from drivers.cia402 import codec
from drivers.cia402.codec import NmtCommand, NmtState
from drivers.cia402.statemachine import decode_state
from virtual_bus.cia402_device import Cia402DeviceGroup

from _cia402_rig import S, SCALINGS, DeviceRunner, Stepper, make_joints, plant_formula, virtual_pair


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    yield from virtual_pair()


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
    assert np.isnan(group.last_commands()).all()  # no RPDO yet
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
    assert group.last_commands().tolist() == [1.0]  # what the RPDO deadline counts from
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
