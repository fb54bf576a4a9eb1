"""A loop behind its schedule does not queue MIT commands behind unanswered ones
(drivers.mit.accounting, "Behind schedule"): held a cycle, the motor keeps its last command, the
owed answers have the wire, and the held motor's next feedback is stale, not a period late.

Back to back on a python-can virtual bus, the emulated motors fed frame by frame by the test
(tests.test_mit_realtime.Device), so which frame is owed, held or answered is exact.
"""
from __future__ import annotations

import time
from typing import Iterator

import can
import numpy as np
import pytest

from drivers.mit import MitBus
from hil.torque_out import TorqueOut
from tests.test_mit_realtime import SHORT, WAIT, Device, close_to, feedback_torque, open_pair


@pytest.fixture
def ahead_pair() -> Iterator[tuple[MitBus, Device]]:
    yield from open_pair(commands_ahead=True)


def no_more_frames(dev: Device) -> bool:
    """Nothing else reached the motors (a virtual bus delivers at send: nothing is in flight)."""
    return dev.bus.recv(0.0) is None


def deadline(host: MitBus, cmd: list[float], *, behind: bool) -> None:
    """A deadline of the overlapped schedule: open the cycle, send what the last compute prepared."""
    host.begin_cycle()
    host.prepare_torques(cmd)
    host.send_prepared(behind=behind)


def test_behind_a_motor_that_owes_gets_no_command_and_its_next_feedback_is_stale(
        ahead_pair: tuple[MitBus, Device]) -> None:
    host, dev = ahead_pair
    deadline(host, [1.0, 2.0], behind=False)
    dev.answer(dev.take(2))
    deadline(host, [3.0, 4.0], behind=False)
    assert host.collect(time.monotonic() + WAIT) == 0  # the answers to [1, 2]
    j1, j2 = dev.take(2)
    dev.answer([j1])  # j2's answer to [4] is late: the backlog

    deadline(host, [5.0, 6.0], behind=True)
    (only,) = dev.take(1)
    assert only.arbitration_id == 1 and no_more_frames(dev), "j2 owes: its command waits"
    assert host.counters.extra["commands_held"] == 1
    dev.answer([j2, only])  # the owed answer, then j1's to [5]
    assert host.collect(time.monotonic() + WAIT) == 0
    assert close_to(feedback_torque(host), [3.0, 4.0], host)  # the answers to the last cycle's commands

    deadline(host, [7.0, 8.0], behind=False)  # on schedule again: both go out
    dev.answer(dev.take(2))
    assert host.collect(time.monotonic() + SHORT) == 1  # j2 got no command last cycle: nothing new
    assert host.missing_joints() == ("j2 (id 0x2)",)
    assert close_to(feedback_torque(host), [5.0, 4.0], host)  # j2 still held 4 N·m: its state is that of [4]
    deadline(host, [9.0, 10.0], behind=False)
    dev.answer(dev.take(2))
    assert host.collect(time.monotonic() + WAIT) == 0
    assert close_to(feedback_torque(host), [7.0, 8.0], host)  # back to one cycle behind the commands
    extra = host.counters.extra
    assert extra["commands_held"] == 1 and extra["late_replies"] == 0 and extra["replies_written_off"] == 0, extra
    assert host.counters.missing == 1


def sent(dev: Device) -> list[can.Message]:
    """The frames that reached the motors at the last deadline (at least one)."""
    frames = dev.take(1)
    while (msg := dev.bus.recv(0.0)) is not None:
        frames.append(msg)
    return frames


def ids(frames: list[can.Message]) -> list[int]:
    return sorted(m.arbitration_id for m in frames)


def test_behind_a_silent_motor_still_gets_every_other_command(ahead_pair: tuple[MitBus, Device]) -> None:
    """A motor that stopped answering owes at every deadline: held at most once in a row, so
    it is not cut off from commands while the loop is behind (its watchdog, the supervisor's
    lost-feedback stop)."""
    host, dev = ahead_pair
    deadline(host, [1.0, 2.0], behind=False)
    dev.answer(dev.take(2))
    got_one = []
    for k in range(6):
        deadline(host, [3.0 + k, 4.0 + k], behind=True)
        frames = sent(dev)
        assert 1 in ids(frames)  # j1 answers every command: it never owes at a deadline
        got_one.append(2 in ids(frames))
        dev.answer([m for m in frames if m.arbitration_id == 1])  # j2 is silent
        host.collect(time.monotonic() + SHORT)
    assert got_one == [True, False, True, False, True, False], got_one
    assert host.counters.extra["commands_held"] == 3


def test_torque_out_holds_back_only_when_the_loop_is_behind(ahead_pair: tuple[MitBus, Device]) -> None:
    """One overrun is not a backlog: the loop passes ``behind`` only after two in a row
    (hil.runtime), and TorqueOut hands it to the bus that prepared its commands."""
    host, dev = ahead_pair
    out = TorqueOut([host], [np.array([0, 1])], (1,))
    host.begin_cycle()
    out.on_deadline(np.array([1.0, 2.0]))  # the first deadline: nothing prepared, sent as is
    dev.answer(dev.take(2))
    out.after_compute(np.array([3.0, 4.0]))
    host.begin_cycle()
    out.on_deadline(np.array([3.0, 4.0]))
    j1, _late = dev.take(2)
    dev.answer([j1])  # j2 owes its answer to [4]
    out.after_compute(np.array([5.0, 6.0]))
    host.begin_cycle()
    out.on_deadline(np.array([5.0, 6.0]), behind=False)  # owing, on schedule: sent all the same
    j1, _late = dev.take(2)
    assert j1.arbitration_id == 1 and no_more_frames(dev)
    dev.answer([j1])
    out.after_compute(np.array([7.0, 8.0]))
    host.begin_cycle()
    out.on_deadline(np.array([7.0, 8.0]), behind=True)
    assert ids(sent(dev)) == [1], "j2 owes two answers: its command waits"
    assert host.counters.extra["commands_held"] == 1
