"""Arms on two buses, end to end (real hub, plant and controller processes, lockstep).

Start-up order: every bus is configured over SDO before any drive is enabled, so no enabled
joint waits at zero torque while the other bus is set up (in realtime it sagged at up to
5 rad/s before the first cycle). Control: the 6-DOF arm, split 3 + 3 over two CiA 402 buses
under the overlapped schedule, tracks with ismc_plus.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from hil.readback import read_recording
from hil.replay import replay
from tests.conftest import CONFIGS, REPO

NMT_START = 0x01
PDO_PARAMETERS = range(0x1400, 0x1C00)  # RPDO/TPDO communication and mapping objects


def run_demo(tmp_path: Path, config: str, duration_s: float) -> tuple[dict, object]:
    summary = tmp_path / "summary.json"
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--config", str(CONFIGS / config),
                           "--duration", str(duration_s), "--clock", "lockstep", "--out", str(tmp_path / "run"),
                           "--json", str(summary), "--zenoh-listen", "tcp/127.0.0.1:0"],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(summary.read_text())
    return result, read_recording(result["recording"])


def test_every_bus_is_configured_before_any_drive_is_enabled(tmp_path: Path) -> None:
    result, rec = run_demo(tmp_path, "arm3dof_2bus.toml", 0.5)
    assert result["loop"]["missing_frames"] == 0
    f = rec.frames
    tx = f["tx"] == 1
    ids = f["can_id"].astype(int)
    data = f["data"]
    sdo_index = data[:, 1].astype(int) | (data[:, 2].astype(int) << 8)
    pdo_setup = np.flatnonzero(tx & (ids >= 0x601) & (ids <= 0x67F) & np.isin(sdo_index, PDO_PARAMETERS))
    nmt_start = np.flatnonzero(tx & (ids == 0x000) & (data[:, 0] == NMT_START))
    assert set(f["bus"][pdo_setup]) == set(f["bus"][nmt_start]) == {0, 1}  # both buses set up, both started
    assert pdo_setup[-1] < nmt_start[0], "a drive was started before the other bus was configured"
    assert replay(result["recording"]).identical


def test_six_dof_arm_on_two_buses_tracks(tmp_path: Path) -> None:
    result, rec = run_demo(tmp_path, "arm6dof_2bus.toml", 3.0)
    c = rec.cycles
    steady = c["t"] >= 2.0
    rms = np.sqrt(np.mean(c["e"][steady] ** 2, axis=0))
    assert rms.shape == (6,) and np.all(rms < 0.02), rms  # ismc: 0.06-0.11 rad; ismc_plus: 0.1-8 mrad
    assert rec.metadata and result["loop"]["missing_frames"] == 0
