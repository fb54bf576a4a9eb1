"""RecordSink and SpscRing: real rings, real recorder files, real Zenoh sessions, real processes."""
from __future__ import annotations

import json
import os
import queue
import select
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh

from hil import keys
from hil.errors import HilError, RecordingError
from hil.readback import read_recording
from hil.recording import McapRecorder
from hil.ring import SpscRing
from hil.sink import SINK_EVENT_NAME, RecorderSpec, RecordSink, TelemetrySpec
from hil.telemetry import TelemetryPublisher
from hil.zenoh_config import make_zenoh_config

from _hil_records import free_port, make_cycles, make_frames

JOINTS = ("j1", "j2", "j3")
PER = 1 + 2 * len(JOINTS)
TESTS = Path(__file__).resolve().parent
TIMEOUT = 20.0


def _feed(sink: RecordSink, cycles: np.ndarray, frames: np.ndarray, events_every: int = 0) -> None:
    """What the loop does each cycle: its frames, then its record."""
    for i in range(len(cycles)):
        sink.submit_frames(frames[i * PER:(i + 1) * PER], PER)
        sink.submit_cycle(cycles[i])
        if events_every and i % events_every == 0:
            sink.submit_event("info", "hil.loop", f"cycle {i}", int(cycles["stamp_ns"][i]))


# ------------------------------------------------------------------------------- SpscRing
def test_ring_wraps_refuses_when_full_and_counts_losses():
    ring = SpscRing(np.dtype([("v", "<i8")]), 8)
    rows = np.zeros(20, dtype=ring.dtype)
    rows["v"] = np.arange(20)
    assert ring.push_many(rows, 6)
    first, second = ring.segments()
    assert first["v"].tolist() == list(range(6)) and len(second) == 0
    ring.advance(5)
    assert ring.push_many(rows[6:], 6)  # wraps: slots 6,7 then 0..3
    first, second = ring.segments()
    assert first["v"].tolist() == [5, 6, 7] and second["v"].tolist() == [8, 9, 10, 11]
    assert not ring.push_many(rows[12:], 2)  # 7 used + 2 > 8: all or nothing
    assert ring.push(rows[12]) and not ring.push(rows[13])
    assert ring.lost_rows == 3 and ring.lost_calls == 2 and ring.available() == 8
    ring.advance(8)
    assert ring.available() == 0 and ring.pushed == 13 and ring.popped == 13


def test_ring_in_a_foreign_buffer_is_seen_by_a_second_view():
    dtype = np.dtype([("v", "<u4")])
    buf = bytearray(SpscRing.nbytes(dtype, 4) + 16)
    producer = SpscRing(dtype, 4, buf, offset=16)
    consumer = SpscRing(dtype, 4, buf, offset=16, initialize=False)
    producer.push(np.array([(7,)], dtype=dtype)[0])
    assert consumer.available() == 1 and consumer.segments()[0]["v"].tolist() == [7]
    consumer.advance(1)
    assert producer.available() == 0


# ------------------------------------------------------------------------------- thread mode
def test_thread_sink_records_every_cycle_and_frame(tmp_path):
    cycles = make_cycles(3000, len(JOINTS))
    frames = make_frames(cycles, len(JOINTS))
    rec = McapRecorder(tmp_path / "t.mcap", robot="arm", joint_names=JOINTS, bus_names=("can0", "can1"))
    sink = RecordSink(len(JOINTS), recorder=rec, period_s=0.002)
    _feed(sink, cycles, frames, events_every=1000)
    sink.submit_drive_status("j2", {"state": "OPERATION_ENABLED", "statusword": 0x0237}, int(cycles["stamp_ns"][-1]))
    stats = sink.close()
    assert rec.finished and not sink.consumer_alive
    assert stats.overflowed_cycles == stats.overflowed_frames == 0
    assert stats.submitted_cycles == stats.written_cycles == 3000
    assert stats.submitted_frames == stats.written_frames == len(frames)
    assert 1 <= stats.max_batch <= 3000
    back = read_recording(tmp_path / "t.mcap")
    assert back.complete and np.array_equal(back.cycles, cycles) and np.array_equal(back.frames, frames)
    assert [e["message"] for e in back.events] == ["cycle 0", "cycle 1000", "cycle 2000"]
    assert back.drives[0]["statusword"] == 0x0237
    assert back.metadata["hil.recording.end"]["sink_lost_cycles"] == "0"


def test_overflow_is_counted_and_reported_as_events_in_mcap_and_zenoh(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    pub_s = zenoh.open(make_zenoh_config(listen=[endpoint]))
    sub_s = zenoh.open(make_zenoh_config(connect=[endpoint]))
    got: queue.Queue = queue.Queue()
    matched = threading.Event()
    sub = sub_s.declare_subscriber(keys.events("arm"), lambda s: got.put(json.loads(s.payload.to_bytes())))
    probe = pub_s.declare_publisher(keys.events("arm"))
    listener = probe.declare_matching_listener(lambda st: st.matching and matched.set())
    assert probe.matching_status or matched.wait(TIMEOUT)
    try:
        cycles = make_cycles(300, len(JOINTS))
        frames = make_frames(cycles, len(JOINTS))
        rec = McapRecorder(tmp_path / "o.mcap", robot="arm", joint_names=JOINTS)
        tel = TelemetryPublisher(pub_s, "arm", JOINTS)
        # consumer not started yet: the loop runs ahead of it, as in a long consumer stall
        sink = RecordSink(len(JOINTS), recorder=rec, telemetry=tel, cycle_capacity=100,
                          frame_capacity=50 * PER, start=False)
        _feed(sink, cycles, frames)
        assert sink.stats().overflowed_cycles == 200 and sink.stats().overflowed_frames == 250 * PER
        sink.start()
        stats = sink.close()
        assert stats.written_cycles == 100 and stats.overflowed_cycles == 200
        back = read_recording(tmp_path / "o.mcap")
        assert back.seq.tolist() == list(range(100))
        lost = [e for e in back.events if e["name"] == SINK_EVENT_NAME]
        assert len(lost) == 1 and lost[0]["level"] == 3
        assert "lost 200 cycle records and 1750 CAN frames" in lost[0]["message"]
        event = got.get(timeout=TIMEOUT)
        assert event["name"] == SINK_EVENT_NAME and "lost 200 cycle records" in event["message"]
    finally:
        listener.undeclare()
        probe.undeclare()
        sub.undeclare()
        sub_s.close()
        pub_s.close()


def test_consumer_failure_surfaces_through_check_and_close(tmp_path):
    rec = McapRecorder(tmp_path / "fail.mcap", robot="arm", joint_names=JOINTS)
    sink = RecordSink(len(JOINTS), recorder=rec, start=False)
    os.close(rec._file.fd)  # the disk goes away underneath the recorder
    sink.submit_cycle(make_cycles(1, len(JOINTS))[0])
    sink.start()
    with pytest.raises(RecordingError, match="recorder"):
        sink.close()
    with pytest.raises(RecordingError):
        sink.check()
    assert sink.close(raise_errors=False).consumer_errors >= 1


def test_process_mode_needs_specs():
    rec_like = object()
    with pytest.raises(HilError, match="RecorderSpec"):
        RecordSink(3, recorder=rec_like, mode="process")
    with pytest.raises(HilError, match="mode"):
        RecordSink(3, mode="fibre")


# ------------------------------------------------------------------------------- process mode
def test_process_sink_records_and_publishes(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cycles = make_cycles(2000, len(JOINTS))
    frames = make_frames(cycles, len(JOINTS))
    spec = RecorderSpec(str(tmp_path / "p.mcap"), robot="arm", joint_names=JOINTS, bus_names=("can0", "can1"),
                        metadata={"config": {"mode": "process"}})
    tel = TelemetrySpec(robot="arm", joint_names=JOINTS, decimation=10, listen=(endpoint,))
    sink = RecordSink(len(JOINTS), recorder=spec, telemetry=tel, mode="process", period_s=0.002)
    assert sink.consumer_pid != os.getpid() and sink.consumer_alive
    sub_s = zenoh.open(make_zenoh_config(connect=[endpoint]))
    got: queue.Queue = queue.Queue()
    sub = sub_s.declare_subscriber(keys.state("arm"), lambda s: got.put(json.loads(s.payload.to_bytes())))
    try:
        # the consumer publishes as it drains: keep feeding until a sample arrives
        seen = None
        i = 0
        while seen is None:
            assert i < len(cycles), "no telemetry sample from the sink process"
            _feed(sink, cycles[i:i + 100], frames[i * PER:(i + 100) * PER])
            i += 100
            try:
                seen = got.get(timeout=1.0)
            except queue.Empty:
                pass
        assert seen["seq"] % 10 == 0 and seen["q"] == cycles["q"][seen["seq"]].tolist()
        _feed(sink, cycles[i:], frames[i * PER:])
        stats = sink.close()
    finally:
        sub.undeclare()
        sub_s.close()
    assert stats.written_cycles == 2000 and stats.overflowed_cycles == 0
    back = read_recording(tmp_path / "p.mcap")
    assert back.complete and np.array_equal(back.cycles, cycles) and np.array_equal(back.frames, frames)
    assert back.metadata["config"]["mode"] == "process"


_LOOP_CHILD = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    from _hil_records import make_cycles, make_frames
    from hil.sink import RecordSink, RecorderSpec
    joints = ("j1", "j2", "j3")
    sink = RecordSink(3, recorder=RecorderSpec(sys.argv[1], robot="arm", joint_names=joints), mode="process")
    print(sink.consumer_pid, flush=True)
    seq = 0
    while True:
        cycles = make_cycles(50, 3, start=seq)
        frames = make_frames(cycles, 3)
        for i in range(50):
            while not sink.submit_frames(frames[i * 7:(i + 1) * 7], 7):
                pass  # test only: wait for room rather than lose rows
            while not sink.submit_cycle(cycles[i]):
                pass
        seq += 50
        print(seq, flush=True)
""")


def test_sigkilled_loop_process_still_gets_a_complete_recording(tmp_path):
    script = tmp_path / "loop.py"
    script.write_text(_LOOP_CHILD.format(tests=str(TESTS)))
    out = tmp_path / "k.mcap"
    proc = subprocess.Popen([sys.executable, str(script), str(out)], stdout=subprocess.PIPE, text=True)
    lines = []
    while len(lines) < 1 or int(lines[-1]) < 1000 or len(lines) < 2:
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        assert ready, "loop child stalled"
        lines.append(proc.stdout.readline())
    consumer_pid, submitted = int(lines[0]), int(lines[-1])
    pidfd = os.pidfd_open(consumer_pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    proc.stdout.close()
    ready, _, _ = select.select([pidfd], [], [], 30.0)  # readable when the consumer exits
    os.close(pidfd)
    assert ready, "sink process did not finish after its parent died"
    back = read_recording(out)
    assert back.complete
    n = len(back.cycles)
    assert n >= submitted and back.seq.tolist() == list(range(n))
    assert np.array_equal(back.cycles, make_cycles(n, 3))
    assert any("disappeared" in e["message"] for e in back.events)


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two CPUs: one for the loop, one for the sink")
def test_process_sink_keeps_off_the_loops_cpu(tmp_path):
    """The loop pins itself to one CPU; the MCAP/Zenoh process must not run there (it would
    evict the loop's caches while the loop sleeps: measured +31 % on the loop's p99 work)."""
    spec = RecorderSpec(str(tmp_path / "k.mcap"), robot="arm", joint_names=JOINTS, bus_names=("can0",), metadata={})
    sink = RecordSink(len(JOINTS), recorder=spec, mode="process", period_s=0.002)
    try:
        loop_cpu = max(os.sched_getaffinity(0))
        assert sink.keep_off_cpu(loop_cpu) is None
        allowed = os.sched_getaffinity(sink._process.pid)
        assert loop_cpu not in allowed and allowed
    finally:
        sink.close()
    thread = RecordSink(len(JOINTS), recorder=McapRecorder(tmp_path / "t.mcap", robot="arm", joint_names=JOINTS),
                        mode="thread")
    try:
        assert thread.keep_off_cpu(0) is None  # a thread shares the loop's process: nothing to move
    finally:
        thread.close()
