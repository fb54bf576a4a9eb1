"""Read a recording back into numpy arrays, including a truncated one (after kill -9).

The file is read front to back with mcap's StreamReader (no summary needed): every complete
chunk is decoded; the first incomplete or corrupt record ends the read, and the result says
``complete=False``. Cycle records are rebuilt in the loop's own layout (hil.record.cycle_dtype)
from /joint_states + /controller + /timing, so replay and reports use the same arrays the loop
filled. JSON floats round-trip exactly (repr), so replayed inputs are bit-identical.
"""
from __future__ import annotations

import json
import os
import struct
import zlib
from dataclasses import dataclass, field

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from hil.errors import RecordingError
from hil.record import (FRAME_DTYPE, FRAME_FLAG_BRS, FRAME_FLAG_ERROR, FRAME_FLAG_EXTENDED,
                        FRAME_FLAG_FD, FRAME_FLAG_REMOTE, cycle_dtype)

EVENT_DTYPE = np.dtype([("stamp_ns", "<i8"), ("level", "u1"), ("name", object), ("message", object)])
_CONTROLLER_FIELDS = ("q_d", "dq_d", "ddq_d", "e", "s", "k", "integral", "tau_ctrl", "tau_cmd")


@dataclass
class Recording:
    """A run as arrays.

    cycles: cycle_dtype(n) rows sorted by seq (seq, stamp_ns, t, timing fields, q, dq, tau_meas,
    q_d, …, tau_cmd), only cycles whose three messages were all read. frames: FRAME_DTYPE rows
    in file order. events: EVENT_DTYPE rows (stamp_ns, level, name, message). drives: dicts.
    metadata: name -> {key: value} (values as written: strings, JSON for non-strings).
    """

    path: str
    complete: bool
    robot: str
    joint_names: list[str]
    bus_names: list[str]
    cycles: np.ndarray
    frames: np.ndarray
    events: np.ndarray
    drives: list[dict]
    metadata: dict[str, dict[str, str]]
    message_counts: dict[str, int] = field(default_factory=dict)
    partial_cycles: int = 0  # cycles with some but not all of their three messages (truncation)
    error: str = ""  # why the read stopped early, if it did

    @property
    def seq(self) -> np.ndarray:
        return self.cycles["seq"]

    def gaps(self) -> list[tuple[int, int]]:
        """(first missing seq, count) for each hole in the cycle sequence."""
        seq = self.cycles["seq"].astype(np.int64)
        jumps = np.flatnonzero(np.diff(seq) != 1)
        return [(int(seq[i] + 1), int(seq[i + 1] - seq[i] - 1)) for i in jumps]


def _stamp_ns(ts: dict) -> int:
    return int(ts["sec"]) * 1_000_000_000 + int(ts["nsec"])


def _nan(values: list) -> list:
    return [np.nan if v is None else v for v in values]


def read_recording(path: str | os.PathLike[str]) -> Recording:
    """Read every complete chunk of an MCAP file written by McapRecorder.

    :raises RecordingError: the file is missing, not an MCAP file, or not a hil recording.
    """
    path = os.fspath(path)
    try:
        stream = open(path, "rb")
    except OSError as err:
        raise RecordingError(f"{path}: cannot open: {err}") from err
    schemas: dict[int, Schema] = {}
    channels: dict[int, str] = {}
    metadata: dict[str, dict[str, str]] = {}
    raw: dict[str, list[Message]] = {}
    complete = False
    error = ""
    with stream:
        reader = StreamReader(stream, validate_crcs=True)
        try:
            for record in reader.records:
                if isinstance(record, Message):
                    topic = channels.get(record.channel_id)
                    if topic is not None:
                        raw.setdefault(topic, []).append(record)
                elif isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    complete = True
        except (McapError, struct.error, ValueError, EOFError, zlib.error, zstandard.ZstdError, MemoryError,
                OverflowError) as err:
            # ValueError covers CRC mismatches; ZstdError a chunk whose compressed bytes are corrupt;
            # OverflowError a corrupt record length
            if not channels and not metadata:
                raise RecordingError(f"{path}: not a readable MCAP file: {err}") from err
            error = f"{type(err).__name__}: {err}"
    info = metadata.get("hil.recording")
    if info is None:
        raise RecordingError(f"{path}: no 'hil.recording' metadata: not written by McapRecorder")
    # metadata records sit outside the CRC-checked chunks: a corrupt one is reported, not raised raw
    try:
        joint_names = json.loads(info["joint_names"])
        bus_names = json.loads(info["bus_names"])
        cycles, partial = _cycles(raw, len(joint_names))
        return Recording(
            path=path, complete=complete, robot=info["robot"], joint_names=joint_names,
            bus_names=bus_names, cycles=cycles, frames=_frames(raw.get("/can/frames", []), bus_names),
            events=_events(raw.get("/events", [])),
            drives=[json.loads(m.data) for m in raw.get("/drives", [])],
            metadata=metadata, message_counts={t: len(v) for t, v in raw.items()},
            partial_cycles=partial, error=error)
    except (KeyError, ValueError, TypeError, IndexError, AttributeError) as err:
        raise RecordingError(f"{path}: corrupt hil recording: {type(err).__name__}: {err}") from err


def _by_seq(messages: list[Message]) -> dict[int, dict]:
    out = {}
    for m in messages:
        d = json.loads(m.data)
        out[int(d["seq"]) if "seq" in d else m.sequence] = d
    return out


def _cycles(raw: dict[str, list[Message]], n: int) -> tuple[np.ndarray, int]:
    joints = {}
    for m in raw.get("/joint_states", []):
        joints[m.sequence] = (m.log_time, json.loads(m.data))
    ctrl = _by_seq(raw.get("/controller", []))
    timing = _by_seq(raw.get("/timing", []))
    # JointStates has no seq field: its MCAP sequence is the low 32 bits of seq; the other two
    # channels carry the full seq, so match on the low 32 bits.
    ctrl32 = {s & 0xFFFFFFFF: (s, d) for s, d in ctrl.items()}
    complete_seqs = sorted(s for s32, (s, _) in ctrl32.items() if s32 in joints and s in timing)
    all_seqs = set(ctrl) | set(timing) | {ctrl32[s][0] if s in ctrl32 else s for s in joints}
    out = np.zeros(len(complete_seqs), dtype=cycle_dtype(n))
    for i, seq in enumerate(complete_seqs):
        log_time, js = joints[seq & 0xFFFFFFFF]
        c, t = ctrl[seq], timing[seq]
        row = out[i]
        row["seq"] = seq
        row["stamp_ns"] = log_time
        row["t"] = c["t"]
        for key in ("late_ns", "io_ns", "compute_ns", "missing"):
            row[key] = t[key]
        row["overrun"] = 1 if t["overrun"] else 0
        row["flags"] = c["flags"]
        jl = js["joints"]
        row["q"] = [j.get("position", np.nan) for j in jl]
        row["dq"] = [j.get("velocity", np.nan) for j in jl]
        row["tau_meas"] = [j.get("effort", np.nan) for j in jl]
        for name in _CONTROLLER_FIELDS:
            row[name] = _nan(c[name])
    return out, len(all_seqs) - len(complete_seqs)


def _frames(messages: list[Message], bus_names: list[str]) -> np.ndarray:
    out = np.zeros(len(messages), dtype=FRAME_DTYPE)
    bus_index = {name: i for i, name in enumerate(bus_names)}
    for i, m in enumerate(messages):
        d = json.loads(m.data)
        row = out[i]
        row["stamp_ns"] = _stamp_ns(d["timestamp"])
        row["cycle"] = d["seq"]
        bus = d["bus"]
        row["bus"] = bus_index.get(bus, int(bus[3:]) if bus.startswith("bus") and bus[3:].isdigit() else 255)
        row["tx"] = 1 if d["dir"] == "tx" else 0
        row["flags"] = ((FRAME_FLAG_EXTENDED if d["extended"] else 0) | (FRAME_FLAG_FD if d["fd"] else 0)
                        | (FRAME_FLAG_BRS if d["brs"] else 0) | (FRAME_FLAG_ERROR if d["error"] else 0)
                        | (FRAME_FLAG_REMOTE if d["remote"] else 0))
        row["dlc"] = d["dlc"]
        row["can_id"] = d["id"]
        data = bytes.fromhex(d["data"])
        row["data"][: len(data)] = np.frombuffer(data, dtype=np.uint8)
    return out


def _events(messages: list[Message]) -> np.ndarray:
    out = np.zeros(len(messages), dtype=EVENT_DTYPE)
    for i, m in enumerate(messages):
        d = json.loads(m.data)
        out[i] = (_stamp_ns(d["timestamp"]), d["level"], d["name"], d["message"])
    return out


def read_run(path: str | os.PathLike[str]) -> Recording:
    """Read a run from its first part through every ``next_part`` (hil.recording_parts), as one
    Recording: cycles, frames and events concatenated, the first part's metadata with the last
    part's end record. A run of one file reads exactly as :func:`read_recording`.

    :raises RecordingError: as read_recording, or a part that the previous one names is missing.
    """
    from hil.recording_parts import next_part_of

    parts = [read_recording(path)]
    while (nxt := next_part_of(parts[-1].metadata.get("hil.recording.end"), parts[-1].path)) is not None:
        if not os.path.exists(nxt):
            raise RecordingError(f"{parts[-1].path} continues in {os.path.basename(nxt)}, which does not exist")
        if len(parts) >= 100000:
            raise RecordingError(f"{path}: more than 100000 parts (a loop of next_part links?)")
        parts.append(read_recording(nxt))
    if len(parts) == 1:
        return parts[0]
    first, last = parts[0], parts[-1]
    for p in parts[1:]:
        if p.joint_names != first.joint_names or p.bus_names != first.bus_names:
            raise RecordingError(f"{p.path}: joints or buses differ from {first.path}: not a part of the same run")
    seen: set[str] = set()
    drives = []
    for p in parts:  # every part restates the drives' last status: keep each status once
        for d in p.drives:
            key = json.dumps(d, sort_keys=True)
            if key not in seen:
                seen.add(key)
                drives.append(d)
    counts: dict[str, int] = {}
    for p in parts:
        for topic, n in p.message_counts.items():
            counts[topic] = counts.get(topic, 0) + n
    metadata = dict(first.metadata)
    if "hil.recording.end" in last.metadata:
        metadata["hil.recording.end"] = last.metadata["hil.recording.end"]
    metadata["hil.recording.parts"] = {"paths": json.dumps([p.path for p in parts])}
    return Recording(
        path=first.path, complete=all(p.complete for p in parts), robot=first.robot,
        joint_names=first.joint_names, bus_names=first.bus_names,
        cycles=np.concatenate([p.cycles for p in parts]), frames=np.concatenate([p.frames for p in parts]),
        events=np.concatenate([p.events for p in parts]), drives=drives, metadata=metadata,
        message_counts=counts, partial_cycles=sum(p.partial_cycles for p in parts),
        error="; ".join(f"{p.path}: {p.error}" for p in parts if p.error))
