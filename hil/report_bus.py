"""Bus load for `hil report`, accumulated window by window so a long run is never held whole.

Load is bit time on the wire per time bin: each recorded frame's length comes from
virtual_bus.timing (the kernel's can_frame_bits count, CAN FD phases at their own rates),
divided by the bus bit rate. A frame is placed in time at its cycle's loop time t (interpolated
for a cycle that was not recorded), the bins start at the run's first cycle.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from hil.record import FRAME_FLAG_BRS, FRAME_FLAG_ERROR, FRAME_FLAG_EXTENDED, FRAME_FLAG_FD, FRAME_FLAG_REMOTE


def frame_seconds(frames: np.ndarray, bitrate: float, data_bitrate: float) -> np.ndarray:
    """Seconds each FRAME_DTYPE row occupied its bus (nominal bit stuffing), computed once per frame kind."""
    from virtual_bus.timing import ERROR_FRAME_BITS, duration_s

    flags = frames["flags"].astype(np.int64)
    fd = (flags & FRAME_FLAG_FD) != 0
    length = np.where(fd, frames["dlc"], np.where((flags & FRAME_FLAG_REMOTE) != 0, 0, np.minimum(frames["dlc"], 8)))
    kind = (flags & (FRAME_FLAG_FD | FRAME_FLAG_EXTENDED | FRAME_FLAG_BRS | FRAME_FLAG_ERROR)) * 256 + length
    out = np.zeros(len(frames))
    for k in np.unique(kind):
        f, n = int(k) // 256, int(k) % 256
        if f & FRAME_FLAG_ERROR:
            sec = ERROR_FRAME_BITS / bitrate
        else:
            sec = duration_s(bool(f & FRAME_FLAG_FD), bool(f & FRAME_FLAG_EXTENDED), n, bool(f & FRAME_FLAG_BRS),
                             bitrate, data_bitrate)
        out[kind == k] = sec
    return out


class BusLoad:
    """Per bus: wire seconds per time bin, total wire seconds and tx/rx counts, fed a window
    (its cycles' seq and t, and its frames) at a time."""

    def __init__(self, bus_names: Sequence[str], rates: Sequence[tuple[float, float]], bin_s: float) -> None:
        self.bus_names = list(bus_names)
        self.rates = list(rates)
        self.bin_s = bin_s
        self._t0: float | None = None
        self._anchor: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros(0))  # the last cycle seen
        self._bins = [np.zeros(0) for _ in self.bus_names]
        self._seconds = [0.0] * len(self.bus_names)
        self._tx = [0] * len(self.bus_names)
        self._rx = [0] * len(self.bus_names)

    def add(self, seq: np.ndarray, t: np.ndarray, frames: np.ndarray) -> None:
        if self._t0 is None and len(t):
            self._t0 = float(t[0])
        anchor_seq = np.concatenate([self._anchor[0], seq.astype(float)])
        anchor_t = np.concatenate([self._anchor[1], t])
        if len(anchor_seq):
            self._anchor = (anchor_seq[-1:], anchor_t[-1:])
        if not len(frames) or self._t0 is None:
            return
        ft = np.interp(frames["cycle"].astype(float), anchor_seq, anchor_t)
        # the global bin edges t0 + i·bin_s, computed as one array of them would be, around these frames
        first = max(0, int(math.floor((float(ft.min()) - self._t0) / self.bin_s)) - 1)
        last = int(math.floor((float(ft.max()) - self._t0) / self.bin_s)) + 2
        edges = self._t0 + np.arange(first, last + 1) * self.bin_s
        index = np.searchsorted(edges, ft, side="right") - 1 + first
        for i in range(len(self.bus_names)):
            sel = frames["bus"] == i
            if not sel.any():
                continue
            secs = frame_seconds(frames[sel], *self.rates[i])
            per_bin = np.bincount(index[sel], weights=secs)
            if len(per_bin) > len(self._bins[i]):
                self._bins[i] = np.concatenate([self._bins[i], np.zeros(len(per_bin) - len(self._bins[i]))])
            self._bins[i][: len(per_bin)] += per_bin
            self._seconds[i] += float(secs.sum())
            tx = frames["tx"][sel]
            self._tx[i] += int((tx == 1).sum())
            self._rx[i] += int((tx == 0).sum())

    def result(self, t: np.ndarray) -> dict[str, Any]:
        """Load per bin (fraction of wire time), mean load and frame counts, over the run whose
        cycle times are ``t``."""
        dt = float(np.median(np.diff(t))) if len(t) > 1 else 1e-3
        span = float(t[-1] - t[0]) + dt if len(t) else 0.0
        n_bins = max(1, int(math.ceil(span / self.bin_s))) if span > 0 else 1
        edges = (t[0] if len(t) else 0.0) + np.arange(n_bins + 1) * self.bin_s
        widths = np.minimum(edges[1:], edges[0] + span) - edges[:-1]
        out: dict[str, Any] = {"bin_s": self.bin_s, "edges": edges, "span_s": span, "buses": {}}
        for i, name in enumerate(self.bus_names):
            per_bin = np.zeros(n_bins)
            kept = self._bins[i][:n_bins]
            per_bin[: len(kept)] = kept
            out["buses"][name] = {
                "load": per_bin / np.where(widths > 0, widths, self.bin_s),
                "mean": self._seconds[i] / span if span else 0.0,
                "frames_tx": self._tx[i], "frames_rx": self._rx[i], "bitrate": self.rates[i][0]}
        return out
