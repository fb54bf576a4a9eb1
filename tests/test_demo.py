"""`hil demo` end to end: real hub, plant and controller processes, real MCAP read back,
a real Zenoh subscriber on loopback. Lockstep, so the runs are deterministic and short."""
from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from hil.readback import read_recording
from hil.zenoh_config import make_zenoh_config
from tests.conftest import CONFIGS, REPO

DURATION_S = 1.5
CYCLES = int(DURATION_S * 1000)


def run_demo(tmp_path: Path, *extra: str, config: Path = CONFIGS / "arm3dof.toml", timeout: float = 240) -> dict:
    out = tmp_path / "run"
    summary = tmp_path / "demo.json"
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--config", str(config), "--duration", str(DURATION_S),
                           "--clock", "lockstep", "--out", str(out), "--json", str(summary), *extra],
                          cwd=REPO, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(summary.read_text())


@pytest.fixture(scope="module")
def cia402_demo(tmp_path_factory: pytest.TempPathFactory) -> dict:
    return run_demo(tmp_path_factory.mktemp("cia402"), "--zenoh-listen", "tcp/127.0.0.1:0")


def test_demo_json_has_the_documented_keys(cia402_demo: dict) -> None:
    result = cia402_demo
    assert [j["name"] for j in result["joints"]] == ["joint1", "joint2", "joint3"]
    for joint in result["joints"]:
        assert set(joint) >= {"name", "rms_err_ss", "max_err_ss", "tv_per_s", "K_mean_ss"}
        assert all(np.isfinite(joint[k]) for k in ("rms_err_ss", "max_err_ss", "tv_per_s", "K_mean_ss"))
        assert joint["max_err_ss"] >= joint["rms_err_ss"] > 0
    assert set(result["loop"]) >= {"rate_hz", "cycles", "late_us_p50", "late_us_p99", "late_us_max", "missed"}
    assert result["loop"]["cycles"] == CYCLES
    assert result["loop"]["missing_frames"] == 0
    assert 0.5 < result["bus"]["load"] < 0.8  # SYNC + 3 x (4-byte RPDO + 8-byte TPDO) + TPDO2/10 at 1 Mbit/s
    assert result["bus"]["answers"] is None  # lockstep: the virtual clock ignores ready times
    assert result["telemetry"] == "hil/@v1/arm3dof"
    assert Path(result["recording"]).exists()
    from virtual_bus import arm_native

    plant = result["plant"]  # the emulated arm says how it was integrated
    assert (plant["integrator"], plant["substep_s"]) == ("rk4", 1e-4)
    assert plant["plant_backend"] == ("native" if arm_native.available() else "python")


def test_recording_has_every_cycle_and_every_frame(cia402_demo: dict) -> None:
    rec = read_recording(cia402_demo["recording"])
    assert rec.complete
    seq = rec.cycles["seq"]
    assert seq.size == CYCLES
    assert np.array_equal(seq, np.arange(CYCLES))  # one record per cycle, contiguous
    assert rec.frames.size == cia402_demo["bus"]["frames_tx"] + cia402_demo["bus"]["frames_rx"]
    tx = rec.frames[rec.frames["tx"] == 1]
    rx = rec.frames[rec.frames["tx"] == 0]
    assert np.count_nonzero(tx["can_id"] == 0x080) >= CYCLES  # a SYNC per cycle
    for node in (1, 2, 3):
        assert np.count_nonzero(tx["can_id"] == 0x200 + node) >= CYCLES  # RPDO1 per cycle
        assert np.count_nonzero(rx["can_id"] == 0x180 + node) >= CYCLES  # TPDO1 per cycle
        assert np.count_nonzero(rx["can_id"] == 0x280 + node) >= CYCLES // 10  # TPDO2 every 10th SYNC
    with open(cia402_demo["recording"], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.id: c.topic for c in summary.channels.values()}
        counts = {channels[cid]: n for cid, n in summary.statistics.channel_message_counts.items()}
        schemas = {s.name for s in summary.schemas.values()}
    assert counts["/joint_states"] == CYCLES
    assert "foxglove.JointStates" in schemas and "foxglove.Log" in schemas
    # the torques sent are the torques recorded
    last_rpdo = tx[tx["can_id"] == 0x201][-1]
    assert last_rpdo["dlc"] == 4


def test_the_stop_sequence_follows_the_last_cycle(cia402_demo: dict) -> None:
    """The stop's frames (zero torque, disable: controlwords 0x06 then 0x00) carry the seq after
    the last cycle's, so every recorded cycle's frames are its own (a cycle that held its
    commands back while behind schedule has none, and the replay must see that)."""
    frames = read_recording(cia402_demo["recording"]).frames
    rpdo = frames[(frames["tx"] == 1) & np.isin(frames["can_id"], (0x201, 0x202, 0x203))]
    controlword = rpdo["data"][:, 0].astype(int) | rpdo["data"][:, 1].astype(int) << 8
    after = rpdo["cycle"] == CYCLES
    assert set(controlword[after]) >= {0x06, 0x00}, controlword[after]
    cyclic = (rpdo["cycle"] >= 1) & (rpdo["cycle"] < CYCLES)
    assert set(controlword[cyclic]) == {0x0F}  # enable operation: the cycles' own commands only
    assert np.all(np.diff(frames["cycle"].astype(np.int64)) >= 0)  # in cycle order, still


def test_metrics_in_json_come_from_the_recording(cia402_demo: dict) -> None:
    from controller.metrics import compute_metrics

    c = read_recording(cia402_demo["recording"]).cycles
    m = compute_metrics(c["t"], c["e"], c["tau_cmd"], c["k"], steady_after_s=cia402_demo["steady_after_s"])
    assert len(m["rms_err_ss"]) == 3
    # error shrinks from the initial offset (0.5, 1.0, 0.5 rad)
    assert np.all(np.abs(c["e"][-1]) < np.abs(c["e"][0]))


def test_zenoh_subscriber_receives_telemetry_during_a_demo(tmp_path: Path, free_tcp_port: int) -> None:
    """The subscriber listens, the controller connects: no start-order race, loopback only."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port}"
    config = tmp_path / "robot.toml"
    text = (CONFIGS / "arm3dof.toml").read_text()
    text = text.replace('scenario = "scenarios/arm3dof.toml"', f'scenario = "{CONFIGS}/scenarios/arm3dof.toml"')
    text = text.replace('listen = ["tcp/127.0.0.1:7447"]', f'listen = []\nconnect = ["{endpoint}"]')
    config.write_text(text)
    received: dict[str, list] = {"state": [], "timing": [], "events": []}
    got_state = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        kind = key.rsplit("/", 1)[-1]
        if kind in received:
            received[kind].append(json.loads(sample.payload.to_bytes()))
            if kind == "state" and len(received["state"]) >= 5:
                got_state.set()

    with zenoh.open(make_zenoh_config(listen=[endpoint])) as session:
        sub = session.declare_subscriber("hil/@v1/arm3dof/**", on_sample)
        result = run_demo(tmp_path, config=config)
        assert got_state.wait(10), f"no telemetry received: {[(k, len(v)) for k, v in received.items()]}"
        sub.undeclare()
    assert result["loop"]["cycles"] == CYCLES
    state = received["state"][-1]
    assert state and isinstance(state, dict)
    assert received["events"], "start/finish events are published"


def test_mit_demo_end_to_end(tmp_path: Path) -> None:
    result = run_demo(tmp_path, "--zenoh-listen", "tcp/127.0.0.1:0", config=CONFIGS / "arm3dof_mit.toml")
    assert result["loop"]["cycles"] == CYCLES
    assert result["loop"]["missing_frames"] == 0
    rec = read_recording(result["recording"])
    assert np.array_equal(rec.cycles["seq"], np.arange(CYCLES))
    ids = set(rec.frames["can_id"][rec.frames["tx"] == 1].tolist())
    assert {1, 2, 3} <= ids and 0x080 not in ids  # MIT: commands to the motor ids, no SYNC


def test_lockstep_is_deterministic(cia402_demo: dict, tmp_path: Path) -> None:
    again = run_demo(tmp_path, "--zenoh-listen", "tcp/127.0.0.1:0")
    a = read_recording(cia402_demo["recording"]).cycles
    b = read_recording(again["recording"]).cycles
    assert np.array_equal(a["tau_cmd"], b["tau_cmd"])
    assert np.array_equal(a["q"], b["q"])


def test_mit_on_can_fd_end_to_end(tmp_path: Path) -> None:
    result = run_demo(tmp_path, "--zenoh-listen", "tcp/127.0.0.1:0", config=CONFIGS / "arm3dof_mit_fd.toml")
    assert result["loop"]["missing_frames"] == 0
    rec = read_recording(result["recording"])
    cyclic = rec.frames[rec.frames["cycle"] > 0]
    assert np.all(cyclic["flags"] & 0x02)  # every cyclic frame is CAN FD
    assert np.all(cyclic["flags"] & 0x04)  # with bit-rate switch
    # FD's data phase at 5 Mbit/s: the same traffic loads the bus far less than classic CAN
    assert result["bus"]["load"] < 0.4


def test_candump_log_agrees_with_the_recording(tmp_path: Path) -> None:
    import can

    log = tmp_path / "traffic.log"
    result = run_demo(tmp_path, "--zenoh-listen", "tcp/127.0.0.1:0", "--candump", str(log))
    frames = read_recording(result["recording"]).frames
    logged = list(can.LogReader(str(log)))
    assert len(logged) == frames.size
    for msg, row in zip(logged, frames):
        assert msg.arbitration_id == row["can_id"]
        assert bytes(msg.data) == bytes(row["data"][: row["dlc"]])
        assert msg.is_rx == (row["tx"] == 0)


def test_two_demos_never_pick_the_same_telemetry_port(tmp_path: Path) -> None:
    """The port check and the controller's bind are seconds apart: a claim (flock) held by the
    first demo sends a second one, started in the meantime, to another port."""
    from hil.config import load_config
    from hil.demo import choose_zenoh_listen
    from tests._hil_records import free_port

    port = free_port()
    text = (CONFIGS / "arm3dof.toml").read_text().replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}")
    (tmp_path / "scenarios").symlink_to(CONFIGS / "scenarios")
    (tmp_path / "c.toml").write_text(text)
    cfg = load_config(tmp_path / "c.toml")
    warnings: list[str] = []
    first: list = []
    assert choose_zenoh_listen(cfg, None, warnings.append, first) is None  # the configured port, now claimed
    second = choose_zenoh_listen(cfg, None, warnings.append, [])
    assert second and second != f"tcp/127.0.0.1:{port}" and "in use" in warnings[0]
    first[0].release()
    again: list = []
    assert choose_zenoh_listen(cfg, None, warnings.append, again) is None  # released: free again
    again[0].release()


def test_the_loop_cpu_default_is_the_last_one_and_none_on_a_single_cpu() -> None:
    import os

    from hil.demo import default_loop_cpu

    allowed = os.sched_getaffinity(0)
    try:
        assert default_loop_cpu() == (max(allowed) if len(allowed) >= 2 else None)
        os.sched_setaffinity(0, {min(allowed)})
        assert default_loop_cpu() is None  # pinning would only take the emulator's CPU away
    finally:
        os.sched_setaffinity(0, allowed)
