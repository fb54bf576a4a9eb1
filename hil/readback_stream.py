"""Read a recording part by part and window by window, in memory bounded by the window.

``PartReader`` walks one MCAP file's records front to back with mcap's StreamReader (no summary
needed, so a file torn by kill -9 reads up to its first bad record) and feeds a RecordDecoder;
hil.readback.read_recording drains it whole. ``RunStream`` follows a run's parts
(hil.recording_parts) and hands out its cycles in seq order, each with its frames, a window at a
time, for hil.replay: a one-hour run then replays in the memory of ``margin_cycles`` cycles, not
of the hour (about 1 MB per second of a 1 kHz 3-joint run).

Why a margin: the loop hands cycles, frames and events to the recorder through three rings
(hil.sink), so a cycle's frames and the events it caused can be written a few drains after the
cycle itself, never more than a ring's capacity later (8192 cycles by default). A cycle is
released only once the file holds cycles ``margin_cycles`` beyond it, or at its part's end.
"""
from __future__ import annotations

import json
import math
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata
from mcap.stream_reader import StreamReader

from hil.errors import RecordingError
from hil.readback_decode import EVENT_DTYPE, RecordDecoder
from hil.record import FRAME_DTYPE

#: Cycles held back before release (see the module doc): four times the sink's default ring.
DEFAULT_MARGIN_CYCLES = 32768
_PUMP_MESSAGES = 20000  # messages decoded between two checks for cycles to release
_READ_ERRORS = (McapError, struct.error, ValueError, EOFError, zlib.error, zstandard.ZstdError, MemoryError,
                OverflowError)  # ValueError: CRC mismatch; ZstdError: corrupt chunk; OverflowError: bad length


#: the recording's file in a run directory (hil.service writes it there)
RUN_FILE = "run.mcap"


class PartReader:
    """One MCAP file written by McapRecorder, decoded as it is read.

    Construction reads up to the first message after the ``hil.recording`` metadata, so
    :attr:`metadata` holds the start-of-file metadata (written before any message) at once.
    A run directory (what ``hil demo --out`` and ``hil run --out`` write) stands for its run.mcap.
    :raises RecordingError: the file is missing, not MCAP, or not a hil recording.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        if os.path.isdir(self.path):
            run = os.path.join(self.path, RUN_FILE)
            if not os.path.isfile(run):
                raise RecordingError(f"{self.path}: a directory without {RUN_FILE} (give the recording's file)")
            self.path = run
        try:
            self._file = open(self.path, "rb")
        except OSError as err:
            raise RecordingError(f"{self.path}: cannot open: {err}") from err
        self._records = StreamReader(self._file, validate_crcs=True).records
        self._channels: dict[int, str] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.decoder: RecordDecoder | None = None
        self.complete = False
        self.error = ""
        self.ended = False
        self._early: list[tuple[str, bytes, int, int]] = []  # messages before the hil.recording metadata
        try:
            while self.decoder is None and not self.ended:
                self._next()
            if self.decoder is not None and not self.ended:
                self.pump(1)  # the rest of the leading metadata
        except BaseException:
            self.close()
            raise
        if self.decoder is None:
            self.close()
            raise RecordingError(f"{self.path}: no 'hil.recording' metadata: not written by McapRecorder")

    @property
    def info(self) -> dict[str, str]:
        return self.metadata["hil.recording"]

    def header(self) -> tuple[str, list[str], list[str]]:
        """(robot, joint names, bus names) of the recording.
        :raises RecordingError: the metadata lacks one or does not parse."""
        info = self.info
        try:
            return info["robot"], json.loads(info["joint_names"]), json.loads(info["bus_names"])
        except (KeyError, ValueError, TypeError) as err:
            raise RecordingError(f"{self.path}: corrupt hil recording: {type(err).__name__}: {err}") from err

    def close(self) -> None:
        self._file.close()

    def pump(self, max_messages: int) -> bool:
        """Decode up to ``max_messages`` more messages; False once the file has ended (its
        footer, its end, or its first unreadable record; then the file is closed)."""
        decoded = 0
        while decoded < max_messages and not self.ended:
            decoded += self._next()
        return not self.ended

    def _next(self) -> int:
        """Read one record; 1 if it was a decoded message."""
        try:
            record = next(self._records)
        except StopIteration:
            return self._end()
        except _READ_ERRORS as err:
            if not self._channels and not self.metadata:
                self.close()
                raise RecordingError(f"{self.path}: not a readable MCAP file: {err}") from err
            self.error = f"{type(err).__name__}: {err}"
            return self._end()
        if isinstance(record, Message):
            topic = self._channels.get(record.channel_id)
            if topic is None:
                return 0
            if self.decoder is None:
                self._early.append((topic, record.data, record.sequence, record.log_time))
                return 0
            self._decode(topic, record.data, record.sequence, record.log_time)
            return 1
        if isinstance(record, Channel):
            self._channels[record.id] = record.topic
        elif isinstance(record, Metadata):
            self.metadata[record.name] = dict(record.metadata)
            if record.name == "hil.recording" and self.decoder is None:
                self.decoder = self._decoder_for(self.metadata[record.name])
                for item in self._early:
                    self._decode(*item)
                self._early.clear()
        elif isinstance(record, Footer):
            self.complete = True
        return 0

    def _end(self) -> int:
        self.ended = True
        self.close()
        return 0

    def _decoder_for(self, info: dict[str, str]) -> RecordDecoder:
        # metadata records sit outside the CRC-checked chunks: a corrupt one is reported, not raised raw
        try:
            return RecordDecoder(len(json.loads(info["joint_names"])), list(json.loads(info["bus_names"])))
        except (KeyError, ValueError, TypeError) as err:
            raise RecordingError(f"{self.path}: corrupt hil recording: {type(err).__name__}: {err}") from err

    def _decode(self, topic: str, data: bytes, sequence: int, log_time: int) -> None:
        """A message that does not fit its schema is a RecordingError, not the end of a torn
        file that the reader's own errors mean."""
        assert self.decoder is not None
        try:
            self.decoder.message(topic, data, sequence, log_time)
        except (KeyError, ValueError, TypeError, IndexError, AttributeError) as err:
            self.close()
            raise RecordingError(f"{self.path}: corrupt hil recording: {topic} message {sequence}: "
                                 f"{type(err).__name__}: {err}") from err


@dataclass(frozen=True, eq=False)
class Window:
    """Consecutive cycles of a run with their frames and the events read so far.

    cycles: cycle_dtype rows sorted by seq; frames: FRAME_DTYPE rows of those cycles sorted by
    cycle, in file order within a cycle; events: EVENT_DTYPE rows not handed out before.
    last: no cycle follows (the run's last part has ended).
    """

    cycles: np.ndarray
    frames: np.ndarray
    events: np.ndarray
    last: bool


class RunStream:
    """A run from the part at ``path`` through every ``next_part``, as :class:`Window` s.

    :attr:`metadata`, :attr:`joint_names` and :attr:`bus_names` are the first part's, known at
    once; :attr:`complete`, :attr:`error` and the end record (``metadata["hil.recording.end"]``)
    once :meth:`windows` is exhausted.
    :raises RecordingError: as PartReader, or a part that the previous one names is missing or
        belongs to another run.
    """

    def __init__(self, path: str | os.PathLike[str], *, margin_cycles: int = DEFAULT_MARGIN_CYCLES,
                 pump_messages: int | None = None) -> None:
        """pump_messages: messages decoded between two looks for cycles to release (default:
        about half a margin's worth, at most 20000)."""
        if pump_messages is None:
            pump_messages = max(1, min(_PUMP_MESSAGES, 4 * margin_cycles))
        if margin_cycles < 0 or pump_messages < 1:
            raise ValueError(f"margin_cycles must be >= 0 and pump_messages >= 1, got {margin_cycles}, {pump_messages}")
        self._part = PartReader(path)
        self.path = self._part.path
        self.metadata = dict(self._part.metadata)
        try:
            self.robot, self.joint_names, self.bus_names = self._part.header()
        except RecordingError:
            self._part.close()
            raise
        self.margin_cycles = margin_cycles
        self.pump_messages = pump_messages
        self.complete = True
        self.errors: list[str] = []
        self.parts: list[str] = []
        # read but not yet released, in file order, and the lowest and highest seq among them
        self._cycle_chunks: list[np.ndarray] = []
        self._frame_chunks: list[np.ndarray] = []
        self._events: list[np.ndarray] = []
        self._seq_span: tuple[float, float] = (math.inf, -math.inf)

    @property
    def error(self) -> str:
        return "; ".join(self.errors)

    def close(self) -> None:
        self._part.close()

    def windows(self) -> Iterator[Window]:
        """Every cycle of the run once, in seq order within each part, parts in order."""
        from hil.recording_parts import next_part_of

        part = self._part
        while True:
            yield from self._part_windows(part)
            self.parts.append(part.path)
            self.complete = self.complete and part.complete
            if part.error:
                self.errors.append(f"{part.path}: {part.error}")
            end = part.metadata.get("hil.recording.end")
            nxt = next_part_of(end, part.path)
            if nxt is None:
                if end is not None:
                    self.metadata["hil.recording.end"] = end
                yield self._release(part, None, last=True)
                return
            yield self._release(part, None, last=False)
            if not os.path.exists(nxt):
                raise RecordingError(f"{part.path} continues in {os.path.basename(nxt)}, which does not exist")
            if len(self.parts) >= 100000:
                raise RecordingError(f"{self.path}: more than 100000 parts (a loop of next_part links?)")
            part = self._part = PartReader(nxt)
            names = json.loads(part.info.get("joint_names", "null")), json.loads(part.info.get("bus_names", "null"))
            if names != (self.joint_names, self.bus_names):
                part.close()
                raise RecordingError(f"{part.path}: joints or buses differ from {self.path}: not a part of the same run")

    def _part_windows(self, part: PartReader) -> Iterator[Window]:
        """The part's windows but its last (its remainder is released by :meth:`windows`)."""
        self._cycle_chunks, self._frame_chunks, self._events = [], [], []
        self._seq_span = (math.inf, -math.inf)
        while part.pump(self.pump_messages):
            self._take(part)
            lo, hi = self._seq_span
            if hi - lo > 2 * self.margin_cycles:
                yield self._release(part, int(hi) - self.margin_cycles, last=False)

    def _take(self, part: PartReader) -> None:
        """Keep what the decoder has, as it came (merged and sorted only at a release)."""
        cycles, frames, events = part.decoder.drain()
        if len(cycles):
            seq = cycles["seq"]
            self._cycle_chunks.append(cycles)
            lo, hi = self._seq_span
            self._seq_span = (min(lo, int(seq.min())), max(hi, int(seq.max())))
        if len(frames):
            self._frame_chunks.append(frames)
        if len(events):
            self._events.append(events)

    def _release(self, part: PartReader, below: int | None, *, last: bool) -> Window:
        """The held cycles with seq < below (None: all) and their frames, and the new events.

        The chunks are in file order, so a stable sort of them all keeps file order within a
        cycle; what stays held is one chunk again."""
        if below is None:
            self._take(part)
        cycles = _sorted(_joined(self._cycle_chunks, part.decoder.cycle_dtype), "seq")
        frames = _sorted(_joined(self._frame_chunks, FRAME_DTYPE), "cycle")
        if below is None:
            n_cycles, n_frames = len(cycles), len(frames)
        else:
            n_cycles = int(np.searchsorted(cycles["seq"], below))
            n_frames = int(np.searchsorted(frames["cycle"], below))
        kept = cycles[n_cycles:].copy()  # a copy: the released rows' memory goes with the window
        self._cycle_chunks = [kept] if len(kept) else []
        self._frame_chunks = [frames[n_frames:].copy()] if n_frames < len(frames) else []
        self._seq_span = (int(kept["seq"][0]), int(kept["seq"][-1])) if len(kept) else (math.inf, -math.inf)
        events = np.concatenate(self._events) if self._events else np.zeros(0, dtype=EVENT_DTYPE)
        self._events = []
        return Window(cycles=cycles[:n_cycles], frames=frames[:n_frames], events=events, last=last)


def _joined(chunks: list[np.ndarray], dtype: np.dtype) -> np.ndarray:
    if not chunks:
        return np.zeros(0, dtype=dtype)
    return chunks[0] if len(chunks) == 1 else np.concatenate(chunks)


def _sorted(rows: np.ndarray, key: str) -> np.ndarray:
    """Rows stably sorted by ``key`` (a no-op copy-free pass when they already are)."""
    values = rows[key]
    if len(rows) > 1 and not bool(np.all(values[1:] >= values[:-1])):
        return rows[np.argsort(values, kind="stable")]
    return rows
