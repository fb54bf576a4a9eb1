"""MitDeviceGroup (emulated motors) alone on a python-can virtual bus, driven by the caller's `now`
(back to back with the host MitBus: test_mit_drive.py)."""
from __future__ import annotations

import uuid
from typing import Iterator

import can
import numpy as np
import pytest

from drivers.mit import MitMotor, MitSpecial, encode_command, model, special_frame
from virtual_bus.mit_device import MitDeviceGroup

WAIT = 2.0  # generous timeout for a reply (never a sleep)
AK80_9 = model("AK80-9").ranges


@pytest.fixture
def device() -> Iterator[tuple[MitDeviceGroup, can.BusABC]]:
    channel = f"mit-{uuid.uuid4().hex}"
    dev_bus = can.Bus(interface="virtual", channel=channel)
    host_bus = can.Bus(interface="virtual", channel=channel)  # receives the replies
    dev = MitDeviceGroup(dev_bus, [MitMotor("j1", 1, AK80_9), MitMotor("j2", 2, AK80_9)], watchdog_s=0.025)
    yield dev, host_bus
    dev_bus.shutdown()
    host_bus.shutdown()


def _frame(motor_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=motor_id, data=data, is_extended_id=False)


def test_watchdog_zeroes_torque_when_commands_stop(device) -> None:
    dev, host_bus = device
    t0 = 100.0
    for mid in (1, 2):
        assert not dev.handle(_frame(mid, special_frame(MitSpecial.ENTER_MOTOR_MODE)), t0)
    assert not dev.handle(_frame(1, encode_command(0, 0, 0, 0, 5.0, AK80_9)), t0 + 0.001)
    assert dev.handle(_frame(2, encode_command(0, 0, 0, 0, -5.0, AK80_9)), t0 + 0.001)  # round complete
    assert dev.poll(t0 + 0.010) == pytest.approx(t0 + 0.026)
    assert dev.torques() == pytest.approx([5.0, -5.0], abs=AK80_9.step("t"))
    dev.handle(_frame(2, encode_command(0, 0, 0, 0, -5.0, AK80_9)), t0 + 0.020)  # only j2 keeps talking
    dev.poll(t0 + 0.030)
    assert dev.torques()[0] == 0.0 and dev.torques()[1] == pytest.approx(-5.0, abs=AK80_9.step("t"))
    assert dev.counters.watchdog_trips == 1 and dev.watchdog_tripped == (True, False)
    assert dev.last_commands().tolist() == [t0 + 0.001, t0 + 0.020]  # what each watchdog counts from
    assert dev.motor_mode == (True, True)  # Katz: commands zeroed, still in motor mode
    dev.handle(_frame(1, encode_command(0, 0, 0, 0, 3.0, AK80_9)), t0 + 0.040)  # re-armed by a command
    assert dev.torques()[0] == pytest.approx(3.0, abs=AK80_9.step("t"))
    # every frame was answered at once, on the master id
    replies = [host_bus.recv(WAIT) for _ in range(6)]
    assert all(m is not None and m.arbitration_id == 0 and len(m.data) == 6 for m in replies)


def test_watchdog_off_in_lockstep() -> None:
    bus = can.Bus(interface="virtual", channel=f"mit-{uuid.uuid4().hex}")
    try:
        dev = MitDeviceGroup(bus, [MitMotor("j1", 1, AK80_9)], lockstep=True)
        dev.handle(_frame(1, special_frame(MitSpecial.ENTER_MOTOR_MODE)), 0.0)
        assert dev.handle(_frame(1, encode_command(0, 0, 0, 0, 5.0, AK80_9)), 0.0)
        dev.poll(10.0)
        assert dev.counters.watchdog_trips == 0 and dev.torques()[0] == pytest.approx(5.0, abs=AK80_9.step("t"))
    finally:
        bus.shutdown()


def test_device_firmware_law_commands_outside_motor_mode_and_zero(device) -> None:
    dev, _ = device
    dev.set_state(np.array([0.5, 0.0]), np.array([1.0, 0.0]))
    assert not dev.handle(_frame(1, encode_command(1.0, 0.0, 10.0, 0.5, 1.0, AK80_9)), 0.0)
    assert dev.counters.commands_outside_motor_mode == 1 and dev.torques()[0] == 0.0
    dev.handle(_frame(1, special_frame(MitSpecial.ENTER_MOTOR_MODE)), 0.0)
    assert dev.handle(_frame(1, encode_command(1.0, 0.0, 10.0, 0.5, 1.0, AK80_9)), 0.0)  # j2 not in motor mode
    c = dev.commands()[0]
    expected = c.kp * (c.p_des - 0.5) + c.kd * (c.v_des - 1.0) + c.t_ff  # ≈ 10*0.5 - 0.5 + 1 = 5.5
    assert dev.torques()[0] == pytest.approx(expected) and expected == pytest.approx(5.5, abs=0.1)
    dev.handle(_frame(1, special_frame(MitSpecial.SET_ZERO)), 0.0)  # position now reads 0
    assert dev.torques()[0] == pytest.approx(c.kp * (c.p_des - 0.0) + c.kd * (c.v_des - 1.0) + c.t_ff)
    dev.handle(_frame(1, bytes(4)), 0.0)
    assert dev.counters.malformed == 1
    assert not dev.handle(_frame(0x77, bytes(8)), 0.0)  # not ours
    assert dev.is_sync(_frame(0x80, b"")) is False


def test_device_rejects_bad_config() -> None:
    bus = can.Bus(interface="virtual", channel=f"mit-{uuid.uuid4().hex}")
    try:
        from virtual_bus.errors import VirtualBusError
        with pytest.raises(VirtualBusError, match="reply_length"):
            MitDeviceGroup(bus, [MitMotor("j1", 1, AK80_9)], reply_length=7)
        dev = MitDeviceGroup(bus, [MitMotor("j1", 1, AK80_9)])
        with pytest.raises(VirtualBusError, match="no joint"):
            dev.inject_fault("nope", 1)
        with pytest.raises(VirtualBusError, match="0..255"):
            dev.inject_fault("j1", 300)
    finally:
        bus.shutdown()

