"""The emulated MIT motors' compiled way (virtual_bus/_mit_native.cpp) against their Python way.

Two groups of the same motors, one compiled and one in Python, each on its own real hub (virtual
timing) with a real HubBus on both sides, get the same frames and the same arm states: every reply
that reaches the host must be the same bytes, and the motors' state, torques and counters the same
numbers, bit for bit. The frames cover plain commands over the whole code range, special frames,
faults, commands outside motor mode and frames of another length (those take the Python way in
both groups, on the same state).
"""
from __future__ import annotations

import random
from pathlib import Path
from typing import Iterator

import can
import numpy as np
import pytest

from drivers.mit import MitMotor, MitSpecial, ReplyFlavour, model, special_frame
from drivers.mit.codec import pack_command_uints
from virtual_bus import mit_rows
from virtual_bus.bus import HubBus
from virtual_bus.emulator_types import SilenceableBus
from virtual_bus.hub import Hub
from virtual_bus.mit_device import MitDeviceGroup

pytestmark = pytest.mark.skipif(mit_rows._mit_native is None, reason="virtual_bus._mit_native is not built")

WAIT = 2.0


def motors(flavour: ReplyFlavour) -> list[MitMotor]:
    ranges = model("DM4310" if flavour is ReplyFlavour.DAMIAO else "AK80-9").ranges
    return [MitMotor("j1", 1, ranges), MitMotor("j2", 2, model("AK70-10").ranges, gear_ratio=2.0, direction=-1),
            MitMotor("j3", 3, ranges, gear_ratio=4.0, direction=-1, master_id=0x10)]


class Side:
    """One group on its own hub, and the host's bus there, which receives the replies."""

    def __init__(self, path: Path, group_motors: list[MitMotor], *, native: bool, fd: bool, **kwargs) -> None:
        self.hub = Hub(str(path), timing="virtual", fd=fd).start()
        self.dev = HubBus(str(path), name="plant", fd=fd)
        self.host = HubBus(str(path), name="host", fd=fd)
        self.tx = SilenceableBus(self.dev)
        self.group = MitDeviceGroup(self.tx, group_motors, native=native, **kwargs)

    def send(self, msg: can.Message, now: float) -> bool:
        return self.group.handle(msg, now)

    def reply(self) -> can.Message:
        msg = self.host.recv(WAIT)
        assert msg is not None, "no reply within the timeout"
        return msg

    def close(self) -> None:
        self.group.close()
        self.dev.shutdown()
        self.host.shutdown()
        self.hub.stop()


@pytest.fixture
def sides(sock_dir: Path, request: pytest.FixtureRequest) -> Iterator[tuple[Side, Side]]:
    flavour, length, fd = request.param
    kwargs = dict(reply_flavour=flavour, reply_length=length, watchdog_s=0.0, temperature_c=31.6)
    pair = (Side(sock_dir / "c.sock", motors(flavour), native=True, fd=fd, **kwargs),
            Side(sock_dir / "p.sock", motors(flavour), native=False, fd=fd, **kwargs))
    try:
        yield pair
    finally:
        for side in pair:
            side.close()


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bytes(np.ascontiguousarray(a, dtype=float).data) == \
        bytes(np.ascontiguousarray(b, dtype=float).data)


def random_command(rng: random.Random) -> bytes:
    extreme = rng.random() < 0.2  # the ends of the code ranges too
    pick = (lambda bits: rng.choice((0, (1 << bits) - 1))) if extreme else (lambda bits: rng.randrange(1 << bits))
    data = pack_command_uints(pick(16), pick(12), pick(12), pick(12), pick(12))
    return data if data[:7] != b"\xff" * 7 else b"\x00" + data[1:]


CASES = [(ReplyFlavour.CUBEMARS, 6, False), (ReplyFlavour.CUBEMARS, 8, False), (ReplyFlavour.DAMIAO, 8, True)]


@pytest.mark.parametrize("sides", CASES, indirect=True, ids=["cubemars6", "cubemars8", "damiao8-fd"])
def test_compiled_and_python_ways_give_the_same_bytes_and_state(sides: tuple[Side, Side]) -> None:
    compiled, python = sides
    assert compiled.group.compiled and not python.group.compiled
    rng = random.Random(7)
    fd = compiled.dev._fd
    ids = [m.motor_id for m in compiled.group.motors]
    limits = [m.ranges.p_max / m.gear_ratio for m in compiled.group.motors]
    answered = 0
    for step in range(600):
        now = 1.0 + 1e-4 * step
        if step % 7 == 0:  # the arm moves: within and (clamped) beyond the reply ranges
            q = np.array([rng.uniform(-1.2, 1.2) * lim for lim in limits])
            dq = np.array([rng.uniform(-60.0, 60.0) for _ in limits])
            for side in sides:
                side.group.set_state(q, dq)
        roll = rng.random()
        motor = rng.choice(ids)
        if step < 3:
            data = special_frame(MitSpecial.ENTER_MOTOR_MODE)
            motor = ids[step]
        elif roll < 0.03:
            data = special_frame(rng.choice([MitSpecial.ENTER_MOTOR_MODE, MitSpecial.EXIT_MOTOR_MODE,
                                             MitSpecial.SET_ZERO, MitSpecial.CLEAR_ERROR]))
        elif roll < 0.05:
            code = rng.choice([1, 2, 0])
            for side in sides:  # a fault: torque off, its code in the replies
                side.group.inject_fault(ids.index(motor), code)
            data = random_command(rng)
        elif roll < 0.06:
            data = random_command(rng)[:rng.choice([6, 7])]  # another length: ignored, no reply
        else:
            data = random_command(rng)
        msg = can.Message(arbitration_id=motor, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd)
        done = [side.send(msg, now) for side in sides]
        assert done[0] == done[1], f"step {step}: round complete {done}"
        if len(data) == 8:
            got = [side.reply() for side in sides]
            assert bytes(got[0].data) == bytes(got[1].data), f"step {step}: replies differ"
            assert (got[0].arbitration_id, got[0].is_fd, got[0].bitrate_switch) == \
                (got[1].arbitration_id, got[1].is_fd, got[1].bitrate_switch)
            answered += 1
        assert same_bits(compiled.group._m, python.group._m), f"step {step}: state differs"
        assert same_bits(compiled.group.torques(), python.group.torques()), f"step {step}: torques differ"
    counters = [side.group.counters for side in sides]
    assert counters[0].compiled > 400 and counters[1].compiled == 0
    counters[0].compiled = 0
    assert counters[0] == counters[1]
    assert counters[0].frames_tx == answered and counters[0].rounds > 50


@pytest.mark.parametrize("sides", CASES[:1], indirect=True, ids=["cubemars6"])
def test_a_silenced_motor_sends_nothing_the_compiled_way(sides: tuple[Side, Side]) -> None:
    compiled = sides[0]
    group = compiled.group
    for i in (1, 2):
        group.handle(can.Message(arbitration_id=i, data=special_frame(MitSpecial.ENTER_MOTOR_MODE),
                                 is_extended_id=False), 1.0)
        assert compiled.reply().data[0] == i
    compiled.tx.silenced.add(1)  # motor 1 lost power
    command = pack_command_uints(0x8000, 0x800, 0, 0, 0x800)
    for i in (1, 2):
        group.handle(can.Message(arbitration_id=i, data=command, is_extended_id=False), 1.1)
    assert compiled.reply().data[0] == 2  # the hub delivers in order: motor 1's reply never came
    assert group.counters.compiled == 2


def test_the_compiled_module_refuses_arrays_that_are_not_a_group() -> None:
    native = mit_rows._mit_native
    consts = np.zeros((3, native.NC))
    with pytest.raises(ValueError, match="state must have 39 values"):
        native.torques(consts, np.zeros((3, native.NF - 1)), np.zeros(3))
    with pytest.raises(ValueError, match="consts must have"):
        native.torques(np.zeros(native.NC + 1), np.zeros((1, native.NF)), np.zeros(1))
    with pytest.raises(ValueError, match="out must have 3 values"):
        native.torques(consts, np.zeros((3, native.NF)), np.zeros(2))
    with pytest.raises(ValueError, match="motor index 3"):
        native.command(consts, np.zeros((3, native.NF)), 3, bytes(8), 0.0, False, bytearray(72))
    with pytest.raises(ValueError, match="out must hold 72 bytes"):
        native.command(consts, np.zeros((3, native.NF)), 0, bytes(8), 0.0, True, bytearray(16))
