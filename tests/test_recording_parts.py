"""A run recorded in parts (hil.recording_parts): real MCAP files read back one by one and as a
run, through the recorder, through the record sink's process, and a real lockstep run whose
parts replay bit for bit."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.bench_soak import SoakError, check_sequences
from hil.errors import RecordingError
from hil.readback import read_recording, read_run
from hil.recording_parts import PART_METADATA, PartedRecorder, part_path
from hil.replay import ReplayError, replay
from hil.sink import RecorderSpec, RecordSink
from tests.conftest import CONFIGS, REPO

from _hil_records import make_cycles, make_frames

JOINTS = ("j1", "j2", "j3")
BUSES = ("can0", "can1")
PER = 1 + 2 * len(JOINTS)


def _parts(first: Path) -> list[Path]:
    out, k = [], 0
    while Path(part_path(first, k)).exists():
        out.append(Path(part_path(first, k)))
        k += 1
    return out


def _write(path: Path, cycles: np.ndarray, frames: np.ndarray, batch: int, **limits) -> PartedRecorder:
    rec = PartedRecorder(path, robot="arm", joint_names=JOINTS, bus_names=BUSES, metadata={"rate_hz": "1000"},
                         **limits)
    rec.write_drive_status("j2", {"state": "OPERATION_ENABLED", "statusword": 0x1237}, int(cycles["stamp_ns"][0]))
    for i in range(0, len(cycles), batch):  # batches of the sink's drain size, crossing part limits
        rec.write_cycles(cycles[i:i + batch], frames[i * PER:(i + batch) * PER])
    rec.write_event("info", "hil.test", "last event", int(cycles["stamp_ns"][-1]))
    rec.finish({"submitted_cycles": len(cycles)})
    return rec


def test_parts_split_by_log_time_between_cycles_and_each_stands_alone(tmp_path):
    cycles = make_cycles(3500, len(JOINTS))  # 3.5 s at 1 kHz
    frames = make_frames(cycles, len(JOINTS))
    rec = _write(tmp_path / "run.mcap", cycles, frames, batch=37, part_s=1.0)
    paths = _parts(tmp_path / "run.mcap")
    assert [Path(p) for p in rec.parts] == paths
    assert [p.name for p in paths] == ["run.mcap", "run-001.mcap", "run-002.mcap", "run-003.mcap"]
    seen = []
    for k, p in enumerate(paths):
        part = read_recording(p)
        assert part.complete and not part.error, p
        seqs = part.seq
        assert np.array_equal(seqs, np.arange(seqs[0], seqs[-1] + 1)), f"{p.name}: gap inside the part"
        stamps = part.cycles["stamp_ns"]
        assert stamps[-1] - stamps[0] < 1_000_000_000, f"{p.name} spans {stamps[-1] - stamps[0]} ns"
        assert set(part.frames["cycle"].tolist()) == set(seqs.tolist()), f"{p.name}: a cycle's frames elsewhere"
        assert part.drives[0]["statusword"] == 0x1237, f"{p.name} does not restate the drive status"
        end = part.metadata["hil.recording.end"]
        assert int(end["cycles_written"]) == len(seqs)
        if k:
            assert part.metadata[PART_METADATA] == {"index": str(k), "first_part": "run.mcap",
                                                    "previous_part": paths[k - 1].name}
        if k < len(paths) - 1:
            assert end["next_part"] == paths[k + 1].name
        else:
            assert "next_part" not in end and int(end["parts"]) == 4 and int(end["run_cycles_written"]) == 3500
        seen.append(seqs)
    assert np.array_equal(np.concatenate(seen), cycles["seq"])

    run = read_run(tmp_path / "run.mcap")
    assert run.complete and np.array_equal(run.cycles, cycles) and np.array_equal(run.frames, frames)
    assert len(run.drives) == 1, "the restated drive status counted once"
    assert [e["message"] for e in run.events] == ["last event"]
    assert run.metadata["hil.recording.end"]["submitted_cycles"] == "3500"
    assert run.metadata["hil.run"]["rate_hz"] == "1000" and PART_METADATA not in run.metadata
    assert json.loads(run.metadata["hil.recording.parts"]["paths"]) == [str(p) for p in paths]
    soak = check_sequences(tmp_path / "run.mcap")  # the soak's streaming check follows the parts too
    assert soak["contiguous"] and soak["cycles"] == 3500 and soak["parts"] == [str(p) for p in paths]


def test_parts_split_by_size_and_no_limit_writes_one_file(tmp_path):
    cycles = make_cycles(3000, len(JOINTS))
    frames = make_frames(cycles, len(JOINTS))
    _write(tmp_path / "one.mcap", cycles, frames, batch=50)
    assert _parts(tmp_path / "one.mcap") == [tmp_path / "one.mcap"]
    whole = read_recording(tmp_path / "one.mcap")
    assert np.array_equal(whole.cycles, cycles) and "next_part" not in whole.metadata["hil.recording.end"]
    size = (tmp_path / "one.mcap").stat().st_size
    _write(tmp_path / "s.mcap", cycles, frames, batch=50, part_bytes=size // 3)
    paths = _parts(tmp_path / "s.mcap")
    assert len(paths) >= 3
    run = read_run(tmp_path / "s.mcap")
    assert np.array_equal(run.cycles, cycles) and np.array_equal(run.frames, frames)


def test_a_missing_part_is_an_error_naming_it(tmp_path):
    cycles = make_cycles(2500, len(JOINTS))
    _write(tmp_path / "run.mcap", cycles, make_frames(cycles, len(JOINTS)), batch=100, part_s=1.0)
    Path(part_path(tmp_path / "run.mcap", 1)).unlink()
    with pytest.raises(RecordingError, match="continues in run-001.mcap, which does not exist"):
        read_run(tmp_path / "run.mcap")
    with pytest.raises(SoakError, match="run-001.mcap"):
        check_sequences(tmp_path / "run.mcap")
    with pytest.raises(RecordingError, match="part_s"):
        PartedRecorder(tmp_path / "x.mcap", robot="arm", joint_names=JOINTS, part_s=-1.0)


def test_the_sink_process_writes_parts_and_loses_nothing(tmp_path):
    cycles = make_cycles(2500, len(JOINTS))
    frames = make_frames(cycles, len(JOINTS))
    spec = RecorderSpec(str(tmp_path / "run.mcap"), robot="arm", joint_names=JOINTS, bus_names=BUSES, part_s=1.0)
    sink = RecordSink(len(JOINTS), recorder=spec, mode="process", period_s=0.002)
    for i in range(len(cycles)):
        while not sink.submit_frames(frames[i * PER:(i + 1) * PER], PER):
            pass  # test only: wait for room rather than lose rows
        while not sink.submit_cycle(cycles[i]):
            pass
    stats = sink.close()
    assert stats.written_cycles == 2500 and stats.overflowed_cycles == 0
    assert len(_parts(tmp_path / "run.mcap")) == 3
    run = read_run(tmp_path / "run.mcap")
    assert run.complete and np.array_equal(run.cycles, cycles) and np.array_equal(run.frames, frames)
    end = run.metadata["hil.recording.end"]
    assert end["sink_lost_cycles"] == "0" and end["run_cycles_written"] == "2500" and end["parts"] == "3"


def test_a_run_in_parts_replays_bit_for_bit_and_a_later_part_alone_is_refused(tmp_path):
    config = tmp_path / "parts.toml"
    text = (CONFIGS / "arm3dof.toml").read_text()
    assert "[recording]\n" in text and 'scenario = "scenarios/' in text
    text = text.replace('scenario = "scenarios/', f'scenario = "{CONFIGS}/scenarios/', 1)
    config.write_text(text.replace("[recording]\n", "[recording]\npart_minutes = 0.005\n", 1))  # 0.3 s parts
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--config", str(config), "--duration", "1.0",
                           "--clock", "lockstep", "--out", str(out), "--zenoh-listen", "tcp/127.0.0.1:0",
                           "--json", str(tmp_path / "demo.json")],
                          cwd=REPO, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((tmp_path / "demo.json").read_text())
    paths = _parts(out / "run.mcap")
    assert summary["recording_cycles"] == 1000, "the demo's summary reads every part"
    assert summary["recording_parts"] == [str(p) for p in paths]
    assert len(paths) >= 3, [p.name for p in paths]
    run = read_run(out / "run.mcap")
    assert run.complete and len(run.cycles) == 1000
    assert np.array_equal(run.seq, np.arange(run.seq[0], run.seq[0] + 1000))
    result = replay(out / "run.mcap")
    assert result.identical and result.cycles_compared == 1000
    with pytest.raises(ReplayError, match="part 1 of a run; replay it from its first part, run.mcap"):
        replay(paths[1])
