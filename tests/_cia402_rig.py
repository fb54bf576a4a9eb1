"""Shared rig of the CiA 402 tests: joints, a virtual python-can channel pair, and the emulated
drives pumped in a thread (DeviceRunner), stepped by hand on the caller's clock (Stepper), or
served with the arm by the plant emulator in lockstep (lockstep_plant)."""
from __future__ import annotations

import contextlib
import threading
import time
import uuid
from pathlib import Path
from typing import Callable, Iterator

import can
import numpy as np

from drivers.cia402 import Cia402Joint
from drivers.cia402 import codec
from drivers.cia402.statemachine import State402
from drivers.scaling import JointScaling
from virtual_bus.cia402_device import Cia402DeviceGroup

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
#: the arm3dof config's drives (configs/arm3dof.toml)
ARM_SCALING = JointScaling(gear_ratio=10.0, counts_per_rev=16384, rated_torque_nm=1.0)

S = State402
SCALINGS = [
    JointScaling(gear_ratio=100.0, counts_per_rev=4096, rated_torque_nm=0.5),
    JointScaling(gear_ratio=50.0, counts_per_rev=16384, rated_torque_nm=1.2),
    JointScaling(gear_ratio=9.0, counts_per_rev=1 << 17, rated_torque_nm=0.25),
]


def make_joints(node_ids=(1, 2, 3), **kw) -> list[Cia402Joint]:
    return [Cia402Joint(f"j{i}", n, SCALINGS[i % 3], **kw) for i, n in enumerate(node_ids)]


def virtual_pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """(host side, device side) of one fresh virtual channel (a test module's ``buses`` fixture)."""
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
                            self.group.on_sync(now, None, bytes(frame.data))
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
                self.group.on_sync(self.now, None, bytes(frame.data))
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


# --- the plant emulator in lockstep: the drives' timers count the arm's time -----------------


@contextlib.contextmanager
def lockstep_plant(period_s: float = 1e-3) -> Iterator[tuple[can.BusABC, Cia402DeviceGroup, list[Cia402Joint]]]:
    """(host bus, device group, joints) of the arm3dof arm behind three emulated drives, served by
    the real Emulator in lockstep in a thread: after the first SYNC with a drive enabled, the
    drives' heartbeats and watchdogs run on plant time, one period per SYNC (virtual_bus/emulator.py)."""
    from hil.plant_main import build_plant
    from hil.scenario import load_scenario
    from virtual_bus.emulator import EmulatedBus, Emulator, SilenceableBus

    plant = build_plant(load_scenario(CONFIGS / "scenarios" / "arm3dof.toml"))
    joints = [Cia402Joint(f"joint{i + 1}", i + 1, ARM_SCALING) for i in range(3)]
    pair = virtual_pair()
    host, device = next(pair)
    tx = SilenceableBus(device)
    group = Cia402DeviceGroup(tx, joints)
    emulator = Emulator(plant, [EmulatedBus(bus=device, group=group, indices=(0, 1, 2), silencer=tx)],
                        clock="lockstep", period_s=period_s)
    try:
        with serving(emulator):
            yield host, group, joints
    finally:
        next(pair, None)  # shuts both ends down


@contextlib.contextmanager
def serving(emulator) -> Iterator[list[BaseException]]:  # noqa: ANN001 - a virtual_bus.emulator.Emulator
    """Run ``emulator.run()`` in a thread; at exit stop, join and close it, and fail on anything
    it raised (the yielded list holds it as soon as it happens)."""
    errors: list[BaseException] = []

    def serve() -> None:
        try:
            emulator.run()
        except BaseException as err:  # noqa: BLE001 - surfaced below
            errors.append(err)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield errors
    finally:
        emulator.stop()
        thread.join(timeout=5)
        emulator.close()
    assert not thread.is_alive() and not errors, errors
