"""A remote gain change in a real run (hub, plant and controller processes, lockstep), and
`hil replay` of its recording: the replay applies the recorded parameters after the cycle that
applied them, so the run still replays bit for bit.

The test listens for the run's telemetry (the run connects to it), so it knows when the
command server is up without polling: the run's "start" event comes after it opened.
"""
from __future__ import annotations

import json
import queue
import subprocess
import sys
from pathlib import Path

import numpy as np
import zenoh

from hil.commands import client_zenoh_config, send_command
from hil.readback import read_recording
from hil.remote import PARAMS_EVENT
from hil.replay import replay
from hil.zenoh_config import make_zenoh_config
from tests._hil_records import free_port
from tests.conftest import CONFIGS, REPO

ROBOT = "arm3dof"


def write_config(tmp_path: Path, telemetry_port: int, listen_port: int, commands_port: int) -> Path:
    creds = tmp_path / "cmd.creds"
    creds.write_text("operator:correct-horse\n")
    creds.chmod(0o600)
    text = (CONFIGS / "arm3dof.toml").read_text()
    old = 'listen = ["tcp/127.0.0.1:7447"]'
    assert old in text
    text = text.replace(old, f'listen = ["tcp/127.0.0.1:{listen_port}"]\nconnect = ["tcp/127.0.0.1:{telemetry_port}"]')
    text += (f'\n[commands]\nenabled = true\ncredentials_file = "cmd.creds"\n'
             f'listen = ["tcp/127.0.0.1:{commands_port}"]\nwait_for_enable = true\n'
             f'[commands.gains]\nK0 = [0.5, 20.0]\n')
    (tmp_path / "scenarios").symlink_to(CONFIGS / "scenarios")
    path = tmp_path / "remote.toml"
    path.write_text(text)
    return path


def test_a_remote_gain_change_replays_bit_for_bit(tmp_path: Path) -> None:
    telemetry_port, commands_port = free_port(), free_port()
    config = write_config(tmp_path, telemetry_port, free_port(), commands_port)
    events: queue.Queue = queue.Queue()
    listener = zenoh.open(make_zenoh_config(listen=[f"tcp/127.0.0.1:{telemetry_port}"]))
    sub = listener.declare_subscriber(f"hil/@v1/{ROBOT}/events", lambda s: events.put(json.loads(s.payload.to_bytes())))
    summary = tmp_path / "demo.json"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "demo", "--config", str(config), "--duration", "2",
                             "--clock", "lockstep", "--out", str(tmp_path / "run"), "--json", str(summary)],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        while True:  # the run's "start" event: its command server is listening by then
            event = events.get(timeout=120)
            if event.get("name") == "start":
                break
        with zenoh.open(client_zenoh_config([f"tcp/127.0.0.1:{commands_port}"], "operator", "correct-horse")) as client:
            assert send_command(client, ROBOT, "enable", {"joints": [0, 1, 2]}, timeout=30)["enabled"]
            reply = send_command(client, ROBOT, "gain", {"gains": {"K0": [2.0, 3.0, 4.0]}}, timeout=30)
            assert reply["ok"] and reply["applies"] == "next cycle"
        _, err = proc.communicate(timeout=240)
        assert proc.returncode == 0, err[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        sub.undeclare()
        listener.close()

    recording = json.loads(summary.read_text())["recording"]
    rec = read_recording(recording)
    swaps = [e for e in rec.events if str(e["name"]) == PARAMS_EVENT]
    assert len(swaps) == 1 and json.loads(str(swaps[0]["message"]))["K0"] == [2.0, 3.0, 4.0]
    k = int(np.flatnonzero(rec.cycles["stamp_ns"] == swaps[0]["stamp_ns"])[0])
    assert 0 <= k < rec.cycles.size - 100  # applied early enough that the new gains shape the run

    result = replay(recording)
    assert result.identical, result.first_divergence
    assert result.cycles_compared == rec.cycles.size
    assert any("remote gain change applied" in note for note in result.notes)
