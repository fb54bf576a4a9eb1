"""The realtime MIT plant's compiled serving loop (virtual_bus/mit_server.py) answers as the
Python way would, bit for bit.

A live run: a real realtime hub (thread), the emulator serving its HubBus from a thread with the
compiled loop, and a host HubBus sending command rounds (with idle gaps, so that the arm catches
up between them). Everything the emulator did is noted with its wall time: the compiled loop's
own trace, and the frames, catch-ups and drive timers of its Python way. Replayed through a
second emulator that has no compiled loop (its bus has no raw receiver), at the same times, the
replies must be the same bytes and the arm the same state.
"""
from __future__ import annotations

import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.mit import MitSpecial, encode_command, special_frame
from hil.buses import device_group, group_joints, mit_motors
from hil.config import load_config
from hil.plant_main import build_plant
from tests.conftest import CONFIGS
from tests.test_mit_realtime_emulator import Capture  # no raw receiver: the Python way only
from virtual_bus import arm_native
from virtual_bus.bus import HubBus
from virtual_bus.emulator import CATCH_UP_AB4_PERIODS, MIT_PREDICT_MAX_S, EmulatedBus, Emulator, SilenceableBus
from virtual_bus.hub import Hub, read_hub_stats
from virtual_bus.mit_server import CompiledMitServer

from _cia402_rig import serving

pytestmark = pytest.mark.skipif(not arm_native.available(), reason="the compiled plant loops are not built")

CONFIG = CONFIGS / "arm3dof_mit.toml"
WAIT = 2.0
ROUNDS = 300


def emulator(bus: can.BusABC) -> Emulator:
    cfg = load_config(CONFIG)
    group = group_joints(cfg)[0]
    tx = SilenceableBus(bus)
    eb = EmulatedBus(bus=bus, group=device_group(group, tx, lockstep=False), indices=group.indices, silencer=tx)
    return Emulator(build_plant(cfg.scenario), [eb], clock="realtime", period_s=1e-3)


def noted(emu: Emulator, events: list[tuple[str, float, bytes, int]], tripped: threading.Event) -> None:
    """Note the Python way's frames, catch-ups and drive timers with their times (wrapping them);
    `tripped` is set once a watchdog tripped."""
    handle, idle, poll = emu.handle, emu._idle, emu.buses[0].group.poll

    def handle_noted(eb: EmulatedBus, msg: can.Message, now: float) -> None:
        events.append(("frame", now, bytes(msg.data), msg.arbitration_id))
        handle(eb, msg, now)

    def idle_noted(now: float) -> None:
        events.append(("idle", now, b"", 0))
        idle(now)

    def poll_noted(now: float) -> float:
        events.append(("poll", now, b"", 0))
        due = poll(now)
        if emu.buses[0].group.counters.watchdog_trips:
            tripped.set()
        return due

    emu.handle, emu._idle = handle_noted, idle_noted  # type: ignore[method-assign]
    emu.buses[0].group.poll = poll_noted  # type: ignore[method-assign]


def test_the_compiled_loop_answers_as_the_python_way_would(sock_dir: Path) -> None:
    sock = str(sock_dir / "can0.sock")
    motors = mit_motors(group_joints(load_config(CONFIG))[0])
    with Hub(sock, timing="realtime"):
        dev, host = HubBus(sock, name="plant"), HubBus(sock, name="host")
        try:
            live = emulator(dev)
            server = CompiledMitServer.build(live, 1e-3, CATCH_UP_AB4_PERIODS, MIT_PREDICT_MAX_S, trace_rows=8 * ROUNDS)
            assert server is not None
            live._compiled_server = lambda: server  # type: ignore[method-assign]
            events: list[tuple[str, float, bytes, int]] = []
            tripped = threading.Event()
            noted(live, events, tripped)
            replies: list[bytes] = []

            def exchange(frames: list[can.Message]) -> None:
                for msg in frames:
                    host.send(msg)
                for _ in frames:
                    reply = host.recv(WAIT)
                    assert reply is not None, "no reply within the timeout"
                    replies.append(bytes(reply.data))

            with serving(live):
                exchange([can.Message(arbitration_id=m.motor_id, data=special_frame(MitSpecial.ENTER_MOTOR_MODE),
                                      is_extended_id=False) for m in motors])
                for k in range(ROUNDS):
                    exchange([can.Message(arbitration_id=m.motor_id, is_extended_id=False, data=encode_command(
                        0.1 * np.sin(0.01 * k + j), 0.0, 30.0, 1.0, 0.5 * (j - 1), m.ranges)) for j, m in enumerate(motors)])
                    if k % 4 == 0:
                        time.sleep(1.5e-3)  # an idle gap: the arm catches up with the wall clock meanwhile
                polls_while_commanded = sum(e[0] == "poll" for e in events)
                # no command now: the watchdogs trip (the Python way: the compiled loop returns for it)
                assert tripped.wait(WAIT), "no watchdog tripped without commands"
            plant = {c["name"]: c for c in read_hub_stats(sock)["clients"]}["plant"]
        finally:
            dev.shutdown()
            host.shutdown()
    # every answer went out with its ready time (the command's end: answer_delay_s 0)
    assert plant["ready_stamped"] == plant["tx"] == len(replies)
    # the compiled loop follows the watchdogs that the commands move on: Python polls them only
    # before it first serves and when one trips, not every watchdog_s of the run
    assert polls_while_commanded <= 3, f"{polls_while_commanded} polls while commanded"
    compiled = [e for e in server.trace() if e[0] == "frame"]
    assert len(compiled) > ROUNDS, f"the compiled loop answered only {len(compiled)} of {3 * ROUNDS} commands"
    assert any(e[0] == "catch_up" for e in server.trace())

    replay_bus = Capture()
    replay = emulator(replay_bus)
    eb = replay.buses[0]
    for kind, now, data, can_id in sorted(events + server.trace(), key=lambda e: e[1]):
        if kind == "frame":
            replay.handle(eb, can.Message(arbitration_id=can_id, data=data, is_extended_id=False), now)
        elif kind in ("idle", "catch_up"):
            replay._idle(now)
        elif kind == "poll":
            eb.group.poll(now)
        else:
            replay._flush_spans()
    assert replay_bus.sent == replies
    assert replay.plant.t == live.plant.t
    assert bytes(replay.plant.q.data) == bytes(live.plant.q.data) and bytes(replay.plant.dq.data) == bytes(live.plant.dq.data)
    assert replay.stats.triggers == live.stats.triggers and replay.stats.frames == live.stats.frames
    counters = [e.buses[0].group.counters for e in (live, replay)]
    assert counters[0].frames_tx == counters[1].frames_tx == len(replies)
    assert counters[0].rounds == counters[1].rounds == ROUNDS
    assert counters[0].watchdog_trips == counters[1].watchdog_trips == len(motors)
