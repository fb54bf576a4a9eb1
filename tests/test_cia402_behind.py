"""A loop behind its schedule holds a CiA 402 cycle's RPDOs back (Cia402Bus.send_torques): the
drives keep the command they latched a period more, the SYNC and the answers still go out, and
the wire gains the RPDOs' time at once instead of draining a backlog by the period's slack.

The host's Cia402Bus against the emulated drives on a python-can virtual bus (every frame the
host sends is recorded by its frame sink), and the realtime demo (real hub, plant and
controller processes) with the hub holding the wire now and then, its recording replayed.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest

from drivers.cia402 import Cia402Bus
from hil.readback import read_recording
from hil.replay import replay
from hil.torque_out import TorqueOut
from tests.conftest import CONFIGS
from tests.test_mit_realtime import open_pair
from tests.test_mit_realtime_demo import demo
from virtual_bus.cia402_device import Cia402DeviceGroup

from _cia402_rig import SCALINGS, DeviceRunner, make_joints, plant_formula, virtual_pair

RPDO1 = (0x201, 0x202, 0x203)


@pytest.fixture
def started() -> Iterator[tuple[Cia402Bus, DeviceRunner, list[int]]]:
    """A started host bus, its drives pumped in a thread, and the ids of what the host sends."""
    for host, device in virtual_pair():
        joints = make_joints()
        sent: list[int] = []
        bus = Cia402Bus(host, joints, name="test",
                        frame_sink=lambda m, tx: sent.append(m.arbitration_id) if tx else None)
        with DeviceRunner(Cia402DeviceGroup(device, joints), device, plant_formula) as runner:
            bus.start(timeout=3.0)
            yield bus, runner, sent
            bus.stop()


def cycle(bus: Cia402Bus, sent: list[int], command: np.ndarray, *, behind: bool) -> list[int]:
    """One cycle (SYNC, fresh feedback, the commands); the ids the host sent in it."""
    sent.clear()
    bus.begin_cycle()
    assert bus.collect(time.monotonic() + 1.0) == 0  # the answers come whether or not commands do
    bus.send_torques(command, behind=behind)
    return list(sent)


def applied(command: np.ndarray) -> list[float]:
    """What the drives apply of a command: its per-mille code, back in N·m."""
    return [s.permille_to_torque(s.torque_to_permille(float(t))) for s, t in zip(SCALINGS, command)]


def test_behind_the_rpdos_are_held_once_and_the_drives_keep_their_command(started) -> None:
    bus, runner, sent = started
    first, second = np.array([0.5, -1.0, 2.0]), np.array([0.1, 0.2, 0.3])
    assert cycle(bus, sent, first, behind=False) == [0x080, *RPDO1]  # latched, applied at the next SYNC
    assert cycle(bus, sent, second, behind=True) == [0x080], "behind: the SYNC alone"
    assert bus.counters.extra["commands_held"] == 3
    runner.wait_for(lambda g: g.torques().tolist() == applied(first))
    syncs = runner.syncs
    assert cycle(bus, sent, second, behind=False) == [0x080, *RPDO1]
    runner.wait_for(lambda g: runner.syncs > syncs)  # its SYNC found nothing latched:
    assert runner.group.torques().tolist() == applied(first), "the held cycle left the command as it was"
    cycle(bus, sent, second, behind=False)
    runner.wait_for(lambda g: g.torques().tolist() == applied(second))
    # behind for good (a wire that does not catch up): every other cycle's commands still go out
    got = [cycle(bus, sent, second, behind=True) == [0x080, *RPDO1] for _ in range(6)]
    assert got == [False, True, False, True, False, True], got
    assert bus.counters.extra["commands_held"] == 12 and bus.counters.missing == 0


def test_torque_out_hands_behind_only_to_buses_that_hold(started) -> None:
    """After the compute, a CiA 402 bus holds when told the loop is behind; an MIT bus of the
    sequential schedule (no hold of its own) sends as always."""
    bus, runner, sent = started
    for mit, _dev in open_pair():
        out = TorqueOut([bus, mit], [np.array([0, 1, 2]), np.array([3, 4])], (0, 0))
        tau = np.array([0.5, -1.0, 2.0, 1.0, 2.0])
        bus.begin_cycle()
        bus.collect(time.monotonic() + 1.0)
        sent.clear()
        mit_sent = mit.counters.frames_tx
        out.after_compute(tau, behind=True)
        assert sent == [] and mit.counters.frames_tx == mit_sent + 2
        bus.begin_cycle()
        bus.collect(time.monotonic() + 1.0)
        sent.clear()
        out.after_compute(tau, behind=False)
        assert sent == list(RPDO1)
    assert bus.counters.extra["commands_held"] == 3


def held_rpdos(recording: str) -> tuple[int, list[int]]:
    """RPDO1 frames missing from the wire in the cycles after the first (it carries the
    start-up's; the stop's follow the last cycle), and the cycles missing some that did not
    follow two overruns in a row, or came right after another such cycle."""
    rec = read_recording(recording)
    tx = rec.frames[(rec.frames["tx"] == 1) & np.isin(rec.frames["can_id"], RPDO1)]
    per_cycle = np.bincount(tx["cycle"].astype(np.int64), minlength=rec.cycles.size)[1:rec.cycles.size]
    short = np.flatnonzero(per_cycle < len(RPDO1)) + 1
    overrun = rec.cycles["overrun"].astype(bool)
    unexplained = [int(k) for k in short if k < 3 or not (overrun[k - 1] and overrun[k - 2]) or k - 1 in short]
    return int(np.sum(len(RPDO1) - per_cycle[per_cycle < len(RPDO1)])), unexplained


def test_cia402_realtime_demo_holds_rpdos_only_behind_and_replays(tmp_path: Path) -> None:
    """Realtime at 1 kHz; the hub holds the wire for 3 ms before ~0.1 % of the frames, so the
    loop falls two overruns behind now and then. The RPDOs missing from the wire are exactly
    the ones counted as held, each in a cycle after two overruns and never two cycles in a
    row, and the replay, which re-derives every command frame, matches bit for bit."""
    text = (CONFIGS / "arm3dof.toml").read_text()
    path = tmp_path / "cia.toml"
    path.write_text(text.replace('scenario = "scenarios/', f'scenario = "{CONFIGS}/scenarios/', 1))
    result = demo(tmp_path, path, 3.0, "--fault", "delay:0.001,0.003", "--fault", "seed:3", clock="realtime")
    assert result["bus"]["injected"]["can0"]["delay_spikes"] > 0, result["bus"]["injected"]
    held, unexplained = held_rpdos(result["recording"])
    assert held == result["bus"]["counters"]["can0"]["extra"]["commands_held"] and not unexplained, (held, unexplained)
    assert held > 0, "no cycle fell two overruns behind: the stalls did not make a backlog"
    rep = replay(result["recording"], config=str(path))
    assert rep.identical, rep.first_divergence
    assert any(f"{held} command(s) held back" in n for n in rep.notes), rep.notes
    assert result["stop_reason"] == "NONE", (result["stop_reason"], result["stop_detail"])
