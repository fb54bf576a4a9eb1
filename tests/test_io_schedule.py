"""The loop's I/O schedules end to end (real hub, plant and controller processes, lockstep):
which cycle's command each frame on the wire carries, and in which order the frames go out.

sequential: the command computed in cycle k goes out in cycle k. overlapped, MIT: it goes out
as cycle k + 1 opens, before that cycle's replies are read; overlapped, CiA 402: it goes out in
cycle k after the compute, but the feedback it was computed from answers the SYNC of cycle
k - 1 (SYNC opens each cycle). Either way the compute overlaps the wire. The recorded frames are
decoded with the drivers' own codecs and matched against the recorded tau_cmd, shifted by 0 and
by 1 cycle: only the right shift explains the wire, code for code.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.cia402.codec import decode_rpdo1, torque_permille
from drivers.mit.codec import T_BITS, float_to_uint
from hil.bench_common import config_variant
from hil.buses import cia402_joints, group_joints, mit_motors
from hil.config import load_config
from hil.readback import read_recording
from hil.replay import replay
from tests.conftest import CONFIGS, REPO

DURATION_S = 1.0
#: realtime runs: missing feedback frames allowed per cycle. A schedule that loses feedback loses
#: a frame per joint in most cycles (~3 per cycle); a host stall under the suite costs a few
#: dozen in a 1 s run (54 once, in a fresh-clone run of the sixteenth session), which 0.02 failed
MISSING_SHARE_MAX = 0.1
RPDO1_IDS = (0x201, 0x202, 0x203)


def run_demo(tmp_path: Path, config: Path, schedule: str, *, compute_lead: float | None = None,
             clock: str = "lockstep", faults: tuple[str, ...] = ()) -> tuple[dict, object]:
    tag = (schedule if compute_lead is None else f"{schedule}_lead{compute_lead:g}") + "".join(
        f"_{f.split(':')[0]}" for f in faults)
    variant = config_variant(config, tmp_path, name=f"{config.stem}_{tag}", io_schedule=schedule,
                             compute_lead=compute_lead)
    summary = tmp_path / f"{tag}.json"
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--config", variant, "--duration", str(DURATION_S),
                           "--clock", clock, "--out", str(tmp_path / tag), "--json", str(summary),
                           "--zenoh-listen", "tcp/127.0.0.1:0", *(a for f in faults for a in ("--fault", f))],
                          cwd=REPO, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(summary.read_text())
    return result, read_recording(result["recording"])


def wire_codes(rec, ids: tuple[int, ...], decode) -> np.ndarray:
    """(cycles, joints): the torque code each cycle's command frame carries (-1 where none)."""
    n = rec.cycles.size
    out = np.full((n, len(ids)), -1, dtype=np.int64)
    for row in rec.frames[rec.frames["tx"] == 1]:
        cid = int(row["can_id"])
        if cid in ids and 0 <= int(row["cycle"]) < n:
            out[int(row["cycle"]), ids.index(cid)] = decode(bytes(row["data"][: int(row["dlc"])]), cid)
    return out


def matching(wire: np.ndarray, expected: np.ndarray, shift: int) -> float:
    """Share of cycles (after the first two) whose frames carry exactly tau_cmd[k - shift]'s code."""
    w, e = wire[shift + 2:], expected[2: expected.shape[0] - shift]
    return float(np.mean(np.all(w == e, axis=1)))


def tx_order(rec, cycle: int) -> list[int | str]:
    """The ids of one cycle's frames in the order the host handled them; "rx" for a received
    one. CiA 402's TPDO2 (every 10th SYNC, sent after the TPDO1s) may come in late at any
    point of a cycle, and the drives' heartbeats (0x701.., every 100 ms of plant time, whose
    phase against the cycles follows how long the enable took) anywhere in one: both are left
    out, the order asserted is the cyclic one."""
    f = rec.frames[rec.frames["cycle"] == cycle]
    return [int(c) if t else "rx" for c, t in zip(f["can_id"], f["tx"])
            if t or not (0x281 <= int(c) <= 0x2FF or 0x701 <= int(c) <= 0x77F)]


@pytest.mark.parametrize("schedule,shift", [("sequential", 0), ("overlapped", 0)])
def test_cia402_commands_go_out_in_the_cycle_the_schedule_says(tmp_path: Path, schedule: str, shift: int) -> None:
    result, rec = run_demo(tmp_path, CONFIGS / "arm3dof.toml", schedule)
    assert result["loop"]["missing_frames"] == 0
    joints = cia402_joints(group_joints(load_config(CONFIGS / "arm3dof.toml"))[0])
    wire = wire_codes(rec, RPDO1_IDS, lambda data, cid: decode_rpdo1(cid, data).torque_permille)
    expected = np.array([[torque_permille(float(t), j.scaling, j.max_torque_permille) for t, j in zip(row, joints)]
                         for row in rec.cycles["tau_cmd"]])
    # the torque changes by less than a code from one cycle to the next: most cycles still differ
    right, wrong = matching(wire, expected, shift), matching(wire, expected, 1 - shift)
    assert right > 0.99 and wrong < 0.5, (right, wrong)
    assert replay(result["recording"]).identical  # the replay knows which cycle each frame carries
    order = tx_order(rec, 500)
    if schedule == "overlapped":  # SYNC opens the cycle (the last SYNC's TPDOs before or after it), then the RPDOs
        assert order.count(0x80) == 1 and order.count("rx") == 3 and order[-3:] == list(RPDO1_IDS), order
    else:  # pipelined: last cycle's TPDOs are read first, the RPDOs and SYNC close the cycle
        assert order[-4:] == [*RPDO1_IDS, 0x80], order


def test_cia402_computing_before_the_sync_changes_when_not_what(tmp_path: Path) -> None:
    """compute_lead (overlapped CiA 402): the loop takes the previous SYNC's answers and computes
    before the deadline, then sends SYNC and the RPDOs back to back. The same feedback, the same
    commands latched at the same SYNC: in lockstep the run equals the one computing after the
    SYNC bit for bit, and only the order of the host's frames in a cycle differs."""
    early, rec_early = run_demo(tmp_path, CONFIGS / "arm3dof.toml", "overlapped")  # the default lead
    after, rec_after = run_demo(tmp_path, CONFIGS / "arm3dof.toml", "overlapped", compute_lead=0.0)
    cycles = early["loop"]["cycles"]
    assert cycles == after["loop"]["cycles"] > 500
    assert (early["loop"]["computed_before_sync"], after["loop"]["computed_before_sync"]) == (cycles, 0)
    for key in ("q", "dq", "tau_ctrl", "tau_cmd"):
        assert np.array_equal(rec_early.cycles[key], rec_after.cycles[key]), key
    assert replay(early["recording"]).identical
    # computed first: all the answers, then SYNC with the RPDOs right behind it (computed after,
    # the answers still on their way when SYNC goes out are read after it)
    assert tx_order(rec_early, 500) == ["rx"] * 3 + [0x80, *RPDO1_IDS]


def test_cia402_compute_lead_in_realtime_falls_back_when_there_is_no_time(tmp_path: Path) -> None:
    """Realtime: with the default lead at 1 kHz the feedback is in long before the compute must
    start, so cycles are computed before their SYNC; with a lead shorter than the compute every
    cycle falls back to SYNC on the deadline and the compute after it. Either way feedback is
    lost only to host stalls, and the replay is exact. With frames dropped on the wire, a joint whose answer was lost
    takes the next one after its SYNC (those cycles fall back too), and the run replays exactly."""
    early, _ = run_demo(tmp_path, CONFIGS / "arm3dof.toml", "overlapped", clock="realtime")
    short, _ = run_demo(tmp_path, CONFIGS / "arm3dof.toml", "overlapped", compute_lead=0.01, clock="realtime")
    lossy, _ = run_demo(tmp_path, CONFIGS / "arm3dof.toml", "overlapped", clock="realtime",
                        faults=("drop:0.01", "seed:3"))
    assert early["loop"]["computed_before_sync"] > 0
    assert short["loop"]["computed_before_sync"] == 0  # 10 µs of lead: less than any compute
    for result in (early, short):
        # a host stall in this 1 s realtime run can make answers late for their cycle (up to 54 in
        # runs under the suite on this 2-core machine); a schedule that lost feedback would lose it
        # in most cycles
        loop = result["loop"]
        assert result["exit_code"] == 0 and loop["missing_frames"] <= MISSING_SHARE_MAX * loop["cycles"], loop
    assert lossy["exit_code"] == 0 and lossy["bus"]["injected"]["can0"]["dropped"] > 0, lossy["bus"]
    for result in (early, short, lossy):
        assert replay(result["recording"]).identical


@pytest.mark.parametrize("schedule,shift", [("sequential", 0), ("overlapped", 1)])
def test_mit_commands_go_out_in_the_cycle_the_schedule_says(tmp_path: Path, schedule: str, shift: int) -> None:
    config = CONFIGS / "arm3dof_mit.toml"
    cfg = load_config(config)
    ids = tuple(j.node_id for j in cfg.joints)
    result, rec = run_demo(tmp_path, config, schedule)
    assert result["loop"]["missing_frames"] == 0
    motors = mit_motors(group_joints(cfg)[0])

    def code(tau: float, m) -> int:
        r = m.ranges
        return float_to_uint(min(max(m.motor_torque(tau), r.t_min), r.t_max), r.t_min, r.t_max, T_BITS)

    wire = wire_codes(rec, ids, lambda data, cid: ((data[6] & 0x0F) << 8) | data[7])
    expected = np.array([[code(float(t), m) for t, m in zip(row, motors)] for row in rec.cycles["tau_cmd"]])
    right, wrong = matching(wire, expected, shift), matching(wire, expected, 1 - shift)
    assert right > 0.99 and wrong < 0.5, (right, wrong)
    assert replay(result["recording"]).identical
    order = tx_order(rec, 500)
    if schedule == "overlapped":  # the previous cycle's commands on the deadline, then the replies read
        assert order == list(ids) + ["rx"] * 3, order
    else:  # the replies read, then the commands computed from them
        assert order == ["rx"] * 3 + list(ids), order
