"""The JSON payloads of the MCAP channels (hil.recording's module doc has the table): pure
bytes from cycle and frame records, no file, no writer, so the recorder and the live Foxglove
server (hil.foxglove_live) encode the same way and the hot per-cycle code is testable alone.

``estimate_cycle_bytes`` measures one synthetic cycle with this encoder; McapRecorder sizes its
chunks from it.
"""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence

import numpy as np

from hil.record import (FRAME_DTYPE, FRAME_FLAG_BRS, FRAME_FLAG_ERROR, FRAME_FLAG_EXTENDED,
                        FRAME_FLAG_FD, FRAME_FLAG_REMOTE, JOINT_FIELDS, cycle_dtype)
from hil.telemetry import LogLevel, clean_floats

#: Message record overhead inside a chunk: opcode 1 + length 8 + channel 2 + sequence 4 + two times 8.
_MESSAGE_OVERHEAD = 31
_CONTROLLER_FIELDS = ("q_d", "dq_d", "ddq_d", "e", "s", "k", "integral", "tau_ctrl", "tau_cmd")
_FLOAT_FIELDS = ("t", *JOINT_FIELDS)
_BOOL = {0: "false"} | {flag: "true" for flag in (1, 2, 4, 8, 16, 32, 64, 128)}
_FRAME_TEMPLATE = ('{"timestamp":{"sec":%d,"nsec":%d},"seq":%d,"bus":%s,"dir":"%s","id":%d,'
                   '"extended":%s,"fd":%s,"brs":%s,"error":%s,"remote":%s,"dlc":%d,"data":"%s"}')
_DUMPS = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode


def _stamp_pair(ns: int) -> tuple[int, int]:
    """(sec, nsec) of a log time; times before the epoch are written as 0."""
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return (sec, nsec) if sec >= 0 else (0, 0)


def _stamp(ns: int) -> dict[str, int]:
    sec, nsec = _stamp_pair(ns)
    return {"sec": sec, "nsec": nsec}


def _cycle_templates(joint_names: Sequence[str]) -> tuple[str, str, str]:
    """%-templates of the JointStates, ControllerState and CycleTiming payloads, in the key
    order and spelling of _DUMPS (floats by repr, as json does; names escaped by json)."""
    stamp = '{"timestamp":{"sec":%d,"nsec":%d},'
    names = [json.dumps(name).replace("%", "%%") for name in joint_names]
    joints = ",".join('{"name":%s,"position":%%r,"velocity":%%r,"effort":%%r}' % name for name in names)
    array = "[" + ",".join(["%r"] * len(joint_names)) + "]"
    fields = ",".join(f'"{name}":{array}' for name in _CONTROLLER_FIELDS)
    return (stamp + '"joints":[' + joints + "]}",
            stamp + '"seq":%d,"t":%r,' + fields + ',"flags":%d}',
            stamp + '"seq":%d,"t":%r,"late_ns":%d,"io_ns":%d,"compute_ns":%d,"missing":%d,"overrun":%s}')


class CycleEncoder:
    """Turns cycle and frame records into the JSON payloads of the channels (pure)."""

    def __init__(self, joint_names: Sequence[str], bus_names: Sequence[str]) -> None:
        self.joint_names = list(joint_names)
        self.bus_names = list(bus_names)
        self._bus_json = [json.dumps(b) for b in self.bus_names]
        self._templates = _cycle_templates(self.joint_names)

    def bus_name(self, index: int) -> str:
        return self.bus_names[index] if index < len(self.bus_names) else f"bus{index}"

    def cycle_messages(self, rec: np.ndarray) -> tuple[list[bytes], list[bytes], list[bytes]]:
        """JointStates, ControllerState and CycleTiming payloads for each record of a batch.

        A batch whose floats are all finite (every cycle of a healthy run) is filled into
        %-templates, the bytes json.dumps would give (tests/test_recording.py compares them):
        34 → 21 µs per 3-DOF cycle, of ~150 µs the recording process spends per cycle; the
        rest of the 21 µs is float repr, which json pays too.
        """
        if all(bool(np.isfinite(rec[name]).all()) for name in _FLOAT_FIELDS):
            return self._cycle_messages_finite(rec)
        return self._cycle_messages_json(rec)

    def _cycle_messages_finite(self, rec: np.ndarray) -> tuple[list[bytes], list[bytes], list[bytes]]:
        js_tpl, cs_tpl, tm_tpl = self._templates
        stamps = [_stamp_pair(ns) for ns in rec["stamp_ns"].tolist()]
        seqs, ts = rec["seq"].tolist(), rec["t"].tolist()
        n = len(rec)
        joints = np.stack([rec["q"], rec["dq"], rec["tau_meas"]], axis=-1).reshape(n, -1).tolist()
        ctrl = np.concatenate([rec[name] for name in _CONTROLLER_FIELDS], axis=1).tolist()
        flags = rec["flags"].tolist()
        late, io, comp = rec["late_ns"].tolist(), rec["io_ns"].tolist(), rec["compute_ns"].tolist()
        missing, overrun = rec["missing"].tolist(), rec["overrun"].tolist()
        js, cs, tm = [], [], []
        for i in range(n):
            stamp, seq, t = stamps[i], seqs[i], ts[i]
            js.append((js_tpl % (*stamp, *joints[i])).encode())
            cs.append((cs_tpl % (*stamp, seq, t, *ctrl[i], flags[i])).encode())
            tm.append((tm_tpl % (*stamp, seq, t, late[i], io[i], comp[i], missing[i],
                                 "true" if overrun[i] else "false")).encode())
        return js, cs, tm

    def _cycle_messages_json(self, rec: np.ndarray) -> tuple[list[bytes], list[bytes], list[bytes]]:
        """The general case, through json: non-finite joint values are left out, non-finite
        controller values written as null."""
        n = len(rec)
        stamps = rec["stamp_ns"].tolist()
        seqs = rec["seq"].tolist()
        ts = rec["t"].tolist()
        q, dq, tau = rec["q"].tolist(), rec["dq"].tolist(), rec["tau_meas"].tolist()
        ctrl = {name: rec[name].tolist() for name in _CONTROLLER_FIELDS}
        finite = {name: bool(np.isfinite(rec[name]).all()) for name in JOINT_FIELDS}
        flags = rec["flags"].tolist()
        late, io, comp = rec["late_ns"].tolist(), rec["io_ns"].tolist(), rec["compute_ns"].tolist()
        missing, overrun = rec["missing"].tolist(), rec["overrun"].tolist()
        joints_ok = finite["q"] and finite["dq"] and finite["tau_meas"]
        names = self.joint_names
        js, cs, tm = [], [], []
        for i in range(n):
            stamp = _stamp(stamps[i])
            if joints_ok:
                joints = [{"name": nm, "position": p, "velocity": v, "effort": e}
                          for nm, p, v, e in zip(names, q[i], dq[i], tau[i])]
            else:  # foxglove.JointStates has no null: leave non-finite values out
                joints = []
                for nm, p, v, e in zip(names, q[i], dq[i], tau[i]):
                    joint = {"name": nm}
                    for key, value in (("position", p), ("velocity", v), ("effort", e)):
                        if np.isfinite(value):
                            joint[key] = value
                    joints.append(joint)
            js.append(_DUMPS({"timestamp": stamp, "joints": joints}).encode())
            c = {"timestamp": stamp, "seq": seqs[i], "t": ts[i]}
            for name in _CONTROLLER_FIELDS:
                values = ctrl[name][i]
                c[name] = values if finite[name] else clean_floats(values)
            c["flags"] = flags[i]
            cs.append(_DUMPS(c).encode())
            tm.append(_DUMPS({"timestamp": stamp, "seq": seqs[i], "t": ts[i], "late_ns": late[i],
                              "io_ns": io[i], "compute_ns": comp[i], "missing": missing[i],
                              "overrun": bool(overrun[i])}).encode())
        return js, cs, tm

    def frame_messages(self, frames: np.ndarray) -> list[bytes]:
        """hil.CanFrame payloads of a batch of FRAME_DTYPE rows.

        A %-template instead of json.dumps: every field is an int, a bool or a pre-escaped
        string, and frames are most of the messages (1 + 2·n per cycle), so this is the hot spot.
        """
        stamps = frames["stamp_ns"].tolist()
        cycles = frames["cycle"].tolist()
        buses = frames["bus"].tolist()
        txs = frames["tx"].tolist()
        flags = frames["flags"].tolist()
        dlcs = frames["dlc"].tolist()
        ids = frames["can_id"].tolist()
        data = frames["data"]
        bus_json = self._bus_json
        out = []
        for i in range(len(frames)):
            f, dlc = flags[i], dlcs[i]
            sec, nsec = divmod(stamps[i], 1_000_000_000)
            bus = bus_json[buses[i]] if buses[i] < len(bus_json) else f'"bus{buses[i]}"'
            out.append((_FRAME_TEMPLATE % (
                sec, nsec, cycles[i], bus, "tx" if txs[i] else "rx", ids[i],
                _BOOL[f & FRAME_FLAG_EXTENDED], _BOOL[f & FRAME_FLAG_FD], _BOOL[f & FRAME_FLAG_BRS],
                _BOOL[f & FRAME_FLAG_ERROR], _BOOL[f & FRAME_FLAG_REMOTE], dlc,
                data[i, :dlc].tobytes().hex())).encode())
        return out

    def frame_message(self, fr: np.void) -> bytes:
        """hil.CanFrame payload of one FRAME_DTYPE row."""
        return self.frame_messages(np.asarray(fr).reshape(1))[0]

    @staticmethod
    def log_message(level: LogLevel, name: str, message: str, stamp_ns: int, file: str = "",
                    line: int = 0) -> bytes:
        return _DUMPS({"timestamp": _stamp(stamp_ns), "level": int(level), "message": message,
                       "name": name, "file": file, "line": int(line)}).encode()

    @staticmethod
    def drive_message(joint: str, status: Mapping[str, object], stamp_ns: int) -> bytes:
        return _DUMPS({"timestamp": _stamp(stamp_ns), "joint": joint, **status}).encode()


def estimate_cycle_bytes(joint_names: Sequence[str], bus_names: Sequence[str] = ("can0",),
                         frames_per_cycle: int | None = None) -> int:
    """Uncompressed chunk bytes one cycle adds (its 3 messages + its frames), measured by
    encoding a synthetic cycle with full-precision floats and 8-byte frames."""
    n = len(joint_names)
    enc = CycleEncoder(joint_names, bus_names)
    rec = np.zeros(1, dtype=cycle_dtype(n))
    rec["seq"], rec["stamp_ns"], rec["t"] = 123_456, 1_700_000_000_123_456_789, 123.456789
    rec["late_ns"], rec["io_ns"], rec["compute_ns"] = 12_345, 123_456, 54_321
    for f, name in enumerate(JOINT_FIELDS):
        rec[name] = -np.pi / 7 * (f + 1 + np.arange(n))  # ~18 significant digits each
    total = sum(len(m[0]) + _MESSAGE_OVERHEAD for m in enc.cycle_messages(rec))
    frame = np.zeros(1, dtype=FRAME_DTYPE)[0]
    frame["stamp_ns"], frame["cycle"], frame["can_id"], frame["dlc"] = 1_700_000_000_123_456_789, 123_456, 0x181, 8
    frame["data"][:8] = 0xAB
    frames = 1 + 2 * n if frames_per_cycle is None else frames_per_cycle
    return total + frames * (len(enc.frame_message(frame)) + _MESSAGE_OVERHEAD)

