"""A run as `hil report` and the demo summary need it, read window by window (hil.readback_stream):
only the cycle fields they use are kept (≈ 170 bytes per cycle for 3 joints) and the frames are
binned into bus load as they come (hil.report_bus), so a long run is never held whole.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.lib.recfunctions import repack_fields

from hil.errors import HilError
from hil.readback_decode import seq_gaps
from hil.readback_stream import RunStream
from hil.report_bus import BusLoad

DEFAULT_BITRATE = 1_000_000.0
DEFAULT_DATA_BITRATE = 5_000_000.0


#: The cycle fields a report uses (the rest of a cycle record is not kept while reading).
REPORT_FIELDS = ("seq", "stamp_ns", "t", "late_ns", "io_ns", "compute_ns", "missing", "overrun", "flags",
                 "e", "k", "tau_ctrl", "tau_cmd", "tau_meas")


@dataclass
class ReportRun:
    """What a report needs of a run: its description, its cycles (REPORT_FIELDS), events, bus load."""

    path: str
    robot: str
    joint_names: list[str]
    bus_names: list[str]
    metadata: dict[str, dict[str, str]]
    complete: bool
    error: str
    cycles: np.ndarray
    events: np.ndarray
    load: dict[str, Any]
    parts: list[str] = field(default_factory=list)  # every part's path, the first included

    def gaps(self) -> list[tuple[int, int]]:
        """(first missing seq, count) for each hole in the cycle sequence."""
        return seq_gaps(self.cycles["seq"])


def read_for_report(recording: str | os.PathLike[str], bitrate: float | None, bin_s: float) -> tuple[ReportRun, Any, str]:
    """The run (every part), read in windows; with its config (None if gone) and where the bus
    bit rates came from."""
    stream = RunStream(recording)  # a run split into parts is reported whole
    try:
        cfg = _run_config(stream.metadata)
        rates, rate_source = _rates(stream.bus_names, cfg, bitrate)
        load = BusLoad(stream.bus_names or ["bus0"], rates, bin_s)
        cycles, events = [], []
        for window in stream.windows():
            c = window.cycles
            load.add(c["seq"], c["t"], window.frames)
            cycles.append(repack_fields(c[list(REPORT_FIELDS)]))
            events.append(window.events)
    finally:
        stream.close()
    c = np.concatenate(cycles)
    run = ReportRun(path=stream.path, robot=stream.robot, joint_names=stream.joint_names,
                    bus_names=stream.bus_names, metadata=stream.metadata, complete=stream.complete,
                    error=stream.error, cycles=c, events=np.concatenate(events), load=load.result(c["t"]),
                    parts=list(stream.parts))
    return run, cfg, rate_source


def _run_config(metadata: dict[str, dict[str, str]]) -> Any | None:
    """The service config the run was started with, if its path is in the metadata and still loads."""
    path = metadata.get("hil.run", {}).get("config")
    if not path or not os.path.isfile(path):
        return None
    try:
        from hil.config import load_config

        return load_config(path)
    except (HilError, OSError, ValueError):
        return None


def _rates(bus_names: list[str], cfg: Any | None, bitrate: float | None) -> tuple[list[tuple[float, float]], str]:
    names = bus_names or ["bus0"]
    if bitrate is not None:
        return [(float(bitrate), DEFAULT_DATA_BITRATE)] * len(names), f"--bitrate {int(bitrate)} bit/s"
    if cfg is not None:
        by_name = {b.name: b for b in cfg.buses}
        if all(n in by_name for n in names):
            return [(float(by_name[n].bitrate), float(by_name[n].data_bitrate)) for n in names], f"run config {cfg.path}"
    return [(DEFAULT_BITRATE, DEFAULT_DATA_BITRATE)] * len(names), f"default {int(DEFAULT_BITRATE)} bit/s (config not found)"
