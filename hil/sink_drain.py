"""RecordSink's shared block and its consumer side (hil.sink's module doc tells the whole story).

``_Block`` lays the stats slots, the first error text and three SpscRings (cycles, frames,
notes) out in one buffer, a bytearray (thread mode) or shared memory (process mode), so the
producer and either kind of consumer see the same layout. ``_Drainer`` moves what the rings
hold into the recorder, telemetry, CAN log and Foxglove consumers, counts and reports losses,
and survives a failing consumer (it disables that one and keeps draining).
"""
from __future__ import annotations

import json
import time
from collections.abc import Mapping

import numpy as np

from hil.record import FRAME_DTYPE, cycle_dtype
from hil.ring import SpscRing
from hil.telemetry import LogLevel

SINK_EVENT_NAME = "hil.sink"

NOTE_EVENT, NOTE_DRIVE, NOTE_BUS = 0, 1, 2
#: Rare, variable-size things (events, status) as fixed rows: strings are truncated to fit.
NOTE_DTYPE = np.dtype([("stamp_ns", "<i8"), ("kind", "u1"), ("level", "u1"),
                       ("name", "S64"), ("text", "S1000")])

# consumer-owned stats slots (uint64) in the shared block
_S_CYCLES, _S_FRAMES, _S_NOTES, _S_MAX_BATCH, _S_DRAINS, _S_ERRORS, _S_REP_CYCLES, _S_REP_FRAMES = range(8)
_STATS_BYTES = 64
_ERROR_BYTES = 1024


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


def _summary(block: _Block) -> dict[str, int]:
    return {"sink_lost_cycles": block.cycles.lost_rows, "sink_lost_frames": block.frames.lost_rows,
            "sink_lost_notes": block.notes.lost_rows, "sink_max_batch": int(block.stats[_S_MAX_BATCH])}
