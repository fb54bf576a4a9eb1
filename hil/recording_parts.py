"""A run recorded as a chain of MCAP parts, so a long-running service stays bounded.

The MCAP writer keeps one chunk index per chunk in memory until ``finish()`` writes the
summary (≈ 0.8 kB per 100 ms chunk, ≈ 30 MB per hour at 1 kHz), and a file without its
summary is slow to open. :class:`PartedRecorder` therefore closes the part it is writing once
it spans ``part_s`` of log time or has reached ``part_bytes`` on disk, and opens the next:
``run.mcap``, ``run-001.mcap``, ``run-002.mcap``, ... Each part is a complete McapRecorder
file (schemas, channels, the run's metadata, its own end record and footer) that opens alone
in Foxglove or ``mcap``; a new part starts with the last status of every drive, and parts
switch only between cycles, so a cycle and its frames are always in one file. The end
record of a part names the next (``next_part``); ``hil.readback.read_run`` follows the links.
"""
from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hil.errors import RecordingError
from hil.recording import McapRecorder
from hil.telemetry import LogLevel

#: metadata record every part after the first carries: its index, the first and previous part
PART_METADATA = "hil.recording.part"


def part_path(first: str | os.PathLike[str], index: int) -> str:
    """The path of part ``index`` of the run whose first part is ``first`` (index 0)."""
    first = os.fspath(first)
    if index == 0:
        return first
    p = Path(first)
    return str(p.with_name(f"{p.stem}-{index:03d}{p.suffix}"))


def next_part_of(end_metadata: Mapping[str, str] | None, path: str | os.PathLike[str]) -> str | None:
    """The path of the part after ``path``, from its end record (None: it is the last)."""
    name = (end_metadata or {}).get("next_part")
    if not name:
        return None
    return str(Path(os.fspath(path)).with_name(name))


class _PartTotals(NamedTuple):
    path: str
    cycles_written: int
    frames_written: int
    events_written: int


class PartedRecorder:
    """McapRecorder's writing interface over a chain of parts (see the module doc).

    ``part_s`` / ``part_bytes``: start a new part before the first cycle at which the current
    part spans that much log time / has that many bytes on disk (None or 0: no limit). With
    neither limit it writes one file, exactly as McapRecorder.
    """

    def __init__(self, path: str | os.PathLike[str], *, part_s: float | None = None,
                 part_bytes: int | None = None, metadata: Mapping[str, object] | None = None,
                 **recorder_args: object) -> None:
        if part_s is not None and not part_s >= 0.0:
            raise RecordingError(f"part_s must be >= 0, got {part_s}")
        if part_bytes is not None and part_bytes < 0:
            raise RecordingError(f"part_bytes must be >= 0, got {part_bytes}")
        self.first_path = os.fspath(path)
        self._part_ns = int(part_s * 1e9) if part_s else 0
        self._part_bytes = int(part_bytes or 0)
        self._metadata = dict(metadata or {})
        self._args = recorder_args
        self._drives: dict[str, tuple[Mapping[str, object], int]] = {}
        self._done: list[_PartTotals] = []  # not the recorders: their chunk indexes must be freed
        self._part_start_ns: int | None = None
        self.current = McapRecorder(self.first_path, metadata=self._metadata, **recorder_args)  # type: ignore[arg-type]

    @property
    def path(self) -> str:
        """The part being written."""
        return self.current.path

    @property
    def parts(self) -> list[str]:
        """Every part so far, in order."""
        return [r.path for r in self._done] + [self.current.path]

    @property
    def finished(self) -> bool:
        return self.current.finished

    def _totals(self, name: str) -> int:
        return sum(getattr(r, name) for r in (*self._done, self.current))

    @property
    def cycles_written(self) -> int:
        return self._totals("cycles_written")

    @property
    def frames_written(self) -> int:
        return self._totals("frames_written")

    @property
    def events_written(self) -> int:
        return self._totals("events_written")

    def _due(self, stamp_ns: int) -> bool:
        if self._part_start_ns is None:
            self._part_start_ns = stamp_ns
            return False
        if self._part_ns and stamp_ns - self._part_start_ns >= self._part_ns:
            return True
        return bool(self._part_bytes) and self.current.bytes_written >= self._part_bytes

    def _next_part(self, stamp_ns: int) -> None:
        """Finish the current part (naming the next), open the next, replay the drive states."""
        index = len(self._done) + 1
        nxt = part_path(self.first_path, index)
        previous = self.current
        previous.finish({"part": index - 1, "next_part": Path(nxt).name})
        self._done.append(_PartTotals(previous.path, previous.cycles_written, previous.frames_written,
                                      previous.events_written))
        meta = {**self._metadata, PART_METADATA: {"index": index, "first_part": Path(self.first_path).name,
                                                  "previous_part": Path(previous.path).name}}
        try:
            self.current = McapRecorder(nxt, metadata=meta, **self._args)  # type: ignore[arg-type]
        except RecordingError as err:
            raise RecordingError(f"cannot start part {index} of {self.first_path}: {err}") from err
        self._part_start_ns = stamp_ns
        for joint, (status, stamp) in self._drives.items():
            self.current.write_drive_status(joint, status, stamp)

    def write_cycles(self, records: np.ndarray, frames: np.ndarray | None = None) -> None:
        """As McapRecorder.write_cycles; a batch that crosses a part limit is split between
        cycles, each cycle's frames going with it."""
        if not len(records) or not (self._part_ns or self._part_bytes) or self.current.finished:
            self.current.write_cycles(records, frames)
            return
        start = 0
        for i, stamp in enumerate(records["stamp_ns"].tolist()):
            if self._due(stamp):
                if i > start:
                    self._write_span(records, frames, start, i)
                    start = i
                self._next_part(stamp)
        self._write_span(records, frames, start, len(records))

    def _write_span(self, records: np.ndarray, frames: np.ndarray | None, lo: int, hi: int) -> None:
        if frames is None or not len(frames):
            self.current.write_cycles(records[lo:hi], frames)
            return
        cycles = frames["cycle"]
        first = -np.inf if lo == 0 else records["seq"][lo]
        last = np.inf if hi == len(records) else records["seq"][hi]
        mask = (cycles >= first) & (cycles < last)
        self.current.write_cycles(records[lo:hi], frames[mask])

    def write_frames(self, frames: np.ndarray) -> None:
        self.current.write_frames(frames)

    def write_event(self, level: int | str | LogLevel, name: str, message: str, stamp_ns: int,
                    **kwargs: object) -> None:
        self.current.write_event(level, name, message, stamp_ns, **kwargs)  # type: ignore[arg-type]

    def write_drive_status(self, joint: str, status: Mapping[str, object], stamp_ns: int, **kwargs: object) -> None:
        self._drives[joint] = (dict(status), int(stamp_ns))
        self.current.write_drive_status(joint, status, stamp_ns, **kwargs)  # type: ignore[arg-type]

    def finish(self, summary: Mapping[str, object] | None = None) -> None:
        """Finish the last part; its end record also carries the run's totals over all parts."""
        if self.current.finished:
            return
        totals = {"parts": len(self._done) + 1, "part": len(self._done),
                  "run_cycles_written": self.cycles_written, "run_frames_written": self.frames_written}
        self.current.finish({**totals, **(summary or {})})

    def __enter__(self) -> PartedRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()


__all__: Sequence[str] = ("PART_METADATA", "PartedRecorder", "part_path", "next_part_of")
