"""Fault matrix: each injected fault ends in its documented safe outcome on the emulated arm.

Real processes (hub, plant, controller), real recordings read back. Lockstep where the fault
is about logic (deterministic and fast); realtime where it is about the drives' own watchdogs
stopping the arm while the controller is frozen or dead.
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.readback import read_recording
from hil.supervisor import FLAG_TORQUE_LIMITED, StopReason
from tests.conftest import CONFIGS, REPO

#: the emulated CiA 402 drives' RPDO deadline (drivers/cia402 Cia402Joint.rpdo_watchdog_ms)
RPDO_WATCHDOG_S = 0.1


def demo(tmp_path: Path, duration: float, *faults: str, clock: str = "lockstep",
         config: Path = CONFIGS / "arm3dof.toml") -> dict:
    summary = tmp_path / "demo.json"
    args = [sys.executable, "-m", "hil.cli", "demo", "--config", str(config), "--clock", clock,
            "--duration", str(duration), "--out", str(tmp_path / "run"), "--json", str(summary),
            "--zenoh-listen", "tcp/127.0.0.1:0"]
    for f in faults:
        args += ["--fault", f]
    proc = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert summary.exists(), proc.stderr[-3000:]
    result = json.loads(summary.read_text())
    assert proc.returncode == result["exit_code"] or result["exit_code"] < 0, proc.stderr[-2000:]
    return result


def events(result: dict) -> list[tuple[int, str, str]]:
    rec = read_recording(result["recording"])
    return [(int(e["level"]), str(e["name"]), str(e["message"])) for e in rec.events]


def assert_safe_stop(result: dict, reason: StopReason, words: str) -> None:
    assert result["exit_code"] == int(reason), (result["stop_reason"], result["stop_detail"])
    assert result["stop_reason"] == reason.name
    assert words in result["stop_detail"]
    rec = read_recording(result["recording"])
    assert rec.complete  # finished on the fault path too
    assert np.all(rec.cycles["tau_cmd"][-1] == 0.0)  # the last command was zero torque
    assert any(reason.name in message for _, _, message in events(result)), events(result)
    # the arm ends held by its brakes (drives disabled by the stop sequence or by their own fault)
    assert result["plant"]["braked"] == [True, True, True]


def test_drive_fault_stops_with_drive_fault_code(tmp_path: Path) -> None:
    result = demo(tmp_path, 2.0, "drive_fault:joint2,1.0,0x2310")
    assert_safe_stop(result, StopReason.DRIVE_FAULT, "joint2")
    assert "0x2310" in result["stop_detail"]
    assert result["plant"]["faults_fired"][0]["joint"] == "joint2"
    assert 1.0 <= result["loop"]["cycles"] / 1000 < 1.2  # stopped right after the fault


def test_heartbeat_loss_stops_on_lost_feedback(tmp_path: Path) -> None:
    result = demo(tmp_path, 2.0, "heartbeat_loss:joint1,0.5")
    assert_safe_stop(result, StopReason.FEEDBACK_LOST, "no feedback from joint1 (node 1) on can0 for 20 consecutive")
    cycles = read_recording(result["recording"]).cycles
    assert cycles["missing"][-1] >= 1


def test_bus_off_detected_from_error_frames(tmp_path: Path) -> None:
    result = demo(tmp_path, 2.0, "busoff:0.5")
    assert result["exit_code"] == int(StopReason.BUS_ERROR), result["stop_detail"]
    assert "bus-off" in result["stop_detail"]
    rec = read_recording(result["recording"])
    assert rec.complete
    assert np.any(rec.frames["flags"] & 0x08)  # the error frame itself is recorded


def test_random_frame_drops_are_counted_not_fatal(tmp_path: Path) -> None:
    result = demo(tmp_path, 1.0, "drop:0.005", "seed:7")
    assert result["exit_code"] == 0, result["stop_detail"]
    assert result["loop"]["cycles"] == 1000
    assert result["loop"]["missing_frames"] > 0


def test_nan_in_the_controller_is_caught(tmp_path: Path) -> None:
    result = demo(tmp_path, 1.5, "nan:0.5")
    assert_safe_stop(result, StopReason.NON_FINITE, "non-finite")
    cycles = read_recording(result["recording"]).cycles
    assert np.isfinite(cycles["tau_cmd"]).all()  # never a NaN on the wire


def test_joint_limit_reached_stops(tmp_path: Path) -> None:
    result = demo(tmp_path, 3.0, "joint_limit:joint1,0.8")
    assert_safe_stop(result, StopReason.POSITION_LIMIT, "joint1")
    cycles = read_recording(result["recording"]).cycles
    assert cycles["q"][-1][0] > 0.8 and cycles["q"][:-1, 0].max() <= 0.8 + 1e-9


def test_torque_saturation_is_flagged_not_fatal(tmp_path: Path) -> None:
    result = demo(tmp_path, 1.0, "saturate:joint1,0.5")  # the yaw joint: no gravity to lose
    assert result["exit_code"] == 0
    cycles = read_recording(result["recording"]).cycles
    assert np.abs(cycles["tau_cmd"][:, 0]).max() <= 0.5
    assert np.any(cycles["flags"] & FLAG_TORQUE_LIMITED)
    assert any("saturated" in m for _, _, m in events(result))


def test_unknown_fault_kind_is_one_clear_line(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--fault", "gremlins:1"], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "unknown kind 'gremlins'" in proc.stderr


@pytest.mark.parametrize("spec,words", [
    ("stall:1.0", "stall takes T,SECONDS[,COUNT,GAP], got 1 value(s)"),
    ("stall:1.0,0.05,2.5", "COUNT must be a whole number, got 2.5"),
    ("stall:1.0,0.05,0", "COUNT must be >= 1"),
    ("stall:1.0,-0.05", "SECONDS must be >= 0.0"),
])
def test_a_bad_stall_spec_names_what_is_wrong(spec: str, words: str) -> None:
    from hil.faults import FaultSpecError, plan_faults

    with pytest.raises(FaultSpecError, match=re.escape(words)):
        plan_faults([spec], ["joint1", "joint2", "joint3"])
    (fault,) = plan_faults(["stall:1.5,0.02,3"], ["joint1"]).process
    assert (fault.kind, fault.at_s, fault.duration_s, fault.count, fault.gap_s) == ("stall", 1.5, 0.02, 3, 0.005)


@pytest.mark.parametrize("fault,expect", [("sigstop:1.0,0.6", "frozen"), ("kill:1.0", "killed")])
def test_drive_watchdogs_stop_the_arm_when_the_controller_goes_silent(tmp_path: Path, fault: str, expect: str) -> None:
    """Realtime: the drives' RPDO deadline trips, torque goes to zero and the brakes hold.

    At 200 Hz, so that a loaded 2-core CI machine still runs the loop cleanly until the fault.
    """
    config = tmp_path / "robot.toml"
    # the paper's ismc: at 200 Hz ismc_plus's initial-error transient of this scenario exceeds the
    # 10 rad/s velocity limit without a soft start (a stop before the fault under test)
    text = (CONFIGS / "arm3dof.toml").read_text().replace("rate_hz = 1000.0", "rate_hz = 200.0")
    text = text.replace("[controller]", '[controller]\nname = "ismc"', 1)
    config.write_text(text.replace('scenario = "scenarios/arm3dof.toml"', f'scenario = "{CONFIGS}/scenarios/arm3dof.toml"'))
    result = demo(tmp_path, 2.5, fault, clock="realtime", config=config)
    assert result["plant"]["brake_log"][0][2] >= 0.99, "the brakes engaged before the fault"
    latency = result["plant"]["brake_latency_s"]
    assert set(latency) == {"joint1", "joint2", "joint3"}, result["plant"]
    # the watchdog's own deadline plus its polling granularity, each counted from that drive's
    # own last RPDO; this is the emulated drive's safety function, not a performance figure
    assert all(RPDO_WATCHDOG_S <= v < RPDO_WATCHDOG_S + 0.15 for v in latency.values()), latency
    assert result["plant"]["braked"] == [True, True, True]
    rec = read_recording(result["recording"])
    if expect == "frozen":
        # it woke up, saw the drives' faults (EMCY 0x8250 RPDO timeout) and stopped
        assert result["exit_code"] == int(StopReason.DRIVE_FAULT), result["stop_detail"]
        assert rec.complete
    else:
        assert result["exit_code"] == -9
        assert rec.cycles.size > 150  # the recording survives up to the last chunk (1 s at 200 Hz)
        assert np.array_equal(rec.cycles["seq"], np.arange(rec.cycles.size))


def test_plant_crash_is_lost_feedback(tmp_path: Path) -> None:
    result = demo(tmp_path, 2.0, "plant_crash:0.5")
    assert result["exit_code"] == int(StopReason.FEEDBACK_LOST), result["stop_detail"]
    assert read_recording(result["recording"]).complete


def test_a_host_stall_of_the_whole_hil_is_ridden_out_and_replays(tmp_path: Path) -> None:
    """Hub, plant and controller frozen at once for 60 ms, twice, 5 ms apart (what a host stall
    does to a VM). The commands sent between the stalls count before the drives' 100 ms RPDO
    watchdogs judge the silence, as they would for real drives (virtual_bus.emulator_loop); the
    first cycle after each stall reads the arm as it was before it and is held, not stepped
    (hil.supervisor.controller_step); the run goes on, and hil replay agrees cycle for cycle."""
    from hil.replay import replay
    from hil.supervisor import FLAG_HELD, MAX_STEP_PERIODS

    result = demo(tmp_path, 2.0, "stall:1.0,0.06,2,0.005", clock="realtime")
    rec = read_recording(result["recording"])
    assert not [e for e in events(result) if "RPDO timeout" in e[2]], events(result)
    assert result["exit_code"] == 0, result.get("error")
    slots = np.rint(rec.cycles["t"] * 1000.0).astype(np.int64)  # arm3dof.toml: 1 kHz
    gaps = np.diff(slots)
    stalls = np.flatnonzero(gaps >= 50) + 1  # the first cycle after each injected stall
    assert len(stalls) == 2, gaps[gaps > 1]
    summary = result["stalls"]  # the demo's own account of them (hil.stats.schedule_stalls)
    assert summary["skipped"] == int((gaps[gaps > 1] - 1).sum()) >= 2 * 49 and summary["longest_s"] >= 0.05
    after = np.flatnonzero(gaps > MAX_STEP_PERIODS) + 1
    held = (rec.cycles["flags"][after] & FLAG_HELD) != 0
    assert held.all(), list(zip(after, rec.cycles["missing"][after], held))
    assert replay(result["recording"]).identical
    assert rec.metadata["hil.run"]["wake_spin_us"] == "60.0"  # the pacer's spin, from the config's default


def test_stale_feedback_decays_toward_gravity_and_replays(tmp_path: Path) -> None:
    """Bursts of lost TPDOs: the first hold_cycles held cycles repeat the last command, later
    ones move toward the model's gravity torque (hil.supervisor.StaleHold), and hil replay
    reproduces every one of them bit for bit."""
    from hil.config import load_config
    from hil.replay import replay
    from hil.service import build_controller
    from hil.supervisor import FLAG_HELD

    result = demo(tmp_path, 2.0, "burst:0.0005,40", "seed:3")  # ~6 cycles of frames per burst
    rec = read_recording(result["recording"])
    c = rec.cycles
    cfg = load_config(CONFIGS / "arm3dof.toml")
    model = build_controller(cfg).model
    held = (c["flags"] & FLAG_HELD) != 0
    runs = []  # (first held cycle, length) of every stretch of held cycles after a step
    k = 1
    while k < c.size:
        if held[k] and not held[k - 1]:
            n = int(np.argmin(held[k:])) if not held[k:].all() else c.size - k
            runs.append((k, n))
            k += n
        k += 1
    long_runs = [(k, n) for k, n in runs if n > cfg.safety.hold_cycles + 1]
    assert long_runs, runs
    for k, n in long_runs:
        last = c["tau_ctrl"][k - 1]
        for i in range(cfg.safety.hold_cycles):
            assert np.array_equal(c["tau_ctrl"][k + i], last)
        g = model.gravity(c["q"][k + cfg.safety.hold_cycles])
        first, end = k + cfg.safety.hold_cycles, k + n - 1
        assert np.linalg.norm(c["tau_ctrl"][end] - g) < np.linalg.norm(last - g)
        assert np.linalg.norm(c["tau_ctrl"][end] - g) < np.linalg.norm(c["tau_ctrl"][first] - g) or n == cfg.safety.hold_cycles + 1
    assert replay(result["recording"]).identical


@pytest.mark.parametrize("fault,injected", [
    ("burst:0.002,5", "burst_dropped"),
    ("delay:0.002,0.003", "delay_spikes"),
    ("corrupt:0.002", "corrupted"),
    ("babble:0x001,2000,0.5,0.3", "babble_frames"),
])
def test_wire_faults_are_survived_and_recorded(tmp_path: Path, fault: str, injected: str) -> None:
    """Bursts, delay spikes, corrupted payloads and a babbling node: the loop keeps its
    schedule, counts what it saw, never crashes a decoder, and the recording is complete."""
    result = demo(tmp_path, 1.5, fault, "seed:3")
    assert result["bus"]["injected"]["can0"][injected] > 0, result["bus"]["injected"]
    safe = {0, int(StopReason.VELOCITY_LIMIT), int(StopReason.POSITION_LIMIT)}
    if injected == "corrupted" and "left OPERATION ENABLED" in result["stop_detail"]:
        # which frames the seeded injector hits depends on how the host's and the drives'
        # frames interleave; a corrupted RPDO1 controlword (e.g. quick stop) makes its drive
        # leave OPERATION ENABLED, and the loop stops on that: safe too (1 run in ~7 here)
        safe.add(int(StopReason.DRIVE_FAULT))
    assert result["exit_code"] in safe, result["stop_detail"]
    rec = read_recording(result["recording"])
    assert rec.complete and np.array_equal(rec.cycles["seq"], np.arange(rec.cycles.size))
    counters = result["bus"]["counters"]["can0"]
    if injected == "burst_dropped":
        assert result["loop"]["missing_frames"] > 0
    if injected == "babble_frames":
        assert counters["unknown"] > 0  # the babbler's id is nobody's: counted, ignored
