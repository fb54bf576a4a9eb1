"""The realtime CiA 402 plant's compiled serving loop (virtual_bus/cia402_server.py) answers as
the Python way would, bit for bit.

A live run: a real realtime hub (thread), the emulator serving its HubBus from a thread with the
compiled loop, and the host's Cia402Bus on another HubBus: configured and enabled over SDO and
NMT (the Python way), then cycles of SYNC, answers and commands (with idle gaps), then stopped
(a controlword that leaves OPERATION ENABLED: back to Python). Everything the emulator did is
noted with its wall time: the compiled loop's own trace, and the frames and drive timers of its
Python way. Replayed through a second emulator that has no compiled loop (its bus has no raw
receiver), at the same times, every frame it sends must be the same bytes and the arm the same
state.
"""
from __future__ import annotations

import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.cia402 import Cia402Bus
from hil.buses import cia402_joints, device_group, group_joints
from hil.config import load_config
from hil.plant_main import build_plant
from tests.conftest import CONFIGS
from tests.test_mit_realtime_emulator import Capture  # no raw receiver: the Python way only
from virtual_bus import arm_native
from virtual_bus.bus import HubBus
from virtual_bus.cia402_server import CompiledCiaServer
from virtual_bus.emulator import (
    SYNC_ANSWER_MAX_LAG_PERIODS,
    DriveFaultEvent,
    EmulatedBus,
    Emulator,
    SilenceableBus,
)
from virtual_bus.hub import Hub, read_hub_stats

from _cia402_rig import serving, virtual_pair

pytestmark = pytest.mark.skipif(not arm_native.available(), reason="the compiled plant loops are not built")

CONFIG = CONFIGS / "arm3dof.toml"
CYCLES = 400
PERIOD = 1e-3
ANSWER_DELAY = 50e-6
WAIT = 5.0


def emulator(bus: can.BusABC, faults: tuple[DriveFaultEvent, ...]) -> Emulator:
    cfg = load_config(CONFIG)
    group = group_joints(cfg)[0]
    tx = SilenceableBus(bus)
    eb = EmulatedBus(bus=bus, group=device_group(group, tx, lockstep=False, answer_delay_s=ANSWER_DELAY),
                     indices=group.indices, silencer=tx)
    return Emulator(build_plant(cfg.scenario), [eb], clock="realtime", period_s=PERIOD, faults=faults)


def noted(emu: Emulator, events: list[tuple]) -> None:
    """Note the Python way's frames, drive timers and idle catch-ups with their times (wrapping them)."""
    handle, idle, poll = emu.handle, emu._idle, emu.buses[0].group.poll

    def handle_noted(eb: EmulatedBus, msg: can.Message, now: float) -> None:
        events.append((now, "frame", bytes(msg.data), msg.arbitration_id, msg.timestamp))
        handle(eb, msg, now)

    def idle_noted(now: float) -> None:
        events.append((now, "idle"))
        idle(now)

    def poll_noted(now: float) -> float:
        events.append((now, "poll"))
        return poll(now)

    emu.handle, emu._idle = handle_noted, idle_noted  # type: ignore[method-assign]
    emu.buses[0].group.poll = poll_noted  # type: ignore[method-assign]


def listen(bus: HubBus, ids: set[int], into: list[bytes], done: threading.Event) -> None:
    """Keep the data of every frame with one of `ids` until the frame 0x7FF (own frames come back)."""
    while (msg := bus.recv(WAIT)) is not None and msg.arbitration_id != 0x7FF:
        if msg.arbitration_id in ids:
            into.append(bytes(msg.data))
    done.set()


#: none, or joint2 faulting mid-run (EMCY 0x2310): the cycle it falls in is the Python way's, and the
#: drive stays out of the steady state after
FAULTS = {"no fault": (), "a drive fault": (DriveFaultEvent(at_s=0.15, index=1, code=0x2310),)}


@pytest.mark.parametrize("faults", FAULTS.values(), ids=FAULTS.keys())
def test_the_compiled_loop_answers_as_the_python_way_would(sock_dir: Path, faults: tuple[DriveFaultEvent, ...]) -> None:
    sock = str(sock_dir / "can0.sock")
    cfg = load_config(CONFIG)
    joints = cia402_joints(group_joints(cfg)[0])
    received: list[bytes] = []
    with Hub(sock, timing="realtime"):
        dev, host_bus = HubBus(sock, name="plant"), HubBus(sock, name="host")
        listener = HubBus(sock, name="listener", receive_own_messages=True)  # the wire, in its order
        try:
            live = emulator(dev, faults)
            server = CompiledCiaServer.build(live, PERIOD, SYNC_ANSWER_MAX_LAG_PERIODS, trace_rows=8 * CYCLES)
            assert server is not None
            live._compiled_server = lambda: server  # type: ignore[method-assign]
            events: list[tuple] = []
            noted(live, events)
            host = Cia402Bus(host_bus, joints, name="can0", sync_counter=10)
            sent_by_drives = {base + j.node_id for j in joints for base in (0x80, 0x180, 0x280, 0x580, 0x700)}
            heard = threading.Event()
            listening = threading.Thread(target=listen, args=(listener, sent_by_drives, received, heard), daemon=True)
            listening.start()
            with serving(live):
                host.start(timeout=5.0)
                for k in range(CYCLES):
                    host.begin_cycle()
                    assert host.collect(time.monotonic() + 0.5) == 0, f"cycle {k}: answers missing"
                    host.send_torques(np.array([0.5 * np.sin(0.01 * k + j) for j in range(3)]))
                    if k % 7 == 0:
                        time.sleep(1.5e-3)  # an idle gap: a SYNC that finds the arm a period behind
                host.stop()
                deadline = time.monotonic() + 2.0
                while live.buses[0].group.enabled().any() and time.monotonic() < deadline:
                    host_bus.recv(0.01)  # until the emulator took the stop (the Python way)
            listener.send(can.Message(arbitration_id=0x7FF, is_extended_id=False))  # the end, for the listener
            heard.wait(WAIT)
            # the emulator is stopped; its last frames may still have been on their way through the hub
            # until the end frame, queued after them, came back: only now is its tx count final
            plant = {c["name"]: c for c in read_hub_stats(sock)["clients"]}["plant"]
        finally:
            dev.shutdown()
            host_bus.shutdown()
            listener.shutdown()
    compiled = server.trace()
    syncs = sum(can_id == 0x80 for _, _, can_id, _ in compiled)
    least = 50 if faults else CYCLES // 2  # a faulted drive leaves the cycles after to the Python way
    assert syncs > least, f"the compiled loop answered only {syncs} of {CYCLES} SYNCs"
    assert len(live.fired) == len(faults)
    assert not live.buses[0].group.enabled().any(), "the stop was not taken"

    replay_bus = Capture()
    replay = emulator(replay_bus, faults)
    eb = replay.buses[0]
    trace = [(now, "frame", data, can_id, stamp) for now, data, can_id, stamp in compiled]
    for event in sorted(events + trace, key=lambda e: e[0]):
        now, kind = event[0], event[1]
        if kind == "frame":
            msg = can.Message(arbitration_id=event[3], data=event[2], is_extended_id=False, timestamp=event[4])
            replay.handle(eb, msg, now)
        elif kind == "idle":
            replay._idle(now)
        else:
            replay._drives_due = eb.group.poll(now)
    assert plant["ready_stamped"] > 3 * syncs  # the compiled loop's TPDOs carry their ready time
    assert len(received) == plant["tx"]
    assert replay_bus.sent == received
    assert replay.plant.t == live.plant.t
    assert bytes(replay.plant.q.data) == bytes(live.plant.q.data) and bytes(replay.plant.dq.data) == bytes(live.plant.dq.data)
    assert replay.stats.triggers == live.stats.triggers and replay.stats.frames == live.stats.frames
    assert replay.fired == live.fired


def test_only_controlwords_that_keep_operation_enabled_are_served() -> None:
    """The loop hands a SYNC back to Python when a latched controlword would leave OPERATION
    ENABLED: its table is the FSA's own transition, for every controlword."""
    from drivers.cia402.statemachine import State402, device_transition
    from virtual_bus.cia402_server import keeps_enabled

    keeps = keeps_enabled()
    assert keeps.shape == (0x10000,) and keeps.dtype == np.uint8
    assert keeps[0x000F] and keeps[0x001F]  # enable operation (bit 4: no meaning in CST)
    assert not keeps[0x0006] and not keeps[0x0007] and not keeps[0x0000] and not keeps[0x0002]  # shutdown, switch on,
    # disable voltage, quick stop
    enabled = State402.OPERATION_ENABLED
    for cw in range(0, 0x10000, 97):
        assert bool(keeps[cw]) == (device_transition(enabled, cw, cw) == enabled), hex(cw)


def test_the_loop_is_only_built_where_it_applies() -> None:
    """A bus it cannot read itself (no raw receiver: python-can's virtual bus, the capture):
    the Python way."""
    assert CompiledCiaServer.build(emulator(Capture(), ()), PERIOD, SYNC_ANSWER_MAX_LAG_PERIODS) is None
    for _host, device in virtual_pair():
        assert CompiledCiaServer.build(emulator(device, ()), PERIOD, SYNC_ANSWER_MAX_LAG_PERIODS) is None


def test_hil_plant_server_0_serves_the_python_way(sock_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The comparisons' switch: the emulator asks for no compiled loop (the same frames, bit for bit)."""
    sock = str(sock_dir / "can0.sock")
    with Hub(sock, timing="realtime"):
        dev = HubBus(sock, name="plant")
        try:
            emu = emulator(dev, ())
            assert isinstance(emu._compiled_server(), CompiledCiaServer)
            monkeypatch.setenv("HIL_PLANT_SERVER", "0")
            assert emu._compiled_server() is None
        finally:
            dev.shutdown()
