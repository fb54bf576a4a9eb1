"""The userspace CAN wire: client processes meet here over a Unix SOCK_SEQPACKET socket.

Model (DESIGN §3): every client has its own TX FIFO, as a CAN controller transmits its own
queue in order. Whenever the bus is idle the heads of all FIFOs arbitrate -- lowest id wins;
at equal base id a standard data frame beats a standard remote frame beats an extended frame
(SRR/IDE are recessive) -- and the winner occupies the wire for its bit time (virtual_bus.timing)
at the configured bitrate(s). When it ends it is delivered to every other client (and to the
sender if it asked for its own messages), stamped with the end-of-frame time.

Clocks: the bus clock runs from 0.0 at open() (kept relative, so sums of frame times stay
exact to the ns). ``timing="realtime"``: it is wall time, and delivered timestamps are
``epoch + bus time`` (epoch seconds like SocketCAN's, with a double's ~0.25 µs resolution); waits
precisely for each end of frame (select until a spin before, then poll; the spin follows what the
select()s here overshoot, at most ``spin_s``: virtual_bus.spin). Arrival times
come from the kernel (SO_TIMESTAMPNS), so a late hub wake-up changes when frames are *handed
out*, never their modelled order or timestamps. ``timing="virtual"``: no waiting; the bus clock
starts at 0.0 and advances only by bus occupancy; pending frames go out at once, still in
arbitration order (deterministic lockstep, faster than real time). In virtual timing the whole
run is busy time, so ``load`` is 1.0 and the useful numbers are bits and busy_s per cycle.

Protocol (see virtual_bus.wire): client -> hub datagrams are a bare can_frame (16 B) or
canfd_frame (72 B), either optionally followed by TX_TRAILER (f64: when the sender had it ready,
in the delivered timestamps' clock), or a control message ``b"HILc" + JSON``. A ready time
stands for the frame's arrival in realtime timing, bounded to the frame's own duration before
the hub had it and never after: an emulated drive answers when the drive it models would, not
when its process woke up (the hub's own wake-ups are kept out the same way, by kernel stamps). Hub -> client datagrams are a frame
followed by RX_TRAILER (timestamp f64, flags u32 (1 = own echo), per-client sequence u32 that
also counts frames dropped for that client), or a control message. Control ops:

  -> {"op": "hello", "role": "bus"|"control", "name", "pid", "recv_own", "fd", "filters"}
  <- {"op": "welcome", "client_id", "bitrate", "data_bitrate", "fd", "timing", "clock"}
  -> {"op": "filters", "filters": [{"can_id", "can_mask", "extended"?}] | null}
  -> {"op": "stats"}   <- {"op": "stats", "stats": {...}}     (see Hub.stats)
  <- {"op": "error", "error": "..."}                          (unknown op, bad control message)

No frames reach a client before its hello. A client whose socket buffer is full loses that
frame (counted in its rx_drops); the wire never waits for a reader. A client whose TX FIFO
holds ``tx_fifo_len`` frames is not read until it drains, so its own send() blocks or times out,
like ENOBUFS on a full kernel txqueue.

Here: the loop and the wire model. Apart from it: hub_wire (arbitration, bit timing, pending
frames: pure), hub_sockets (listener, lifecycle, reading and delivering), hub_control (control
ops, stats, read_hub_stats) and hub_cli (``python -m virtual_bus.hub``).
"""
from __future__ import annotations

import math
import os
import select
import socket
import struct
import sys
import threading
import time
from collections import deque
from typing import Any, Literal

from virtual_bus import timing as _timing
from virtual_bus import wire
from virtual_bus.errors import HubError
from virtual_bus.faults import BUS_ERROR_FRAME, BUS_OFF_FRAME, FaultConfig, FaultInjector, Outcome
from virtual_bus.hub_control import HubControl, read_hub_stats
from virtual_bus.spin import SpinEstimate
from virtual_bus.hub_sockets import Client, HubSockets
from virtual_bus.hub_wire import (Corrupted, Dropped, FrameInfo, FrameTimes, Pending,
                                  arbitration_key, ready_arrival)

__all__ = ["DEFAULT_SPIN_S", "Hub", "arbitration_key", "read_hub_stats"]

_select = select.select
_U64 = struct.Struct("<Q").unpack_from
_KIND_CACHE_MAX = 4096  # distinct frame headers remembered (ids x lengths x flags)
_MAX_BATCH = 1024  # frames handled per loop turn before looking at sockets again
DEFAULT_SPIN_S = 50e-6


class Hub(HubSockets, HubControl):
    """The bus. ``start()``/``stop()`` (or ``with``) for a thread, ``serve_forever()`` for a process."""

    def __init__(self, socket_path: str | os.PathLike[str], *, bitrate: int = 1_000_000,
                 data_bitrate: int | None = None, fd: bool = False, timing: str = "realtime",
                 faults: FaultConfig | None = None, stuffing: str = "nominal",
                 window_s: float = 1.0, tx_fifo_len: int = 64, rx_buffer_bytes: int | None = None,
                 spin_s: float = DEFAULT_SPIN_S) -> None:
        if timing not in ("realtime", "virtual"):
            raise HubError(f"timing: {timing!r} is not 'realtime' or 'virtual'")
        if stuffing not in ("nominal", "worst"):
            raise HubError(f"stuffing: {stuffing!r} is not 'nominal' or 'worst'")
        if not bitrate > 0:
            raise HubError(f"bitrate: {bitrate} must be > 0")
        if data_bitrate is not None and not data_bitrate > 0:
            raise HubError(f"data_bitrate: {data_bitrate} must be > 0")
        if not window_s > 0 or tx_fifo_len < 1 or spin_s < 0:
            raise HubError(f"window_s {window_s} / tx_fifo_len {tx_fifo_len} / spin_s {spin_s}: "
                           "must be > 0 / >= 1 / >= 0")
        self.socket_path = os.fspath(socket_path)
        self.bitrate, self.data_bitrate = bitrate, data_bitrate
        self.fd = fd or data_bitrate is not None
        self.timing, self.stuffing = timing, stuffing
        self.faults = faults or FaultConfig()
        self.window_s, self.tx_fifo_len = window_s, tx_fifo_len
        self.rx_buffer_bytes, self.spin_s = rx_buffer_bytes, spin_s
        self.spin = SpinEstimate(spin_s)  # the spin before each end of frame: learnt, at most spin_s
        self._sleep_until = 0.0  # realtime: when the last timed select was to end (0: none)
        self._realtime = timing == "realtime"
        self._inj = FaultInjector(self.faults) if self.faults.active else None
        self._listener: socket.socket | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_fd = self._wake_r.fileno()
        self._listener_fd = -1
        self._wake_w.setblocking(False)
        self._stop = False
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._clients: list[Client] = []  # connected, in connection order
        self._all: list[Client] = []  # every client ever (stats)
        self._by_fd: dict[int, Client] = {}
        self._next_cid = 1
        self._rlist: list[Any] = []
        self._rlist_dirty = True
        self._times = FrameTimes(fd=self.fd, bitrate=bitrate, data_bitrate=data_bitrate,
                                 worst=stuffing == "worst")
        self._kinds: dict[int, FrameInfo | Literal[False]] = {}
        self._out = bytearray(wire.RX_CANFD_SIZE)
        self._out_view = memoryview(self._out)
        self._out_classic = self._out_view[:wire.RX_CAN_SIZE]
        self._out_fd = self._out_view[:wire.RX_CANFD_SIZE]
        # the wire
        self._t0 = 0.0  # bus clock at open()
        self._epoch_ns = 0  # realtime: wall time (ns) at bus time 0
        self._epoch = 0.0  # added to bus time in delivered timestamps
        self._free_at = self._t0  # end of the last bus occupancy (bus clock)
        self._inflight: tuple[Pending, float, float] | None = None
        self._busy_log: deque[tuple[float, float]] = deque()
        self.frames = self.bits = self.error_frames = self.malformed = 0
        self.busy_s = 0.0
        self.drops = {"fault": 0, "busoff": 0, "rx_overflow": 0, "tx_discarded": 0}
        self.retransmissions = 0
        self.bus_off = False
        self._babbler = Client(0, self._wake_r)  # pseudo-client: the babbling node's FIFO
        self._babbler.name, self._babbler.connected = "babbler", False
        # whoever may have frames to send: the babbler, connected clients, and clients that
        # closed their end with frames still queued (sent, as a kernel txqueue would)
        self._senders: list[Client] = [self._babbler]
        self._babble_due = (self._t0 + self.faults.babble_start_s
                            if self._inj and self._inj.babble_raw else math.inf)
        self._busoff_at = (self._t0 + self.faults.bus_off_at_s
                           if self.faults.bus_off_at_s is not None else math.inf)

    # --- the loop ---------------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop:
            self._turn()

    def _turn(self) -> None:
        """One pass: wait (sleep, then spin to the next end of frame), read, advance the wire."""
        timeout = self._wait()  # may deliver a frame, and so drop a client that went away
        if self._rlist_dirty:
            self._rlist = [self._listener_fd, self._wake_fd] + [
                c.fileno for c in self._clients if len(c.fifo) < self.tx_fifo_len]
            self._rlist_dirty = False
        readable = _select(self._rlist, (), (), timeout)[0]
        if self._sleep_until:  # a sleep towards an end of frame: how late did it end?
            if not readable:
                self.spin.observe(self._wall() - self._sleep_until)
            self._sleep_until = 0.0
        if readable:
            by_fd = self._by_fd
            for fd in readable:
                client = by_fd.get(fd)
                if client is not None:
                    self._read(client)
                elif fd == self._listener_fd:
                    self._accept()
                elif fd == self._wake_fd:
                    try:
                        self._wake_r.recv(4096)
                    except BlockingIOError:
                        pass
        self._advance()

    def _now(self) -> float:
        return self._wall() if self._realtime else self._free_at

    def _wall(self) -> float:
        return (time.time_ns() - self._epoch_ns) * 1e-9

    def _wait(self) -> float | None:
        """How long to sleep in select; in realtime the last ``spin_s`` before the next end of
        frame (or fault event) is spun on the clock alone and a frame due then is completed and
        delivered right here, before any socket is looked at: frames that arrived meanwhile wait
        in their sockets with their kernel timestamps and are read before the next arbitration,
        so the order and timestamps are those of a hub that polled all along."""
        if not self._realtime:
            return 0.0 if self._inflight is not None or self._has_pending() else None
        inflight = self._inflight
        if inflight is not None:
            t = inflight[2]
        elif self._has_pending():
            return 0.0
        elif self.bus_off:
            return None
        else:
            t = min(self._babble_due, self._busoff_at)
            if t == math.inf:
                return None
        wall = self._wall
        remaining = t - wall()
        spin = self.spin.spin_s
        if remaining > spin:
            self._sleep_until = t - spin
            return remaining - spin
        while remaining > 0:
            remaining = t - wall()
        if inflight is not None:
            self._inflight = None
            self._complete(*inflight)
        return 0.0

    def _has_pending(self) -> bool:
        for c in self._senders:
            if c.fifo:
                return True
        return False

    # --- the wire model ---------------------------------------------------------------------
    def _queue_frame(self, c: Client, data: bytes, arrival: float, ready: float | None = None) -> None:
        # everything the wire model needs follows from the 8-byte header and the size: decoded
        # (strictly) once per kind of frame, then looked up; `ready`: when the sender had it
        # ready, in delivered-timestamp seconds (wire.TX_TRAILER; realtime only)
        kind = _U64(data)[0] << 1 | (len(data) == wire.CANFD_MTU)
        info = self._kinds.get(kind)
        if info is None:
            info = self._times.classify(data)
            if len(self._kinds) >= _KIND_CACHE_MAX:
                self._kinds.clear()
            self._kinds[kind] = info
        if info is False or (ready is not None and not math.isfinite(ready)):
            c.malformed += 1
            self.malformed += 1
            return
        if self.bus_off:
            self.drops["busoff"] += 1
            return
        key, bits, dur, arb_id, extended = info
        pending = Pending(data, key, arrival, bits, dur, c, arb_id, extended)
        if ready is not None and self._realtime:
            ready -= self._epoch
            pending.arrival, late = ready_arrival(arrival, ready, dur)
            pending.ready = min(ready, pending.arrival)
            c.ready_stamped += 1
            c.ready_late += late
        c.fifo.append(pending)

    def _advance(self) -> None:
        now = self._wall() if self._realtime else math.inf
        for _ in range(_MAX_BATCH):
            if self._inflight is not None:
                pending, start, end = self._inflight
                if end > now:
                    return
                self._inflight = None
                self._complete(pending, start, end)
            horizon = now if self._realtime else self._free_at
            if not self.bus_off and self._busoff_at <= max(horizon, self._free_at):
                self._enter_bus_off()
            if self.bus_off:
                return
            if not self._start_next(horizon):
                return

    def _babble(self) -> None:
        """Queue the babbler's next frame at its due time (its dues march on at its rate)."""
        inj = self._inj
        assert inj is not None and inj.babble_raw is not None
        if inj.babble_end is not None and self._babble_due - self._t0 >= inj.babble_end:
            self._babble_due = math.inf
            return
        babble_id = self.faults.babble_id or 0
        ext = babble_id > wire.CAN_SFF_MASK
        bits, dur = self._times.frame_time(False, ext, 8, False)
        self._babbler.fifo.append(Pending(
            inj.babble_raw, arbitration_key(babble_id, ext, False),
            self._babble_due, bits, dur, None, babble_id, ext))
        inj.counts["babble_frames"] += 1
        self._babble_due += 1.0 / self.faults.babble_rate_hz

    def _start_next(self, horizon: float) -> bool:
        earliest = math.inf
        for c in self._senders:
            if c.fifo and c.fifo[0].arrival < earliest:
                earliest = c.fifo[0].arrival
        babbler_idle = not self._babbler.fifo
        if babbler_idle and self._babble_due < earliest:
            earliest = self._babble_due
        if earliest == math.inf:
            return False
        start = max(self._free_at, earliest)
        if start > horizon:
            return False
        if babbler_idle and self._babble_due <= start:
            self._babble()  # in model time, so a late hub wake-up does not starve it
            if not self._babbler.fifo:
                return True  # its run just ended: look again without it
        winner: Client | None = None
        best = None
        for c in self._senders:
            if c.fifo:
                head = c.fifo[0]
                if head.arrival <= start and (best is None or head.key < best.key):
                    winner, best = c, head
        assert winner is not None and best is not None
        winner.fifo.popleft()
        if start > self._free_at and best.ready < start and winner is not self._babbler:  # late, wire idle
            winner.ready_idle += 1
            winner.ready_idle_s += start - max(self._free_at, best.ready)
        if winner is not self._babbler:
            if not winner.connected and not winner.fifo:
                self._senders.remove(winner)  # a closed client's last queued frame
            elif len(winner.fifo) == self.tx_fifo_len - 1:
                self._rlist_dirty = True
        dur = best.dur
        if self._inj is not None:
            start += self._inj.delay()
            outcome = self._inj.outcome()
            if outcome == Outcome.ERROR:
                best.error = True
                bits = self._inj.error_bit(best.bits) + _timing.ERROR_FRAME_BITS
                dur = bits / self.bitrate
            elif outcome == Outcome.DROP:
                best = Dropped(best)
                self.drops["fault"] += 1
            elif outcome == Outcome.CORRUPT:
                best = Corrupted(best, self._inj.corrupt(best.raw))
        self._inflight = (best, start, start + dur)
        return True

    def _complete(self, p: Pending, start: float, end: float) -> None:
        self._free_at = end
        dur = end - start
        self.busy_s += dur
        self._busy_log.append((start, end))
        while self._busy_log and self._busy_log[0][1] < end - self.window_s:
            self._busy_log.popleft()
        if p.error:  # destroyed: error frame to all, the controller retransmits
            p.error = False
            self.error_frames += 1
            self.bits += round(dur * self.bitrate)
            self.retransmissions += 1
            p.arrival = end
            sender = self._babbler if p.src is None else p.src
            if not (sender is self._babbler or sender.connected or sender.fifo):
                self._senders.append(sender)  # closed since; its controller still retransmits
            sender.fifo.appendleft(p)
            self._deliver(BUS_ERROR_FRAME, end, None, 0, False, error=True)
            return
        self.frames += 1
        self.bits += p.bits
        src = p.src
        if src is not None:
            src.tx += 1
        if isinstance(p, Dropped):
            if src is not None and src.recv_own and src.connected:
                self._send_one(src, p.raw, end, wire.RX_FLAG_ECHO)
            return
        if isinstance(p, Corrupted):
            if src is not None and src.recv_own and src.connected:
                self._send_one(src, p.raw, end, wire.RX_FLAG_ECHO)
            self._deliver(p.corrupted, end, src, p.arb_id, p.extended, echo=False)
        else:
            self._deliver(p.raw, end, src, p.arb_id, p.extended)

    def _enter_bus_off(self) -> None:
        self.bus_off = True
        at = self._busoff_at
        if self._inflight is not None:
            self._inflight = None  # the frame in flight is lost with the controller
        for c in self._senders:
            self.drops["busoff"] += len(c.fifo)
            c.fifo.clear()
        self._senders = [c for c in self._senders if c.connected or c is self._babbler]
        self._babble_due = math.inf
        self._rlist_dirty = True
        self.error_frames += 1
        self._deliver(BUS_OFF_FRAME, max(at, self._free_at), None, 0, False, error=True)


if __name__ == "__main__":
    from virtual_bus.hub_cli import run_hub

    sys.exit(run_hub())
