"""McapRecorder + read_recording on real MCAP files, read back with mcap's own readers too."""
from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from hil import mcap_schemas
from hil.errors import RecordingError
from hil.readback import read_recording
from hil.record import JOINT_FIELDS
from hil.recording import McapRecorder, estimate_cycle_bytes
from hil.recording_encode import CycleEncoder

from _hil_records import make_cycles, make_frames

JOINTS = ["shoulder", "elbow", "wrist"]
BUSES = ["can0", "can1"]
N = 1200
TESTS = Path(__file__).resolve().parent


def _record(path: Path, n: int = N, batch: int = 7, **kw) -> tuple[np.ndarray, np.ndarray]:
    cycles = make_cycles(n, len(JOINTS))
    frames = make_frames(cycles, len(JOINTS))
    per = 1 + 2 * len(JOINTS)
    with McapRecorder(path, robot="arm", joint_names=JOINTS, bus_names=BUSES,
                      metadata={"config": {"rate_hz": 1000, "controller": "ismc"}, "scenario": "step"}, **kw) as rec:
        for s in range(0, n, batch):
            rec.write_cycles(cycles[s:s + batch], frames[s * per:(s + batch) * per])
            if s % 350 == 0:
                rec.write_event("warning", "hil.test", f"event at {s}", int(cycles["stamp_ns"][s]))
        rec.write_drive_status("elbow", {"state": "FAULT", "statusword": 0x0008, "fault_code": 0x2310},
                               int(cycles["stamp_ns"][-1]))
    return cycles, frames


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    cycles, frames = _record(path)
    return path, cycles, frames


def _messages(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = [(schema, channel, message) for schema, channel, message in reader.iter_messages(log_time_order=False)]
    return summary, msgs


def test_every_cycle_once_with_contiguous_sequences(recorded):
    path, cycles, frames = recorded
    summary, msgs = _messages(path)
    by_topic: dict[str, list] = {}
    for schema, channel, message in msgs:
        by_topic.setdefault(channel.topic, []).append((schema, message))
    assert len(by_topic["/joint_states"]) == N
    for topic in ("/joint_states", "/controller", "/timing"):
        seqs = [m.sequence for _, m in by_topic[topic]]
        assert seqs == list(range(N)), topic
        assert [m.log_time for _, m in by_topic[topic]] == cycles["stamp_ns"].tolist()
    schema, first = by_topic["/joint_states"][0]
    assert schema.name == "foxglove.JointStates" and schema.encoding == "jsonschema"
    js = json.loads(first.data)
    assert [j["name"] for j in js["joints"]] == JOINTS
    assert js["joints"][1]["position"] == cycles["q"][0, 1] and js["joints"][2]["effort"] == cycles["tau_meas"][0, 2]
    assert js["timestamp"] == {"sec": int(cycles["stamp_ns"][0]) // 10**9, "nsec": int(cycles["stamp_ns"][0]) % 10**9}
    ctrl = json.loads(by_topic["/controller"][5][1].data)
    assert ctrl["seq"] == 5 and ctrl["s"] == cycles["s"][5].tolist() and ctrl["tau_cmd"] == cycles["tau_cmd"][5].tolist()
    assert summary.statistics.message_count == len(msgs)
    assert len(by_topic["/can/frames"]) == len(frames)


def test_frames_recorded_exactly(recorded):
    path, _, frames = recorded
    _, msgs = _messages(path)
    got = [json.loads(m.data) for _, c, m in msgs if c.topic == "/can/frames"]
    assert len(got) == len(frames)
    for d, fr in zip(got, frames):
        dlc = int(fr["dlc"])
        assert d["id"] == int(fr["can_id"]) and d["dir"] == ("tx" if fr["tx"] else "rx")
        assert bytes.fromhex(d["data"]) == fr["data"][:dlc].tobytes() and d["dlc"] == dlc
        assert d["seq"] == int(fr["cycle"]) and d["bus"] == BUSES[int(fr["bus"])]
        assert d["extended"] == bool(fr["flags"] & 1)
    assert any(d["extended"] for d in got) and any(d["dlc"] == 0 for d in got)


def test_readback_rebuilds_the_loop_records_bit_for_bit(recorded):
    path, cycles, frames = recorded
    rec = read_recording(path)
    assert rec.complete and rec.error == "" and rec.partial_cycles == 0
    assert rec.robot == "arm" and rec.joint_names == JOINTS and rec.bus_names == BUSES
    assert rec.cycles.dtype == cycles.dtype
    for name in cycles.dtype.names:
        assert np.array_equal(rec.cycles[name], cycles[name]), name
    assert np.array_equal(rec.frames, frames)
    assert rec.gaps() == []
    assert [e["message"] for e in rec.events] == [f"event at {s}" for s in (0, 350, 700, 1050)]
    assert rec.drives[0]["joint"] == "elbow" and rec.drives[0]["fault_code"] == 0x2310
    assert json.loads(rec.metadata["config"]["rate_hz"]) == 1000
    assert rec.metadata["hil.run"]["scenario"] == "step"
    assert rec.metadata["hil.versions"]["mcap"]
    assert rec.metadata["hil.recording.end"]["cycles_written"] == str(N)


def test_events_are_foxglove_log_and_every_message_matches_its_schema(recorded):
    path, _, _ = recorded
    _, msgs = _messages(path)
    seen = set()
    for schema, channel, message in msgs:
        problems = mcap_schemas.validate(json.loads(message.data), json.loads(schema.data))
        assert problems == [], (channel.topic, problems)
        seen.add((channel.topic, schema.name))
    assert ("/events", "foxglove.Log") in seen and ("/drives", "hil.DriveStatus") in seen
    assert ("/controller", "hil.ControllerState") in seen and ("/timing", "hil.CycleTiming") in seen
    assert ("/can/frames", "hil.CanFrame") in seen
    log = next(json.loads(m.data) for _, c, m in msgs if c.topic == "/events")
    assert log["level"] == 3 and log["name"] == "hil.test" and set(log) >= {"timestamp", "file", "line"}


def test_schemas_are_json_schema_documents_and_the_validator_can_fail():
    for topic, schema in mcap_schemas.CHANNELS.items():
        assert schema["type"] == "object" and schema["title"]
        assert set(schema["required"]) <= set(schema["properties"]), topic
        json.loads(mcap_schemas.schema_bytes(schema))
    bad = {"timestamp": {"sec": 1, "nsec": 2_000_000_000}, "seq": 1, "bus": "can0", "dir": "up", "id": -1,
           "extended": 0, "fd": False, "brs": False, "error": False, "remote": False, "dlc": 2, "data": "XYZ"}
    problems = " ".join(mcap_schemas.validate(bad, mcap_schemas.CAN_FRAME))
    for what in ("nsec", "dir", "id", "extended", "data"):
        assert what in problems
    assert mcap_schemas.validate({"timestamp": {"sec": 0, "nsec": 0}}, mcap_schemas.LOG)


def test_chunks_hold_at_most_100_ms(recorded):
    path, _, _ = recorded
    summary, _ = _messages(path)
    assert len(summary.chunk_indexes) >= N // 100
    for ci in summary.chunk_indexes:
        # message times include frames (stamps up to +50 µs after their cycle's deadline)
        assert ci.message_end_time - ci.message_start_time < 100_000_000
    rec = McapRecorder(path.parent / "size.mcap", robot="arm", joint_names=JOINTS, bus_names=BUSES)
    assert rec.chunk_size == 100 * estimate_cycle_bytes(JOINTS, BUSES)
    rec.finish()


def test_non_finite_values(tmp_path):
    cycles = make_cycles(3, len(JOINTS))
    cycles["tau_meas"][1, 2] = np.nan
    cycles["s"][2, 0] = np.nan
    with McapRecorder(tmp_path / "nan.mcap", robot="arm", joint_names=JOINTS) as rec:
        rec.write_cycles(cycles)
    _, msgs = _messages(tmp_path / "nan.mcap")
    js = [json.loads(m.data) for _, c, m in msgs if c.topic == "/joint_states"]
    assert "effort" not in js[1]["joints"][2] and "effort" in js[1]["joints"][1]
    for schema, _, m in msgs:
        assert mcap_schemas.validate(json.loads(m.data), json.loads(schema.data)) == []
    back = read_recording(tmp_path / "nan.mcap").cycles
    assert np.isnan(back["tau_meas"][1, 2]) and np.isnan(back["s"][2, 0]) and back["s"][1, 0] == cycles["s"][1, 0]


@pytest.mark.parametrize("n_joints", [0, 1, 3, 7])
def test_finite_cycles_are_templated_to_the_bytes_json_gives(n_joints):
    """The fast path of healthy runs writes exactly what json.dumps writes: floats of every
    magnitude (subnormal, huge, -0.0), 64-bit sequence numbers, log times before 1970, joint
    names that need escaping or hold a %."""
    rng = np.random.default_rng(n_joints)
    names = [f'j{i} "%s" ü' for i in range(n_joints)]
    enc = CycleEncoder(names, BUSES)
    cycles = make_cycles(40, n_joints)
    cycles["seq"] = rng.integers(0, 2**63, 40)
    cycles["stamp_ns"] = rng.integers(-10**12, 2**62, 40)
    cycles["t"] = rng.normal(size=40) * 1e3
    cycles["overrun"] = rng.integers(0, 2, 40)
    for name in JOINT_FIELDS:
        shape = cycles[name].shape
        cycles[name] = rng.normal(size=shape) * 10.0 ** rng.integers(-320, 300, size=shape)
    if n_joints:
        cycles["q"][0, 0] = -0.0
    assert enc.cycle_messages(cycles) == enc._cycle_messages_json(cycles)
    if n_joints:  # one non-finite value anywhere: the whole batch takes the json path
        cycles["e"][5, 0] = np.nan
        assert enc.cycle_messages(cycles) == enc._cycle_messages_json(cycles)


def test_finish_is_idempotent_and_later_writes_are_counted(tmp_path):
    path = tmp_path / "f.mcap"
    rec = McapRecorder(path, robot="arm", joint_names=JOINTS)
    rec.write_cycles(make_cycles(10, len(JOINTS)))
    rec.finish()
    size = path.stat().st_size
    rec.finish()
    rec.write_cycles(make_cycles(5, len(JOINTS), start=10))
    rec.write_event("info", "x", "late", 0)
    assert path.stat().st_size == size and rec.dropped_after_finish == 6
    assert len(read_recording(path).cycles) == 10


def test_context_manager_finishes_on_exception(tmp_path):
    path = tmp_path / "e.mcap"
    with pytest.raises(ZeroDivisionError):
        with McapRecorder(path, robot="arm", joint_names=JOINTS) as rec:
            rec.write_cycles(make_cycles(4, len(JOINTS)))
            1 / 0
    assert read_recording(path).complete


def test_unreadable_files_raise_recording_error(tmp_path):
    with pytest.raises(RecordingError, match="cannot open"):
        read_recording(tmp_path / "missing.mcap")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError):
        read_recording(tmp_path / "junk.mcap")
    with pytest.raises(RecordingError, match="cannot create"):
        McapRecorder(tmp_path / "no" / "dir" / "x.mcap", robot="arm", joint_names=JOINTS)


def test_truncated_prefix_reads_up_to_the_last_complete_chunk(recorded, tmp_path):
    path, cycles, frames = recorded
    data = path.read_bytes()
    summary, _ = _messages(path)
    chunks = summary.chunk_indexes
    for k in (1, len(chunks) // 2, len(chunks) - 1):
        ci = chunks[k]
        cut = ci.chunk_start_offset + ci.chunk_length // 2  # in the middle of chunk k
        part = tmp_path / f"cut{k}.mcap"
        part.write_bytes(data[:cut])
        rec = read_recording(part)
        assert not rec.complete and rec.error
        # exactly the cycles of chunks 0..k-1 (chunks are closed at cycle boundaries by time)
        end_ns = chunks[k - 1].message_end_time
        expected = int((cycles["stamp_ns"] <= end_ns).sum())
        assert len(rec.cycles) == expected > 0
        assert rec.cycles["seq"].tolist() == list(range(expected)) and rec.partial_cycles == 0
        for name in cycles.dtype.names:
            assert np.array_equal(rec.cycles[name], cycles[name][:expected]), name
        assert np.array_equal(rec.frames, frames[: len(rec.frames)])
        # mcap's own streaming reader agrees: it reads those chunks and then fails
        n_msgs = 0
        with pytest.raises(Exception):
            with open(part, "rb") as f:
                for record in StreamReader(f).records:
                    n_msgs += type(record).__name__ == "Message"
        assert n_msgs >= expected * 3


_WRITER_CHILD = textwrap.dedent("""
    import signal, sys
    sys.path.insert(0, {tests!r})
    from _hil_records import make_cycles, make_frames
    from hil.recording import McapRecorder
    joints = ["shoulder", "elbow", "wrist"]
    rec = McapRecorder(sys.argv[1], robot="arm", joint_names=joints, bus_names=["can0", "can1"])
    if sys.argv[2] == "term":
        def on_term(signum, frame):
            rec.finish()
            sys.exit(0)
        signal.signal(signal.SIGTERM, on_term)
    seq = 0
    while True:
        cycles = make_cycles(5, 3, start=seq)
        rec.write_cycles(cycles, make_frames(cycles, 3))
        seq += 5
        print(seq, flush=True)
""")


def _run_writer_until(tmp_path: Path, mode: str, cycles: int) -> tuple[Path, int, subprocess.Popen]:
    script = tmp_path / "writer.py"
    script.write_text(_WRITER_CHILD.format(tests=str(TESTS)))
    out = tmp_path / f"{mode}.mcap"
    proc = subprocess.Popen([sys.executable, str(script), str(out), mode], stdout=subprocess.PIPE, text=True)
    written = 0
    while written < cycles:
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        assert ready, "writer child stalled"
        written = int(proc.stdout.readline())
    return out, written, proc


def test_sigkilled_writer_loses_at_most_the_last_chunk(tmp_path):
    out, written, proc = _run_writer_until(tmp_path, "kill", 1500)
    proc.kill()  # SIGKILL: no finish, no flush, no atexit
    proc.wait(30)
    proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    rec = read_recording(out)
    assert not rec.complete
    n = len(rec.cycles)
    # everything reported written, minus at most one 100-cycle chunk (+ the batch in flight)
    assert written - 100 - 5 <= n <= written + 1000
    assert rec.cycles["seq"].tolist() == list(range(n))
    assert np.array_equal(rec.cycles, make_cycles(n, 3))


def test_finish_from_a_signal_handler_leaves_a_complete_file(tmp_path):
    out, written, proc = _run_writer_until(tmp_path, "term", 700)
    proc.send_signal(signal.SIGTERM)  # lands while the child is inside write_cycles, mostly
    proc.wait(30)
    proc.stdout.close()
    assert proc.returncode == 0
    rec = read_recording(out)
    assert rec.complete
    n = len(rec.cycles)
    assert n >= written and rec.cycles["seq"].tolist() == list(range(n))
