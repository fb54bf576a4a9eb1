"""The demo on kernel SocketCAN (vcan0/vcan1), both protocols and a two-bus robot.

The kernel here has no CAN, so the host-side test boots ../shared/vcan-vm/run (a User-Mode
Linux kernel with vcan0 and vcan1) and runs this file's `vcan` tests inside it. Where neither
a vcan interface nor that script exists, they skip with the reason.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.readback import read_recording
from tests.conftest import CONFIGS, REPO

VM_RUN = REPO.parent / "shared" / "vcan-vm" / "run"
HAVE_VCAN = Path("/sys/class/net/vcan0").exists()
vcan = pytest.mark.skipif(not HAVE_VCAN, reason="needs kernel SocketCAN vcan0 (run inside ../shared/vcan-vm/run)")


@pytest.mark.skipif(HAVE_VCAN or os.environ.get("VCAN_VM") == "1", reason="already in a kernel with vcan")
def test_vcan_suite_in_the_vm() -> None:
    if not VM_RUN.exists():
        pytest.skip(f"no vcan on this kernel and no {VM_RUN} to boot one")
    python = REPO / ".venv" / "bin" / "python"
    cmd = [str(VM_RUN), "--timeout", "900", "--", str(python), "-m", "pytest", "-q", "-p", "no:cacheprovider",
           "-m", "vcan", str(Path(__file__).resolve())]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=1000)
    tail = (proc.stdout + proc.stderr)[-4000:]
    assert proc.returncode == 0, tail
    assert " passed" in proc.stdout and "skipped" not in proc.stdout.splitlines()[-1], tail


def demo(tmp_path: Path, config: Path, *bus: str) -> dict:
    summary = tmp_path / "demo.json"
    args = [sys.executable, "-m", "hil.cli", "demo", "--config", str(config), "--clock", "lockstep", "--duration", "1",
            "--out", str(tmp_path / "run"), "--json", str(summary), "--zenoh-listen", "tcp/127.0.0.1:0"]
    for b in bus:
        args += ["--bus", b]
    proc = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(summary.read_text())


def check_run(result: dict) -> np.ndarray:
    assert result["loop"]["cycles"] == 1000
    assert result["loop"]["missing_frames"] == 0
    rec = read_recording(result["recording"])
    assert np.array_equal(rec.cycles["seq"], np.arange(1000))
    assert rec.frames.size == result["bus"]["frames_tx"] + result["bus"]["frames_rx"]
    return rec.frames


@vcan
@pytest.mark.vcan
def test_cia402_demo_on_vcan0(tmp_path: Path) -> None:
    frames = check_run(demo(tmp_path, CONFIGS / "arm3dof.toml", "socketcan:vcan0"))
    assert np.count_nonzero((frames["can_id"] == 0x080) & (frames["tx"] == 1)) >= 1000


@vcan
@pytest.mark.vcan
def test_mit_demo_on_vcan0(tmp_path: Path) -> None:
    frames = check_run(demo(tmp_path, CONFIGS / "arm3dof_mit.toml", "socketcan:vcan0"))
    assert np.count_nonzero((frames["can_id"] == 1) & (frames["tx"] == 1)) >= 1000


@vcan
@pytest.mark.vcan
def test_two_bus_robot_on_vcan0_and_vcan1(tmp_path: Path) -> None:
    result = demo(tmp_path, CONFIGS / "arm3dof_2bus.toml", "can0=socketcan:vcan0", "can1=socketcan:vcan1")
    frames = check_run(result)
    syncs = frames[(frames["can_id"] == 0x080) & (frames["tx"] == 1)]
    assert set(syncs["bus"].tolist()) == {0, 1}  # a SYNC on each bus
    assert set(result["bus"]["loads"]) == {"can0", "can1"}
