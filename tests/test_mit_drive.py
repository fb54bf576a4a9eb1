"""MitBus (host) <-> MitDeviceGroup (emulated motors) back to back on python-can virtual buses."""
from __future__ import annotations

import queue
import threading
import time
import uuid
from typing import Iterator

import can
import numpy as np
import pytest

from drivers.base import DriveLifecycle
from drivers.errors import DriveError, DriveTimeoutError
from drivers.mit import MitBus, MitMotor, MitSpecial, ReplyFlavour, encode_command, model, special_frame
from virtual_bus.mit_device import MitDeviceGroup

WAIT = 2.0  # generous timeout for every hand-off between threads (never a sleep)
AK80_9 = model("AK80-9").ranges
DM4310 = model("DM4310").ranges


def three_motors() -> list[MitMotor]:
    return [
        MitMotor("j1", 1, AK80_9),
        MitMotor("j2", 2, model("AK70-10").ranges, gear_ratio=2.0, direction=-1),
        MitMotor("j3", 3, AK80_9, direction=-1),
    ]


def t_step(m: MitMotor) -> float:
    """One torque quantization step, joint side."""
    return m.ranges.step("t") * m.gear_ratio


class Pump:
    """The emulator stand-in: recv -> handle in a thread; rounds and frames reported on queues."""

    def __init__(self, bus: can.BusABC, dev: MitDeviceGroup) -> None:
        self.bus, self.dev = bus, dev
        self.rounds: queue.Queue[int] = queue.Queue()
        self.seen: queue.Queue[can.Message] = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.02)
            if msg is None:
                continue
            done = self.dev.handle(msg, time.monotonic())
            self.seen.put(msg)
            if done:
                self.rounds.put(self.dev.counters.rounds)

    def wait_round(self) -> int:
        return self.rounds.get(timeout=WAIT)

    def wait_frames(self, pred, count: int) -> list[can.Message]:
        got: list[can.Message] = []
        while len(got) < count:
            msg = self.seen.get(timeout=WAIT)
            if pred(msg):
                got.append(msg)
        return got

    def close(self) -> None:
        self._stop.set()
        self._thread.join(WAIT)


class Rig:
    def __init__(self, motors: list[MitMotor], *, device_motors: list[MitMotor] | None = None,
                 flavour: ReplyFlavour = ReplyFlavour.CUBEMARS, reply_length: int = 6, fd: bool = False,
                 **host_kwargs) -> None:
        self.channel = f"mit-{uuid.uuid4().hex}"
        self.host_bus = can.Bus(interface="virtual", channel=self.channel)
        self.dev_bus = can.Bus(interface="virtual", channel=self.channel)
        self.motors = motors
        self.dev = MitDeviceGroup(self.dev_bus, device_motors if device_motors is not None else motors,
                                  reply_length=reply_length, reply_flavour=flavour)
        self.frames: list[tuple[can.Message, bool]] = []
        self.host = MitBus(self.host_bus, motors, name="test", reply_flavour=flavour, fd=fd,
                           frame_sink=lambda m, tx: self.frames.append((m, tx)), **host_kwargs)
        self.pump = Pump(self.dev_bus, self.dev)
        n = len(motors)
        self.q, self.dq, self.tau = np.zeros(n), np.zeros(n), np.zeros(n)

    def cycle(self, tau) -> int:
        """One host cycle; waits until the device has handled the whole round."""
        self.host.begin_cycle()
        missing = self.host.collect(time.monotonic() + WAIT)
        self.host.feedback(self.q, self.dq, self.tau)
        self.host.send_torques(tau)
        self.pump.wait_round()
        return missing

    def close(self) -> None:
        self.pump.close()
        self.host_bus.shutdown()
        self.dev_bus.shutdown()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig(three_motors())
    yield r
    r.close()


def test_start_cycle_torques_arrive_within_quantization(rig: Rig) -> None:
    rig.host.start(WAIT)
    assert rig.dev.motor_mode == (True, True, True)
    assert [s.lifecycle for s in rig.host.statuses()] == [DriveLifecycle.ACTIVE] * 3
    commanded = np.array([5.0, -20.0, 7.5])
    assert rig.cycle(commanded) == 0
    applied = rig.dev.torques()
    for i, m in enumerate(rig.motors):
        assert abs(applied[i] - commanded[i]) <= t_step(m) * 1.001, m.name
    # pure torque: the device decoded kp = kd = 0
    assert all(c.kp == 0.0 and c.kd == 0.0 for c in rig.dev.commands())
    assert rig.host.counters.extra["torque_clamped"] == 0
    assert rig.host.counters.malformed == rig.host.counters.unknown == rig.host.counters.missing == 0
    assert sum(tx for _, tx in rig.frames) == rig.host.counters.frames_tx == 6
    rig.host.stop()


def test_state_has_one_period_delay(rig: Rig) -> None:
    q0, q1 = np.array([0.1, -0.2, 0.3]), np.array([1.0, 1.5, -2.0])
    dq1 = np.array([2.0, -3.0, 4.0])
    rig.dev.set_state(q0, np.zeros(3))
    rig.host.start(WAIT)
    rig.cycle([0.0, 0.0, 0.0])  # cycle 0: state from the ENTER replies (q0); reply to cmd 0 carries q0
    np.testing.assert_allclose(rig.q, q0, atol=1e-3)
    rig.dev.set_state(q1, dq1)  # the arm moves after the device answered cycle 0
    rig.cycle([0.0, 0.0, 0.0])  # cycle 1 reads the reply to cycle 0: still q0
    np.testing.assert_allclose(rig.q, q0, atol=1e-3)
    rig.cycle([0.0, 0.0, 0.0])  # cycle 2 reads the reply to cycle 1: q1
    for i, m in enumerate(rig.motors):
        assert abs(rig.q[i] - q1[i]) <= m.ranges.step("p") / m.gear_ratio * 1.01 + 1e-6
        assert abs(rig.dq[i] - dq1[i]) <= m.ranges.step("v") / m.gear_ratio * 1.01 + 1e-5
    rig.host.stop()


def test_torque_clamped_and_nonfinite_counted(rig: Rig) -> None:
    rig.host.start(WAIT)
    rig.cycle([100.0, float("nan"), -18.0])
    applied = rig.dev.torques()
    assert applied[0] == pytest.approx(18.0)  # ±18 N·m range of the AK80-9
    assert abs(applied[1]) <= t_step(rig.motors[1])  # NaN sent as zero torque
    assert applied[2] == pytest.approx(-18.0, abs=t_step(rig.motors[2]))
    assert rig.host.counters.extra["torque_clamped"] == 1
    assert rig.host.counters.extra["torque_nonfinite"] == 1
    rig.host.stop()


def test_prepared_commands_are_the_ones_send_torques_sends(rig: Rig) -> None:
    """commands_ahead: the loop encodes after its compute and only sends on the deadline."""
    rig.host.start(WAIT)
    tau = [5.0, -20.0, 100.0]
    rig.cycle(tau)
    direct = [bytes(m.data) for m, tx in rig.frames[-6:] if tx]
    clamped = rig.host.counters.extra["torque_clamped"]
    rig.host.begin_cycle()
    rig.host.collect(time.monotonic() + WAIT)
    rig.host.prepare_torques(tau)
    assert sum(tx for _, tx in rig.frames[-3:]) == 0, "prepared is not sent"
    rig.host.send_prepared()
    rig.pump.wait_round()
    assert [bytes(m.data) for m, tx in rig.frames[-3:] if tx] == direct
    assert rig.host.counters.extra["torque_clamped"] == 2 * clamped == 2
    with pytest.raises(DriveError, match="without prepare_torques"):
        rig.host.send_prepared()  # each preparation is sent once
    rig.host.prepare_torques(tau)
    rig.host.stop()
    with pytest.raises(DriveError, match="without prepare_torques"):
        rig.host.send_prepared()  # stop() drops what was prepared


def test_stop_zeroes_then_exits_and_is_idempotent(rig: Rig) -> None:
    rig.host.start(WAIT)
    rig.cycle([3.0, 3.0, 3.0])
    rig.host.stop()
    exits = rig.pump.wait_frames(lambda m: bytes(m.data) == special_frame(MitSpecial.EXIT_MOTOR_MODE), 3)
    assert {m.arbitration_id for m in exits} == {1, 2, 3}
    assert rig.dev.motor_mode == (False, False, False)
    assert np.all(rig.dev.torques() == 0.0)
    sent = rig.host.counters.frames_tx
    rig.host.stop()
    assert rig.host.counters.frames_tx == sent
    with pytest.raises(DriveError, match="before start"):
        rig.host.send_torques([0.0, 0.0, 0.0])
    # the zero-torque command precedes each exit
    tx = [bytes(m.data) for m, is_tx in rig.frames if is_tx][-6:]
    assert tx[0] == encode_command(0, 0, 0, 0, 0, AK80_9) and tx[1] == special_frame(MitSpecial.EXIT_MOTOR_MODE)


def test_start_timeout_names_the_silent_motor_and_stop_releases_the_others() -> None:
    motors = three_motors()
    r = Rig(motors, device_motors=motors[:2])
    try:
        with pytest.raises(DriveTimeoutError, match=r"j3 \(id 0x3\)") as err:
            r.host.start(0.2)
        assert "j1" not in str(err.value)
        assert r.host.statuses()[2].lifecycle is DriveLifecycle.FAULT
        with pytest.raises(DriveError):
            r.host.send_torques([0.0] * 3)
        r.host.stop()
        r.pump.wait_frames(lambda m: bytes(m.data) == special_frame(MitSpecial.EXIT_MOTOR_MODE), 3)
        assert r.dev.motor_mode == (False, False)
    finally:
        r.close()


def test_set_zero_on_start_only_when_asked() -> None:
    motors = three_motors()
    for zero in (False, True):
        r = Rig(motors, set_zero_on_start=zero)
        try:
            r.dev.set_state(np.array([1.0, 0.5, -1.0]), np.zeros(3))
            r.host.start(WAIT)
            r.host.feedback(r.q, r.dq, r.tau)
            if zero:
                np.testing.assert_allclose(r.q, 0.0, atol=1e-3)
            else:
                np.testing.assert_allclose(r.q, [1.0, 0.5, -1.0], atol=1e-3)
            r.host.stop()
        finally:
            r.close()


def test_malformed_and_unknown_frames_are_counted_and_ignored(rig: Rig) -> None:
    rig.host.start(WAIT)
    rig.cycle([1.0, 1.0, 1.0])
    injector = can.Bus(interface="virtual", channel=rig.channel)
    try:
        bad = [
            can.Message(arbitration_id=0x000, data=bytes(5), is_extended_id=False),  # reply id, wrong DLC
            can.Message(arbitration_id=0x000, data=bytes(7), is_extended_id=False),  # reply id, wrong DLC
            can.Message(arbitration_id=0x000, data=bytes([0x42, 0, 0, 0, 0, 0]), is_extended_id=False),  # no such motor
            can.Message(arbitration_id=0x123, data=b"\xde\xad\xbe\xef", is_extended_id=False),  # unknown id
            can.Message(arbitration_id=0x1ABCDEF, data=bytes(6), is_extended_id=True),
            can.Message(arbitration_id=0x001, data=bytes(3), is_extended_id=False),  # to motor 1, wrong DLC
            can.Message(is_error_frame=True, arbitration_id=0x40, data=bytes(8)),
        ]
        for msg in bad:
            injector.send(msg)
        # the device saw them all before the host's next commands; its counters prove it
        rig.pump.wait_frames(lambda m: m.arbitration_id == 0x001 and len(m.data) == 3, 1)
        assert rig.dev.counters.malformed == 1
        assert rig.cycle([2.0, 2.0, 2.0]) == 0
        assert rig.cycle([2.0, 2.0, 2.0]) == 0
        c = rig.host.counters
        assert c.malformed == 2
        assert c.unknown == 4  # 0x42 on the reply id, 0x123, the extended frame, the frame to motor 1
        assert c.error_frames == 1
        assert c.missing == 0
        assert abs(rig.dev.torques()[0] - 2.0) <= t_step(rig.motors[0])
    finally:
        injector.shutdown()
    rig.host.stop()


def test_missing_reply_counted_at_deadline(rig: Rig) -> None:
    rig.host.start(WAIT)
    rig.cycle([0.0, 0.0, 0.0])
    assert rig.host.collect(time.monotonic() + WAIT) == 0  # the replies to that cycle
    assert rig.host.missing_joints() == ()
    rig.dev.close()  # the motors go silent
    rig.host.send_torques([0.0, 0.0, 0.0])
    assert rig.host.collect(time.monotonic() + 0.05) == 3
    assert rig.host.counters.missing == 3
    assert rig.host.missing_joints() == tuple(f"{m.name} (id 0x{m.motor_id:X})" for m in rig.host.motors)
    assert rig.host.collect(time.monotonic()) == 3  # deadline already passed: no blocking
    rig.host.stop()


def test_fault_code_in_8_byte_replies_reaches_status() -> None:
    r = Rig(three_motors(), reply_length=8)
    try:
        r.host.start(WAIT)
        r.cycle([4.0, 4.0, 4.0])
        r.dev.inject_fault("j2", 2)
        assert r.dev.torques()[1] == 0.0 and abs(r.dev.torques()[0] - 4.0) <= t_step(r.motors[0])
        r.cycle([4.0, 4.0, 4.0])  # replies to these commands carry the code
        r.cycle([4.0, 4.0, 4.0])
        st = r.host.statuses()
        assert st[1].fault and st[1].last_error_code == 2 and "over-current" in st[1].fault_text
        assert st[1].lifecycle is DriveLifecycle.FAULT
        assert not st[0].fault and st[0].lifecycle is DriveLifecycle.ACTIVE
        r.host.stop()
    finally:
        r.close()


def test_damiao_flavour_and_fd_framing() -> None:
    motors = [MitMotor(f"d{i}", i, DM4310, master_id=0x10) for i in (1, 2, 3)]
    r = Rig(motors, flavour=ReplyFlavour.DAMIAO, reply_length=8, fd=True)
    try:
        r.host.start(WAIT)
        r.cycle([1.0, -1.0, 9.9])
        cmds = r.pump.wait_frames(lambda m: m.arbitration_id in (1, 2, 3), 1)
        assert cmds[0].is_fd and cmds[0].bitrate_switch and len(cmds[0].data) == 8
        replies = [m for m, tx in r.frames if not tx]
        assert replies and all(m.arbitration_id == 0x10 and len(m.data) == 8 and m.is_fd for m in replies)
        assert all(m.data[0] >> 4 == 1 for m in replies)  # Damiao state nibble: enabled
        np.testing.assert_allclose(r.dev.torques(), [1.0, -1.0, 9.9], atol=DM4310.step("t"))
        assert not any(s.fault for s in r.host.statuses())
        r.host.stop()
    finally:
        r.close()


def test_damiao_id_nibble_collision_refused() -> None:
    bus = can.Bus(interface="virtual", channel=f"mit-{uuid.uuid4().hex}")
    try:
        with pytest.raises(DriveError, match="nibble"):
            MitBus(bus, [MitMotor("a", 0x01, DM4310), MitMotor("b", 0x11, DM4310)], reply_flavour=ReplyFlavour.DAMIAO)
    finally:
        bus.shutdown()
