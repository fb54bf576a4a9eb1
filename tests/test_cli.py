"""Each piece starts alone from the `hil` command: the hub, the plant, the controller."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

from hil.procs import Child
from tests.conftest import CONFIGS, REPO


def test_bus_plant_and_run_started_one_by_one(sock_dir: Path, tmp_path: Path) -> None:
    sock = sock_dir / "can0.sock"
    hub = Child.python("hub", "hil.cli", ["bus", "--socket", str(sock), "--timing", "virtual",
                                          "--stats-json", str(tmp_path / "hub.json")], log_path=str(tmp_path / "hub.log"))
    plant = None
    try:
        assert hub.wait_line("READY", 20).endswith(str(sock))
        bus = ["--bus", f"can0=hilbus:{sock}"]
        plant = Child.python("plant", "hil.cli", ["plant", "--clock", "lockstep", "--config", str(CONFIGS / "arm3dof.toml"),
                                                  *bus], log_path=str(tmp_path / "plant.log"))
        assert plant.wait_line("READY", 60).startswith("READY plant arm3dof lockstep")
        summary = tmp_path / "run.json"
        proc = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--clock", "lockstep", "--duration", "0.5",
                               "--config", str(CONFIGS / "arm3dof.toml"), *bus, "--out", str(tmp_path / "out"),
                               "--summary-json", str(summary), "--zenoh-listen", "tcp/127.0.0.1:0"],
                              cwd=REPO, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr[-2000:]
        result = json.loads(summary.read_text())
        assert result["loop"]["cycles"] == 500 and result["loop"]["missing_frames"] == 0
    finally:
        if plant is not None:
            plant.close()
        hub.proc.send_signal(signal.SIGINT)
        assert hub.proc.wait(timeout=20) == 0
        hub.close()
    stats = json.loads((tmp_path / "hub.json").read_text())
    assert stats["frames"] > 500 * 7  # SYNC + 3 RPDO + 3 TPDO per cycle went over this hub


def test_run_without_a_hub_is_one_line_and_exit_4(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--duration", "1", "--bus",
                           f"hilbus:{tmp_path}/none.sock", "--out", str(tmp_path / "out")],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 4
    assert proc.stderr.strip().count("\n") == 0 and "no hub listening" in proc.stderr
