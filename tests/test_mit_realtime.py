"""MIT replies matched to the commands they answer when replies come late (realtime HIL).

MIT frames carry no sequence number: a motor answers every frame once, in order. The host
must take, at each cycle, the answer to its *last* command. The bug this guards against: after
one late reply, the host took the first reply of each cycle as "the" reply, i.e. the answer to
the command before, for good, so every late reply added a period of delay to the loop until it
went unstable (`hil demo --config configs/arm3dof_mit.toml` in realtime, VELOCITY_LIMIT after a
few seconds).

Real hub process, real realtime plant process (the emulated motors answer each command with
the torque they apply, so a reply names the command it answers), the host's MitBus and codecs.
A late reply is made deterministically: the plant is stopped (SIGSTOP, and waited until it is
stopped) before a command goes out, so that command's reply cannot come before the deadline;
then it is resumed. No sleeps, no timing asserts: every wait is for a message or a process state.
"""
from __future__ import annotations

import math
import os
import signal
import threading
import time
import uuid
from pathlib import Path
from typing import Iterator

import can
import numpy as np
from can.interfaces.virtual import VirtualBus
import pytest

from drivers.mit import MitBus, MitMotor, model
from hil.buses import group_joints, mit_flavour, mit_motors
from hil.config import load_config
from hil.procs import Child
from virtual_bus.mit_device import MitDeviceGroup
from tests.conftest import CONFIGS

WAIT = 5.0  # generous deadline for replies that will come (never a sleep)
CONFIG = CONFIGS / "arm3dof_mit.toml"


class Host:
    """The host side of one cycle as the loop runs it: collect, feedback, send."""

    def __init__(self, bus: MitBus) -> None:
        self.bus = bus
        n = len(bus.motors)
        self.q, self.dq, self.tau = np.zeros(n), np.zeros(n), np.zeros(n)

    def collect(self, deadline: float) -> int:
        missing = self.bus.collect(deadline)
        self.bus.feedback(self.q, self.dq, self.tau)
        return missing

    def step(self, tau_cmd: np.ndarray) -> int:
        missing = self.collect(time.monotonic() + WAIT)
        self.bus.send_torques(tau_cmd)
        return missing


def torque_step(m: MitMotor) -> float:
    """One reply torque code, joint side."""
    return m.ranges.step("t") * m.gear_ratio


def commands(k: int) -> np.ndarray:
    """Distinct small torques per cycle (joint side, N·m): ~1 N·m apart, many codes apart."""
    return np.array([0.5 + 1.0 * (k % 7), -1.0 - 1.1 * (k % 5), 0.2 + 0.9 * (k % 3)])


@pytest.fixture
def rig(sock_dir: Path, tmp_path: Path) -> Iterator[tuple[Host, Child]]:
    sock = sock_dir / "can0.sock"
    hub = Child.python("hub", "hil.cli", ["bus", "--socket", str(sock), "--timing", "realtime", "--bitrate", "1000000"],
                       log_path=str(tmp_path / "hub.log"))
    plant = bus = host = None
    try:
        assert hub.wait_line("READY", 20).endswith(str(sock))
        plant = Child.python("plant", "hil.cli", ["plant", "--clock", "realtime", "--config", str(CONFIG),
                                                  "--bus", f"can0=hilbus:{sock}"], log_path=str(tmp_path / "plant.log"))
        assert plant.wait_line("READY", 60).startswith("READY plant arm3dof realtime")
        group = group_joints(load_config(CONFIG))[0]
        bus = can.Bus(interface="hilbus", channel=str(sock), name="host")
        host = Host(MitBus(bus, mit_motors(group), name="can0", reply_flavour=mit_flavour(group)))
        host.bus.start(WAIT)
        yield host, plant
    finally:
        if host is not None:
            host.bus.stop()
        if bus is not None:
            bus.shutdown()
        if plant is not None:
            if plant.proc.poll() is None:
                plant.proc.send_signal(signal.SIGCONT)
            plant.close()
        hub.close()


def assert_answers(host: Host, sent: np.ndarray) -> None:
    """The feedback read is the motors' answer to `sent` (each reply reports the torque the
    motor applies: the command it just got, quantized)."""
    steps = np.array([torque_step(m) for m in host.bus.motors])
    assert np.all(np.abs(host.tau - sent) <= steps), (host.tau, sent)


def test_after_a_late_reply_the_feedback_answers_the_last_command(rig: tuple[Host, Child]) -> None:
    host, plant = rig
    sent = None
    for k in range(5):  # on time: each cycle reads the answer to the previous cycle's command
        assert host.step(commands(k)) == 0
        if sent is not None:
            assert_answers(host, sent)
        sent = commands(k)
    assert host.collect(time.monotonic() + WAIT) == 0  # every reply is in: nothing owed
    assert_answers(host, sent)

    # the plant stalls: the next command's reply cannot come before this cycle's deadline
    os.kill(plant.proc.pid, signal.SIGSTOP)
    _, status = os.waitpid(plant.proc.pid, os.WUNTRACED)
    assert os.WIFSTOPPED(status)
    late = commands(10)
    host.bus.send_torques(late)
    assert host.collect(time.monotonic()) == 3  # deadline already passed: missing, feedback held
    assert_answers(host, sent)
    newer = commands(11)
    host.bus.send_torques(newer)  # the loop holds its last torque, here a new one: any command
    os.kill(plant.proc.pid, signal.SIGCONT)

    # the late reply comes, then the answer to the newer command: the newer one is the feedback
    assert host.collect(time.monotonic() + WAIT) == 0
    assert_answers(host, newer)
    sent = newer
    for k in range(12, 20):  # and the loop is back to one command behind, not two
        assert host.step(commands(k)) == 0
        assert_answers(host, sent)
        sent = commands(k)
    extra = host.bus.counters.extra
    assert extra["late_replies"] == 0 and extra["replies_written_off"] == 0, extra


# ---------------------------------------------------------------------------- lost replies
# A reply lost on the wire cannot be told from a late one by counting. The rules
# (drivers/mit/drive.py): a motor that answers yet still owes, at LOST_AFTER deadlines in a row or
# at a deadline long after its last command, has the rest written off; a written-off reply that
# turns up after all is newer than the one read, so it is taken. Back to back on a python-can
# virtual bus, with the device's frames handled, held or lost by hand, so that "lost" and
# "late" are exact.

AK80_9 = model("AK80-9").ranges
SHORT = 0.2  # deadline for a reply that will not come: the collect returns at it, nothing asserted on time


class Device:
    """The emulated motors, fed frame by frame by the test."""

    def __init__(self, bus: can.BusABC, motors: list[MitMotor]) -> None:
        self.bus, self.group = bus, MitDeviceGroup(bus, motors)

    def take(self, n: int) -> list[can.Message]:
        out = []
        for _ in range(n):
            msg = self.bus.recv(WAIT)
            assert msg is not None
            out.append(msg)
        return out

    def answer(self, msgs: list[can.Message]) -> None:
        for msg in msgs:
            self.group.handle(msg, time.monotonic())


def open_pair(*, commands_ahead: bool = False, host_bus_type: type[VirtualBus] = VirtualBus
              ) -> Iterator[tuple[MitBus, Device]]:
    channel = f"mit-rt-{uuid.uuid4().hex}"
    host_bus = host_bus_type(channel=channel)
    dev_bus = can.Bus(interface="virtual", channel=channel)
    motors = [MitMotor("j1", 1, AK80_9, gear_ratio=4.0), MitMotor("j2", 2, AK80_9, gear_ratio=4.0)]
    host = MitBus(host_bus, motors, name="test", commands_ahead=commands_ahead)
    dev = Device(dev_bus, motors)
    try:
        starter = threading.Thread(target=lambda: dev.answer(dev.take(2)))  # the ENTER_MOTOR_MODE frames
        starter.start()
        host.start(WAIT)
        starter.join(WAIT)
        yield host, dev
    finally:
        host_bus.shutdown()
        dev_bus.shutdown()


class RefusingBus(VirtualBus):
    """A virtual bus that refuses the next frame to one id, as an adapter with a full TX queue
    refuses a send (ENOBUFS): the one condition here that needs real hardware to happen."""

    refuse_id: int | None = None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == self.refuse_id:
            self.refuse_id = None
            raise can.CanOperationError("transmit buffer full")
        super().send(msg, timeout)


@pytest.fixture
def pair() -> Iterator[tuple[MitBus, Device]]:
    yield from open_pair()


@pytest.fixture
def ahead_pair() -> Iterator[tuple[MitBus, Device]]:
    """The overlapped schedule's host: each cycle sends first, then collects."""
    yield from open_pair(commands_ahead=True)


@pytest.fixture
def refusing_ahead_pair() -> Iterator[tuple[MitBus, Device]]:
    """ahead_pair, on a host bus that can refuse a send (RefusingBus)."""
    yield from open_pair(commands_ahead=True, host_bus_type=RefusingBus)


def feedback_torque(host: MitBus) -> np.ndarray:
    q, dq, tau = np.zeros(2), np.zeros(2), np.zeros(2)
    host.feedback(q, dq, tau)
    return tau


def close_to(tau: np.ndarray, expected: list[float], host: MitBus) -> bool:
    return bool(np.all(np.abs(tau - np.array(expected)) <= torque_step(host.motors[0])))


@pytest.mark.parametrize("rule", ["long after the command", "deadlines in a row"])
def test_a_lost_reply_is_written_off_and_the_replies_that_came_are_the_feedback(
        pair: tuple[MitBus, Device], rule: str, monkeypatch: pytest.MonkeyPatch) -> None:
    import drivers.mit.drive as drive

    if rule == "deadlines in a row":  # the realtime case: deadlines come a period after the command
        monkeypatch.setattr(drive, "LOST_AFTER_S", math.inf)
        grace = drive.LOST_AFTER
    else:  # the lockstep case: SHORT is far beyond any reply latency
        assert SHORT > drive.LOST_AFTER_S
        grace = 1
    host, dev = pair
    host.send_torques([1.0, 2.0])
    j1, j2 = dev.take(2)
    dev.answer([j1])  # j2's reply is lost
    assert host.collect(time.monotonic() + SHORT) == 1
    assert host.missing_joints() == ("j2 (id 0x2)",)
    for n in range(1, drive.LOST_AFTER + 1):
        cmd = [1.0 + 2 * n, 2.0 + 2 * n]
        host.send_torques(cmd)
        dev.answer(dev.take(2))
        # j2 owes one more reply than it will ever send; it answers, so it is not missing, and
        # its newest reply is the feedback
        assert host.collect(time.monotonic() + SHORT) == 0
        assert close_to(feedback_torque(host), cmd, host)
        assert host.counters.extra["replies_written_off"] == (1 if n >= grace else 0)
    # the written-off reply may still be awaited (to the deadline, realtime rule) once; then
    # nothing more is owed: back to normal
    for deadline, cmd in ((SHORT, [17.0, 18.0]), (WAIT, [19.0, 20.0])):
        host.send_torques(cmd)
        dev.answer(dev.take(2))
        assert host.collect(time.monotonic() + deadline) == 0
        assert close_to(feedback_torque(host), cmd, host)
    assert host.counters.extra["late_replies"] == 0
    assert host.counters.extra["replies_written_off"] == 1
    assert host.counters.missing == 1


def test_a_written_off_reply_that_comes_after_all_is_not_mistaken_for_the_next(pair: tuple[MitBus, Device]) -> None:
    host, dev = pair
    held = None
    for cmd in ([1.0, 2.0], [3.0, 4.0], [5.0, 6.0]):  # j2 answers every command one cycle late
        host.send_torques(cmd)
        j1, j2 = dev.take(2)
        dev.answer([j1] + ([held] if held is not None else []))
        held = j2
        host.collect(time.monotonic() + SHORT)
    assert host.counters.extra["replies_written_off"] == 1  # answering, yet owing
    host.send_torques([7.0, 8.0])
    j1, j2 = dev.take(2)
    dev.answer([held, j1, j2])  # the written-off reply comes after all, then the answers to [7, 8]
    assert host.collect(time.monotonic() + WAIT) == 0
    # j2's late reply was counted as the answer to [7, 8]; the reply queued behind it is newer:
    # taken (and counted late), so the next cycle does not start one reply behind
    assert close_to(feedback_torque(host), [7.0, 8.0], host)
    assert host.counters.extra["late_replies"] == 1
    host.send_torques([9.0, 10.0])
    dev.answer(dev.take(2))
    assert host.collect(time.monotonic() + WAIT) == 0
    assert close_to(feedback_torque(host), [9.0, 10.0], host)


def ahead_cycle(host: MitBus, cmd: list[float], deadline: float = WAIT) -> int:
    """One overlapped cycle as the loop runs it: open, send the commands, then collect."""
    host.begin_cycle()
    host.send_torques(cmd)
    return host.collect(time.monotonic() + deadline)


def test_commands_ahead_the_collect_takes_the_answers_to_the_last_cycles_commands(
        ahead_pair: tuple[MitBus, Device]) -> None:
    """The answers to this cycle's commands are already queued when the collect runs (the
    device answers at once): it must still stop at the answers to the last cycle's."""
    host, dev = ahead_pair
    previous = [0.0, 0.0]  # the feedback before the first cycle: the start state, no torque
    for k in range(6):
        cmd = [1.0 + 2 * k, -2.0 - 2 * k]
        host.begin_cycle()
        host.send_torques(cmd)
        dev.answer(dev.take(2))  # answered before the host reads anything
        assert host.collect(time.monotonic() + WAIT) == 0
        assert close_to(feedback_torque(host), previous, host), (k, feedback_torque(host), previous)
        previous = cmd
    extra = host.counters.extra
    assert extra["late_replies"] == 0 and extra["replies_written_off"] == 0, extra
    assert host.counters.missing == 0


def test_commands_ahead_a_late_reply_costs_one_held_cycle_not_a_period_of_delay(
        ahead_pair: tuple[MitBus, Device]) -> None:
    host, dev = ahead_pair
    assert ahead_cycle(host, [1.0, 2.0]) == 0
    dev.answer(dev.take(2))
    assert ahead_cycle(host, [3.0, 4.0]) == 0  # reads the answers to [1, 2]
    j1, j2 = dev.take(2)
    dev.answer([j1])  # j2's answer to [3, 4] is late
    assert ahead_cycle(host, [5.0, 6.0], SHORT) == 1  # (the collect does not wait for [5, 6]'s answers)
    assert host.missing_joints() == ("j2 (id 0x2)",)
    dev.answer([j2] + dev.take(2))  # the late one, then the answers to [5, 6]
    assert ahead_cycle(host, [7.0, 8.0]) == 0
    # j2 owed the answers to [3, 4] and [5, 6]: both read, the newer is the feedback
    assert close_to(feedback_torque(host), [5.0, 6.0], host)
    dev.answer(dev.take(2))
    assert ahead_cycle(host, [9.0, 10.0]) == 0
    assert close_to(feedback_torque(host), [7.0, 8.0], host)  # one cycle behind the commands, as before
    extra = host.counters.extra
    assert extra["late_replies"] == 0 and extra["replies_written_off"] == 0, extra
    assert host.counters.missing == 1


def test_commands_ahead_a_lost_reply_is_written_off_and_the_order_holds(
        ahead_pair: tuple[MitBus, Device], monkeypatch: pytest.MonkeyPatch) -> None:
    import drivers.mit.drive as drive

    monkeypatch.setattr(drive, "LOST_AFTER_S", math.inf)  # realtime: the deadlines-in-a-row rule
    host, dev = ahead_pair
    ahead_cycle(host, [1.0, 2.0])
    j1, _lost = dev.take(2)
    dev.answer([j1])
    assert ahead_cycle(host, [3.0, 4.0], SHORT) == 1
    sent = [3.0, 4.0]
    for n in range(drive.LOST_AFTER + 2):
        dev.answer(dev.take(2))
        cmd = [5.0 + 2 * n, 6.0 + 2 * n]
        assert ahead_cycle(host, cmd, SHORT) == 0  # j2 answers, owing one reply it will never send
        assert close_to(feedback_torque(host), sent, host), (n, feedback_torque(host), sent)
        sent = cmd
    extra = host.counters.extra
    assert extra["replies_written_off"] == 1 and extra["late_replies"] == 0, extra


def test_a_loop_refuses_a_command_lag_its_bus_does_not_follow() -> None:
    """ControlLoop sends through a TorqueOut (hil/torque_out.py), which refuses the mismatch."""
    from hil.torque_out import TorqueOut

    raw = can.Bus(interface="virtual", channel=f"mit-lag-{uuid.uuid4().hex}")
    try:
        bus = MitBus(raw, [MitMotor("j1", 1, AK80_9)], name="can7")
        with pytest.raises(ValueError, match="can7.*commands_ahead is False"):
            TorqueOut([bus], [np.array([0])], (1,))
        with pytest.raises(ValueError, match="one 0 or 1 per bus"):
            TorqueOut([bus], [np.array([0])], (0, 1))
    finally:
        raw.shutdown()


def test_commands_ahead_an_unsent_command_makes_the_next_cycles_feedback_stale(
        refusing_ahead_pair: tuple[MitBus, Device], monkeypatch: pytest.MonkeyPatch) -> None:
    """The command that could not go out was due to be answered at the next collect: that
    collect has nothing new from the motor, so it is missing there (not in the cycle of the
    failed send, whose feedback answers the commands before)."""
    host, dev = refusing_ahead_pair
    assert ahead_cycle(host, [1.0, 2.0]) == 0
    dev.answer(dev.take(2))
    monkeypatch.setattr(RefusingBus, "refuse_id", 2)  # the next frame to j2 (then the bus takes all again)
    assert ahead_cycle(host, [3.0, 4.0]) == 0  # the answers to [1, 2]; j2's [4] never left
    assert host.counters.extra["tx_errors"] == 1
    assert close_to(feedback_torque(host), [1.0, 2.0], host)
    dev.answer(dev.take(1))  # j1's answer to [3]
    assert ahead_cycle(host, [5.0, 6.0], SHORT) == 1  # j2 owes nothing, and has nothing new
    assert host.missing_joints() == ("j2 (id 0x2)",)
    dev.answer(dev.take(2))
    assert ahead_cycle(host, [7.0, 8.0]) == 0
    assert close_to(feedback_torque(host), [5.0, 6.0], host)
    assert host.counters.extra["replies_written_off"] == 0 and host.counters.extra["late_replies"] == 0
