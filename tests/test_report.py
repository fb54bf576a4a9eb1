"""hil report on a real MCAP file written by McapRecorder: PNGs are PNGs, the markdown tables
carry the numbers computed independently from the records."""
from __future__ import annotations

import re

import can
import numpy as np
import pytest

from controller.metrics import compute_metrics
from hil.cli import main
from hil.errors import HilError
from hil.recording import McapRecorder
from hil.report import PLOTS, make_report
from virtual_bus.timing import frame_bits

from _hil_records import make_cycles, make_frames

JOINTS = ["j1", "j2", "j3"]
BUSES = ["can0", "can1"]
N = 3000
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def run_mcap(tmp_path):
    path = tmp_path / "run.mcap"
    cycles = make_cycles(N, len(JOINTS))
    cycles["e"][:, 2] *= 3.0
    cycles["late_ns"][::500] = 250_000  # a few big misses the histogram and p99.9 must show
    frames = make_frames(cycles, len(JOINTS), n_buses=2)
    with McapRecorder(path, robot="arm", joint_names=JOINTS, bus_names=BUSES,
                      metadata={"scenario": "sine", "controller": "ismc", "clock": "lockstep", "rate_hz": "1000"}) as rec:
        rec.write_event("info", "start", "starting 2 bus(es)", int(cycles["stamp_ns"][0]))
        for start in range(0, N, 100):
            rec.write_cycles(cycles[start:start + 100], frames[(frames["cycle"] >= start) & (frames["cycle"] < start + 100)])
        rec.write_event("warning", "supervisor", "torque | limited on j2", int(cycles["stamp_ns"][1500]))
    return path, cycles, frames


def _md_table(text: str, heading: str) -> list[list[str]]:
    block = text.split(heading, 1)[1].split("\n## ", 1)[0]
    rows = [line for line in block.splitlines() if line.startswith("|")]
    return [[c.strip() for c in re.split(r"(?<!\\)\|", r)[1:-1]] for r in rows[2:]]


def test_report_plots_and_summary(run_mcap, tmp_path):
    path, cycles, frames = run_mcap
    out = tmp_path / "report"
    result = make_report(path, out, bitrate=500_000, steady_after_s=1.0)
    for name in PLOTS.values():
        data = (out / name).read_bytes()
        assert data[:8] == PNG and len(data) > 5000, name
    text = (out / "report.md").read_text()

    metrics = compute_metrics(cycles["t"], cycles["e"], cycles["tau_cmd"], cycles["k"], steady_after_s=1.0)
    rows = _md_table(text, "## Per-joint metrics")
    assert [r[0] for r in rows] == JOINTS
    for j, row in enumerate(rows):
        assert float(row[1]) == pytest.approx(metrics["rms_err_ss"][j], rel=1e-3)
        assert float(row[2]) == pytest.approx(metrics["max_err_ss"][j], rel=1e-3)
    assert float(rows[2][1]) > float(rows[0][1])  # joint 3 error was scaled up

    timing = {r[0]: r for r in _md_table(text, "## Loop timing")}
    late_us = cycles["late_ns"] / 1e3
    assert float(timing["late"][1]) == pytest.approx(np.percentile(late_us, 50), rel=1e-3)
    assert float(timing["late"][-1]) == pytest.approx(250.0)
    assert float(timing["compute"][-1]) == pytest.approx(cycles["compute_ns"].max() / 1e3)

    # bus load from an independent count: python-can Messages through frame_bits
    span = N * 1e-3
    bus = {r[0]: r for r in _md_table(text, "## Bus load")}
    for b, name in enumerate(BUSES):
        sel = frames[frames["bus"] == b]
        bits = sum(frame_bits(can.Message(arbitration_id=int(f["can_id"]), is_extended_id=bool(f["flags"] & 1),
                                          data=bytes(f["data"][: f["dlc"]]))) for f in sel)
        assert float(bus[name][2]) == pytest.approx(bits / 500_000 / span * 100, rel=1e-3)
        assert int(bus[name][4]) == int((sel["tx"] == 1).sum()) and int(bus[name][5]) == int((sel["tx"] == 0).sum())
    assert "--bitrate 500000" in text

    events = _md_table(text, "## Events")
    assert [e[1] for e in events] == ["INFO", "WARNING"]
    assert events[1][3] == "torque \\| limited on j2" and float(events[1][0]) == pytest.approx(1.5)
    run = {r[0]: r[1] for r in _md_table(text, "## Run")}
    assert run["scenario"] == "sine" and run["cycles"] == str(N) and run["complete file"] == "yes"
    assert result["cycles"] == N and (out / "report.json").exists()


def test_cli_report(run_mcap, tmp_path, capsys):
    path, _, _ = run_mcap
    assert main(["report", str(path), "--out", str(tmp_path / "r")]) == 0
    assert capsys.readouterr().out.strip().endswith("report.md")
    text = (tmp_path / "r" / "report.md").read_text()
    assert "default 1000000 bit/s (config not found)" in text  # no config in the metadata: says so


def test_report_refuses_what_it_cannot_read(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(HilError):
        make_report(bad, tmp_path / "r")
    empty = tmp_path / "empty.mcap"
    McapRecorder(empty, robot="arm", joint_names=JOINTS).finish()
    with pytest.raises(HilError, match="nothing to report"):
        make_report(empty, tmp_path / "r2")


def test_bus_load_fed_in_windows_equals_one_window(run_mcap):
    """The report bins frames window by window (hil.report_bus): any split gives the bins of
    one pass, and frames of a cycle that was not recorded still land next to their neighbours."""
    from hil.report_bus import BusLoad

    _, cycles, frames = run_mcap
    kept = cycles[cycles["seq"] != 1234]  # one cycle lost; its frames are still on the wire
    rates = [(500_000.0, 2_000_000.0), (1_000_000.0, 5_000_000.0)]
    whole = BusLoad(BUSES, rates, 0.05)
    whole.add(kept["seq"], kept["t"], frames)
    split = BusLoad(BUSES, rates, 0.05)
    for lo, hi in ((0, 7), (7, 1234), (1234, 1990), (1990, N + 1)):
        c = kept[(kept["seq"] >= lo) & (kept["seq"] < hi)]
        split.add(c["seq"], c["t"], frames[(frames["cycle"] >= lo) & (frames["cycle"] < hi)])
    a, b = whole.result(kept["t"]), split.result(kept["t"])
    for name in BUSES:
        assert np.allclose(a["buses"][name]["load"], b["buses"][name]["load"], rtol=1e-12, atol=0)
        assert a["buses"][name]["load"].max() > 0
        assert {k: v for k, v in a["buses"][name].items() if k != "load"} == pytest.approx(
            {k: v for k, v in b["buses"][name].items() if k != "load"})


def test_a_run_in_parts_is_reported_whole(tmp_path):
    from hil.recording_parts import PartedRecorder

    cycles = make_cycles(2500, len(JOINTS))
    frames = make_frames(cycles, len(JOINTS), n_buses=2)
    rec = PartedRecorder(tmp_path / "run.mcap", robot="arm", joint_names=JOINTS, bus_names=BUSES,
                         metadata={"rate_hz": "1000"}, part_s=1.0)
    for i in range(0, len(cycles), 50):
        rec.write_cycles(cycles[i:i + 50], frames[(frames["cycle"] >= i) & (frames["cycle"] < i + 50)])
    rec.finish()
    assert len(rec.parts) == 3
    result = make_report(tmp_path / "run.mcap", tmp_path / "r", bitrate=500_000)
    assert result["cycles"] == 2500 and result["complete"]
    assert result["bus"]["can0"]["frames_tx"] == int(((frames["bus"] == 0) & (frames["tx"] == 1)).sum())


def test_stalls_are_counted_from_the_slots_and_reported(tmp_path):
    """Deadlines skipped after stalls (the loop's slot jumps, t = slot / rate): counted, the
    longest named with where it ended, in report.md and report.json; none in a steady run."""
    from hil.stats import schedule_stalls

    t = np.arange(10) * 1e-3
    assert schedule_stalls(t, 1000.0) == {"skipped": 0, "stalls": 0, "longest_s": None, "longest_at_s": None,
                                          "quota": None}
    t[4:] += 0.002  # two slots lost after cycle 3
    t[7:] += 0.060  # sixty more after cycle 6
    assert schedule_stalls(t, 1000.0) == {"skipped": 62, "stalls": 2, "longest_s": pytest.approx(0.061),
                                          "longest_at_s": pytest.approx(t[7]), "quota": None}

    cycles = make_cycles(1000, len(JOINTS))
    cycles["t"][500:] += 0.045
    cycles["stamp_ns"][500:] += 45_000_000
    path = tmp_path / "stalled.mcap"
    with McapRecorder(path, robot="arm", joint_names=JOINTS, bus_names=BUSES,
                      metadata={"controller": "ismc", "clock": "realtime", "rate_hz": "1000"}) as rec:
        rec.write_cycles(cycles, make_frames(cycles, len(JOINTS), n_buses=2))
    result = make_report(path, tmp_path / "r")
    assert result["stalls"]["skipped"] == 45 and result["stalls"]["longest_s"] == pytest.approx(0.046)
    text = (tmp_path / "r" / "report.md").read_text()
    assert "deadlines skipped in 1 stall(s) of the loop: 45 (the longest 46 ms, before t = 0.545 s)" in text


def _stalled_schedule(resume_phases_ms: list[float], rate_hz: float = 1000.0) -> tuple[np.ndarray, np.ndarray]:
    """Loop times and wall-clock deadlines of a run that loses 3 slots before each given phase of
    successive 100 ms periods (one stall every 300 ms)."""
    period_ns = int(1e9 / rate_hz)
    epoch = 1_700_000_000_000_000_000  # a multiple of 100 ms
    slots = []
    k = 0
    for i, phase in enumerate(resume_phases_ms):
        resume = (i + 1) * 300 + int(round(phase))  # ms = slots at 1 kHz
        slots.extend(range(k, resume - 3))
        k = resume
    slots.extend(range(k, k + 50))
    slots = np.array(slots, dtype=np.int64)
    return slots / rate_hz, epoch + slots * period_ns


def test_stalls_that_end_at_one_phase_of_the_100ms_period_are_named_a_cpu_quota(tmp_path):
    """A CPU quota (CFS bandwidth: 100 ms periods) freezes everything once it is used up, so the
    stalls end where the period does, whatever the run; stalls at random times do not look so."""
    from hil.stats import quota_hint, quota_pattern, schedule_stalls

    rng = np.random.default_rng(5)
    t, stamps = _stalled_schedule(list(80.0 + rng.uniform(-1.5, 1.5, 12)))
    quota = schedule_stalls(t, 1000.0, stamps)["quota"]
    assert quota["likely"] and quota["alignment"] > 0.95 and quota["phase_ms"] == pytest.approx(80.0, abs=1.0)
    assert "CPU quota" in quota_hint(schedule_stalls(t, 1000.0, stamps))
    t_random, stamps_random = _stalled_schedule(list(rng.uniform(0.0, 100.0, 12)))
    random = schedule_stalls(t_random, 1000.0, stamps_random)
    assert random["stalls"] == 12 and not random["quota"]["likely"] and quota_hint(random) is None
    wrapped = quota_pattern(np.array([99, 1, 99.5, 0.5, 98.5, 1.5, 99.8, 0.2]) * 1e6 + 1e11)  # across the period's end
    assert wrapped["likely"] and min(wrapped["phase_ms"], 100 - wrapped["phase_ms"]) < 1.0
    assert quota_pattern(np.array([80e6, 80e6, 80e6, 80e6])) is None  # too few to judge

    cycles = make_cycles(t.size, len(JOINTS))
    cycles["t"], cycles["stamp_ns"] = t, stamps
    path = tmp_path / "throttled.mcap"
    with McapRecorder(path, robot="arm", joint_names=JOINTS, bus_names=BUSES,
                      metadata={"controller": "ismc", "clock": "realtime", "rate_hz": "1000"}) as rec:
        rec.write_cycles(cycles, make_frames(cycles, len(JOINTS), n_buses=2))
    result = make_report(path, tmp_path / "r")
    assert result["stalls"]["stalls"] == 12 and result["stalls"]["quota"]["likely"]
    text = (tmp_path / "r" / "report.md").read_text()
    assert "Stalls: the stalls end at the same point of the wall clock's 100 ms period (80 ms" in text
