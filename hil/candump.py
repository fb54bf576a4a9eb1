"""Standard CAN logs of a run (``--candump PATH``): candump ``.log``, Vector ``.asc``, ``.blf``.

Written by python-can's own writers (``can.Logger`` picks the format from the suffix), from the
recording side: RecordSink's consumer hands the same FRAME_DTYPE batches it gives the MCAP
recorder to a CandumpWriter, so the loop never formats or writes a log line, and the MCAP
/can/frames channel and the log of one run hold the same frames in the same order.

The FRAME_DTYPE row <-> can.Message conversion lives here only (``frame_to_message``,
``message_to_frame``); readback and replay reuse it.

Channel: ``.log`` lines carry the bus *name* (``can0``, ``arm_b``); ``.asc`` and ``.blf`` can only
carry channel *numbers*, so they carry the bus *index* in the config's [[bus]] list
(python-can writes index + 1, i.e. CANalyzer "CAN 1" is the first bus, and reads back the index).

What each format keeps (python-can 4.6 writers and readers), everything else is exact:

=======  ===================  ===========================================================
format   timestamp            error frames keep
=======  ===================  ===========================================================
.log     1 µs (``%f``)        timestamp and the error flag only (the writer writes the fixed
                              id ``20000080#``; the reader returns a bare error frame:
                              no bus, no direction, no class, no data)
.asc     1 µs after the       timestamp and bus ("ErrorFrame" event): no direction, class, data
         first frame
.blf     1 ns (float ≈0.2 µs) timestamp, bus, class (id) and data; no direction
=======  ===================  ===========================================================

Timestamps in all three are anchored at the first batch's earliest frame floored to the whole
second, so no frame is clamped to the first frame's time even if frames were stamped out of
order, and the .asc start-time header is exact (python-can 4.6 writes its milliseconds without
zero padding, ``.34`` for 34 ms, which its reader takes for 340 ms; a whole second is ``.0``).
"""
from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import can
import numpy as np

from hil.errors import RecordingError
from hil.record import (FRAME_DTYPE, FRAME_FLAG_BRS, FRAME_FLAG_ERROR, FRAME_FLAG_EXTENDED, FRAME_FLAG_FD,
                        FRAME_FLAG_REMOTE)

#: Suffixes --candump accepts (lower case).
CANDUMP_FORMATS = (".log", ".asc", ".blf")
#: Formats whose channel is a number (the bus index), not the bus name.
NUMERIC_CHANNEL_FORMATS = (".asc", ".blf")


def candump_format(path: str | os.PathLike[str]) -> str:
    """The log format of a path, from its suffix.

    :raises RecordingError: the suffix is not one of CANDUMP_FORMATS.
    """
    suffix = os.path.splitext(os.fspath(path))[1].lower()
    if suffix not in CANDUMP_FORMATS:
        raise RecordingError(f"--candump {os.fspath(path)}: unknown log format {suffix or '(no suffix)'!r}; "
                             f"use one of {', '.join(CANDUMP_FORMATS)} (candump -L, Vector ASC, Vector BLF)")
    return suffix


def frame_to_message(row: np.void, channel: str | int | None = None) -> can.Message:
    """One FRAME_DTYPE row as a can.Message (is_rx = not tx, timestamp = stamp_ns in s)."""
    flags = int(row["flags"])
    n = int(row["dlc"])
    remote = bool(flags & FRAME_FLAG_REMOTE)
    return can.Message(
        timestamp=int(row["stamp_ns"]) / 1e9, arbitration_id=int(row["can_id"]),
        is_extended_id=bool(flags & FRAME_FLAG_EXTENDED), is_remote_frame=remote,
        is_error_frame=bool(flags & FRAME_FLAG_ERROR), is_fd=bool(flags & FRAME_FLAG_FD),
        bitrate_switch=bool(flags & FRAME_FLAG_BRS), is_rx=not bool(row["tx"]), channel=channel,
        dlc=n, data=None if remote else row["data"][:n].tobytes(), check=False)


def message_flags(msg: can.Message) -> int:
    """FRAME_FLAG_* bits of a can.Message."""
    return ((FRAME_FLAG_EXTENDED if msg.is_extended_id else 0) | (FRAME_FLAG_FD if msg.is_fd else 0)
            | (FRAME_FLAG_BRS if msg.bitrate_switch else 0) | (FRAME_FLAG_ERROR if msg.is_error_frame else 0)
            | (FRAME_FLAG_REMOTE if msg.is_remote_frame else 0))


def message_to_frame(out: np.ndarray, index: int, msg: can.Message, *, bus: int, cycle: int = 0) -> None:
    """Fill row ``index`` of a FRAME_DTYPE array from a can.Message (dlc = data length, as the loop records)."""
    row = out[index]
    row["stamp_ns"] = round(float(msg.timestamp or 0.0) * 1e9)
    row["cycle"] = cycle
    row["bus"] = bus
    row["tx"] = 0 if msg.is_rx else 1
    row["flags"] = message_flags(msg)
    data = bytes(msg.data or b"")
    row["dlc"] = len(data)
    row["can_id"] = msg.arbitration_id
    row["data"][: len(data)] = np.frombuffer(data, dtype=np.uint8)
    row["data"][len(data):] = 0


def bus_channels(path: str | os.PathLike[str], bus_names: Sequence[str]) -> list[str | int]:
    """The channel each bus index is written as: its name (.log) or its index (.asc/.blf)."""
    if candump_format(path) in NUMERIC_CHANNEL_FORMATS:
        return list(range(len(bus_names)))
    return list(bus_names)


@dataclass(frozen=True)
class CandumpSpec:
    """Picklable CandumpWriter arguments (built in RecordSink's consumer, whichever mode).

    Checks the suffix at once, so a wrong ``--candump`` fails before any drive is started.
    """

    path: str
    bus_names: tuple[str, ...]

    def __post_init__(self) -> None:
        candump_format(self.path)

    def build(self) -> CandumpWriter:
        return CandumpWriter(self.path, self.bus_names)


class CandumpWriter:
    """Writes FRAME_DTYPE batches through a python-can writer (see the module doc)."""

    def __init__(self, path: str | os.PathLike[str], bus_names: Sequence[str]) -> None:
        self.path = os.fspath(path)
        self.format = candump_format(self.path)
        self.bus_names = list(bus_names)
        self._channels = bus_channels(self.path, self.bus_names)
        self.frames_written = 0
        self.finished = False
        try:
            self._writer = can.Logger(self.path)
        except OSError as err:
            raise RecordingError(f"--candump {self.path}: cannot create the log: {err}") from err
        self._anchored = False

    def _channel(self, bus: int) -> str | int:
        if bus < len(self._channels):
            return self._channels[bus]
        return bus if self.format in NUMERIC_CHANNEL_FORMATS else f"bus{bus}"

    def _anchor(self, frames: np.ndarray) -> None:
        """Fix the log's start time at or before every frame of the first batch (module doc)."""
        self._anchored = True
        start = float(int(frames["stamp_ns"].min()) // 1_000_000_000)
        if self.format == ".log":
            self._writer.last_timestamp = start  # the writer clamps frames earlier than this
        else:  # .asc / .blf: the first object fixes the start time; a marker, skipped by readers
            self._writer.log_event("hil candump start", start)

    def write_frames(self, frames: np.ndarray) -> None:
        """Write a batch of FRAME_DTYPE rows, in order.

        :raises RecordingError: the log cannot be written (disk full, closed file).
        """
        if self.finished or len(frames) == 0:
            return
        if not self._anchored:
            self._anchor(frames)
        on_message = self._writer.on_message_received
        try:
            for row in frames:
                on_message(frame_to_message(row, self._channel(int(row["bus"]))))
        except OSError as err:
            raise RecordingError(f"--candump {self.path}: write failed after {self.frames_written} frames: {err}") from err
        self.frames_written += len(frames)

    def finish(self, summary: object = None) -> None:
        """Flush and close the log (idempotent)."""
        if self.finished:
            return
        self.finished = True
        try:
            self._writer.stop()
        except OSError as err:
            raise RecordingError(f"--candump {self.path}: close failed: {err}") from err


def read_candump(path: str | os.PathLike[str], bus_names: Sequence[str]) -> np.ndarray:
    """Read a .log/.asc/.blf file with python-can's readers into FRAME_DTYPE rows (cycle = 0).

    Channels map back to bus indices (by name for .log, by number for .asc/.blf); an unknown
    channel (or none: error frames of a .log) becomes bus 255.
    """
    fmt = candump_format(path)
    kwargs = {"relative_timestamp": False} if fmt == ".asc" else {}
    by_name = {name: i for i, name in enumerate(bus_names)}
    try:
        messages: Iterable[can.Message] = list(can.LogReader(os.fspath(path), **kwargs))
    except (OSError, ValueError) as err:
        raise RecordingError(f"{os.fspath(path)}: cannot read the CAN log: {err}") from err
    out = np.zeros(len(messages), dtype=FRAME_DTYPE)
    for i, msg in enumerate(messages):
        ch = msg.channel
        if fmt in NUMERIC_CHANNEL_FORMATS:
            bus = ch if isinstance(ch, int) and 0 <= ch < 255 else 255
        else:
            bus = by_name.get(ch, 255) if isinstance(ch, str) else 255
        message_to_frame(out, i, msg, bus=bus)
    return out
