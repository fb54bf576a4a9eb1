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

Where the parts live: the consumer specs in hil.sink_specs, the shared block and the drainer
in hil.sink_drain, the child process's entry in hil.sink_child (still started as
``python -m hil.sink``); this module keeps RecordSink and re-exports the rest.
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
from collections.abc import Mapping
from multiprocessing import shared_memory
from typing import NamedTuple

import numpy as np

from hil.candump import CandumpSpec
from hil.errors import HilError, RecordingError
from hil.foxglove_live import FoxgloveSpec
from hil.sink_child import _child_main
from hil.sink_drain import (_S_CYCLES, _S_DRAINS, _S_ERRORS, _S_FRAMES, _S_MAX_BATCH, NOTE_BUS, NOTE_DRIVE,
                            NOTE_DTYPE, NOTE_EVENT, SINK_EVENT_NAME, _Block, _Drainer, _summary)
from hil.sink_specs import _SPECS, RecorderSpec, TelemetrySpec, _build
from hil.telemetry import LogLevel, as_level

# what ``from hil.sink import ...`` offered before the specs, the shared block, the drainer and
# the child process moved to hil.sink_specs, hil.sink_drain and hil.sink_child
__all__ = ["DEFAULT_CYCLE_CAPACITY", "DEFAULT_FRAME_CAPACITY", "DEFAULT_NOTE_CAPACITY", "DEFAULT_PERIOD_S",
           "NOTE_BUS", "NOTE_DRIVE", "NOTE_DTYPE", "NOTE_EVENT", "SINK_EVENT_NAME", "CandumpSpec",
           "FoxgloveSpec", "RecordSink", "RecorderSpec", "SinkStats", "TelemetrySpec"]

DEFAULT_CYCLE_CAPACITY = 8192
DEFAULT_FRAME_CAPACITY = 65536
DEFAULT_NOTE_CAPACITY = 1024
DEFAULT_PERIOD_S = 0.005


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
