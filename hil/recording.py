"""MCAP recording of a run: every cycle, every raw CAN frame, every event, run metadata.

Channels (JSON messages, JSON Schema in hil.mcap_schemas; ``sequence`` = cycle seq,
``log_time`` = ``publish_time`` = the record's ``stamp_ns``):

=================  ====================  ===============================================
topic              schema                one message per
=================  ====================  ===============================================
/joint_states      foxglove.JointStates  cycle (position q, velocity dq, effort tau_meas)
/controller        hil.ControllerState   cycle (q_d, dq_d, ddq_d, e, s, k, integral,
                                         tau_ctrl, tau_cmd, flags)
/timing            hil.CycleTiming       cycle (late/io/compute ns, missing, overrun)
/can/frames        hil.CanFrame          raw frame (seq = its cycle)
/events            foxglove.Log          event (including "records lost" reports)
/drives            hil.DriveStatus       drive status change
=================  ====================  ===============================================

Crash resilience: the writer's output goes straight to the file descriptor (no user-space
buffer), so every finished chunk is in the kernel when ``add_message`` returns and a kill -9
loses only the chunk being built. A chunk is closed when it exceeds ``chunk_size`` bytes
(uncompressed) or when it spans ``max_chunk_ms`` of log time, whichever comes first. The
default ``chunk_size`` is measured, not guessed: ``estimate_cycle_bytes`` encodes a synthetic
cycle (3 cycle messages + 1 + 2·n frames: SYNC, one reply and one command per joint) and the
size is that times ``max_chunk_ms · rate_hz / 1000`` cycles. Measured: ≈ 2.9 kB per cycle at
3 joints and ≈ 5.9 kB at 7 joints (7 joints, 2 buses, 15 frames/cycle), so ≈ 290 kB / 590 kB
per 100 ms chunk at 1 kHz, ≈ 125 kB after zstd. Compressing such a chunk took ≈ 2 ms here:
smaller than the 1 MiB default, but still a GIL stall for a loop in the same process, which
is why RecordSink has a process mode (FIELD_NOTES.md §8). Encoding + writing costs
≈ 190 µs per 7-joint cycle of consumer time.
"""
from __future__ import annotations

import atexit
import json
import os
import platform
import threading
import time
import weakref
from collections.abc import Mapping, Sequence

import numpy as np
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from hil import mcap_schemas
from hil.errors import RecordingError
# the payloads are built in hil.recording_encode (pure); CycleEncoder and estimate_cycle_bytes
# are also importable from here, as before the split
from hil.recording_encode import CycleEncoder, estimate_cycle_bytes
from hil.telemetry import LogLevel, as_level

PROFILE = "hil"
DEFAULT_MAX_CHUNK_MS = 100.0
DEFAULT_RATE_HZ = 1000.0


class _DirectFile:
    """Unbuffered write-only file for mcap.Writer: every write reaches the kernel at once.

    (Passing a raw FileIO makes Writer wrap it in a BufferedWriter, which would keep up to
    8 KiB of finished chunks in user space, lost on kill -9.)
    """

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.position = 0

    def write(self, data: bytes | memoryview) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self.fd, view)
            view = view[n:]
        self.position += len(data)
        return len(data)

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self.fd >= 0:
            os.fsync(self.fd)
            os.close(self.fd)
            self.fd = -1


def _versions() -> dict[str, str]:
    from importlib import metadata as md

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for dist in ("hil", "numpy", "mcap", "eclipse-zenoh", "python-can", "canopen", "pin"):
        try:
            out[dist] = md.version(dist)
        except md.PackageNotFoundError:
            out[dist] = "absent"
    return out


def _as_str_map(data: Mapping[str, object]) -> dict[str, str]:
    return {str(k): v if isinstance(v, str) else json.dumps(v, default=str) for k, v in data.items()}


class McapRecorder:
    """Writes one run to an MCAP file (zstd chunks, JSON + JSON Schema, see the module doc).

    Not thread-safe for concurrent writers (one consumer writes), but ``finish()`` may be
    called from any thread or from a signal handler: if it interrupts a write in the same
    thread, the finish happens when that write returns.
    """

    def __init__(self, path: str | os.PathLike[str], *, robot: str, joint_names: Sequence[str],
                 bus_names: Sequence[str] = (), chunk_size: int | None = None,
                 max_chunk_ms: float = DEFAULT_MAX_CHUNK_MS, rate_hz: float = DEFAULT_RATE_HZ,
                 frames_per_cycle: int | None = None,
                 metadata: Mapping[str, object] | None = None) -> None:
        self.path = os.fspath(path)
        self.robot = robot
        self.joint_names = list(joint_names)
        self.bus_names = list(bus_names)
        self.cycle_bytes = estimate_cycle_bytes(self.joint_names, self.bus_names or ("can0",), frames_per_cycle)
        cycles_per_chunk = max(1, int(max_chunk_ms * rate_hz / 1000.0))
        self.chunk_size = int(chunk_size) if chunk_size is not None else self.cycle_bytes * cycles_per_chunk
        self.max_chunk_ns = int(max_chunk_ms * 1e6)
        self._enc = CycleEncoder(self.joint_names, self.bus_names)
        self._lock = threading.Lock()
        self._owner: int | None = None
        self._finish_pending = False
        self.finished = False
        self.cycles_written = self.frames_written = self.events_written = 0
        self.dropped_after_finish = 0
        self.first_seq: int | None = None
        self.last_seq: int | None = None
        self._chunk_start_stamp: int | None = None
        try:
            self._file = _DirectFile(self.path)
            self._writer = Writer(self._file, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
            self._writer.start(profile=PROFILE, library=f"hil {_versions()['hil']}")
            ids = {}
            for topic, schema in mcap_schemas.CHANNELS.items():
                sid = self._writer.register_schema(name=schema["title"], encoding=SchemaEncoding.JSONSchema,
                                                   data=mcap_schemas.schema_bytes(schema))
                ids[topic] = self._writer.register_channel(topic=topic, message_encoding=MessageEncoding.JSON,
                                                           schema_id=sid)
            self._ch_joints, self._ch_ctrl, self._ch_timing = ids["/joint_states"], ids["/controller"], ids["/timing"]
            self._ch_frames, self._ch_events, self._ch_drives = ids["/can/frames"], ids["/events"], ids["/drives"]
            self._writer.add_metadata("hil.recording", _as_str_map({
                "robot": robot, "joint_names": self.joint_names, "bus_names": self.bus_names,
                "schema_version": mcap_schemas.SCHEMA_VERSION, "chunk_size": self.chunk_size,
                "max_chunk_ms": max_chunk_ms, "cycle_bytes_estimate": self.cycle_bytes,
                "started_unix_ns": time.time_ns()}))
            self._writer.add_metadata("hil.versions", _versions())
            flat = {k: v for k, v in (metadata or {}).items() if not isinstance(v, Mapping)}
            if flat:
                self._writer.add_metadata("hil.run", _as_str_map(flat))
            for name, value in (metadata or {}).items():
                if isinstance(value, Mapping):
                    self._writer.add_metadata(str(name), _as_str_map(value))
            self._mark = self._file.position
        except OSError as err:
            raise RecordingError(f"{self.path}: cannot create the recording: {err}") from err
        self._atexit = _finish_at_exit(self)

    @property
    def bytes_written(self) -> int:
        """Bytes in the file so far (finished chunks; the chunk being built is in memory)."""
        return self._file.position

    # -- locking that tolerates a finish() from a signal handler in the writing thread
    def _enter(self) -> bool:
        if self.finished:
            return False
        self._lock.acquire()
        self._owner = threading.get_ident()
        return True

    def _leave(self) -> None:
        self._owner = None
        self._lock.release()
        if self._finish_pending:
            self.finish()

    def _before_cycle(self, stamp_ns: int) -> None:
        """Close the chunk before a cycle that would make it span max_chunk_ms of log time
        (a chunk the writer closed by size restarts the clock)."""
        if self._file.position != self._mark:  # the writer closed a chunk by size meanwhile
            self._mark = self._file.position
            self._chunk_start_stamp = None
        if self._chunk_start_stamp is None:
            self._chunk_start_stamp = stamp_ns
        elif stamp_ns - self._chunk_start_stamp >= self.max_chunk_ns:
            self._writer.flush()
            self._mark = self._file.position
            self._chunk_start_stamp = stamp_ns

    def write_cycles(self, records: np.ndarray, frames: np.ndarray | None = None) -> None:
        """Write a batch of cycle records (cycle_dtype) and raw frames (FRAME_DTYPE), each
        frame after the cycle it belongs to.

        :raises RecordingError: the file cannot be written (disk full, closed fd).
        """
        if not self._enter():
            self.dropped_after_finish += len(records) + (0 if frames is None else len(frames))
            return
        try:
            js, cs, tm = self._enc.cycle_messages(records)
            seqs = records["seq"].tolist()
            stamps = records["stamp_ns"].tolist()
            add = self._writer.add_message
            nf = 0 if frames is None else len(frames)
            if nf:
                f_msgs = self._enc.frame_messages(frames)
                f_cycles = frames["cycle"].tolist()
                f_stamps = frames["stamp_ns"].tolist()
                f_seqs = [c & 0xFFFFFFFF for c in f_cycles]
            fi = 0
            for i in range(len(records)):
                seq, stamp = seqs[i], stamps[i]
                self._before_cycle(stamp)
                add(self._ch_joints, stamp, js[i], stamp, seq & 0xFFFFFFFF)
                add(self._ch_ctrl, stamp, cs[i], stamp, seq & 0xFFFFFFFF)
                add(self._ch_timing, stamp, tm[i], stamp, seq & 0xFFFFFFFF)
                while fi < nf and f_cycles[fi] <= seq:
                    add(self._ch_frames, f_stamps[fi], f_msgs[fi], f_stamps[fi], f_seqs[fi])
                    fi += 1
            while fi < nf:
                add(self._ch_frames, f_stamps[fi], f_msgs[fi], f_stamps[fi], f_seqs[fi])
                fi += 1
            self.frames_written += nf
            if seqs:
                self.first_seq = seqs[0] if self.first_seq is None else self.first_seq
                self.last_seq = seqs[-1]
            self.cycles_written += len(records)
        except OSError as err:
            raise RecordingError(f"{self.path}: write failed after {self.cycles_written} cycles: {err}") from err
        finally:
            self._leave()

    def write_frames(self, frames: np.ndarray) -> None:
        """Write frames without cycle records (e.g. during bring-up, before the loop runs)."""
        if not self._enter():
            self.dropped_after_finish += len(frames)
            return
        try:
            for fr, data in zip(frames, self._enc.frame_messages(frames)):
                stamp = int(fr["stamp_ns"])
                self._writer.add_message(self._ch_frames, stamp, data, stamp, int(fr["cycle"]) & 0xFFFFFFFF)
            self.frames_written += len(frames)
        except OSError as err:
            raise RecordingError(f"{self.path}: frame write failed: {err}") from err
        finally:
            self._leave()

    def write_event(self, level: int | str | LogLevel, name: str, message: str, stamp_ns: int,
                    *, file: str = "", line: int = 0, seq: int = 0) -> None:
        """Write one foxglove.Log message on /events."""
        if not self._enter():
            self.dropped_after_finish += 1
            return
        try:
            data = self._enc.log_message(as_level(level), name, message, stamp_ns, file, line)
            self._writer.add_message(self._ch_events, int(stamp_ns), data, int(stamp_ns), seq & 0xFFFFFFFF)
            self.events_written += 1
        except OSError as err:
            raise RecordingError(f"{self.path}: event write failed: {err}") from err
        finally:
            self._leave()

    def write_drive_status(self, joint: str, status: Mapping[str, object], stamp_ns: int, *, seq: int = 0) -> None:
        """Write one hil.DriveStatus message on /drives."""
        if not self._enter():
            self.dropped_after_finish += 1
            return
        try:
            self._writer.add_message(self._ch_drives, int(stamp_ns),
                                     self._enc.drive_message(joint, status, stamp_ns), int(stamp_ns), seq & 0xFFFFFFFF)
        except OSError as err:
            raise RecordingError(f"{self.path}: drive status write failed: {err}") from err
        finally:
            self._leave()

    def finish(self, summary: Mapping[str, object] | None = None) -> None:
        """Write the last chunk, the end metadata, the summary and the footer; close the file.

        Idempotent. Safe from a signal handler: if the handler interrupted a write of this
        thread, the finish is deferred to the end of that write.

        :raises RecordingError: the file could not be completed.
        """
        if self.finished:
            return
        if self._owner == threading.get_ident():
            self._finish_pending = True
            return
        if not self._lock.acquire(timeout=10.0):
            raise RecordingError(f"{self.path}: finish() timed out waiting for a write in another thread")
        try:
            if self.finished:
                return
            self.finished = True
            self._finish_pending = False
            end = {"cycles_written": self.cycles_written, "frames_written": self.frames_written,
                   "events_written": self.events_written, "first_seq": self.first_seq,
                   "last_seq": self.last_seq, "finished_unix_ns": time.time_ns()}
            end.update(summary or {})
            self._writer.add_metadata("hil.recording.end", _as_str_map(end))
            self._writer.finish()
            self._file.close()
        except OSError as err:
            raise RecordingError(f"{self.path}: finish failed: {err}") from err
        finally:
            self._lock.release()
            atexit.unregister(self._atexit)

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()


def _finish_at_exit(recorder: McapRecorder):
    """Register an atexit hook holding only a weak reference (the recorder can still be collected)."""
    ref = weakref.ref(recorder)

    def hook() -> None:
        r = ref()
        if r is not None and not r.finished:
            r.finish()

    atexit.register(hook)
    return hook
