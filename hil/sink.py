"""RecordSink: the loop-side handoff to recording and telemetry, never blocking the loop.

The loop calls ``submit_cycle`` / ``submit_frames`` (a numpy copy into a preallocated ring and
one counter store: no lock, no wait, no buffer allocation) and, rarely, ``submit_event`` /
``submit_drive_status`` / ``submit_bus_status``. A consumer wakes every ``period_s``
(``Event.wait`` with a timeout), takes everything available as contiguous batches and hands
them to ``McapRecorder.write_cycles``, ``TelemetryPublisher.publish_cycles`` and (``--candump``)
``CandumpWriter.write_frames`` (hil.candump: python-can's .log/.asc/.blf writers), so the MCAP
/can/frames channel and the CAN log hold the same frames in the same order; ``--foxglove``
adds a live Foxglove WebSocket server (hil.foxglove_live: decimated cycles and every event).

Modes:
- ``"thread"``: the consumer is a (non-daemon, joined) thread of the loop's process; takes
  recorder/telemetry objects or specs. Simple, but a zstd chunk flush holds the GIL for ≈ 2 ms
  (FIELD_NOTES.md §8).
- ``"process"``: the rings live in multiprocessing.shared_memory and a child interpreter
  (``python -m hil.sink``) builds the recorder, telemetry, CAN log and Foxglove server from
  picklable specs (RecorderSpec, TelemetrySpec, CandumpSpec, FoxgloveSpec) and
  drains the rings: the loop's process never compresses or publishes. If the loop's process
  dies (even by kill -9) the child notices, drains what was handed over and finishes the
  recording cleanly.

Nothing is lost silently: a full ring refuses the row and counts it, and the consumer writes a
WARNING event (/events in MCAP and on Zenoh) saying how many cycle records and frames were lost.
"""
from __future__ import annotations

import json
import os
import pickle
import select
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from multiprocessing import shared_memory
from typing import NamedTuple

import numpy as np

from hil.candump import CandumpSpec
from hil.errors import HilError, RecordingError
from hil.foxglove_live import FoxgloveSpec
from hil.record import FRAME_DTYPE, cycle_dtype
from hil.ring import SpscRing
from hil.telemetry import LogLevel, as_level

DEFAULT_CYCLE_CAPACITY = 8192
DEFAULT_FRAME_CAPACITY = 65536
DEFAULT_NOTE_CAPACITY = 1024
DEFAULT_PERIOD_S = 0.005
SINK_EVENT_NAME = "hil.sink"

NOTE_EVENT, NOTE_DRIVE, NOTE_BUS = 0, 1, 2
#: Rare, variable-size things (events, status) as fixed rows: strings are truncated to fit.
NOTE_DTYPE = np.dtype([("stamp_ns", "<i8"), ("kind", "u1"), ("level", "u1"),
                       ("name", "S64"), ("text", "S1000")])

# consumer-owned stats slots (uint64) in the shared block
_S_CYCLES, _S_FRAMES, _S_NOTES, _S_MAX_BATCH, _S_DRAINS, _S_ERRORS, _S_REP_CYCLES, _S_REP_FRAMES = range(8)
_STATS_BYTES = 64
_ERROR_BYTES = 1024


class SinkStats(NamedTuple):
    submitted_cycles: int
    submitted_frames: int
    written_cycles: int
    written_frames: int
    overflowed_cycles: int
    overflowed_frames: int
    overflowed_notes: int
    max_batch: int
    drains: int
    consumer_errors: int


@dataclass(frozen=True)
class RecorderSpec:
    """Picklable McapRecorder arguments (built in the consumer, whichever mode)."""

    path: str
    robot: str
    joint_names: tuple[str, ...]
    bus_names: tuple[str, ...] = ()
    metadata: Mapping[str, object] = field(default_factory=dict)
    chunk_size: int | None = None
    max_chunk_ms: float = 100.0
    part_s: float | None = None  # start a new part file after this much log time (hil.recording_parts)
    part_bytes: int | None = None  # ... or once a part has this many bytes on disk

    def build(self):
        from hil.recording import McapRecorder
        from hil.recording_parts import PartedRecorder

        args = dict(robot=self.robot, joint_names=self.joint_names, bus_names=self.bus_names,
                    metadata=dict(self.metadata), chunk_size=self.chunk_size, max_chunk_ms=self.max_chunk_ms)
        if self.part_s or self.part_bytes:
            return PartedRecorder(self.path, part_s=self.part_s, part_bytes=self.part_bytes, **args)
        return McapRecorder(self.path, **args)


@dataclass(frozen=True)
class TelemetrySpec:
    """Picklable TelemetryPublisher + Zenoh session arguments (the consumer opens the session)."""

    robot: str
    joint_names: tuple[str, ...]
    bus_names: tuple[str, ...] = ()
    decimation: int = 10
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    config_file: str | None = None

    def build(self):
        import zenoh

        from hil.telemetry import TelemetryPublisher
        from hil.zenoh_config import make_zenoh_config

        session = zenoh.open(make_zenoh_config(
            listen=None if self.listen is None else list(self.listen),
            connect=None if self.connect is None else list(self.connect), config_file=self.config_file))
        publisher = TelemetryPublisher(session, self.robot, self.joint_names, decimation=self.decimation,
                                       bus_names=self.bus_names)
        publisher.owned_session = session  # closed with the publisher by the consumer
        return publisher


_SPECS = (RecorderSpec, TelemetrySpec, CandumpSpec, FoxgloveSpec)


class _Block:
    """The memory shared by producer and consumer: stats, error text, three rings."""

    def __init__(self, n_joints: int, cycles: int, frames: int, notes: int, buffer=None, initialize=True):
        self.layout = (n_joints, cycles, frames, notes)
        cdt = cycle_dtype(n_joints)
        sizes = [_STATS_BYTES, _ERROR_BYTES, SpscRing.nbytes(cdt, cycles),
                 SpscRing.nbytes(FRAME_DTYPE, frames), SpscRing.nbytes(NOTE_DTYPE, notes)]
        self.nbytes = sum(sizes)
        if buffer is None:
            buffer = bytearray(self.nbytes)
        self.buffer = buffer
        off = 0
        self.stats = np.ndarray((8,), dtype="<u8", buffer=buffer, offset=off)
        off += sizes[0]
        self.error = np.ndarray((_ERROR_BYTES,), dtype="u1", buffer=buffer, offset=off)
        off += sizes[1]
        if initialize:
            self.stats[:] = 0
            self.error[:] = 0
        self.cycles = SpscRing(cdt, cycles, buffer, offset=off, initialize=initialize)
        off += sizes[2]
        self.frames = SpscRing(FRAME_DTYPE, frames, buffer, offset=off, initialize=initialize)
        off += sizes[3]
        self.notes = SpscRing(NOTE_DTYPE, notes, buffer, offset=off, initialize=initialize)

    @staticmethod
    def size(n_joints: int, cycles: int, frames: int, notes: int) -> int:
        return (_STATS_BYTES + _ERROR_BYTES + SpscRing.nbytes(cycle_dtype(n_joints), cycles)
                + SpscRing.nbytes(FRAME_DTYPE, frames) + SpscRing.nbytes(NOTE_DTYPE, notes))

    def set_error(self, text: str) -> None:
        if self.error[0] == 0:  # keep the first error
            raw = text.encode(errors="replace")[: _ERROR_BYTES - 1]
            self.error[: len(raw)] = np.frombuffer(raw, dtype="u1")

    def error_text(self) -> str:
        raw = self.error.tobytes()
        return raw[: raw.find(b"\0")].decode(errors="replace") if raw[0] else ""

    def release(self) -> None:
        """Drop every view into the buffer (needed before closing a shared memory block)."""
        self.stats = self.error = self.cycles = self.frames = self.notes = None  # type: ignore[assignment]


class _Drainer:
    """Consumer side: move everything available from the rings into recorder and telemetry."""

    def __init__(self, block: _Block, recorder, telemetry, candump=None, foxglove=None) -> None:
        self.block = block
        self.recorder = recorder
        self.telemetry = telemetry
        self.candump = candump
        self.foxglove = foxglove
        self.errors: list[BaseException] = []
        self._empty_frames = np.zeros(0, dtype=FRAME_DTYPE)
        self._last_stamp = 0

    def _call(self, which: str, fn, *args) -> None:
        """Call a consumer; on error keep the first exception, disable that consumer, go on
        (a failed disk must not stop telemetry, and the rings must keep draining)."""
        try:
            fn(*args)
        except Exception as err:  # noqa: BLE001 - reported through check()
            self.errors.append(err)
            self.block.stats[_S_ERRORS] += 1
            self.block.set_error(f"{which}: {type(err).__name__}: {err}")
            setattr(self, which, None)

    def drain(self) -> int:
        b = self.block
        cycles = b.cycles.segments()
        frames = b.frames.segments()
        n_cycles = len(cycles[0]) + len(cycles[1])
        n_frames = len(frames[0]) + len(frames[1])
        for part in (0, 1):
            c, f = cycles[part], frames[part]
            if len(c) == 0 and len(f) == 0:
                continue
            if len(c):
                self._last_stamp = int(c["stamp_ns"][-1])
            if self.recorder is not None:
                if len(c):
                    self._call("recorder", self.recorder.write_cycles, c, f)
                else:
                    self._call("recorder", self.recorder.write_frames, f)
            if self.telemetry is not None and len(c):
                self._call("telemetry", self.telemetry.publish_cycles, c)
            if self.candump is not None and len(f):
                self._call("candump", self.candump.write_frames, f)
            if self.foxglove is not None and len(c):
                self._call("foxglove", self.foxglove.publish_cycles, c)
        b.cycles.advance(n_cycles)
        b.frames.advance(n_frames)
        b.stats[_S_CYCLES] += n_cycles
        b.stats[_S_FRAMES] += n_frames
        b.stats[_S_DRAINS] += 1
        if n_cycles > int(b.stats[_S_MAX_BATCH]):
            b.stats[_S_MAX_BATCH] = n_cycles
        self._drain_notes()
        self._report_losses()
        return n_cycles + n_frames

    def _drain_notes(self) -> None:
        b = self.block
        first, second = b.notes.segments()
        for part in (first, second):
            for row in part:
                kind, stamp = int(row["kind"]), int(row["stamp_ns"])
                name = row["name"].decode(errors="replace")
                text = row["text"].decode(errors="replace")
                if kind == NOTE_EVENT:
                    self.event(int(row["level"]), name, text, stamp)
                else:
                    try:
                        status = json.loads(text)
                    except ValueError:
                        status = {"raw": text}
                    if kind == NOTE_DRIVE:
                        if self.recorder is not None:
                            self._call("recorder", self.recorder.write_drive_status, name, status, stamp)
                        if self.telemetry is not None:
                            self._call("telemetry", self.telemetry.publish_drive_status, name, status, stamp)
                    elif self.telemetry is not None:
                        self._call("telemetry", self.telemetry.publish_bus_status, name, status, stamp)
        n = len(first) + len(second)
        b.notes.advance(n)
        b.stats[_S_NOTES] += n

    def event(self, level: int, name: str, message: str, stamp_ns: int) -> None:
        if self.recorder is not None:
            self._call("recorder", self.recorder.write_event, level, name, message, stamp_ns)
        if self.telemetry is not None:
            self._call("telemetry", self.telemetry.publish_event, level, name, message, stamp_ns)
        if self.foxglove is not None:
            self._call("foxglove", self.foxglove.write_event, level, name, message, stamp_ns)

    def _report_losses(self) -> None:
        b = self.block
        lost_c, lost_f, lost_n = b.cycles.lost_rows, b.frames.lost_rows, b.notes.lost_rows
        new_c = lost_c - int(b.stats[_S_REP_CYCLES])
        new_f = lost_f - int(b.stats[_S_REP_FRAMES])
        if new_c <= 0 and new_f <= 0:
            return
        b.stats[_S_REP_CYCLES] = lost_c
        b.stats[_S_REP_FRAMES] = lost_f
        self.event(int(LogLevel.WARNING), SINK_EVENT_NAME,
                   f"record ring full: lost {new_c} cycle records and {new_f} CAN frames "
                   f"(totals: {lost_c} cycles, {lost_f} frames, {lost_n} events/status; "
                   f"ring capacity {b.cycles.capacity} cycles, {b.frames.capacity} frames)",
                   self._last_stamp or time.time_ns())

    def close_consumers(self, summary: Mapping[str, object]) -> None:
        if self.recorder is not None:
            self._call("recorder", self.recorder.finish, summary)
        if self.candump is not None:
            self._call("candump", self.candump.finish)
        if self.foxglove is not None:
            self._call("foxglove", self.foxglove.finish)
        if self.telemetry is not None:
            session = getattr(self.telemetry, "owned_session", None)
            self._call("telemetry", self.telemetry.close)
            if session is not None:
                session.close()


def _build(consumer):
    return consumer.build() if isinstance(consumer, _SPECS) else consumer


def _read_exact(fd: int, n: int) -> bytes:
    """Unbuffered read of exactly n bytes (a buffered read could swallow the stop byte)."""
    out = b""
    while len(out) < n:
        chunk = os.read(fd, n - len(out))
        if not chunk:
            raise RecordingError("record sink process: setup truncated (parent gone?)")
        out += chunk
    return out


def _child_main() -> int:
    """Consumer process (``python -m hil.sink``): read the pickled setup from stdin, attach to
    the block, build the consumers, say ready on stdout, then drain every period until stdin
    reaches EOF (the parent closed it, or the parent died: either way finish cleanly)."""
    from multiprocessing import resource_tracker

    stdin = sys.stdin.buffer
    fd = stdin.fileno()
    (size,) = struct.unpack("<I", _read_exact(fd, 4))
    shm_name, layout, recorder, telemetry, candump, foxglove, period_s = pickle.loads(_read_exact(fd, size))
    shm = shared_memory.SharedMemory(name=shm_name)
    # the parent owns (and unlinks) the block: keep this process's tracker from unlinking it
    resource_tracker.unregister(shm._name, "shared_memory")  # noqa: SLF001 - no track=False before 3.13
    block = _Block(*layout, buffer=shm.buf, initialize=False)
    drainer = _Drainer(block, None, None)
    data = b""
    try:
        drainer._call("recorder", lambda: setattr(drainer, "recorder", recorder.build() if recorder else None))
        drainer._call("telemetry", lambda: setattr(drainer, "telemetry", telemetry.build() if telemetry else None))
        drainer._call("candump", lambda: setattr(drainer, "candump", candump.build() if candump else None))
        drainer._call("foxglove", lambda: setattr(drainer, "foxglove", foxglove.build() if foxglove else None))
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        while True:
            readable, _, _ = select.select([stdin], [], [], period_s)
            if readable:
                data = os.read(fd, 64)
                if not data or b"S" in data:
                    break
            drainer.drain()
        if not data or b"S" not in data:  # EOF without a stop byte: the parent died
            drainer.drain()
            drainer.event(int(LogLevel.ERROR), SINK_EVENT_NAME,
                          "controller process disappeared; recording finished by the sink process",
                          drainer._last_stamp or time.time_ns())
        while drainer.drain():
            pass
        drainer.close_consumers(_summary(block))
    finally:
        drainer.block = None  # type: ignore[assignment]
        block.release()
        shm.close()
    return 0


def _summary(block: _Block) -> dict[str, int]:
    return {"sink_lost_cycles": block.cycles.lost_rows, "sink_lost_frames": block.frames.lost_rows,
            "sink_lost_notes": block.notes.lost_rows, "sink_max_batch": int(block.stats[_S_MAX_BATCH])}


class RecordSink:
    """Loop-side handoff (see the module doc). Use as a context manager or call ``close()``.

    :param recorder: a McapRecorder, a RecorderSpec, or None.
    :param telemetry: a TelemetryPublisher, a TelemetrySpec, or None.
    :param candump: a CandumpWriter, a CandumpSpec (``--candump PATH``), or None.
    :param foxglove: a FoxgloveLive, a FoxgloveSpec (``--foxglove``), or None.
    :param mode: "thread" (objects or specs) or "process" (specs only).
    """

    def __init__(self, n_joints: int, *, recorder=None, telemetry=None, candump=None, foxglove=None,
                 cycle_capacity: int = DEFAULT_CYCLE_CAPACITY, frame_capacity: int = DEFAULT_FRAME_CAPACITY,
                 note_capacity: int = DEFAULT_NOTE_CAPACITY, period_s: float = DEFAULT_PERIOD_S,
                 mode: str = "thread", start: bool = True) -> None:
        if mode not in ("thread", "process"):
            raise HilError(f"RecordSink mode must be 'thread' or 'process', got {mode!r}")
        self.mode = mode
        self.n_joints = n_joints
        self.period_s = period_s
        layout = (n_joints, cycle_capacity, frame_capacity, note_capacity)
        self._note_lock = threading.Lock()  # several producer threads may send events
        self._closed = False
        self._started = False
        if mode == "thread":
            self._shm = None
            self._block = _Block(*layout)
            self._drainer = _Drainer(self._block, _build(recorder), _build(telemetry), _build(candump),
                                    _build(foxglove))
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._run, name="hil-record-sink", daemon=False)
        else:
            for consumer in (recorder, telemetry, candump, foxglove):
                if consumer is not None and not isinstance(consumer, _SPECS):
                    raise HilError("RecordSink(mode='process') needs RecorderSpec/TelemetrySpec/CandumpSpec/FoxgloveSpec, "
                                   f"not a live {type(consumer).__name__} (it cannot cross processes)")
            self._shm = shared_memory.SharedMemory(create=True, size=_Block.size(*layout))
            self._block = _Block(*layout, buffer=self._shm.buf)
            self._setup = (self._shm.name, layout, recorder, telemetry, candump, foxglove, period_s)
            self._process: subprocess.Popen | None = None
        self._cycles = self._block.cycles
        self._frames = self._block.frames
        self._notes = self._block.notes
        self._note_row = np.zeros(1, dtype=NOTE_DTYPE)
        if start:
            self.start(timeout=30.0)

    # ------------------------------------------------------------------ lifecycle
    def start(self, timeout: float = 30.0) -> None:
        """Start the consumer (process mode: wait until it has built its consumers)."""
        if self._started:
            return
        self._started = True
        if self.mode == "thread":
            self._thread.start()
            return
        # A fresh interpreter (not multiprocessing's spawn, which re-imports the caller's
        # __main__): stdin carries the setup, then stays open as the stop/liveness channel.
        payload = pickle.dumps(self._setup)
        self._process = subprocess.Popen(
            [sys.executable, "-m", "hil.sink"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            env={**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)})
        self._process.stdin.write(struct.pack("<I", len(payload)) + payload)
        self._process.stdin.flush()
        ready, _, _ = select.select([self._process.stdout], [], [], timeout)
        line = self._process.stdout.readline() if ready else b""
        if line.strip() != b"ready":
            self._process.kill()
            self._process.wait()
            raise RecordingError(f"record sink process did not start within {timeout} s "
                                 f"(exit code {self._process.returncode})")
        try:
            self.check()  # a consumer that could not be built (bad --candump path, unwritable run dir)
        except RecordingError:
            self.close(raise_errors=False)  # no child or shared memory left behind
            raise

    def keep_off_cpu(self, cpu: int) -> str | None:
        """Keep the consumer process (MCAP writer, Zenoh) off the loop's CPU, so it neither
        competes with the loop nor evicts its caches while the loop sleeps; a warning if it
        cannot (thread mode, one CPU, not permitted)."""
        if self.mode == "thread":
            return None
        if self._process is None:
            return "record sink not started"
        others = set(range(os.cpu_count() or 1))
        others.discard(cpu)
        if not others:
            return f"no CPU but {cpu} for the record sink"
        try:
            os.sched_setaffinity(self._process.pid, others)
        except OSError as err:
            return f"cannot move the record sink off CPU {cpu}: {err}"
        return None

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self._drainer.drain()
        while self._drainer.drain():
            pass
        self._drainer.close_consumers(_summary(self._block))

    def close(self, timeout: float = 30.0, *, raise_errors: bool = True) -> SinkStats:
        """Drain everything, finish the recorder, close telemetry, join the consumer.

        :raises RecordingError: the consumer did not stop within ``timeout``, or (with
            ``raise_errors``) a consumer failed during the run.
        """
        if not self._closed:
            if self._started:
                self._stop_consumer(timeout)
            self._final = self.stats()
            self._final_error = self._block.error_text()
            self._closed = True
            if self._shm is not None:
                self._cycles = self._frames = self._notes = None
                self._block.release()
                self._shm.close()
                self._shm.unlink()
        if raise_errors and self._final_error:
            raise RecordingError(f"record sink consumer failed: {self._final_error}")
        return self._final

    def _stop_consumer(self, timeout: float) -> None:
        if self.mode == "thread":
            self._stop.set()
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise RecordingError(f"record sink consumer did not finish within {timeout} s")
            return
        proc = self._process
        try:
            proc.stdin.write(b"S")
            proc.stdin.close()
        except BrokenPipeError:
            pass
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise RecordingError(f"record sink process {proc.pid} did not finish within {timeout} s") from None
        proc.stdout.close()
        if proc.returncode != 0:
            self._block.set_error(f"record sink process exited with code {proc.returncode}")

    def __enter__(self) -> RecordSink:
        self.start()
        return self

    def __exit__(self, exc_type, *exc: object) -> None:
        self.close(raise_errors=exc_type is None)

    def check(self) -> None:
        """Re-raise a consumer failure in the caller's thread (call it from the main loop's
        supervision, not every cycle)."""
        text = self._final_error if self._closed else self._block.error_text()
        if text:
            raise RecordingError(f"record sink consumer failed: {text}")

    @property
    def consumer_alive(self) -> bool:
        if self.mode == "thread":
            return self._thread.is_alive()
        return self._process is not None and self._process.poll() is None

    @property
    def consumer_pid(self) -> int:
        return self._process.pid if self.mode == "process" and self._process else os.getpid()

    # ------------------------------------------------------------------ producer side (the loop)
    def submit_cycle(self, record_row: np.void | np.ndarray) -> bool:
        """Copy one cycle record into the ring. Never blocks; False if the ring was full
        (counted, and reported by the consumer as an event)."""
        return self._cycles.push(record_row)

    def submit_frames(self, frame_rows: np.ndarray, count: int) -> bool:
        """Copy frame_rows[:count] (FRAME_DTYPE) into the ring, all or nothing. Never blocks."""
        return self._frames.push_many(frame_rows, count)

    def _submit_note(self, kind: int, level: int, name: str, text: str, stamp_ns: int) -> bool:
        with self._note_lock:
            row = self._note_row[0]
            row["stamp_ns"] = stamp_ns
            row["kind"] = kind
            row["level"] = level
            row["name"] = name.encode()[:64]
            row["text"] = text.encode()[:1000]
            return self._notes.push(row)

    def submit_event(self, level: int | str | LogLevel, name: str, message: str, stamp_ns: int) -> bool:
        """Queue a log event (rare: faults, state changes). Strings are truncated to 64/1000 bytes."""
        return self._submit_note(NOTE_EVENT, int(as_level(level)), name, message, stamp_ns)

    def submit_drive_status(self, joint: str, status: Mapping[str, object], stamp_ns: int) -> bool:
        """Queue a drive status (send on change, not every cycle)."""
        return self._submit_note(NOTE_DRIVE, 0, joint, json.dumps(dict(status), default=str), stamp_ns)

    def submit_bus_status(self, bus: str, status: Mapping[str, object], stamp_ns: int) -> bool:
        """Queue a bus status (load, counters) for telemetry."""
        return self._submit_note(NOTE_BUS, 0, bus, json.dumps(dict(status), default=str), stamp_ns)

    # ------------------------------------------------------------------ stats
    def stats(self) -> SinkStats:
        if self._closed:
            return self._final
        b = self._block
        return SinkStats(
            submitted_cycles=b.cycles.pushed, submitted_frames=b.frames.pushed,
            written_cycles=int(b.stats[_S_CYCLES]), written_frames=int(b.stats[_S_FRAMES]),
            overflowed_cycles=b.cycles.lost_rows, overflowed_frames=b.frames.lost_rows,
            overflowed_notes=b.notes.lost_rows, max_batch=int(b.stats[_S_MAX_BATCH]),
            drains=int(b.stats[_S_DRAINS]), consumer_errors=int(b.stats[_S_ERRORS]))


if __name__ == "__main__":
    sys.exit(_child_main())
