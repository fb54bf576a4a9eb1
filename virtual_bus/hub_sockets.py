"""The hub's socket side: its listener and lifecycle, reading clients' frames, handing frames out.

A mixin of virtual_bus.hub.Hub, whose __init__ owns all the state: the wire model there stays
apart from the I/O here, while every per-frame call remains a plain method of one object.
"""
from __future__ import annotations

import ctypes
import os
import socket
import stat
import struct
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any, Self

from virtual_bus import wire
from virtual_bus.errors import HubError

if TYPE_CHECKING:
    from virtual_bus.faults import FaultConfig, FaultInjector
    from virtual_bus.hub_wire import Pending

SO_TIMESTAMPNS = 35
_ANC_SIZE = socket.CMSG_SPACE(16)
_TIMESPEC = struct.Struct("@ll")
SEND_FLAGS = socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL
_TRAILER_INTO = wire.RX_TRAILER.pack_into
_READY = wire.TX_TRAILER.unpack_from
_READY_SIZE = wire.TX_TRAILER.size
_FRAME_SIZES = wire.CLIENT_FRAME_SIZES


class Client:
    """One connection: what its hello asked for, its TX FIFO, and its counters."""

    __slots__ = ("cid", "sock", "fileno", "name", "pid", "role", "ready", "recv_own", "fd",
                 "filters", "fifo", "tx", "rx", "rx_drops", "malformed", "discarded", "seq",
                 "connected", "ready_stamped", "ready_late", "ready_idle", "ready_idle_s")

    def __init__(self, cid: int, sock: socket.socket) -> None:
        self.cid, self.sock, self.fileno = cid, sock, sock.fileno()
        self.name, self.pid, self.role = f"client-{cid}", 0, "bus"
        self.ready = self.recv_own = self.fd = False
        self.filters: list[tuple[int, int, bool | None]] | None = None
        self.fifo: deque[Pending] = deque()
        self.tx = self.rx = self.rx_drops = self.malformed = self.discarded = self.seq = 0
        # frames that came with a ready time (wire.TX_TRAILER); those whose ready time was more
        # than their own frame time before the hub had them (started a frame time before then)
        self.ready_stamped = self.ready_late = 0
        # of the late ones, those that found the wire idle, and how long it idled for them: where
        # the sender's own latency, not the model, set the frame's place on the wire
        self.ready_idle, self.ready_idle_s = 0, 0.0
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
                "tx_queued": len(self.fifo), "ready_stamped": self.ready_stamped,
                "ready_late": self.ready_late, "ready_idle": self.ready_idle, "ready_idle_s": self.ready_idle_s}


def _set_timer_slack_1ns() -> None:
    """Sub-100 µs waits need the thread's timer slack lowered (FIELD_NOTES §8)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):  # pragma: no cover - non-Linux
        pass


class HubSockets:
    """Hub's I/O: bind/serve/stop, accept and forget clients, read their frames, deliver."""

    # the Hub's state (set in Hub.__init__) that this mixin reads and writes
    socket_path: str
    faults: FaultConfig
    tx_fifo_len: int
    rx_buffer_bytes: int | None
    drops: dict[str, int]
    _realtime: bool
    _inj: FaultInjector | None
    _listener: socket.socket | None
    _listener_fd: int
    _wake_r: socket.socket
    _wake_w: socket.socket
    _stop: bool
    _thread: threading.Thread | None
    _error: BaseException | None
    _clients: list[Client]
    _all: list[Client]
    _by_fd: dict[int, Client]
    _senders: list[Client]
    _next_cid: int
    _rlist_dirty: bool
    _out: bytearray
    _out_classic: memoryview
    _out_fd: memoryview
    _t0: float
    _epoch_ns: int
    _epoch: float
    _free_at: float
    _babble_due: float
    _busoff_at: float

    if TYPE_CHECKING:  # the Hub's and HubControl's, which this mixin calls
        def _loop(self) -> None: ...
        def _wall(self) -> float: ...
        def _queue_frame(self, c: Client, data: bytes, arrival: float, ready: float | None = None) -> None: ...
        def _control(self, c: Client, data: bytes) -> None: ...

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

    def start(self) -> Self:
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

    @property
    def wakeup_fd(self) -> int:
        """The fd whose write wakes the loop's select(): for ``signal.set_wakeup_fd`` (hub_cli)."""
        return self._wake_w.fileno()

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

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run_guarded(self) -> None:
        try:
            _set_timer_slack_1ns()
            self._loop()
        except BaseException as err:  # surfaced by stop()/serve_forever(), never swallowed
            self._error = err

    # --- clients ----------------------------------------------------------------------------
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
        client = Client(self._next_cid, sock)
        self._next_cid += 1
        self._clients.append(client)
        self._senders.append(client)
        self._all.append(client)
        self._by_fd[client.fileno] = client
        self._rlist_dirty = True

    def _remove(self, c: Client, *, drain: bool = False) -> None:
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

    def _discard(self, c: Client) -> None:
        c.discarded += len(c.fifo)
        self.drops["tx_discarded"] += len(c.fifo)
        c.fifo.clear()

    def _read(self, c: Client) -> None:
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
            if size in _FRAME_SIZES:
                arrival = self._free_at
                if self._realtime:
                    if anc:
                        sec, nsec = _TIMESPEC.unpack_from(anc[0][2])
                        arrival = (sec * 1_000_000_000 + nsec - self._epoch_ns) * 1e-9
                    else:
                        arrival = self._wall()
                if size == wire.CAN_MTU or size == wire.CANFD_MTU:
                    self._queue_frame(c, data, arrival)
                else:  # the frame, then when its sender had it ready (wire.TX_TRAILER)
                    mtu = size - _READY_SIZE
                    self._queue_frame(c, data[:mtu], arrival, _READY(data, mtu)[0])
            else:
                self._control(c, data)
        if len(c.fifo) >= self.tx_fifo_len:
            self._rlist_dirty = True  # stop reading it until its FIFO drains

    # --- delivery ---------------------------------------------------------------------------
    def _deliver(self, raw: bytes, ts: float, src: Client | None, arb_id: int,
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
                c.sock.send(datagram, SEND_FLAGS)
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

    def _send_one(self, c: Client, raw: bytes, ts: float, flags: int) -> None:
        c.seq = (c.seq + 1) & 0xFFFFFFFF
        try:
            c.sock.send(raw + wire.RX_TRAILER.pack(ts + self._epoch, flags, c.seq), SEND_FLAGS)
            c.rx += 1
        except BlockingIOError:
            c.rx_drops += 1
            self.drops["rx_overflow"] += 1
        except OSError:
            self._remove(c)

