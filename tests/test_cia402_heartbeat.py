"""The host's consumer of its CiA 402 drives' heartbeats: the overdue rule, an active drive that
stops its heartbeat while its PDOs go on, no false timeout when the loop runs slower than the
wall in lockstep, and the config key (drivers/cia402/heartbeat.py says which clock and why)."""
from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Callable, Iterator

import can
import numpy as np
import pytest

from drivers.base import DriveLifecycle, DriveStatus
from drivers.cia402 import Cia402Bus
from drivers.cia402.codec import Od
from drivers.cia402.heartbeat import HeartbeatConsumer, HostClock
from drivers.cia402.status import heartbeat_overdue, on_heartbeat_silence
from drivers.errors import ConfigurationError
from hil.config import load_config
from hil.errors import ConfigError
from virtual_bus.cia402_device import Cia402DeviceGroup

from _cia402_rig import CONFIGS, DeviceRunner, lockstep_plant, make_joints, plant_formula, virtual_pair

MESSAGE = re.compile(r"no heartbeat on (\S+) for (\d+) ms \(heartbeat timeout (\d+) ms\)")


def _silence(status: DriveStatus) -> tuple[str, int, str, int, int]:
    """(joint, node, bus, silent ms, timeout ms) of a heartbeat-silence fault."""
    match = MESSAGE.fullmatch(status.fault_text)
    assert match, status.fault_text
    return status.joint, status.node_id, match.group(1), int(match.group(2)), int(match.group(3))


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    yield from virtual_pair()


# --- the rule, pure --------------------------------------------------------------------------


def test_overdue_only_when_silent_longer_than_the_consumer_time() -> None:
    assert not heartbeat_overdue(10.0, 10.25, 250)  # exactly the consumer time: not yet
    assert heartbeat_overdue(10.0, 10.2501, 250)
    assert not heartbeat_overdue(10.0, 10.1, 250)
    assert not heartbeat_overdue(10.0, 9.0, 250)  # heard "after" now (a clock that restarted)
    assert not heartbeat_overdue(0.0, 1e9, 0)  # 0 = off


def test_silence_faults_only_an_active_drive_and_names_joint_node_bus_and_times() -> None:
    status = DriveStatus(joint="joint1", node_id=1, lifecycle=DriveLifecycle.ACTIVE, state="OPERATION ENABLED")
    on_heartbeat_silence(status, bus="can0", silence_s=0.312, timeout_ms=300)
    assert status.fault and status.lifecycle == DriveLifecycle.FAULT
    assert status.fault_text == "no heartbeat on can0 for 312 ms (heartbeat timeout 300 ms)"
    idle = DriveStatus(joint="joint2", node_id=2, lifecycle=DriveLifecycle.INACTIVE)
    on_heartbeat_silence(idle, bus="can0", silence_s=5.0, timeout_ms=300)
    assert not idle.fault and idle.lifecycle == DriveLifecycle.INACTIVE


def test_consumer_watches_a_drive_from_its_first_heartbeat_and_reports_each_silence_once() -> None:
    consumer = HeartbeatConsumer(3, 250)  # times in binary fractions: exact boundaries
    consumer.heard(0, 0.0)
    consumer.heard(1, 0.0)
    consumer.heard(2, 0.0)
    assert consumer.overdue(1.0) == []  # not watched before start
    consumer.heard(2, 1000.0)  # drive 2 beats on through the checks below
    consumer.watch(0.0)
    consumer.heard(1, 0.125)
    assert consumer.overdue(0.25) == []
    assert consumer.overdue(0.3125) == [(0, 0.3125)]
    assert consumer.overdue(0.375) == []  # drive 0 reported already; drive 1 silent exactly 250 ms
    assert consumer.overdue(0.4375) == [(1, 0.3125)]
    consumer.heard(0, 0.5)  # beating again: watched again
    assert consumer.overdue(0.75) == [] and consumer.overdue(0.8125) == [(0, 0.3125)]
    assert all(i != 2 for i, _ in consumer.overdue(1000.0))
    assert consumer.overdue(1000.25) == [] and consumer.overdue(1000.5) == [(2, 0.5)]


def test_a_drive_that_never_beats_is_timed_out_from_the_start() -> None:
    """The host wrote its producer time itself: no heartbeat at all after start is a fault, not
    a drive nobody watches (CiA 301 alone would wait for a first heartbeat forever)."""
    consumer = HeartbeatConsumer(2, 250)
    consumer.heard(0, 0.0)
    consumer.watch(2.0)
    consumer.heard(0, 2.125)
    assert consumer.overdue(2.25) == []
    assert consumer.overdue(2.3125) == [(1, 0.3125)]  # silent since the start at 2.0
    consumer.heard(1, 2.5)  # a late first beat: monitored on like any other
    assert consumer.overdue(2.75) == [(0, 0.625)] and consumer.overdue(2.8125) == [(1, 0.3125)]


def test_lockstep_first_cycle_forgives_the_silence_before_it() -> None:
    consumer = HeartbeatConsumer(1, 250)
    consumer.heard(0, 1.0)
    consumer.watch(5.0, forgive_before=True)  # the arm's time may have stood still until now
    assert consumer.overdue(5.25) == [] and consumer.overdue(5.5) == [(0, 0.5)]


def test_off_never_times_out() -> None:
    off = HeartbeatConsumer(1, 0)
    off.heard(0, 0.0)
    off.watch(0.0)
    assert off.overdue(1e9) == []


def test_lockstep_clock_is_the_wall_until_the_first_cycle_then_one_period_per_cycle() -> None:
    wall = iter([5.0, 7.0, 100.0, 200.0])
    clock = HostClock(1e-3, wall=lambda: next(wall))
    assert not clock.counts_silence and clock.now() == 5.0
    assert clock.cycle() is True  # origin: the wall now (7.0)
    assert clock.counts_silence
    for _ in range(250):
        assert clock.cycle() is False
    assert clock.now() == pytest.approx(7.25)  # the wall (100, 200) no longer counts
    assert next(wall) == 100.0
    with pytest.raises(ConfigurationError, match="lockstep_period_s"):
        HostClock(0.0)


# --- real drives' time base: the emulated drives on the wall clock ---------------------------


class HeartbeatLog:
    """Frame sink: how many heartbeats (not boot-up messages) the host received per node."""

    def __init__(self) -> None:
        self.by_node: dict[int, int] = {}

    def __call__(self, msg: can.Message, tx: bool) -> None:
        if not tx and msg.arbitration_id & 0x780 == 0x700 and bytes(msg.data) != b"\0":
            node = msg.arbitration_id & 0x7F
            self.by_node[node] = self.by_node.get(node, 0) + 1

    def total(self) -> int:
        return sum(self.by_node.values())


def _read_until(bus: Cia402Bus, done: Callable[[], bool], limit_s: float = 5.0) -> None:
    """SDO reads (which receive every other frame too) until done(), bounded."""
    deadline = time.monotonic() + limit_s
    while not done():
        assert time.monotonic() < deadline, "condition not reached in time"
        bus.read_object(0, Od.STATUSWORD)


def _cycle_until_faulted(bus: Cia402Bus, n: int, limit_s: float = 10.0) -> int:
    """Cycle until some drive is faulted (polled, bounded); every cycle's TPDO1s must arrive."""
    deadline = time.monotonic() + limit_s
    cycles = 0
    while not any(s.fault for s in bus.statuses()):
        assert time.monotonic() < deadline, f"no drive faulted in {cycles} cycles: {bus.statuses()}"
        bus.begin_cycle()
        assert bus.collect(time.monotonic() + 1.0) == 0  # the PDOs go on
        bus.send_torques(np.zeros(n))
        cycles += 1
    return cycles


def test_active_drive_whose_heartbeat_stops_while_its_pdos_go_on_is_faulted(buses) -> None:
    host, device = buses
    joints = make_joints()
    group = Cia402DeviceGroup(device, joints)
    beats = HeartbeatLog()
    bus = Cia402Bus(host, joints, name="can7", heartbeat_ms=50, heartbeat_timeout_ms=250, frame_sink=beats)
    with DeviceRunner(group, device, plant_formula):
        bus.start(timeout=3.0)
        _read_until(bus, lambda: beats.by_node.keys() >= {1, 2, 3})  # monitored from the first beat on
        bus.write_object("j1", Od.PRODUCER_HEARTBEAT_TIME, 0, 0)  # the drive stops producing
        _cycle_until_faulted(bus, 3)
        statuses = bus.statuses()
        faulted = statuses[1]
        joint, node, bus_name, silent_ms, timeout_ms = _silence(faulted)
        assert (joint, node, bus_name, timeout_ms) == ("j1", 2, "can7", 250)
        assert silent_ms >= 250
        assert faulted.lifecycle == DriveLifecycle.FAULT and faulted.state == "OPERATION ENABLED"
        # the drives still beating were never faulted (no false timeout in the same run)
        assert [(s.fault, s.lifecycle) for s in (statuses[0], statuses[2])] == [(False, DriveLifecycle.ACTIVE)] * 2
        assert bus.counters.missing == 0
        bus.stop()


def test_drive_silent_before_the_loop_cycles_is_faulted(buses) -> None:
    """Its heartbeat stops between configure and start: the silence counts from its last beat."""
    host, device = buses
    joints = make_joints((4, 5))
    group = Cia402DeviceGroup(device, joints)
    beats = HeartbeatLog()
    bus = Cia402Bus(host, joints, name="can0", heartbeat_ms=50, heartbeat_timeout_ms=200, frame_sink=beats)
    with DeviceRunner(group, device, plant_formula):
        bus.configure(timeout=3.0)
        _read_until(bus, lambda: 4 in beats.by_node)
        bus.write_object("j0", Od.PRODUCER_HEARTBEAT_TIME, 0, 0)
        bus.start(timeout=3.0)
        _cycle_until_faulted(bus, 2)
        assert _silence(bus.statuses()[0])[:3] == ("j0", 4, "can0")
        assert not bus.statuses()[1].fault
        bus.stop()


# --- lockstep: the plant emulator's drives count the arm's time ------------------------------


def _lockstep_cycles(bus: Cia402Bus, n_cycles: int, until: Callable[[], bool] = lambda: False) -> int:
    """Run n cycles, or until a fault or until(); returns the cycles run."""
    for k in range(n_cycles):
        if until() or any(s.fault for s in bus.statuses()):
            return k
        bus.begin_cycle()
        assert bus.collect(time.monotonic() + 1.0) == 0
        bus.send_torques(np.zeros(3))
    return n_cycles


def _until_all_beat(bus: Cia402Bus, beats: HeartbeatLog) -> None:
    """Cycle until every drive has beaten: an emulated drive starts producing at its next timer
    poll, up to a second (of plant time, once the arm's time runs) after 0x1017 was written."""
    ran = _lockstep_cycles(bus, 3000, until=lambda: beats.by_node.keys() >= {1, 2, 3})
    assert ran < 3000 and beats.by_node.keys() >= {1, 2, 3}, (ran, beats.by_node, bus.statuses())


def test_lockstep_loop_slower_than_the_wall_is_no_heartbeat_timeout() -> None:
    """Between two lockstep cycles no plant time passes, so the drives send no heartbeat: a host
    busy that long (here: SDO reads for more than twice the timeout) has not missed any."""
    with lockstep_plant() as (host, _group, joints):
        beats = HeartbeatLog()
        bus = Cia402Bus(host, joints, name="can0", heartbeat_ms=50, lockstep_period_s=1e-3, frame_sink=beats)
        assert bus.heartbeat_timeout_ms == 150  # 3 x the drives' 50 ms
        bus.start(timeout=5.0)
        _until_all_beat(bus, beats)
        before = beats.total()
        assert _lockstep_cycles(bus, 200) == 200
        paused = time.monotonic()
        while time.monotonic() < paused + 0.35:
            bus.read_object(0, Od.STATUSWORD)
        assert _lockstep_cycles(bus, 400) == 400
        assert not any(s.fault for s in bus.statuses()), bus.statuses()
        assert beats.total() - before >= 3 * 11  # three drives beat every 50 cycles over the 600
        bus.stop()


def test_lockstep_heartbeat_timeout_counts_plant_time() -> None:
    """A drive that stops beating is faulted after the timeout's worth of cycles, however fast
    the loop runs: its last beat is at most one period (50 cycles) before the stop."""
    with lockstep_plant() as (host, _group, joints):
        beats = HeartbeatLog()
        bus = Cia402Bus(host, joints, name="can0", heartbeat_ms=50, heartbeat_timeout_ms=200, lockstep_period_s=1e-3,
                        frame_sink=beats)
        bus.start(timeout=5.0)
        _until_all_beat(bus, beats)
        assert _lockstep_cycles(bus, 120) == 120
        bus.write_object("joint3", Od.PRODUCER_HEARTBEAT_TIME, 0, 0)
        cycles = _lockstep_cycles(bus, 1000)
        assert 200 - 50 - 2 <= cycles <= 200 + 2, cycles
        status = bus.statuses()[2]
        joint, node, bus_name, _, timeout_ms = _silence(status)
        assert (joint, node, bus_name, timeout_ms) == ("joint3", 3, "can0", 200)
        assert [s.fault for s in bus.statuses()] == [False, False, True]
        bus.stop()


# --- the config key --------------------------------------------------------------------------


def _config(tmp_path: Path, bus_lines: str, base: str = "arm3dof.toml") -> Path:
    text = (CONFIGS / base).read_text()
    text = text.replace('scenario = "scenarios/', f'scenario = "{CONFIGS}/scenarios/', 1)
    text = text.replace("bitrate = 1000000", f"bitrate = 1000000\n{bus_lines}", 1)
    path = tmp_path / "robot.toml"
    path.write_text(text)
    return path


def test_heartbeat_timeout_comes_from_the_config(tmp_path: Path) -> None:
    from hil.buses import group_joints, host_cyclic_bus

    def host_timeout(bus_lines: str) -> int:
        cfg = load_config(_config(tmp_path, bus_lines))
        with can.Bus(interface="virtual", channel=f"cfg-{tmp_path.name}") as raw:
            return host_cyclic_bus(group_joints(cfg)[0], raw, None).heartbeat_timeout_ms

    assert load_config(CONFIGS / "arm3dof.toml").buses[0].heartbeat_timeout_ms is None
    assert host_timeout("") == 300  # unset: 3 x the 100 ms the host writes to 0x1017
    assert host_timeout("heartbeat_timeout_ms = 450") == 450
    assert host_timeout("heartbeat_timeout_ms = 0") == 0  # off


@pytest.mark.parametrize("value,words", [
    ("-1", ">= 0"),
    ("70000", "<= 65535"),
    ("100", "more than the drives' heartbeat period 100 ms"),
    ("20", "more than the drives' heartbeat period 100 ms"),
    ('"300ms"', "must be a number"),
    ("300.5", "must be an integer"),
])
def test_bad_heartbeat_timeout_is_a_config_error_naming_the_key(tmp_path: Path, value: str, words: str) -> None:
    path = _config(tmp_path, f"heartbeat_timeout_ms = {value}")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.field == "bus[0].heartbeat_timeout_ms" and words in info.value.problem, str(info.value)


def test_heartbeat_timeout_on_an_mit_bus_is_refused(tmp_path: Path) -> None:
    path = _config(tmp_path, "heartbeat_timeout_ms = 300", base="arm3dof_mit.toml")
    with pytest.raises(ConfigError, match=r"bus\[0\]\.heartbeat_timeout_ms: .*no CiA 402 drives"):
        load_config(path)


def test_bus_refuses_a_timeout_that_fires_between_heartbeats(buses) -> None:
    host, _ = buses
    with pytest.raises(ConfigurationError, match=r"bus can3: heartbeat_timeout_ms 100 must exceed .* 100 ms"):
        Cia402Bus(host, make_joints((1,)), name="can3", heartbeat_timeout_ms=100)
    with pytest.raises(ConfigurationError, match=r"bus can3: heartbeat_timeout_ms must be .* >= 0"):
        Cia402Bus(host, make_joints((1,)), name="can3", heartbeat_timeout_ms=-5)


def test_heartbeat_period_comes_from_the_config_and_sets_the_default_timeout(tmp_path: Path) -> None:
    from hil.buses import group_joints, host_cyclic_bus

    cfg = load_config(_config(tmp_path, "heartbeat_ms = 50"))
    assert cfg.buses[0].heartbeat_period_ms == 50
    with can.Bus(interface="virtual", channel=f"hb-{tmp_path.name}") as raw:
        assert host_cyclic_bus(group_joints(cfg)[0], raw, None).heartbeat_timeout_ms == 150  # 3 x 50 ms
    assert load_config(CONFIGS / "arm3dof.toml").buses[0].heartbeat_period_ms == 100


@pytest.mark.parametrize("bus_lines,field,words", [
    ("heartbeat_ms = 5", "bus[0].heartbeat_ms", ">= 10"),
    ("heartbeat_ms = 250\nheartbeat_timeout_ms = 200", "bus[0].heartbeat_timeout_ms",
     "more than the drives' heartbeat period 250 ms"),
])
def test_bad_heartbeat_period_is_a_config_error_naming_the_key(tmp_path: Path, bus_lines: str, field: str,
                                                               words: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(_config(tmp_path, bus_lines))
    assert info.value.field == field and words in info.value.problem, str(info.value)


def test_a_drive_watching_the_host_slower_than_it_beats_is_a_config_error(tmp_path: Path) -> None:
    text = _config(tmp_path, "heartbeat_ms = 400").read_text()
    assert "heartbeat_consumer_ms = 0 " in text  # joint1's line: make it watch the host every 300 ms
    (tmp_path / "robot.toml").write_text(text.replace("heartbeat_consumer_ms = 0 ", "heartbeat_consumer_ms = 300 ", 1))
    with pytest.raises(ConfigError, match=r"joint\[0\]\.heartbeat_consumer_ms: must exceed bus can0's heartbeat "
                                          r"period 400 ms"):
        load_config(tmp_path / "robot.toml")


def test_heartbeat_period_on_an_mit_bus_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"bus\[0\]\.heartbeat_ms: .*no CiA 402 drives"):
        load_config(_config(tmp_path, "heartbeat_ms = 50", base="arm3dof_mit.toml"))


def test_the_drives_beat_at_the_configured_period(tmp_path: Path) -> None:
    """End to end (lockstep demo: hub, plant, controller processes): 0x1017 = heartbeat_ms."""
    import json
    import subprocess
    import sys

    from hil.readback import read_recording
    from tests.conftest import REPO

    beats = {}
    for period in (100, 50):
        out = tmp_path / f"run{period}"
        config = _config(tmp_path, f"heartbeat_ms = {period}")
        summary = tmp_path / f"demo{period}.json"
        proc = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--config", str(config), "--clock", "lockstep",
                               "--duration", "2", "--out", str(out), "--json", str(summary),
                               "--zenoh-listen", "tcp/127.0.0.1:0"], cwd=REPO, capture_output=True, text=True,
                              timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
        frames = read_recording(json.loads(summary.read_text())["recording"]).frames
        rx = frames[(frames["tx"] == 0) & (frames["cycle"] > 0)]  # the loop's 2 s of plant time
        beats[period] = int(np.count_nonzero(rx["can_id"] == 0x701))
    assert 18 <= beats[100] <= 21 and 38 <= beats[50] <= 41, beats
