"""Decode a recording's messages into compact rows as they are read (hil.readback's engine).

Why incremental: keeping every mcap ``Message`` until the end of the file cost about 13 MB per
second of a 1 kHz run (ten Python objects per cycle), twenty times the arrays they become. Here
each message is decoded when it is read: frames and events go straight into fixed-size blocks
of their final dtype, and a cycle's three messages (/joint_states, /controller, /timing) wait
in small dicts only until all three are in, then become one cycle_dtype row. Memory is the
arrays plus the few cycles in flight.
"""
from __future__ import annotations

import json
from collections.abc import Callable

import numpy as np

from hil.record import (FRAME_DTYPE, FRAME_FLAG_BRS, FRAME_FLAG_ERROR, FRAME_FLAG_EXTENDED,
                        FRAME_FLAG_FD, FRAME_FLAG_REMOTE, JOINT_FIELDS, cycle_dtype)

EVENT_DTYPE = np.dtype([("stamp_ns", "<i8"), ("level", "u1"), ("name", object), ("message", object)])
_CONTROLLER_FIELDS = JOINT_FIELDS[3:]  # q_d … tau_cmd: the /controller message's vectors
_TIMING_FIELDS = ("late_ns", "io_ns", "compute_ns", "missing")
_LOW32 = 0xFFFFFFFF
_BLOCK_ROWS = 16384


class CorruptCycle(ValueError):
    """A cycle's three messages were all read but do not make a cycle row (a field missing,
    a vector of the wrong length)."""


class RowBlocks:
    """Rows of one dtype appended one by one into fixed-size blocks (no regrowth copies)."""

    def __init__(self, dtype: np.dtype, block_rows: int = _BLOCK_ROWS) -> None:
        self.dtype = dtype
        self._block_rows = block_rows
        self._full: list[np.ndarray] = []
        self._block = np.zeros(block_rows, dtype=dtype)
        self._used = 0

    def __len__(self) -> int:
        return len(self._full) * self._block_rows + self._used

    def slot(self) -> tuple[np.ndarray, int]:
        """The block and index of the next row, counted as used: zeroed, or after :meth:`clear`
        holding an old row that the caller overwrites whole."""
        if self._used == self._block_rows:
            self._full.append(self._block)
            self._block = np.zeros(self._block_rows, dtype=self.dtype)
            self._used = 0
        index = self._used
        self._used += 1
        return self._block, index

    def array(self) -> np.ndarray:
        """Every row so far, in order, as one array."""
        return np.concatenate([*self._full, self._block[: self._used]])

    def clear(self) -> None:
        """Forget the rows, keeping the current block for the next ones (no new allocation)."""
        self._full = []
        self._used = 0


def seq_gaps(seq: np.ndarray) -> list[tuple[int, int]]:
    """(first missing seq, count) for each hole in a sorted cycle sequence."""
    seq = seq.astype(np.int64)
    jumps = np.flatnonzero(np.diff(seq) != 1)
    return [(int(seq[i] + 1), int(seq[i + 1] - seq[i] - 1)) for i in jumps]


def _nan(values: list) -> list:
    """JSON null (how NaN is written) -> NaN."""
    return [np.nan if v is None else v for v in values]


def _stamp_ns(ts: dict) -> int:
    return int(ts["sec"]) * 1_000_000_000 + int(ts["nsec"])


def _seq_of(d: dict, sequence: int) -> int:
    return int(d["seq"]) if "seq" in d else sequence


class RecordDecoder:
    """Turns the messages of one recording into cycle, frame and event rows.

    Feed it with :meth:`message` in file order; :meth:`cycles`, :meth:`frames`,
    :meth:`events` and :attr:`drives` give the result. JSON floats round-trip exactly (repr),
    so rows equal what the loop filled.
    """

    def __init__(self, n_joints: int, bus_names: list[str]) -> None:
        self.cycle_dtype = cycle_dtype(n_joints)
        self._cycles = RowBlocks(self.cycle_dtype)
        self._frames = RowBlocks(FRAME_DTYPE)
        self._events: list[tuple[int, int, str, str]] = []
        self.drives: list[dict] = []
        self.counts: dict[str, int] = {}
        self._bus_index = {name: i for i, name in enumerate(bus_names)}
        # a cycle in flight: its messages by seq (joint states by the low 32 bits of seq: the
        # JointStates schema has no seq field, its MCAP sequence is seq's low 32 bits)
        self._joints: dict[int, tuple[int, dict]] = {}
        self._controller: dict[int, dict] = {}
        self._timing: dict[int, dict] = {}
        self._seq_by_low: dict[int, int] = {}
        self._handlers: dict[str, Callable[[bytes, int, int], None]] = {
            "/joint_states": self._on_joint_states, "/controller": self._on_controller,
            "/timing": self._on_timing, "/can/frames": self._on_frame, "/events": self._on_event,
            "/drives": self._on_drive,
        }

    def message(self, topic: str, data: bytes, sequence: int, log_time: int) -> None:
        """One message of ``topic`` (other topics are counted and skipped)."""
        self.counts[topic] = self.counts.get(topic, 0) + 1
        handler = self._handlers.get(topic)
        if handler is not None:
            handler(data, sequence, log_time)

    # --- cycles: three messages joined by seq ---

    def _on_joint_states(self, data: bytes, sequence: int, log_time: int) -> None:
        self._joints[sequence] = (log_time, json.loads(data))
        seq = self._seq_by_low.get(sequence)
        if seq is not None:
            self._try_complete(seq)

    def _on_controller(self, data: bytes, sequence: int, log_time: int) -> None:
        d = json.loads(data)
        seq = _seq_of(d, sequence)
        self._controller[seq] = d
        self._seq_by_low[seq & _LOW32] = seq
        self._try_complete(seq)

    def _on_timing(self, data: bytes, sequence: int, log_time: int) -> None:
        d = json.loads(data)
        seq = _seq_of(d, sequence)
        self._timing[seq] = d
        self._try_complete(seq)

    def _try_complete(self, seq: int) -> None:
        low = seq & _LOW32
        if seq not in self._controller or seq not in self._timing or low not in self._joints:
            return
        c, t = self._controller.pop(seq), self._timing.pop(seq)
        log_time, js = self._joints.pop(low)
        del self._seq_by_low[low]
        try:
            joints = js["joints"]
            row = (
                seq, log_time, c["t"], *(t[key] for key in _TIMING_FIELDS), 1 if t["overrun"] else 0, c["flags"],
                _nan([j.get("position") for j in joints]), _nan([j.get("velocity") for j in joints]),
                _nan([j.get("effort") for j in joints]), *(_nan(c[name]) for name in _CONTROLLER_FIELDS),
            )
            block, i = self._cycles.slot()
            block[i] = row
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise CorruptCycle(f"cycle {seq}: its /joint_states, /controller and /timing messages do not fit "
                               f"the cycle layout: {type(err).__name__}: {err}") from err

    def partial_cycles(self) -> int:
        """Cycles some but not all of whose three messages were read (a truncated file)."""
        pending = set(self._controller) | set(self._timing)
        pending |= {self._seq_by_low.get(low, low) for low in self._joints}
        return len(pending)

    def cycles(self) -> np.ndarray:
        """The complete cycles, sorted by seq."""
        out = self._cycles.array()
        seq = out["seq"]
        if len(out) > 1 and not bool(np.all(seq[1:] > seq[:-1])):
            out = out[np.argsort(seq, kind="stable")]
        return out

    # --- frames, events, drive status ---

    def _on_frame(self, data: bytes, sequence: int, log_time: int) -> None:
        d = json.loads(data)
        bus = d["bus"]
        index = self._bus_index.get(bus)
        if index is None:
            index = int(bus[3:]) if bus.startswith("bus") and bus[3:].isdigit() else 255
        flags = ((FRAME_FLAG_EXTENDED if d["extended"] else 0) | (FRAME_FLAG_FD if d["fd"] else 0)
                 | (FRAME_FLAG_BRS if d["brs"] else 0) | (FRAME_FLAG_ERROR if d["error"] else 0)
                 | (FRAME_FLAG_REMOTE if d["remote"] else 0))
        payload = bytes.fromhex(d["data"])
        block, i = self._frames.slot()
        block[i] = (_stamp_ns(d["timestamp"]), d["seq"], index, 1 if d["dir"] == "tx" else 0, flags, d["dlc"],
                    d["id"], 0)
        if payload:
            block["data"][i, : len(payload)] = np.frombuffer(payload, dtype=np.uint8)

    def frames(self) -> np.ndarray:
        """The frames in file order."""
        return self._frames.array()

    def _on_event(self, data: bytes, sequence: int, log_time: int) -> None:
        d = json.loads(data)
        self._events.append((_stamp_ns(d["timestamp"]), d["level"], d["name"], d["message"]))

    def events(self) -> np.ndarray:
        out = np.zeros(len(self._events), dtype=EVENT_DTYPE)
        for i, event in enumerate(self._events):
            out[i] = event
        return out

    def _on_drive(self, data: bytes, sequence: int, log_time: int) -> None:
        self.drives.append(json.loads(data))

    def drain(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The complete cycles (in completion order), frames and events decoded since the last
        drain, handed over and forgotten (cycles in flight stay); for reading in windows."""
        cycles, frames, events = self._cycles.array(), self._frames.array(), self.events()
        self._cycles.clear()
        self._frames.clear()
        self._events = []
        return cycles, frames, events
