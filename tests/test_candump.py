"""--candump: a real RecordSink (thread and process mode) fed frames captured from real python-can
buses writes .log/.asc/.blf files that python-can's readers read back frame for frame equal to
the MCAP /can/frames channel of the same run (within each format's documented resolution)."""
from __future__ import annotations

import re
import uuid

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.candump import (CANDUMP_FORMATS, CandumpSpec, CandumpWriter, frame_to_message, message_to_frame,
                         read_candump)
from hil.errors import RecordingError
from hil.readback import read_recording
from hil.record import (FRAME_DTYPE, FRAME_FLAG_BRS, FRAME_FLAG_ERROR, FRAME_FLAG_EXTENDED, FRAME_FLAG_FD,
                        FRAME_FLAG_REMOTE)
from hil.frames import FrameBuffer, FrameCollector
from hil.sink import RecorderSpec, RecordSink

from _hil_records import make_cycles

JOINTS = ("j1", "j2", "j3")
BUSES = ("can0", "arm_b")  # a non-numeric name: .asc/.blf must carry the index, .log the name
N_CYCLES = 60
RECV_TIMEOUT = 5.0
#: Timestamp resolution of each format as written by python-can (module doc of hil.candump), ns.
RESOLUTION_NS = {".log": 1000, ".asc": 1000, ".blf": 1000}


class _ListSink:
    """Stands in for RecordSink while capturing: keeps what FrameBuffer hands over."""

    def __init__(self) -> None:
        self.batches: list[np.ndarray] = []

    def submit_frames(self, rows: np.ndarray, count: int) -> bool:
        self.batches.append(rows[:count].copy())
        return True


def _exchange(host: can.BusABC, drive: can.BusABC, collector: FrameCollector, msg: can.Message,
              reply: can.Message | None) -> None:
    """host sends msg; the drive receives it and maybe replies; the host receives the reply.
    Both directions go through the loop's own FrameCollector, as in hil.runtime."""
    host.send(msg)
    collector(msg, True)
    got = drive.recv(RECV_TIMEOUT)
    assert got is not None and got.arbitration_id == msg.arbitration_id
    if reply is not None:
        drive.send(reply)
        back = host.recv(RECV_TIMEOUT)
        assert back is not None
        collector(back, False)


@pytest.fixture(scope="module")
def captured() -> tuple[np.ndarray, list[np.ndarray]]:
    """N_CYCLES of CiA 402-/MIT-like traffic on two python-can virtual buses, captured by the
    loop's FrameBuffer: SYNC, commands, replies, extended ids, FD (+BRS), remote and error frames."""
    tag = uuid.uuid4().hex[:8]
    pairs = [(can.Bus(interface="virtual", channel=f"cd-{tag}-{b}", receive_own_messages=False),
              can.Bus(interface="virtual", channel=f"cd-{tag}-{b}", receive_own_messages=False)) for b in BUSES]
    sink = _ListSink()
    frames = FrameBuffer()
    frames.sink = sink
    collectors = [FrameCollector(i, frames) for i in range(len(BUSES))]
    try:
        for k in range(N_CYCLES):
            frames.reset(k)
            (h0, d0), (h1, d1) = pairs
            _exchange(h0, d0, collectors[0], can.Message(arbitration_id=0x080, is_extended_id=False, data=b""), None)
            for j in range(2):
                cmd = can.Message(arbitration_id=0x201 + j, is_extended_id=False,
                                  data=bytes([0x0F, 0x00, k & 0xFF, j]))
                reply = can.Message(arbitration_id=0x181 + j, is_extended_id=False,
                                    data=bytes((k + j + i) & 0xFF for i in range(8)))
                _exchange(h0, d0, collectors[0], cmd, reply)
            # bus 1: an MIT motor on CAN FD with BRS, 8-byte command, 16-byte reply
            cmd = can.Message(arbitration_id=0x003, is_extended_id=False, is_fd=True, bitrate_switch=True,
                              data=bytes([0x7F, 0xFF, 0x80, 0x00, k & 0xFF, 0x33, 0x37, 0xFF]))
            reply = can.Message(arbitration_id=0x013, is_extended_id=False, is_fd=True, bitrate_switch=k % 2 == 0,
                                data=bytes((3 * k + i) & 0xFF for i in range(16)))
            _exchange(h1, d1, collectors[1], cmd, reply)
            if k % 10 == 3:  # an extended-id frame and a remote request
                _exchange(h1, d1, collectors[1], can.Message(arbitration_id=0x1ABCDE0 + k, is_extended_id=True,
                                                             data=bytes([k & 0xFF] * 5)), None)
                _exchange(h0, d0, collectors[0], can.Message(arbitration_id=0x701, is_extended_id=False,
                                                             is_remote_frame=True, dlc=1), None)
            if k % 20 == 7:  # a bus-off error frame as SocketCAN delivers it (class in the id)
                err = can.Message(arbitration_id=0x040, is_error_frame=True, is_extended_id=False,
                                  data=bytes([0, 0, 0, 0, 0, 0, 0x7F, 0x80]))
                d0.send(err)
                back = h0.recv(RECV_TIMEOUT)
                assert back is not None and back.is_error_frame
                collectors[0](back, False)
            frames.flush()
    finally:
        for pair in pairs:
            for bus in pair:
                bus.shutdown()
    per_cycle = sink.batches
    assert len(per_cycle) == N_CYCLES
    return np.concatenate(per_cycle), per_cycle


def test_captured_traffic_has_every_kind_of_frame(captured) -> None:
    allf, _ = captured
    flags = allf["flags"]
    for flag in (FRAME_FLAG_EXTENDED, FRAME_FLAG_FD, FRAME_FLAG_BRS, FRAME_FLAG_ERROR, FRAME_FLAG_REMOTE):
        assert (flags & flag).any(), hex(flag)
    assert set(allf["bus"].tolist()) == {0, 1} and set(allf["tx"].tolist()) == {0, 1}
    assert allf["dlc"].max() == 16


def _payload(frames: np.ndarray) -> np.ndarray:
    """data[:dlc] of each row, zero beyond (the loop reuses rows and leaves stale bytes past dlc)."""
    keep = np.arange(frames["data"].shape[1])[None, :] < frames["dlc"][:, None]
    return np.where(keep, frames["data"], 0)


def _field(frames: np.ndarray, name: str) -> np.ndarray:
    return _payload(frames) if name == "data" else frames[name]


def _run_sink(tmp_path, mode: str, suffix: str, per_cycle: list[np.ndarray]):
    mcap = tmp_path / "run.mcap"
    log = tmp_path / f"run{suffix}"
    cycles = make_cycles(len(per_cycle), len(JOINTS))
    with RecordSink(len(JOINTS), mode=mode,
                    recorder=RecorderSpec(path=str(mcap), robot="arm", joint_names=JOINTS, bus_names=BUSES),
                    candump=CandumpSpec(str(log), BUSES)) as sink:
        for k, batch in enumerate(per_cycle):
            assert sink.submit_frames(batch, len(batch))
            assert sink.submit_cycle(cycles[k])
    stats = sink.close()
    assert stats.overflowed_frames == 0 and stats.consumer_errors == 0
    return read_recording(mcap), read_candump(log, BUSES), log


def _assert_same_frames(mcap: np.ndarray, log: np.ndarray, suffix: str) -> None:
    """Frame for frame, in order; error frames only for what the format keeps (hil.candump doc)."""
    assert len(log) == len(mcap)
    stamp_err = np.abs(log["stamp_ns"].astype(np.int64) - mcap["stamp_ns"].astype(np.int64))
    assert stamp_err.max() <= RESOLUTION_NS[suffix], (suffix, int(stamp_err.max()))
    is_err = (mcap["flags"] & FRAME_FLAG_ERROR) != 0
    assert ((log["flags"] & FRAME_FLAG_ERROR) != 0).tolist() == is_err.tolist()
    ok = ~is_err
    for name in ("bus", "tx", "flags", "dlc", "can_id", "data"):
        assert np.array_equal(_field(log, name)[ok], _field(mcap, name)[ok]), (suffix, name)
    if suffix in (".asc", ".blf"):
        assert np.array_equal(log["bus"][is_err], mcap["bus"][is_err])
    if suffix == ".blf":
        for name in ("can_id", "dlc", "data"):
            assert np.array_equal(_field(log, name)[is_err], _field(mcap, name)[is_err]), name


@pytest.mark.parametrize("mode", ["thread", "process"])
@pytest.mark.parametrize("suffix", CANDUMP_FORMATS)
def test_mcap_frames_and_candump_agree_frame_for_frame(tmp_path, captured, mode, suffix) -> None:
    allf, per_cycle = captured
    rec, log, _ = _run_sink(tmp_path, mode, suffix, per_cycle)
    assert rec.complete
    for name in ("stamp_ns", "bus", "tx", "flags", "dlc", "can_id", "data"):  # MCAP = what the loop captured
        assert np.array_equal(_field(rec.frames, name), _field(allf, name)), name
    _assert_same_frames(rec.frames, log, suffix)


def test_log_is_candump_dash_L_text_with_bus_names_and_direction(tmp_path, captured) -> None:
    _, per_cycle = captured
    _, _, log = _run_sink(tmp_path, "thread", ".log", per_cycle[:12])
    lines = log.read_text().splitlines()
    pattern = re.compile(r"^\(\d+\.\d{6}\) (can0|arm_b) [0-9A-F]{3}(?:[0-9A-F]{5})?#[#0-9A-FR]*( [RT])?$")
    assert lines and all(pattern.match(line) for line in lines), [ln for ln in lines if not pattern.match(ln)][:3]
    assert any(line.startswith("(") and " arm_b 003##1" in line and line.endswith(" T") for line in lines)
    assert any(" can0 181#" in line and line.endswith(" R") for line in lines)


def test_a_mismatch_would_be_caught(tmp_path, captured) -> None:
    """The comparison itself can fail: one flipped byte or direction is found."""
    _, per_cycle = captured
    rec, log, _ = _run_sink(tmp_path, "thread", ".blf", per_cycle[:5])
    _assert_same_frames(rec.frames, log, ".blf")
    for field, change in (("data", lambda r: r["data"].__setitem__(0, r["data"][0] ^ 1)),
                          ("tx", lambda r: r.__setitem__("tx", 1 - r["tx"]))):
        bad = log.copy()
        change(bad[1])
        with pytest.raises(AssertionError):
            _assert_same_frames(rec.frames, bad, ".blf")


def test_unknown_suffix_is_refused_before_anything_starts(tmp_path) -> None:
    with pytest.raises(RecordingError, match=r"run\.txt.*\.log, \.asc, \.blf"):
        CandumpSpec(str(tmp_path / "run.txt"), BUSES)
    with pytest.raises(RecordingError, match="no suffix"):
        CandumpWriter(tmp_path / "run", BUSES)


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_an_uncreatable_candump_fails_at_start(tmp_path, mode) -> None:
    bad = CandumpSpec(str(tmp_path / "missing-dir" / "run.log"), BUSES)
    with pytest.raises(RecordingError, match=r"--candump .*missing-dir.*cannot create"):
        RecordSink(len(JOINTS), mode=mode, candump=bad)


def test_a_failing_candump_does_not_stop_the_mcap_recording(tmp_path, captured) -> None:
    """Disk full under the log mid-run (/dev/full): the log is dropped and reported, the MCAP
    recording goes on and finishes complete."""
    _, per_cycle = captured
    mcap = tmp_path / "run.mcap"
    full = tmp_path / "run.log"
    full.symlink_to("/dev/full")
    sink = RecordSink(len(JOINTS), mode="process", candump=CandumpSpec(str(full), BUSES),
                      recorder=RecorderSpec(path=str(mcap), robot="arm", joint_names=JOINTS, bus_names=BUSES))
    cycles = make_cycles(len(per_cycle), len(JOINTS))
    for k, batch in enumerate(per_cycle):
        assert sink.submit_frames(batch, len(batch))
        assert sink.submit_cycle(cycles[k])
    with pytest.raises(RecordingError, match=r"candump: RecordingError: --candump .*run\.log: write failed"):
        sink.close()
    assert sink.stats().consumer_errors == 1
    rec = read_recording(mcap)
    assert rec.complete and len(rec.cycles) == len(per_cycle) and len(rec.frames) == sum(map(len, per_cycle))


_row = st.fixed_dictionaries({
    "stamp_ns": st.integers(1_600_000_000_000_000_000, 1_900_000_000_000_000_000),
    "bus": st.integers(0, 3), "tx": st.integers(0, 1),
    "flags": st.sampled_from([0, FRAME_FLAG_EXTENDED, FRAME_FLAG_FD, FRAME_FLAG_FD | FRAME_FLAG_BRS,
                              FRAME_FLAG_EXTENDED | FRAME_FLAG_FD | FRAME_FLAG_BRS, FRAME_FLAG_REMOTE,
                              FRAME_FLAG_ERROR]),
    "can_id": st.integers(0, 0x1FFFFFFF), "data": st.binary(max_size=64)})


@settings(max_examples=200, deadline=None)
@given(_row)
def test_frame_message_round_trip(values) -> None:
    row = np.zeros(1, dtype=FRAME_DTYPE)
    data = b"" if values["flags"] & FRAME_FLAG_REMOTE else values["data"]
    row[0]["stamp_ns"], row[0]["bus"], row[0]["tx"] = values["stamp_ns"], values["bus"], values["tx"]
    row[0]["flags"], row[0]["can_id"], row[0]["dlc"] = values["flags"], values["can_id"], len(data)
    row[0]["data"][: len(data)] = np.frombuffer(data, dtype=np.uint8)
    msg = frame_to_message(row[0], channel="can0")
    assert msg.is_rx == (values["tx"] == 0) and bytes(msg.data) == data and msg.channel == "can0"
    back = np.zeros(1, dtype=FRAME_DTYPE)
    message_to_frame(back, 0, msg, bus=values["bus"])
    assert abs(int(back[0]["stamp_ns"]) - values["stamp_ns"]) <= 256  # float seconds near 1.7e9
    for name in ("bus", "tx", "flags", "dlc", "can_id", "data"):
        assert np.array_equal(back[0][name], row[0][name]), name


def _reference_row(row: np.void, bus: int, msg: can.Message, tx: bool, cycle: int) -> None:
    """The loop's row, field by field (what FrameBuffer.add wrote before it packed the row)."""
    from hil.candump import message_flags

    row["stamp_ns"] = int(msg.timestamp * 1e9)
    row["cycle"], row["bus"], row["tx"], row["flags"] = cycle, bus, tx, message_flags(msg)
    n = len(msg.data)
    row["dlc"], row["can_id"] = n, msg.arbitration_id
    row["data"][:n] = np.frombuffer(bytes(msg.data), dtype=np.uint8)


_message = st.builds(
    lambda kind, ext, brs, arb, data, dlc, stamp: can.Message(
        timestamp=stamp, arbitration_id=arb if ext or kind == "error" else arb & 0x7FF,
        is_extended_id=ext, is_fd=kind == "fd", bitrate_switch=brs and kind == "fd",
        is_error_frame=kind == "error", is_remote_frame=kind == "remote",
        dlc=dlc if kind == "remote" else None,
        data=None if kind == "remote" else (data if kind == "fd" else data[:8]), check=False),
    st.sampled_from(["classic", "fd", "remote", "error"]), st.booleans(), st.booleans(),
    st.integers(0, 0x1FFFFFFF), st.binary(max_size=64), st.integers(0, 8),
    st.floats(1_600_000_000.0, 1_900_000_000.0))


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), _message, st.booleans()), min_size=1, max_size=40))
def test_frame_buffer_rows_and_wire_time_match_the_field_by_field_record(frames_in) -> None:
    """FrameBuffer.add packs the row in one go and caches wire time per frame kind: every field
    equals the field-by-field record, bytes past dlc are zero (rows are reused), and the bus time
    equals the uncached sum."""
    from virtual_bus.timing import frame_duration_s

    rates = [(1_000_000, 5_000_000), (500_000, 2_000_000), (250_000, None), (125_000, None)]
    wire_time = lambda msg, i: frame_duration_s(msg, rates[i][0], rates[i][1] if msg.is_fd else None)  # noqa: E731
    fb = FrameBuffer(capacity=16)
    fb.use_wire_time(wire_time)
    fb.rows["data"] = 0xEE  # stale bytes of earlier cycles
    sink = _ListSink()
    fb.sink = sink
    fb.reset(7)
    expect_busy = [0.0] * 4
    for bus, msg, tx in frames_in:
        fb.add(bus, msg, tx)
        expect_busy[bus] += wire_time(msg, bus)
    fb.flush()
    got = np.concatenate(sink.batches)
    ref = np.zeros(len(frames_in), dtype=FRAME_DTYPE)
    for i, (bus, msg, tx) in enumerate(frames_in):
        _reference_row(ref[i], bus, msg, tx, 7)
    for name in ("stamp_ns", "cycle", "bus", "tx", "flags", "dlc", "can_id"):
        assert got[name].tolist() == ref[name].tolist(), name
    assert got["data"].tolist() == ref["data"].tolist()
    assert fb.tx_total == sum(tx for _, _, tx in frames_in)
    assert fb.rx_total == len(frames_in) - fb.tx_total
    assert fb.busy_by_bus[:4].tolist() == pytest.approx(expect_busy, rel=1e-12, abs=0)


def test_frame_buffer_stamps_a_non_epoch_timestamp_with_the_local_clock() -> None:
    import time

    fb = FrameBuffer()
    before = time.time_ns()
    fb.add(0, can.Message(timestamp=12.5, arbitration_id=0x80, data=b""), True)
    after = time.time_ns()
    assert before <= int(fb.rows[0]["stamp_ns"]) <= after


def test_frame_buffer_without_a_sink_counts_overflow() -> None:
    fb = FrameBuffer(capacity=2)
    msg = can.Message(timestamp=1.7e9, arbitration_id=0x1, data=b"\x01")
    for _ in range(5):
        fb.add(0, msg, False)
    assert fb.count == 2 and fb.overflow == 3 and fb.rx_total == 5
