"""The MIT demo configs end to end (real hub, plant and controller processes, recordings read back).

- lockstep: the arm tracks. Nothing caught configs/arm3dof_mit.toml when its gear ratio made
  the AK80-9's reply ranges clamp the joint readings (±1.25 rad, ±5 rad/s at the joint):
  this does.
- realtime, with late replies forced by the hub (delay spikes on the wire): every reply the
  loop reads answers the command of the cycle before, so a late reply costs held cycles, not
  a period of delay for the rest of the run (the VELOCITY_LIMIT stop of the realtime demo).

Each reply of the emulated motors reports the torque the motor applies, i.e. the command it
answers: the recording's tau_meas at cycle k is tau_cmd at cycle k - 1, code for code.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.mit.codec import T_BITS, float_to_uint
from drivers.mit.drive import MitBus
from hil.buses import command_lag, group_joints, mit_motors
from hil.config import load_config
from hil.readback import read_recording
from hil.replay import replay
from tests.conftest import CONFIGS, REPO

#: steady state starts at the scenario's steady_after_s (2 s): 2 s of it
LOCKSTEP_S = 4.0
#: the demo's own tracking is ~1-3 mrad rms in steady state; the broken gear ratio gave ~0.1-1 rad
RMS_ERR_SS_MAX = 0.01


def demo(tmp_path: Path, config: Path, duration: float, *extra: str, clock: str = "lockstep") -> dict:
    summary = tmp_path / "demo.json"
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--config", str(config), "--clock", clock,
                           "--duration", str(duration), "--out", str(tmp_path / "run"), "--json", str(summary),
                           "--zenoh-listen", "tcp/127.0.0.1:0", *extra],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert summary.exists(), proc.stderr[-3000:]
    return json.loads(summary.read_text())


def answered_commands(result: dict, config: Path, lags: tuple[int, ...]) -> np.ndarray:
    """Per cycle with fresh feedback (from the ninth on): does every joint's reply answer the
    command frames of one of the cycles `lags` before, code for code? (The emulated motors
    answer with the torque they apply: the command's torque code, decoded as the host decodes
    replies.) Under the overlapped schedule a cycle's frames carry the previous cycle's
    tau_cmd: one cycle more between a reply and the tau_cmd it echoes."""
    cfg = load_config(config)
    lags = tuple(lag + command_lag("mit", cfg.controller.io_schedule) for lag in lags)
    cycles = read_recording(result["recording"]).cycles
    motors = mit_motors(group_joints(cfg)[0])

    def echo(tau: float, m) -> float:
        r = m.ranges
        code = float_to_uint(min(max(m.motor_torque(tau), r.t_min), r.t_max), r.t_min, r.t_max, T_BITS)
        return MitBus._joint_tables(m)[2][code]

    sent = np.array([[echo(float(t), m) for t, m in zip(row, motors)] for row in cycles["tau_cmd"]])
    meas, first = cycles["tau_meas"], max(lags) + 8
    ok = np.zeros(meas.shape, dtype=bool)
    for lag in lags:
        ok[first:] |= meas[first:] == sent[first - lag: sent.shape[0] - lag]
    fresh = cycles["missing"][first:] == 0
    return np.all(ok[first:], axis=1)[fresh]


def held_commands(result: dict, config: Path) -> tuple[int, list[int]]:
    """Command frames missing from the wire in the cycles after the first (it carries the
    start-up's; the stop's follow the last cycle), and the cycles they were missing in that
    did not follow two overruns: a loop on schedule holds back nothing."""
    rec = read_recording(result["recording"])
    ids = [m.motor_id for m in mit_motors(group_joints(load_config(config))[0])]
    tx = rec.frames[(rec.frames["tx"] == 1) & np.isin(rec.frames["can_id"], ids)]
    per_cycle = np.bincount(tx["cycle"].astype(np.int64), minlength=rec.cycles.size)[1:rec.cycles.size]
    short = np.flatnonzero(per_cycle < len(ids)) + 1
    overrun = rec.cycles["overrun"].astype(bool)
    unexplained = [int(k) for k in short if k < 3 or not (overrun[k - 1] and overrun[k - 2])]
    return int(np.sum(len(ids) - per_cycle[per_cycle < len(ids)])), unexplained


@pytest.mark.parametrize("config", ["arm3dof_mit.toml", "arm3dof_mit_fd.toml"])
def test_mit_lockstep_demo_tracks(tmp_path: Path, config: str) -> None:
    path = CONFIGS / config
    result = demo(tmp_path, path, LOCKSTEP_S)
    assert result["exit_code"] == 0, (result["stop_reason"], result["stop_detail"])
    assert result["loop"]["missing_frames"] == 0
    rms = {j["name"]: j["rms_err_ss"] for j in result["joints"]}
    assert all(np.isfinite(v) and v < RMS_ERR_SS_MAX for v in rms.values()), rms
    assert np.all(answered_commands(result, path, (1,)))


def test_mit_realtime_late_replies_cost_held_cycles_not_delay(tmp_path: Path) -> None:
    """Realtime at 1 kHz; the hub holds the wire for 4 ms before ~0.3 % of the frames, so
    replies come after their cycle's deadline, again and again.

    The feedback-lost stop is pushed out to 200 cycles: a 20 ms stall of this shared machine
    (they come about once a second under load) ended 1 run in 8 on FEEDBACK_LOST, which is the
    supervisor doing its job, not what this test is about."""
    text = (CONFIGS / "arm3dof_mit.toml").read_text()
    assert "missing_frame_limit = 20" in text
    text = text.replace("missing_frame_limit = 20", "missing_frame_limit = 200", 1)
    path = tmp_path / "mit.toml"
    path.write_text(text.replace('scenario = "scenarios/', f'scenario = "{CONFIGS}/scenarios/', 1))
    result = demo(tmp_path, path, 3.0, "--fault", "delay:0.003,0.004", "--fault", "seed:7", clock="realtime")
    assert result["bus"]["injected"]["can0"]["delay_spikes"] > 0, result["bus"]["injected"]
    answers = result["bus"]["answers"]["can0"]  # every reply went out with its ready time
    assert answers["stamped"] >= result["bus"]["frames_rx"] > 0 and 0 <= answers["late"] <= answers["stamped"]
    # those that left the wire idle are among the late ones, each for at most the stall it met
    assert 0 <= answers["idle"] <= answers["late"] and 0.0 <= answers["idle_s"] <= 3.0
    assert result["loop"]["missing_frames"] > 0  # the spikes did make replies late
    # a late reply may make a cycle's feedback the answer to the command before last (the answer
    # to the last one had not come by the deadline); older only now and then, never for good.
    # Before the fix each late reply put every later reply one more command behind: the share
    # below fell towards 0 (0.04 measured) and the arm hit the velocity limit.
    matched = answered_commands(result, path, (1, 2))
    assert matched.mean() > 0.95, matched.mean()
    # behind schedule (two overruns in a row), the loop held back the commands of motors that
    # still owed an answer, and only then: the wire's missing commands are the count, no more
    held, unexplained = held_commands(result, path)
    assert held == result["bus"]["counters"]["can0"]["extra"]["commands_held"] and not unexplained, (held, unexplained)
    # and the replay, which re-derives every command frame, knows which were held back
    rep = replay(result["recording"], config=str(path))
    assert rep.identical, rep.first_divergence
    assert any(f"{held} command(s) held back" in n for n in rep.notes) == bool(held), rep.notes
    assert result["stop_reason"] == "NONE", (result["stop_reason"], result["stop_detail"])


def test_a_faulted_ak_motor_that_reports_no_error_stops_the_arm(tmp_path: Path) -> None:
    """CubeMars 6-byte replies carry no error code: a faulted AK motor just answers with 0 N·m.
    The host sees it apply none of the torque it is sent and stops on DRIVE_FAULT, naming it
    (before, the run went on to its end with joint2 limp)."""
    result = demo(tmp_path, CONFIGS / "arm3dof_mit.toml", 2.0, "--fault", "drive_fault:joint2,1.0")
    assert result["exit_code"] == 14, (result["stop_reason"], result["stop_detail"])  # StopReason.DRIVE_FAULT
    assert "joint2" in result["stop_detail"] and "not producing torque" in result["stop_detail"], result["stop_detail"]
    cycles = read_recording(result["recording"]).cycles
    stopped_at = float(cycles["t"][-1])
    assert 1.0 < stopped_at < 1.0 + 0.2, stopped_at  # within LIMP_REPLIES cycles and a drive check
