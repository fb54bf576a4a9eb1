"""read_recording's incremental decoder and the windowed RunStream: real McapRecorder files,
rewritten by mcap's own Writer with their records reordered, split or damaged, must read back
as the loop wrote them, whole or window by window."""
from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from hil.errors import RecordingError
from hil.readback import read_recording
from hil.readback_decode import RowBlocks
from hil.readback_stream import RunStream
from hil.record import FRAME_DTYPE
from hil.recording import McapRecorder
from hil.recording_parts import PartedRecorder

from _hil_records import make_cycles, make_frames

JOINTS = ["shoulder", "elbow", "wrist"]
BUSES = ["can0", "can1"]
N = 300
PER = 1 + 2 * len(JOINTS)


@pytest.fixture(scope="module")
def original(tmp_path_factory) -> tuple[Path, np.ndarray, np.ndarray]:
    path = tmp_path_factory.mktemp("readback") / "run.mcap"
    cycles = make_cycles(N, len(JOINTS))
    frames = make_frames(cycles, len(JOINTS))
    with McapRecorder(path, robot="arm", joint_names=JOINTS, bus_names=BUSES,
                      metadata={"config": {"rate_hz": 1000, "controller": "ismc"}}) as rec:
        for s in range(0, N, 10):
            rec.write_cycles(cycles[s:s + 10], frames[s * PER:(s + 10) * PER])
        rec.write_event("info", "hil.test", "done", int(cycles["stamp_ns"][-1]))
    return path, cycles, frames


def _rewrite(src: Path, dst: Path, *, order=None, edit=None, metadata_last: bool = False) -> None:
    """Copy src's schemas, channels, messages and metadata into a new MCAP file with mcap's
    Writer: ``order`` permutes the messages, ``edit(topic, index, data)`` may replace a payload."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = list(reader.iter_messages(log_time_order=False))
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
    if order is not None:
        messages = order(messages)
    with open(dst, "wb") as out:
        writer = Writer(out)
        writer.start(profile="", library="test")
        if not metadata_last:
            for name, values in metadata:
                writer.add_metadata(name, values)
        schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channel_ids = {cid: writer.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id])
                       for cid, c in summary.channels.items()}
        for index, (_, channel, message) in enumerate(messages):
            data = message.data if edit is None else edit(channel.topic, index, message.data)
            writer.add_message(channel_ids[channel.id], message.log_time, data, message.publish_time,
                               message.sequence)
        if metadata_last:
            for name, values in metadata:
                writer.add_metadata(name, values)
        writer.finish()


def test_reordered_messages_still_join_into_the_same_cycles(original, tmp_path: Path) -> None:
    path, cycles, frames = original
    shuffled = tmp_path / "shuffled.mcap"

    def shuffle(messages):
        messages = list(messages)
        random.Random(5).shuffle(messages)  # a cycle's three messages far apart, in any order
        return messages

    _rewrite(path, shuffled, order=shuffle)
    rec = read_recording(shuffled)
    assert rec.complete and rec.partial_cycles == 0
    assert rec.cycles.tobytes() == cycles.tobytes()  # sorted by seq again, every value exact
    back = rec.frames[np.lexsort((rec.frames["stamp_ns"], rec.frames["cycle"]))]
    want = frames[np.lexsort((frames["stamp_ns"], frames["cycle"]))]
    assert back.tobytes() == want.tobytes()


def test_messages_before_the_metadata_are_kept(original, tmp_path: Path) -> None:
    path, cycles, frames = original
    late = tmp_path / "late.mcap"
    _rewrite(path, late, metadata_last=True)
    rec = read_recording(late)
    assert rec.cycles.tobytes() == cycles.tobytes()
    assert rec.frames.tobytes() == frames.tobytes()
    assert [str(e["message"]) for e in rec.events] == ["done"]


def test_a_cycle_missing_one_message_is_counted_partial(original, tmp_path: Path) -> None:
    path, cycles, _ = original
    holed = tmp_path / "holed.mcap"

    def drop_timing_of_cycle_7(messages):
        return [m for m in messages
                if not (m[1].topic == "/timing" and json.loads(m[2].data)["seq"] == 7)]

    _rewrite(path, holed, order=drop_timing_of_cycle_7)
    rec = read_recording(holed)
    assert rec.partial_cycles == 1
    assert 7 not in rec.cycles["seq"] and len(rec.cycles) == N - 1
    assert rec.gaps() == [(7, 1)]


def test_a_message_that_breaks_its_schema_is_named(original, tmp_path: Path) -> None:
    path, _, _ = original
    bad = tmp_path / "bad.mcap"
    hits: list[int] = []

    def break_one_controller_message(topic: str, index: int, data: bytes) -> bytes:
        if topic == "/controller" and not hits:
            hits.append(index)
            d = json.loads(data)
            del d["tau_cmd"]
            return json.dumps(d).encode()
        return data

    _rewrite(path, bad, edit=break_one_controller_message)
    with pytest.raises(RecordingError, match=r"corrupt hil recording: .*cycle 0: .*KeyError: 'tau_cmd'"):
        read_recording(bad)


def test_a_message_that_is_not_json_is_named_not_taken_for_a_torn_file(original, tmp_path: Path) -> None:
    path, _, _ = original
    bad = tmp_path / "garbage.mcap"
    hits: list[int] = []

    def garble_one_frame(topic: str, index: int, data: bytes) -> bytes:
        if topic == "/can/frames" and len(hits) < 1:
            hits.append(index)
            return b"{not json"
        return data

    _rewrite(path, bad, edit=garble_one_frame)
    with pytest.raises(RecordingError, match=r"garbage\.mcap: corrupt hil recording: /can/frames message \d+: "
                                             r"JSONDecodeError"):
        read_recording(bad)


def test_row_blocks_keep_order_across_block_boundaries() -> None:
    blocks = RowBlocks(FRAME_DTYPE, block_rows=4)
    for i in range(11):
        block, row = blocks.slot()
        block[row]["can_id"] = 100 + i
    assert len(blocks) == 11
    assert blocks.array()["can_id"].tolist() == list(range(100, 111))
    assert len(RowBlocks(FRAME_DTYPE).array()) == 0


def _gather(stream) -> tuple[list, np.ndarray, np.ndarray, list[str]]:
    windows = list(stream.windows())
    cycles = np.concatenate([w.cycles for w in windows])
    frames = np.concatenate([w.frames for w in windows])
    events = [str(e["message"]) for w in windows for e in w.events]
    for w in windows:  # each window's frames are its own cycles' (start-up frames carry cycle 0)
        if len(w.cycles):
            assert set(w.frames["cycle"].tolist()) <= set(w.cycles["seq"].tolist())
    return windows, cycles, frames, events


def test_a_run_stream_hands_out_every_cycle_once_with_its_frames(original) -> None:
    path, cycles, frames = original
    stream = RunStream(path, margin_cycles=20, pump_messages=60)
    assert stream.joint_names == JOINTS and stream.metadata["config"]["rate_hz"] == "1000"  # known before any window
    windows, got_cycles, got_frames, events = _gather(stream)
    assert len(windows) > 5 and [w.last for w in windows] == [False] * (len(windows) - 1) + [True]
    assert got_cycles.tobytes() == cycles.tobytes()
    by_cycle = frames[np.argsort(frames["cycle"], kind="stable")]  # what replay sorted the whole run into
    assert got_frames.tobytes() == by_cycle.tobytes()
    assert events == ["done"]
    assert stream.complete and stream.error == "" and "hil.recording.end" in stream.metadata


def test_a_run_stream_follows_the_parts_and_reports_a_torn_last_one(tmp_path: Path) -> None:
    cycles = make_cycles(2500, len(JOINTS))
    frames = make_frames(cycles, len(JOINTS))
    rec = PartedRecorder(tmp_path / "run.mcap", robot="arm", joint_names=JOINTS, bus_names=BUSES,
                         metadata={"rate_hz": "1000"}, part_s=1.0)
    for i in range(0, len(cycles), 37):
        rec.write_cycles(cycles[i:i + 37], frames[i * PER:(i + 37) * PER])
    rec.finish()
    assert len(rec.parts) == 3
    windows, got_cycles, got_frames, _ = _gather(RunStream(tmp_path / "run.mcap", margin_cycles=100, pump_messages=500))
    assert got_cycles.tobytes() == cycles.tobytes()
    assert got_frames.tobytes() == frames[np.argsort(frames["cycle"], kind="stable")].tobytes()

    last = Path(rec.parts[-1])
    last.write_bytes(last.read_bytes()[: last.stat().st_size // 2])  # as kill -9 leaves it
    stream = RunStream(tmp_path / "run.mcap", margin_cycles=100, pump_messages=500)
    _, torn, _, _ = _gather(stream)
    assert not stream.complete and last.name in stream.error
    assert 2000 < len(torn) < 2500 and np.array_equal(torn["seq"], np.arange(len(torn)))


def test_the_release_margin_covers_the_sink_rings() -> None:
    """A cycle's frames and events reach the file at most a drain (a ring's worth of cycles)
    after the cycle: replay's margin must stay above that if the rings grow."""
    from hil.readback_stream import DEFAULT_MARGIN_CYCLES
    from hil.sink import DEFAULT_CYCLE_CAPACITY

    assert DEFAULT_MARGIN_CYCLES >= 2 * DEFAULT_CYCLE_CAPACITY


def test_a_run_directory_reads_as_its_run_mcap(original, tmp_path: Path) -> None:
    """`hil demo --out DIR` writes DIR/run.mcap: DIR itself reads as that file, and a directory
    without one is named, not reported as a file that cannot be opened."""
    path, cycles, _ = original
    rec = read_recording(path.parent)
    assert rec.path == str(path)
    assert np.array_equal(rec.cycles["q"], cycles["q"])
    with pytest.raises(RecordingError, match="a directory without run.mcap"):
        read_recording(tmp_path)
