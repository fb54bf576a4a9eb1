"""`hil demo` ended by SIGTERM (a CI timeout, `kill`, systemd): the processes it started are
stopped, controller first, and the recording is finished; nothing is left running."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import zenoh

from hil.cpu_waits import children_of
from hil.readback import read_run
from hil.zenoh_config import make_zenoh_config
from tests.conftest import CONFIGS, REPO


def alive(pid: int) -> bool:
    """Whether `pid` still runs (a zombie waiting for its reaper does not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_sigterm_stops_every_process_of_the_demo_and_keeps_the_recording(tmp_path: Path, free_tcp_port: int) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port}"
    config = tmp_path / "robot.toml"  # the demo connects to this test's subscriber
    text = (CONFIGS / "arm3dof.toml").read_text()
    text = text.replace('scenario = "scenarios/arm3dof.toml"', f'scenario = "{CONFIGS}/scenarios/arm3dof.toml"')
    text = text.replace('listen = ["tcp/127.0.0.1:7447"]', f'listen = []\nconnect = ["{endpoint}"]')
    config.write_text(text)
    running = threading.Event()
    out = tmp_path / "run"
    with zenoh.open(make_zenoh_config(listen=[endpoint])) as session:
        sub = session.declare_subscriber("hil/@v1/arm3dof/state", lambda _sample: running.set())
        demo = subprocess.Popen([sys.executable, "-m", "hil.cli", "demo", "--config", str(config), "--clock", "realtime",
                                 "--duration", "60", "--out", str(out)],
                                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert running.wait(120), "the demo published no state"
            started = children_of(demo.pid)  # hub, plant, controller
            assert len(started) >= 3, started
            recorder = [c for pid in started for c in children_of(pid)]
            demo.send_signal(signal.SIGTERM)
            _, err = demo.communicate(timeout=60)
        finally:
            if demo.poll() is None:
                demo.kill()
                demo.wait()
            sub.undeclare()
    assert demo.returncode == 143, err[-2000:]
    assert "SIGTERM: the demo's processes were stopped" in err, err[-2000:]
    left = [pid for pid in started + recorder if alive(pid)]
    assert not left, f"still running after the demo ended: {left}"
    # the controller stopped as on any signal: its stop sequence ran and the recording is whole
    summary = json.loads((out / "controller.json").read_text())
    assert summary["exit_code"] == 0 and summary["loop"]["cycles"] > 0, summary
    rec = read_run(out / "run.mcap")
    assert rec.complete and len(rec.cycles) == summary["loop"]["cycles"], (rec.complete, len(rec.cycles))
    assert "stopped by signal" in [str(e["message"]) for e in rec.events]
    assert os.path.getsize(out / "run.mcap") > 0
