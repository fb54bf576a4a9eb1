"""hil monitor against real TelemetryPublishers on real Zenoh sessions (loopback, free ports):
in process (snapshot_once / MonitorState) and as a real `hil monitor --once --json` subprocess."""
from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh

from hil.monitor import Monitor, MonitorError, MonitorState, parse_key, render, snapshot_once
from hil.telemetry import TelemetryPublisher
from hil.zenoh_config import make_zenoh_config

from _hil_records import free_port, make_cycles

REPO = Path(__file__).resolve().parent.parent
JOINTS = ["j1", "j2", "j3"]


class Robot:
    """A publisher session listening on its own loopback port, publishing cycles in a thread
    until stopped (pacing by Event.wait, so the publisher never outruns the test's patience)."""

    def __init__(self, name: str, joints: list[str], offset: float = 0.0) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.session = zenoh.open(make_zenoh_config(listen=[self.endpoint]))
        self.tp = TelemetryPublisher(self.session, name, joints, decimation=10, bus_names=["can0"])
        self.records = make_cycles(200, len(joints))
        self.records["e"] += offset
        # joint 1 torque-limited on every cycle (the supervisor sent less than asked), others not
        self.records["tau_cmd"] = self.records["tau_ctrl"]
        self.records["tau_ctrl"][:, 1] = 50.0
        self.records["tau_cmd"][:, 1] = 12.0
        self.stop = threading.Event()
        self.rounds = 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.is_set():
            for start in range(0, len(self.records), 20):
                self.tp.publish_cycles(self.records[start:start + 20])
            self.tp.publish_status(stamp_ns=1, drives={"j2": {"state": "OPERATION_ENABLED", "fault": None}},
                                   buses={"can0": {"load": 0.25, "tx": 100}})
            self.tp.publish_event("error", "drive", f"round {self.rounds}", 2)
            self.rounds += 1
            self.records["seq"] += len(self.records)
            self.stop.wait(0.02)

    def __enter__(self) -> Robot:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(5)
        self.tp.close()
        self.session.close()


def _peer_config(tmp_path: Path, endpoints: list[str]) -> Path:
    """A monitor config file connecting to several robots at once (as from another machine)."""
    path = tmp_path / "monitor.json5"
    path.write_text(json.dumps({"mode": "peer", "connect": {"endpoints": endpoints}, "listen": {"endpoints": []},
                                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}))
    return path


def _check_robot(view: dict, name: str, records: np.ndarray) -> None:
    assert view["robot"] == name and view["complete"]
    assert [j["name"] for j in view["joints"]] == JOINTS
    seq = view["seq"] % len(records)
    assert seq % 10 == 0  # on the decimation grid
    row = records[seq]
    assert [j["e"] for j in view["joints"]] == row["e"].tolist()
    assert [j["k"] for j in view["joints"]] == row["k"].tolist()
    assert [j["tau_cmd"] for j in view["joints"]] == row["tau_cmd"].tolist()
    assert [j["limited"] for j in view["joints"]] == [False, True, False]
    assert view["joints"][1]["limit_hits"] >= 1 and view["joints"][0]["limit_hits"] == 0
    assert view["timing"]["cycles"] >= 1 and "overruns_total" in view["timing"]


def test_parse_key_and_state_ignore_foreign_keys():
    assert parse_key("hil/@v1/arm/drive/j1") == ("arm", "drive", "j1")
    assert parse_key("hil/@v2/arm/state") is None
    s = MonitorState()
    s.ingest("other/x", {"a": 1})
    s.ingest("hil/@v1/arm/state", {"seq": 0, "names": ["a"], "q": [1.0]})
    assert s.ignored == 1 and s.robots() == ["arm"] and s.robots(complete_only=True) == []
    assert not s.wait_for(lambda st: bool(st.robots(complete_only=True)), 0.05)


def test_snapshot_in_process_one_robot():
    with Robot("arm", JOINTS) as robot:
        snap = snapshot_once(robot="arm", connect=robot.endpoint, timeout=10)
    assert list(snap["robots"]) == ["arm"]
    view = snap["robots"]["arm"]
    _check_robot(view, "arm", robot.records)
    render(snap)  # the dashboard renders the same snapshot


def test_events_drives_and_buses_reach_the_monitor():
    with Robot("arm", JOINTS) as robot, Monitor(robot="arm", connect=robot.endpoint) as mon:
        assert mon.state.wait_for(lambda s: (v := s.snapshot()["robots"].get("arm")) is not None
                                  and v["events"] and v["buses"] and v["drives"], 10)
        view = mon.state.snapshot()["robots"]["arm"]
    assert view["events"][-1]["level_name"] == "ERROR" and view["events"][-1]["message"].startswith("round ")
    assert view["buses"]["can0"]["load"] == 0.25
    assert view["drives"]["j2"]["state"] == "OPERATION_ENABLED"
    assert view["joints"][1]["drive"]["state"] == "OPERATION_ENABLED"


def test_nothing_arrives_is_a_clear_error():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    quiet = zenoh.open(make_zenoh_config(listen=[endpoint]))
    try:
        with pytest.raises(MonitorError, match=r"hil/@v1/arm/\*\*.*within 0.3 s"):
            snapshot_once(robot="arm", connect=endpoint, timeout=0.3)
    finally:
        quiet.close()


def _run_monitor(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", "monitor", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=60)


def test_cli_once_json_one_robot():
    with Robot("arm", JOINTS) as robot:
        proc = _run_monitor("--connect", robot.endpoint, "--robot", "arm", "--once", "--json", "--timeout", "15")
    assert proc.returncode == 0, proc.stderr
    snap = json.loads(proc.stdout)
    _check_robot(snap["robots"]["arm"], "arm", robot.records)
    assert snap["selector"] == "hil/@v1/arm/**"


def test_two_robots_under_one_monitor(tmp_path):
    with Robot("left", JOINTS) as left, Robot("right", JOINTS, offset=10.0) as right:
        config = _peer_config(tmp_path, [left.endpoint, right.endpoint])
        snap_in = snapshot_once(robot="all", zenoh_config=str(config), timeout=10, min_robots=2)
        proc = _run_monitor("--zenoh-config", str(config), "--robot", "all", "--once", "--json",
                            "--min-robots", "2", "--timeout", "15")
    assert proc.returncode == 0, proc.stderr
    for snap in (snap_in, json.loads(proc.stdout)):
        assert sorted(snap["robots"]) == ["left", "right"]
        _check_robot(snap["robots"]["left"], "left", left.records)
        _check_robot(snap["robots"]["right"], "right", right.records)
        # the offset proves the two streams were not mixed up
        assert snap["robots"]["right"]["joints"][0]["e"] > 5 > snap["robots"]["left"]["joints"][0]["e"]


def test_cli_once_times_out_with_a_clear_message():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    quiet = zenoh.open(make_zenoh_config(listen=[endpoint]))
    try:
        proc = _run_monitor("--connect", endpoint, "--once", "--json", "--timeout", "0.5")
    finally:
        quiet.close()
    assert proc.returncode != 0 and proc.stdout == ""
    assert "hil monitor: error: no complete telemetry" in proc.stderr and endpoint in proc.stderr
