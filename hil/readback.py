"""Read a recording back into numpy arrays, including a truncated one (after kill -9).

The file is read front to back with mcap's StreamReader (no summary needed): every complete
chunk is decoded; the first incomplete or corrupt record ends the read, and the result says
``complete=False``. Cycle records are rebuilt in the loop's own layout (hil.record.cycle_dtype)
from /joint_states + /controller + /timing, so replay and reports use the same arrays the loop
filled. JSON floats round-trip exactly (repr), so replayed inputs are bit-identical.

Memory is about the arrays returned (messages are decoded as they are read,
hil.readback_decode); to go through a long run in bounded memory, window by window, use
hil.readback_stream.RunStream, as hil.replay does.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np

from hil.errors import RecordingError
from hil.readback_decode import EVENT_DTYPE, seq_gaps
from hil.readback_stream import PartReader

__all__ = ["EVENT_DTYPE", "Recording", "read_recording", "read_run"]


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
        return seq_gaps(self.cycles["seq"])


def read_recording(path: str | os.PathLike[str]) -> Recording:
    """Read every complete chunk of an MCAP file written by McapRecorder.

    Messages are decoded as they are read (hil.readback_decode), so memory is about the
    arrays returned, not the file's records.
    :raises RecordingError: the file is missing, not an MCAP file, or not a hil recording.
    """
    part = PartReader(path)
    while part.pump(1 << 62):
        pass
    decoder = part.decoder
    robot, joint_names, bus_names = part.header()
    try:
        return Recording(
            path=part.path, complete=part.complete, robot=robot, joint_names=joint_names,
            bus_names=bus_names, cycles=decoder.cycles(), frames=decoder.frames(),
            events=decoder.events(), drives=decoder.drives, metadata=part.metadata,
            message_counts=dict(decoder.counts), partial_cycles=decoder.partial_cycles(), error=part.error)
    except (KeyError, ValueError, TypeError) as err:
        raise RecordingError(f"{part.path}: corrupt hil recording: {type(err).__name__}: {err}") from err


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
