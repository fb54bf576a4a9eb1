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
precisely for each end of frame (select until ``spin_s`` before, then poll). Arrival times
come from the kernel (SO_TIMESTAMPNS), so a late hub wake-up changes when frames are *handed
out*, never their modelled order or timestamps. ``timing="virtual"``: no waiting; the bus clock
starts at 0.0 and advances only by bus occupancy; pending frames go out at once, still in
arbitration order (deterministic lockstep, faster than real time). In virtual timing the whole
run is busy time, so ``load`` is 1.0 and the useful numbers are bits and busy_s per cycle.

Protocol (see virtual_bus.wire): client -> hub datagrams are a bare can_frame (16 B) or
canfd_frame (72 B), or a control message ``b"HILc" + JSON``. Hub -> client datagrams are a frame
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
"""
from __future__ import annotations

import argparse
import ctypes
import gc
import json
import math
import os
import select
import signal
import socket
import stat
import struct
import sys
import threading
import time
from collections import deque
from typing import Any, Sequence

from virtual_bus import timing as _timing
from virtual_bus import wire
from virtual_bus.errors import (HubError, HubNotFoundError, HubTimeoutError, VirtualBusError,
                                WireDecodeError)
from virtual_bus.faults import BUS_ERROR_FRAME, BUS_OFF_FRAME, FaultConfig, FaultInjector, Outcome

SO_TIMESTAMPNS = 35
_ANC_SIZE = socket.CMSG_SPACE(16)
_TIMESPEC = struct.Struct("@ll")
_SEND_FLAGS = socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL
_select = select.select
_TRAILER_INTO = wire.RX_TRAILER.pack_into
_U64 = struct.Struct("<Q").unpack_from
_KIND_CACHE_MAX = 4096  # distinct frame headers remembered (ids x lengths x flags)
_MAX_BATCH = 1024  # frames handled per loop turn before looking at sockets again
DEFAULT_SPIN_S = 50e-6


class _Client:
    __slots__ = ("cid", "sock", "fileno", "name", "pid", "role", "ready", "recv_own", "fd",
                 "filters", "fifo", "tx", "rx", "rx_drops", "malformed", "discarded", "seq",
                 "connected")

    def __init__(self, cid: int, sock: socket.socket) -> None:
        self.cid, self.sock, self.fileno = cid, sock, sock.fileno()
        self.name, self.pid, self.role = f"client-{cid}", 0, "bus"
        self.ready = self.recv_own = self.fd = False
        self.filters: list[tuple[int, int, bool | None]] | None = None
        self.fifo: deque[_Pending] = deque()
        self.tx = self.rx = self.rx_drops = self.malformed = self.discarded = self.seq = 0
        self.connected = True

    def accepts(self, arb_id: int, extended: bool) -> bool:
        """python-can filter semantics (BusABC._matches_filters)."""
        if self.filters is None:
            return True
        for can_id, mask, ext in self.filters:
            if ext is not None and ext != extended:
                continue
            if (can_id ^ arb_id) & mask == 0:
                return True
        return False

    def info(self) -> dict[str, Any]:
        return {"id": self.cid, "name": self.name, "pid": self.pid, "connected": self.connected,
                "tx": self.tx, "rx": self.rx, "rx_drops": self.rx_drops,
                "malformed": self.malformed, "tx_discarded": self.discarded,
                "tx_queued": len(self.fifo)}


class _Pending:
    __slots__ = ("raw", "key", "arrival", "bits", "dur", "src", "arb_id", "extended", "error")

    def __init__(self, raw: bytes, key: int, arrival: float, bits: int, dur: float,
                 src: _Client | None, arb_id: int, extended: bool) -> None:
        self.raw, self.key, self.arrival, self.bits, self.dur = raw, key, arrival, bits, dur
        self.src, self.arb_id, self.extended = src, arb_id, extended
        self.error = False


def arbitration_key(arb_id: int, extended: bool, remote: bool) -> int:
    """Integer whose order is the CAN arbitration order (the bits after SOF, dominant = 0)."""
    if extended:
        return ((arb_id >> 18) << 21) | (3 << 19) | ((arb_id & 0x3FFFF) << 1) | int(remote)
    return (arb_id << 21) | (int(remote) << 20)


def _set_timer_slack_1ns() -> None:
    """Sub-100 µs waits need the thread's timer slack lowered (FIELD_NOTES §8)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):  # pragma: no cover - non-Linux
        pass


class Hub:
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
        self._realtime = timing == "realtime"
        self._worst = stuffing == "worst"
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
        self._clients: list[_Client] = []  # connected, in connection order
        self._all: list[_Client] = []  # every client ever (stats)
        self._by_fd: dict[int, _Client] = {}
        self._next_cid = 1
        self._rlist: list[Any] = []
        self._rlist_dirty = True
        self._dur_cache: dict[tuple[bool, bool, int, bool], tuple[int, float]] = {}
        self._kinds: dict[int, tuple[int, int, float, int, bool] | bool] = {}
        self._out = bytearray(wire.RX_CANFD_SIZE)
        self._out_view = memoryview(self._out)
        self._out_classic = self._out_view[:wire.RX_CAN_SIZE]
        self._out_fd = self._out_view[:wire.RX_CANFD_SIZE]
        # the wire
        self._t0 = 0.0  # bus clock at open()
        self._epoch_ns = 0  # realtime: wall time (ns) at bus time 0
        self._epoch = 0.0  # added to bus time in delivered timestamps
        self._free_at = self._t0  # end of the last bus occupancy (bus clock)
        self._inflight: tuple[_Pending, float, float] | None = None
        self._busy_log: deque[tuple[float, float]] = deque()
        self.frames = self.bits = self.error_frames = self.malformed = 0
        self.busy_s = 0.0
        self.drops = {"fault": 0, "busoff": 0, "rx_overflow": 0, "tx_discarded": 0}
        self.retransmissions = 0
        self.bus_off = False
        self._babbler = _Client(0, self._wake_r)  # pseudo-client: the babbling node's FIFO
        self._babbler.name, self._babbler.connected = "babbler", False
        # whoever may have frames to send: the babbler, connected clients, and clients that
        # closed their end with frames still queued (sent, as a kernel txqueue would)
        self._senders: list[_Client] = [self._babbler]
        self._babble_due = (self._t0 + self.faults.babble_start_s
                            if self._inj and self._inj.babble_raw else math.inf)
        self._busoff_at = (self._t0 + self.faults.bus_off_at_s
                           if self.faults.bus_off_at_s is not None else math.inf)

    # --- lifecycle --------------------------------------------------------------------------
    def open(self) -> None:
        """Bind and listen (idempotent). After this, clients can connect."""
        if self._listener is not None:
            return
        path = self.socket_path
        if os.path.lexists(path):
            if not stat.S_ISSOCK(os.lstat(path).st_mode):
                raise HubError(f"socket_path: {path} exists and is not a socket")
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                probe.connect(path)
            except OSError:
                os.unlink(path)  # stale socket of a dead hub
            else:
                raise HubError(f"socket_path: a hub is already listening at {path}")
            finally:
                probe.close()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            sock.bind(path)
        except OSError as err:
            sock.close()
            raise HubError(f"socket_path: cannot bind {path}: {err.strerror}") from err
        sock.listen(64)
        sock.setblocking(False)
        self._listener = sock
        self._listener_fd = sock.fileno()
        self._rlist_dirty = True
        if self._realtime:
            self._epoch_ns = time.time_ns()
            self._epoch = self._epoch_ns * 1e-9
        self._free_at = self._t0
        if self._inj and self._inj.babble_raw:
            self._babble_due = self._t0 + self.faults.babble_start_s
        if self.faults.bus_off_at_s is not None:
            self._busoff_at = self._t0 + self.faults.bus_off_at_s

    def start(self) -> Hub:
        """Run the hub in a daemon thread (embedded use)."""
        self.open()
        self._thread = threading.Thread(target=self._run_guarded, name="hil-hub", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Run in the calling thread until request_stop() (e.g. from a signal handler)."""
        self.open()
        self._run_guarded()
        if self._error is not None:
            raise HubError(f"hub at {self.socket_path} failed: {self._error!r}") from self._error

    def request_stop(self) -> None:
        """Ask the loop to end (thread- and signal-safe)."""
        self._stop = True
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the thread, close every socket, remove the socket file; re-raise a loop error."""
        self.request_stop()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        self.close()
        if self._error is not None:
            err, self._error = self._error, None
            raise HubError(f"hub at {self.socket_path} failed: {err!r}") from err

    def close(self) -> None:
        """Release sockets and the socket file (idempotent)."""
        for c in list(self._clients):
            self._remove(c)
        if self._listener is not None:
            self._listener.close()
            self._listener = None
            try:
                os.unlink(self.socket_path)
            except FileNotFoundError:
                pass
        for s in (self._wake_r, self._wake_w):
            s.close()

    def __enter__(self) -> Hub:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- the loop ---------------------------------------------------------------------------
    def _run_guarded(self) -> None:
        try:
            _set_timer_slack_1ns()
            self._loop()
        except BaseException as err:  # surfaced by stop()/serve_forever(), never swallowed
            self._error = err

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
        if remaining > self.spin_s:
            return remaining - self.spin_s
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

    def _accept(self) -> None:
        assert self._listener is not None
        try:
            sock, _ = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        sock.setblocking(False)
        if self._realtime:
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        if self.rx_buffer_bytes is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.rx_buffer_bytes)
        client = _Client(self._next_cid, sock)
        self._next_cid += 1
        self._clients.append(client)
        self._senders.append(client)
        self._all.append(client)
        self._by_fd[client.fileno] = client
        self._rlist_dirty = True

    def _remove(self, c: _Client, *, drain: bool = False) -> None:
        """Forget a client; with drain, frames it already queued still go out."""
        if not c.connected:
            return
        c.connected = False
        if not drain:
            self._discard(c)
        self._by_fd.pop(c.fileno, None)
        self._clients.remove(c)
        c.sock.close()
        if not c.fifo:
            self._senders.remove(c)
        self._rlist_dirty = True

    def _discard(self, c: _Client) -> None:
        c.discarded += len(c.fifo)
        self.drops["tx_discarded"] += len(c.fifo)
        c.fifo.clear()

    def _read(self, c: _Client) -> None:
        sock = c.sock
        while c.connected and len(c.fifo) < self.tx_fifo_len:
            try:
                data, anc, _flags, _addr = sock.recvmsg(256, _ANC_SIZE)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._remove(c)
                return
            if not data:
                self._remove(c, drain=True)  # EOF: the client closed its end
                return
            size = len(data)
            if size == wire.CAN_MTU or size == wire.CANFD_MTU:
                arrival = self._free_at
                if self._realtime:
                    if anc:
                        sec, nsec = _TIMESPEC.unpack_from(anc[0][2])
                        arrival = (sec * 1_000_000_000 + nsec - self._epoch_ns) * 1e-9
                    else:
                        arrival = self._wall()
                self._queue_frame(c, data, arrival)
            else:
                self._control(c, data)
        if len(c.fifo) >= self.tx_fifo_len:
            self._rlist_dirty = True  # stop reading it until its FIFO drains

    def _queue_frame(self, c: _Client, data: bytes, arrival: float) -> None:
        # everything the wire model needs follows from the 8-byte header and the size: decoded
        # (strictly) once per kind of frame, then looked up
        kind = _U64(data)[0] << 1 | (len(data) == wire.CANFD_MTU)
        info = self._kinds.get(kind)
        if info is None:
            info = self._classify(data)
            if len(self._kinds) >= _KIND_CACHE_MAX:
                self._kinds.clear()
            self._kinds[kind] = info
        if info is False:
            c.malformed += 1
            self.malformed += 1
            return
        if self.bus_off:
            self.drops["busoff"] += 1
            return
        key, bits, dur, arb_id, extended = info
        c.fifo.append(_Pending(data, key, arrival, bits, dur, c, arb_id, extended))

    def _classify(self, data: bytes) -> tuple[int, int, float, int, bool] | bool:
        """(arbitration key, bits, duration, id, extended) of a client's frame; False if the hub
        refuses it (malformed, an error frame, FD on a classic hub)."""
        try:
            f = wire.decode(data)
            if f.is_error_frame:
                raise WireDecodeError("can_id: CAN_ERR_FLAG set: error frames come from the bus")
            if f.is_fd and not self.fd:
                raise WireDecodeError("size: a canfd_frame on a classic (non-FD) hub")
        except WireDecodeError:
            return False
        length = f.dlc if f.is_fd else (0 if f.is_remote_frame else min(f.dlc, 8))
        bits, dur = self._frame_time(f.is_fd, f.is_extended_id, length, f.bitrate_switch)
        key = arbitration_key(f.arbitration_id, f.is_extended_id, f.is_remote_frame)
        return key, bits, dur, f.arbitration_id, f.is_extended_id

    def _frame_time(self, fd: bool, ext: bool, length: int, brs: bool) -> tuple[int, float]:
        k = (fd, ext, length, brs)
        hit = self._dur_cache.get(k)
        if hit is None:
            arb, data = _timing.phase_bits(fd, ext, length, self._worst)
            dur = _timing.duration_s(fd, ext, length, brs, self.bitrate, self.data_bitrate,
                                     self._worst)
            hit = self._dur_cache[k] = (arb + data, dur)
        return hit

    # --- the wire model ---------------------------------------------------------------------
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
        bits, dur = self._frame_time(False, ext, 8, False)
        self._babbler.fifo.append(_Pending(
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
        winner: _Client | None = None
        best = None
        for c in self._senders:
            if c.fifo:
                head = c.fifo[0]
                if head.arrival <= start and (best is None or head.key < best.key):
                    winner, best = c, head
        assert winner is not None and best is not None
        winner.fifo.popleft()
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
                best = _Dropped(best)
                self.drops["fault"] += 1
            elif outcome == Outcome.CORRUPT:
                best = _Corrupted(best, self._inj.corrupt(best.raw))
        self._inflight = (best, start, start + dur)
        return True

    def _complete(self, p: _Pending, start: float, end: float) -> None:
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
        if isinstance(p, _Dropped):
            if src is not None and src.recv_own and src.connected:
                self._send_one(src, p.raw, end, wire.RX_FLAG_ECHO)
            return
        if isinstance(p, _Corrupted):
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

    def _deliver(self, raw: bytes, ts: float, src: _Client | None, arb_id: int,
                 extended: bool, *, error: bool = False, echo: bool = True) -> None:
        """Hand one frame to every client that takes it (never blocks; a full client drops).

        Error frames pass every filter (as SocketCAN's error mask is separate from its filters).
        One preallocated datagram: the frame is copied in once, each receiver costs a trailer
        pack and one send.
        """
        n = len(raw)
        out = self._out
        out[:n] = raw
        is_fd = n == wire.CANFD_MTU
        datagram = self._out_fd if is_fd else self._out_classic
        pack_trailer = _TRAILER_INTO
        stamp = ts + self._epoch
        dead = None
        for c in self._clients:
            if c is src:
                if not (echo and c.recv_own):
                    continue
                flags = wire.RX_FLAG_ECHO
            else:
                if not c.ready or c.role != "bus" or (is_fd and not c.fd):
                    continue
                if not error and c.filters is not None and not c.accepts(arb_id, extended):
                    continue
                flags = 0
            seq = c.seq = (c.seq + 1) & 0xFFFFFFFF
            pack_trailer(out, n, stamp, flags, seq)
            try:
                c.sock.send(datagram, _SEND_FLAGS)
            except BlockingIOError:
                c.rx_drops += 1
                self.drops["rx_overflow"] += 1
                continue
            except OSError:
                dead = dead or []
                dead.append(c)
                continue
            c.rx += 1
        if dead:
            for c in dead:
                self._remove(c)

    def _send_one(self, c: _Client, raw: bytes, ts: float, flags: int) -> None:
        c.seq = (c.seq + 1) & 0xFFFFFFFF
        try:
            c.sock.send(raw + wire.RX_TRAILER.pack(ts + self._epoch, flags, c.seq), _SEND_FLAGS)
            c.rx += 1
        except BlockingIOError:
            c.rx_drops += 1
            self.drops["rx_overflow"] += 1
        except OSError:
            self._remove(c)

    # --- control ----------------------------------------------------------------------------
    def _control(self, c: _Client, data: bytes) -> None:
        try:
            msg = wire.decode_control(data)
            op = msg["op"]
            if op == "hello":
                c.name = str(msg.get("name") or c.name)
                c.pid = int(msg.get("pid") or 0)
                c.role = "control" if msg.get("role") == "control" else "bus"
                c.recv_own = bool(msg.get("recv_own", False))
                c.fd = bool(msg.get("fd", False))
                c.filters = _parse_filters(msg.get("filters"))
                c.ready = True
                if c.role == "control":
                    self._all.remove(c)  # transient stats readers are not bus nodes
                self._reply(c, {"op": "welcome", "client_id": c.cid, "bitrate": self.bitrate,
                                "data_bitrate": self.data_bitrate, "fd": self.fd,
                                "timing": self.timing, "clock": self._now() + self._epoch})
            elif op == "filters":
                c.filters = _parse_filters(msg.get("filters"))
            elif op == "stats":
                self._reply(c, {"op": "stats", "stats": self.stats()})
            else:
                raise WireDecodeError(f"control: unknown op {op!r}")
        except (WireDecodeError, ValueError, TypeError, KeyError) as err:
            c.malformed += 1
            self.malformed += 1
            self._reply(c, {"op": "error", "error": str(err)})

    def _reply(self, c: _Client, obj: dict) -> None:
        try:
            c.sock.send(wire.encode_control(obj), _SEND_FLAGS)
        except OSError:
            pass  # a reader that cannot take a reply loses it, like a frame

    # --- stats ------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Snapshot of the counters (approximate while running in a thread, exact after stop)."""
        now = self._now() if self._realtime else self._free_at
        elapsed = now - self._t0
        lo = now - self.window_s
        log = tuple(self._busy_log)  # one C-level copy: safe against the hub thread appending
        busy_window = sum(min(e, now) - max(s, lo) for s, e in log if e > lo and s < now)
        faults = dict(self._inj.counts) if self._inj else {}
        return {
            "socket": self.socket_path, "timing": self.timing, "bitrate": self.bitrate,
            "data_bitrate": self.data_bitrate, "fd": self.fd, "stuffing": self.stuffing,
            "epoch": self._epoch, "clock_s": elapsed, "frames": self.frames, "bits": self.bits,
            "error_frames": self.error_frames, "busy_s": self.busy_s,
            "load": self.busy_s / elapsed if elapsed > 0 else 0.0,
            "load_window": max(0.0, busy_window) / self.window_s, "window_s": self.window_s,
            "malformed": self.malformed, "drops": dict(self.drops),
            "retransmissions": self.retransmissions, "bus_off": self.bus_off,
            "fault_config": self.faults.to_dict() if self._inj else None, "faults": faults,
            "clients": [c.info() for c in self._all],
        }


class _Dropped(_Pending):
    """A frame that occupied the wire but reaches no receiver (fault)."""

    __slots__ = ()

    def __init__(self, p: _Pending) -> None:
        super().__init__(p.raw, p.key, p.arrival, p.bits, p.dur, p.src, p.arb_id, p.extended)


class _Corrupted(_Pending):
    """A frame receivers get with a flipped payload bit (fault); the sender's echo is intact."""

    __slots__ = ("corrupted",)

    def __init__(self, p: _Pending, corrupted: bytes) -> None:
        super().__init__(p.raw, p.key, p.arrival, p.bits, p.dur, p.src, p.arb_id, p.extended)
        self.corrupted = corrupted


def _parse_filters(raw: object) -> list[tuple[int, int, bool | None]] | None:
    if not raw:
        return None
    if not isinstance(raw, list):
        raise ValueError("filters: must be a list of {can_id, can_mask, extended?}")
    return [(int(f["can_id"]), int(f["can_mask"]),
             None if f.get("extended") is None else bool(f["extended"])) for f in raw]


def read_hub_stats(socket_path: str | os.PathLike[str], timeout: float = 2.0) -> dict[str, Any]:
    """Ask a running hub for its stats (a short-lived control connection).

    :raises HubNotFoundError: nothing listens at socket_path.
    :raises HubTimeoutError: the hub did not answer within timeout.
    """
    path = os.fspath(socket_path)
    deadline = time.monotonic() + timeout
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        try:
            sock.connect(path)
        except (FileNotFoundError, ConnectionRefusedError) as err:
            raise HubNotFoundError(f"no hub listening at {path}: start one with `hil bus` "
                                   "or use `hil demo`") from err
        sock.send(wire.encode_control({"op": "hello", "role": "control", "name": "stats",
                                       "pid": os.getpid()}))
        sock.send(wire.encode_control({"op": "stats"}))
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise HubTimeoutError(f"hub at {path} did not answer a stats request in {timeout} s")
            sock.settimeout(left)
            try:
                data = sock.recv(1 << 20)
            except socket.timeout:
                continue
            if not data:
                raise HubTimeoutError(f"hub at {path} closed the connection before answering")
            try:
                msg = wire.decode_control(data)
            except WireDecodeError:
                continue
            if msg["op"] == "stats":
                return msg["stats"]
    finally:
        sock.close()


def run_hub(argv: Sequence[str] | None = None) -> int:
    """`python -m virtual_bus.hub`: READY line on stdout, run until SIGINT/SIGTERM, stats JSON."""
    p = argparse.ArgumentParser(prog="python -m virtual_bus.hub", description=__doc__.split("\n")[0])
    p.add_argument("--socket", required=True, help="Unix socket path the clients connect to")
    p.add_argument("--bitrate", type=int, default=1_000_000)
    p.add_argument("--data-bitrate", type=int, default=None, help="CAN FD data phase (implies FD)")
    p.add_argument("--fd", action="store_true", help="accept CAN FD frames")
    p.add_argument("--timing", choices=("realtime", "virtual"), default="realtime")
    p.add_argument("--stuffing", choices=("nominal", "worst"), default="nominal")
    p.add_argument("--fault", action="append", default=[], metavar="KIND[:ARGS]",
                   help="drop:P burst:P,N delay:P,S corrupt:P errors:P babble:ID,HZ[,T0[,DUR]] "
                        "busoff:T seed:N (repeatable)")
    p.add_argument("--stats-json", default=None, help="write the final stats here on exit")
    p.add_argument("--window", type=float, default=1.0, help="bus load window, s")
    p.add_argument("--spin-us", type=float, default=DEFAULT_SPIN_S * 1e6,
                   help="realtime: poll instead of sleeping this long before each end of frame")
    p.add_argument("--priority", type=int, default=0,
                   help="SCHED_FIFO priority of the hub (0 = normal): the wire must not wait for a CPU")
    args = p.parse_args(argv)
    if args.priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.priority))
        except (OSError, AttributeError) as err:
            print(f"hub: warning: SCHED_FIFO {args.priority} not permitted ({err}); running at normal priority",
                  file=sys.stderr)
    try:
        hub = Hub(args.socket, bitrate=args.bitrate, data_bitrate=args.data_bitrate, fd=args.fd,
                  timing=args.timing, faults=FaultConfig.parse(args.fault),
                  stuffing=args.stuffing, window_s=args.window, spin_s=args.spin_us * 1e-6)
        hub.open()
    except VirtualBusError as err:
        print(f"hub: {err}", file=sys.stderr)
        return 2
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: hub.request_stop())
    # the start-up objects go to the permanent generation: a full collection in the middle of
    # a frame would hold the bus for milliseconds
    gc.collect()
    gc.freeze()
    print(f"READY {hub.socket_path}", flush=True)
    try:
        hub.serve_forever()
    finally:
        stats = hub.stats()
        hub.close()
        if args.stats_json:
            with open(args.stats_json, "w", encoding="utf-8") as fh:
                json.dump(stats, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(run_hub())
