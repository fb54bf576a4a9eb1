"""Live Foxglove server (hil.foxglove_live) behind a real RecordSink, checked with a real
WebSocket client: no websocket library is installed, so the client side of the Foxglove
WebSocket protocol is written here with the standard library (RFC 6455 handshake and frames,
then the protocol's serverInfo / advertise / subscribe / binary message data)."""
from __future__ import annotations

import base64
import hashlib
import json
import os
import socket
import struct
import time

import pytest

from hil import mcap_schemas
from hil.errors import RecordingError
from hil.foxglove_live import LIVE_CHANNELS, SUBPROTOCOL, FoxgloveSpec, is_loopback
from hil.sink import RecordSink

from _hil_records import free_port, make_cycles

JOINTS = ("joint1", "joint2", "joint3")
_WS_GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING, OP_PONG = 0x1, 0x2, 0x8, 0x9, 0xA
MESSAGE_DATA = 0x01  # Foxglove binary opcode: u8 op, u32 subscription id, u64 log time ns, payload


class FoxgloveClient:
    """Just enough of a Foxglove WebSocket client to subscribe and read messages."""

    def __init__(self, port: int, protocols: tuple[str, ...] = (SUBPROTOCOL,), timeout: float = 10.0) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                           f"Sec-WebSocket-Protocol: {', '.join(protocols)}\r\n\r\n").encode())
        self._buf = b""
        head = self._read_until(b"\r\n\r\n").decode("latin-1")
        self.status_line = head.split("\r\n", 1)[0]
        self.headers = {k.strip().lower(): v.strip() for k, _, v in
                        (line.partition(":") for line in head.split("\r\n")[1:] if line)}
        if " 101 " in self.status_line + " ":
            expect = base64.b64encode(hashlib.sha1((key + _WS_GUID).encode()).digest()).decode()
            assert self.headers["sec-websocket-accept"] == expect

    def _read_until(self, marker: bytes) -> bytes:
        while marker not in self._buf:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed during handshake")
            self._buf += chunk
        head, _, self._buf = self._buf.partition(marker)
        return head

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("connection closed")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _send_frame(self, opcode: int, payload: bytes) -> None:
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 65536:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(head + mask + masked)

    def send_json(self, obj: dict) -> None:
        self._send_frame(OP_TEXT, json.dumps(obj).encode())

    def recv(self) -> tuple[int, bytes]:
        """The next whole message (text or binary), answering pings; raises on close/timeout."""
        opcode, parts = None, []
        while True:
            b0, b1 = self._read(2)
            op, fin, n = b0 & 0x0F, b0 & 0x80, b1 & 0x7F
            if n == 126:
                (n,) = struct.unpack(">H", self._read(2))
            elif n == 127:
                (n,) = struct.unpack(">Q", self._read(8))
            mask = self._read(4) if b1 & 0x80 else None
            data = self._read(n)
            if mask:
                data = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
            if op == OP_PING:
                self._send_frame(OP_PONG, data)
                continue
            if op == OP_CLOSE:
                raise ConnectionError(f"server closed the connection: {data!r}")
            if op in (OP_TEXT, OP_BINARY):
                opcode = op
            parts.append(data)
            if fin:
                return opcode, b"".join(parts)

    def recv_json(self, op_name: str) -> dict:
        """Skip to the next text message with that ``op``."""
        while True:
            opcode, data = self.recv()
            if opcode == OP_TEXT:
                msg = json.loads(data)
                if msg.get("op") == op_name:
                    return msg

    def channels(self, topics: set[str]) -> dict[str, dict]:
        """Read advertise messages until every topic is known: topic -> channel."""
        out: dict[str, dict] = {}
        while not topics <= set(out):
            for ch in self.recv_json("advertise")["channels"]:
                out[ch["topic"]] = ch
        return out

    def close(self) -> None:
        try:
            self._send_frame(OP_CLOSE, struct.pack(">H", 1000))
        except OSError:
            pass
        self.sock.close()


def decode_message_data(data: bytes) -> tuple[int, int, dict]:
    assert data[0] == MESSAGE_DATA
    sub_id, log_time = struct.unpack_from("<IQ", data, 1)
    return sub_id, log_time, json.loads(data[13:])


def receive_until(client: FoxgloveClient, sink: RecordSink, subs: dict[int, str], want: set[str],
                  batches, timeout: float = 20.0) -> dict[str, list[tuple[int, dict]]]:
    """Submit cycle batches (from ``batches``) while reading until a message arrived on every
    topic of ``want``. The subscribe has no acknowledgement, so the data keeps coming until the
    server routes it: bounded by ``timeout``, no sleeping."""
    got: dict[str, list[tuple[int, dict]]] = {t: [] for t in subs.values()}
    deadline = time.monotonic() + timeout
    client.sock.settimeout(0.05)
    while not all(got[t] for t in want):
        assert time.monotonic() < deadline, f"no message on {sorted(t for t in want if not got[t])} in {timeout} s"
        batch = next(batches, None)
        if batch is not None:
            for row in batch:
                assert sink.submit_cycle(row)
        try:
            while True:
                opcode, data = client.recv()
                if opcode == OP_BINARY and data[0] == MESSAGE_DATA:
                    sub_id, log_time, msg = decode_message_data(data)
                    got[subs[sub_id]].append((log_time, msg))
        except TimeoutError:
            pass
    client.sock.settimeout(10.0)
    return got


def _batches(n_batches: int, per_batch: int = 25):
    for b in range(n_batches):
        yield make_cycles(per_batch, len(JOINTS), start=b * per_batch)


def test_spec_defaults_to_loopback_and_checks_values():
    spec = FoxgloveSpec(robot="arm", joint_names=JOINTS)
    assert (spec.host, spec.port, spec.decimation) == ("127.0.0.1", 8765, 10) and is_loopback(spec.host)
    assert not is_loopback("0.0.0.0") and is_loopback("::1") and is_loopback("localhost")
    with pytest.raises(RecordingError, match="0..65535"):
        FoxgloveSpec(robot="arm", joint_names=JOINTS, port=70000)
    with pytest.raises(RecordingError, match="decimation 0"):
        FoxgloveSpec(robot="arm", joint_names=JOINTS, decimation=0)


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_live_channels_and_messages_match_what_was_submitted(mode):
    port = free_port()
    spec = FoxgloveSpec(robot="arm", joint_names=JOINTS, port=port, decimation=10)
    with RecordSink(len(JOINTS), foxglove=spec, mode=mode) as sink:
        client = FoxgloveClient(port)
        try:
            assert client.status_line.startswith("HTTP/1.1 101")
            assert client.headers["sec-websocket-protocol"] == SUBPROTOCOL
            info = client.recv_json("serverInfo")
            assert info["name"] == "hil arm"
            channels = client.channels(set(LIVE_CHANNELS))
            assert set(channels) == set(LIVE_CHANNELS)  # no /can/frames, no /drives live
            for topic, ch in channels.items():
                schema = LIVE_CHANNELS[topic]
                assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
                assert ch["schemaName"] == schema["title"]
                assert json.loads(ch["schema"]) == schema == mcap_schemas.CHANNELS[topic]  # as in the MCAP
            subs = {1: "/joint_states", 2: "/events", 3: "/timing"}
            client.send_json({"op": "subscribe", "subscriptions": [
                {"id": sid, "channelId": channels[topic]["id"]} for sid, topic in subs.items()]})
            cycles = make_cycles(2000, len(JOINTS))
            by_stamp = {int(r["stamp_ns"]): r for r in cycles}
            batches = (cycles[i:i + 25] for i in range(0, len(cycles), 25))
            got = receive_until(client, sink, subs, {"/joint_states", "/timing"}, batches)
            sink.submit_event("warning", "rpc", "remote gain #1 refused: K0 out of range", 1_700_000_000_123_456_789)
            got_events = receive_until(client, sink, subs, {"/events"}, iter(()))["/events"]
        finally:
            client.close()
    for log_time, msg in got["/joint_states"]:
        assert not mcap_schemas.validate(msg, mcap_schemas.JOINT_STATES)
        row = by_stamp[log_time]  # log time = the cycle's stamp
        assert int(row["seq"]) % 10 == 0  # decimated on the seq grid
        sec, nsec = divmod(log_time, 1_000_000_000)
        assert msg["timestamp"] == {"sec": sec, "nsec": nsec}
        assert [j["name"] for j in msg["joints"]] == list(JOINTS)
        for i, j in enumerate(msg["joints"]):
            assert (j["position"], j["velocity"], j["effort"]) == (row["q"][i], row["dq"][i], row["tau_meas"][i])
    for log_time, msg in got["/timing"]:
        row = by_stamp[log_time]
        assert msg["seq"] == int(row["seq"]) and msg["late_ns"] == int(row["late_ns"])
        assert msg["overrun"] == bool(row["overrun"])
    (log_time, event), = [e for e in got_events if e[1]["name"] == "rpc"]
    assert not mcap_schemas.validate(event, mcap_schemas.LOG)
    assert (event["level"], event["message"], log_time) == (3, "remote gain #1 refused: K0 out of range",
                                                             1_700_000_000_123_456_789)


def test_old_subprotocol_alone_is_refused_and_server_stops_with_the_sink():
    port = free_port()
    with RecordSink(len(JOINTS), foxglove=FoxgloveSpec(robot="arm", joint_names=JOINTS, port=port), mode="thread"):
        old = FoxgloveClient(port, protocols=("foxglove.websocket.v1",))
        assert not old.status_line.startswith("HTTP/1.1 101")
        old.sock.close()
    # the server's own shutdown is asynchronous: wait (bounded) for the port to refuse
    deadline = time.monotonic() + 5.0
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
        except (ConnectionRefusedError, TimeoutError):  # closed, or no longer accepting
            break
        except ConnectionResetError:  # queued on the listener as it closed: try again
            pass
        assert time.monotonic() < deadline, f"port {port} still accepts connections after the sink closed"


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_busy_port_fails_at_start_naming_it(mode):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(RecordingError, match=rf"--foxglove 127.0.0.1:{port}: cannot start"):
            RecordSink(len(JOINTS), foxglove=FoxgloveSpec(robot="arm", joint_names=JOINTS, port=port), mode=mode)


def test_nothing_is_encoded_without_a_subscriber():
    live = FoxgloveSpec(robot="arm", joint_names=JOINTS, port=0).build()
    try:
        live.publish_cycles(make_cycles(100, len(JOINTS)))
        assert live.cycles_published == 0
        client = FoxgloveClient(live.port)
        try:
            channels = client.channels({"/joint_states"})
            client.send_json({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channels["/joint_states"]["id"]}]})
            deadline = time.monotonic() + 20
            start = 0
            while live.cycles_published == 0:  # until the server has routed the subscription
                assert time.monotonic() < deadline
                live.publish_cycles(make_cycles(10, len(JOINTS), start=start))
                start += 10
            assert live.cycles_published == 1  # one row of the batch of 10 on the seq grid
            opcode, data = client.recv()
            while opcode != OP_BINARY:
                opcode, data = client.recv()
            sub_id, _, msg = decode_message_data(data)
            assert sub_id == 7 and [j["name"] for j in msg["joints"]] == list(JOINTS)
        finally:
            client.close()
    finally:
        live.finish()
        live.finish()  # idempotent
