"""HubBus: a python-can Bus on the userspace hub (entry point ``hilbus``, group can.interface).

    bus = can.Bus(interface="hilbus", channel="/tmp/hil/can0.sock", receive_own_messages=False)

Drivers run unchanged on socketcan, virtual and this bus. Frames travel in SocketCAN's binary
layout over a Unix SOCK_SEQPACKET connection to a virtual_bus.hub.Hub (protocol in hub.py).
Timestamps are the hub's end-of-frame times (wall clock in realtime timing, the virtual bus
clock in virtual timing). Filters are applied by the hub (like kernel filters) and checked
again here, so a frame that raced a filter change never leaks; error frames pass every filter,
as on SocketCAN. The per-frame path uses one preallocated TX and RX buffer; the only object
made per received frame is the can.Message (and its data bytearray).
"""
from __future__ import annotations

import logging
import math
import os
import select
import socket
import struct
import time
from typing import Any

import can
from can.bus import BusState, CanProtocol

from virtual_bus import wire
from virtual_bus.errors import (HubConnectionLost, HubInitError, HubNotFoundError,
                                HubTimeoutError, VirtualBusError, WireDecodeError)

log = logging.getLogger(__name__)

_SEND_FLAGS = socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL
_RECV_FLAGS = socket.MSG_DONTWAIT
_HDR = wire.HEADER.unpack_from
_TRL = wire.RX_TRAILER.unpack_from
_TRL_SIZE = wire.RX_TRAILER.size
_READY_INTO, _READY_SIZE = wire.TX_TRAILER.pack_into, wire.TX_TRAILER.size
_EFF, _RTR, _ERR = wire.CAN_EFF_FLAG, wire.CAN_RTR_FLAG, wire.CAN_ERR_FLAG
_EFF_MASK, _SFF_MASK = wire.CAN_EFF_MASK, wire.CAN_SFF_MASK
_CAN_ERR_BUSOFF = 0x40
_RX_CAN_SIZE, _RX_CANFD_SIZE = wire.RX_CAN_SIZE, wire.RX_CANFD_SIZE
_BRS, _ESI, _ECHO = wire.CANFD_BRS, wire.CANFD_ESI, wire.RX_FLAG_ECHO
_Message = can.Message
_new_message = object.__new__
#: A received frame becomes a can.Message without the keyword-argument constructor (~0.4 µs of
#: ~0.7 µs): every slot set directly. Only where can.Message's slots are the ones set below.
_FAST_MESSAGE = set(getattr(can.Message, "__slots__", ())) == {
    "__weakref__", "arbitration_id", "bitrate_switch", "channel", "data", "dlc",
    "error_state_indicator", "is_error_frame", "is_extended_id", "is_fd", "is_remote_frame",
    "is_rx", "timestamp"}
NO_HUB_HINT = "start one with `hil bus` or use `hil demo`"


def answer_delay_on(bus: Any, answer_delay_s: float, owner: str,
                    error: type[Exception] = VirtualBusError) -> float | None:
    """What an emulated drive group adds to a request's timestamp for its answer's ready time
    on `bus` (HubBus.takes_ready_at), or None where the bus takes no ready times.

    :raises error: answer_delay_s not finite or negative, naming `owner`.
    """
    if not (math.isfinite(answer_delay_s) and answer_delay_s >= 0.0):
        raise error(f"{owner}: answer_delay_s must be finite and >= 0, got {answer_delay_s!r}")
    return answer_delay_s if getattr(bus, "takes_ready_at", False) is True else None


class HubBus(can.BusABC):
    """One node on a userspace CAN hub."""

    def __init__(self, channel: str | os.PathLike[str], *, receive_own_messages: bool = False,
                 can_filters: can.typechecking.CanFilters | None = None, fd: bool = False,
                 connect_timeout: float = 5.0, name: str | None = None, **kwargs: Any) -> None:
        """Connect to the hub listening at `channel` (a socket path).

        :raises HubNotFoundError: (a can.CanInitializationError) nothing listens at channel.
        :raises HubInitError: the hub did not answer in connect_timeout, or cannot do CAN FD.
        """
        path = os.fspath(channel)
        self.channel = path
        self.receive_own_messages = receive_own_messages
        self._fd = fd
        self._state = BusState.ACTIVE
        self._closed = False
        self.hub_drops = 0  # frames the hub could not hand us (our socket was full)
        self._seq = 0
        self._rx = bytearray(256)
        self._rx_view = memoryview(self._rx)
        self._tx = bytearray(wire.TX_CANFD_SIZE)
        self._tx_view = memoryview(self._tx)
        # the frame alone, and the frame with its ready time (wire.TX_TRAILER), by frame size
        self._tx_frames = {n: self._tx_view[:n] for n in (wire.CAN_MTU, wire.CANFD_MTU)}
        self._tx_stamped = {n: self._tx_view[:n + _READY_SIZE] for n in (wire.CAN_MTU, wire.CANFD_MTU)}
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            welcome = self._connect(sock, path, connect_timeout, name)
        except BaseException:
            sock.close()
            raise
        self._sock = sock
        self._rlist = [sock.fileno()]  # what recv() waits on (an int: no fileno() per wait)
        self.client_id = int(welcome.get("client_id", 0))
        self.hub_info = welcome
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self.channel_info = (f"hilbus {path} (client {self.client_id}, {welcome.get('bitrate')} "
                             f"bit/s, {welcome.get('timing')} timing)")
        bitrate = kwargs.get("bitrate")
        if bitrate is not None and bitrate != welcome.get("bitrate"):
            log.warning("%s: bitrate=%s requested but the hub runs at %s bit/s", path, bitrate,
                        welcome.get("bitrate"))
        super().__init__(channel=path, can_filters=can_filters, **kwargs)

    def _connect(self, sock: socket.socket, path: str, timeout: float,
                 name: str | None) -> dict[str, Any]:
        try:
            sock.connect(path)
        except (FileNotFoundError, ConnectionRefusedError, NotADirectoryError) as err:
            raise HubNotFoundError(f"no hub listening at {path}: {NO_HUB_HINT}") from err
        except OSError as err:
            raise HubNotFoundError(f"cannot connect to a hub at {path} ({err.strerror}): "
                                   f"{NO_HUB_HINT}") from err
        sock.send(wire.encode_control({
            "op": "hello", "role": "bus", "name": name or f"pid{os.getpid()}",
            "pid": os.getpid(), "recv_own": self.receive_own_messages, "fd": self._fd}))
        sock.setblocking(False)
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([sock], [], [], left)[0]:
                raise HubInitError(f"hub at {path} did not answer the handshake in {timeout} s")
            try:
                data = sock.recv(4096)
            except BlockingIOError:
                continue
            except OSError as err:
                raise HubNotFoundError(f"hub at {path} dropped the connection: {err}") from err
            if not data:
                raise HubNotFoundError(f"hub at {path} closed the connection during the handshake")
            try:
                msg = wire.decode_control(data)
            except WireDecodeError:
                continue  # not ours yet (cannot happen: no frames before the welcome)
            if msg["op"] == "welcome":
                if self._fd and not msg.get("fd"):
                    raise HubInitError(f"hub at {path} is classic CAN; fd=True needs a hub "
                                       "started with --fd or --data-bitrate")
                return msg
            if msg["op"] == "error":
                raise HubInitError(f"hub at {path} refused the handshake: {msg.get('error')}")

    # --- python-can API ---------------------------------------------------------------------
    #: send and send_raw take ``ready_at``: the emulated drives' answers tell the hub when the
    #: drive they model had them ready (wire.TX_TRAILER), so their process's wake-up is not the
    #: answer's turnaround. Other buses have no such thing: the drives look for this attribute.
    takes_ready_at = True

    def send(self, msg: can.Message, timeout: float | None = None, *, ready_at: float | None = None) -> None:
        """Queue msg on this node's TX FIFO at the hub; `ready_at`: when it was ready, in the
        clock of received timestamps (e.g. a request's timestamp plus a drive's turnaround).

        :raises can.CanOperationError: bus shut down, FD frame on a classic bus, error frame.
        :raises HubTimeoutError: the transmit buffer stayed full for `timeout` seconds.
        :raises HubConnectionLost: the hub went away.
        :raises WireEncodeError: (a ValueError) the message does not fit its frame format.
        """
        if self._closed:
            raise can.CanOperationError(f"{self.channel}: send on a bus that is shut down")
        if msg.is_fd and not self._fd:
            raise can.CanOperationError(f"{self.channel}: CAN FD frame on a classic bus "
                                        "(open HubBus with fd=True)")
        if msg.is_error_frame:
            raise can.CanOperationError(f"{self.channel}: error frames are made by the bus, "
                                        "not sent (use the hub's fault injection)")
        size = wire.pack_into(self._tx, msg)
        if ready_at is None:
            self._send_datagram(self._tx_frames[size], timeout)
        else:
            _READY_INTO(self._tx, size, ready_at)
            self._send_datagram(self._tx_stamped[size], timeout)

    def send_raw(self, frame: bytes | bytearray | memoryview, timeout: float | None = None, *,
                 ready_at: float | None = None) -> None:
        """Queue one frame already in SocketCAN layout (a 16-byte can_frame or a 72-byte
        canfd_frame): the emulated motors' compiled replies (virtual_bus/_mit_native.cpp) skip
        building a can.Message. The hub checks the frame as it checks every frame. `ready_at`:
        as in :meth:`send`.

        :raises can.CanOperationError: bus shut down, a size that is neither, FD on a classic bus.
        :raises HubTimeoutError, HubConnectionLost: as :meth:`send`.
        """
        if self._closed:
            raise can.CanOperationError(f"{self.channel}: send on a bus that is shut down")
        size = len(frame)
        if size != wire.CAN_MTU and not (size == wire.CANFD_MTU and self._fd):
            raise can.CanOperationError(f"{self.channel}: a {size}-byte datagram is not a frame of this bus "
                                        f"({wire.CAN_MTU}{f' or {wire.CANFD_MTU}' if self._fd else ''} bytes)")
        if ready_at is None:
            self._send_datagram(frame, timeout)
        else:
            self._tx[:size] = frame
            _READY_INTO(self._tx, size, ready_at)
            self._send_datagram(self._tx_stamped[size], timeout)

    def _send_datagram(self, frame: bytes | bytearray | memoryview, timeout: float | None) -> None:
        """One datagram to the hub, waiting up to `timeout` while its socket buffer is full."""
        deadline = None  # computed only if the first try finds the socket full
        while True:
            try:
                self._sock.send(frame, _SEND_FLAGS)
                return
            except BlockingIOError:
                pass
            except OSError as err:
                raise self._lost(err) from err
            if deadline is None:
                deadline = time.monotonic() + timeout if timeout is not None else None
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise HubTimeoutError(f"{self.channel}: transmit buffer full for {timeout} s")
            try:
                select.select([], [self._sock], [], left)
            except (OSError, ValueError) as err:
                raise self._lost(err) from err

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._closed:
            raise can.CanOperationError(f"{self.channel}: recv on a bus that is shut down")
        sock, buf = self._sock, self._rx
        deadline = None
        while True:
            try:
                n = sock.recv_into(buf, 256, _RECV_FLAGS)
            except BlockingIOError:
                if timeout is not None:
                    if deadline is None:
                        deadline = time.monotonic() + timeout
                    left = deadline - time.monotonic()
                    if left <= 0:
                        return None, True
                else:
                    left = None
                try:
                    select.select(self._rlist, (), (), left)
                except (OSError, ValueError) as err:
                    raise self._lost(err) from err
                continue
            except OSError as err:
                raise self._lost(err) from err
            if n == 0:
                raise self._lost(None)
            msg = self.take_datagram(n)
            if msg is not None:
                return msg, True
            if timeout is not None and deadline is not None and time.monotonic() >= deadline:
                return None, True

    def take_datagram(self, n: int) -> can.Message | None:
        """The datagram of `n` bytes in the receive buffer, as recv returns it: a frame (seq and
        drops counted), or None for a control message (handled) or a frame the filters drop."""
        if n == _RX_CAN_SIZE or n == _RX_CANFD_SIZE:
            msg = self._message(self._rx, n)
            if msg.is_error_frame or self._filters is None or self._matches_filters(msg):
                return msg
            return None
        self._control(self._rx_view[:n])
        return None

    def raw_receiver(self) -> tuple[int, bytearray] | None:
        """(socket, receive buffer) for a compiled server that reads this bus's datagrams itself
        (virtual_bus/_mit_server.hpp) and hands the ones it does not take to take_datagram; None
        while filters are set (they are applied here) or when shut down."""
        if self._closed or self._filters is not None:
            return None
        return self._sock.fileno(), self._rx

    @property
    def rx_seq(self) -> int:
        """The hub's sequence number of the last datagram received (gaps count as hub_drops)."""
        return self._seq

    def note_received(self, seq: int, drops: int) -> None:
        """What a compiled server (raw_receiver) received: the last sequence number and the gaps."""
        self._seq = seq & 0xFFFFFFFF
        self.hub_drops += drops

    def _message(self, buf: bytearray, n: int) -> can.Message:
        can_id, length, flags, _res, last = _HDR(buf, 0)
        ts, rx_flags, seq = _TRL(buf, n - _TRL_SIZE)
        gap = (seq - self._seq - 1) & 0xFFFFFFFF
        if gap:
            self.hub_drops += gap
        self._seq = seq
        ext = can_id & _EFF != 0
        err = can_id & _ERR != 0
        if n == _RX_CANFD_SIZE:
            fd, remote, dlc = True, False, length
            brs, esi = flags & _BRS != 0, flags & _ESI != 0
            arb = can_id & _EFF_MASK if ext else can_id & _SFF_MASK
            data = buf[8:8 + length]
        else:
            fd = brs = esi = False
            remote = can_id & _RTR != 0
            dlc = last if length == 8 and 8 < last <= 15 else length
            if err:
                if can_id & _CAN_ERR_BUSOFF:
                    self._state = BusState.ERROR
                arb = can_id & _EFF_MASK
            else:
                arb = can_id & (_EFF_MASK if ext else _SFF_MASK)
            data = bytearray() if remote else buf[8:8 + length]
        if not _FAST_MESSAGE:  # pragma: no cover - another python-can's Message
            return _Message(timestamp=ts, arbitration_id=arb, is_extended_id=ext,
                            is_remote_frame=remote, is_error_frame=err, channel=self.channel,
                            dlc=dlc, data=data, is_fd=fd, is_rx=not rx_flags & _ECHO,
                            bitrate_switch=brs, error_state_indicator=esi)
        msg = _new_message(_Message)
        msg.timestamp = ts
        msg.arbitration_id = arb
        msg.is_extended_id = ext
        msg.is_remote_frame = remote
        msg.is_error_frame = err
        msg.channel = self.channel
        msg.dlc = dlc
        msg.data = data
        msg.is_fd = fd
        msg.is_rx = not rx_flags & _ECHO
        msg.bitrate_switch = brs
        msg.error_state_indicator = esi
        return msg

    def _control(self, data: memoryview) -> None:
        try:
            msg = wire.decode_control(data)
        except WireDecodeError as err:
            log.warning("%s: ignoring a datagram from the hub: %s", self.channel, err)
            return
        if msg["op"] == "error":
            log.warning("%s: hub reports: %s", self.channel, msg.get("error"))

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """Let the hub drop what we would discard anyway (saves a wake-up per foreign frame)."""
        if getattr(self, "_sock", None) is None or self._closed:
            return
        payload = None if not filters else [
            {"can_id": int(f["can_id"]), "can_mask": int(f["can_mask"]),
             **({"extended": bool(f["extended"])} if "extended" in f else {})} for f in filters]
        try:
            self._sock.send(wire.encode_control({"op": "filters", "filters": payload}), _SEND_FLAGS)
        except OSError as err:
            raise self._lost(err) from err

    def _lost(self, err: BaseException | None) -> HubConnectionLost:
        self._state = BusState.ERROR
        why = f" ({err})" if err else ""
        return HubConnectionLost(f"hub at {self.channel} went away{why}")

    def fileno(self) -> int:
        """The socket's fd, so select()/Notifier can wait on the bus."""
        return self._sock.fileno()

    @property
    def state(self) -> BusState:
        """ACTIVE; ERROR after a bus-off error frame or when the hub went away."""
        return self._state

    def hub_stats(self, timeout: float = 2.0) -> dict[str, Any]:
        """The hub's stats (over a separate control connection, so recv() is not disturbed)."""
        from virtual_bus.hub import read_hub_stats

        return read_hub_stats(self.channel, timeout)

    def shutdown(self) -> None:
        """Leave the hub (idempotent)."""
        if self._closed:
            return
        self._closed = True
        super().shutdown()
        self._sock.close()


# struct size sanity (the protocol depends on these exact sizes)
assert struct.calcsize("=IBBBB") == 8 and wire.RX_CAN_SIZE == 32 and wire.RX_CANFD_SIZE == 88
