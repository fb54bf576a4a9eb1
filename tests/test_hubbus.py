"""HubBus as a python-can interface: across processes, with Notifier, filters, errors."""
from __future__ import annotations

import asyncio
import json
import os
import select
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Iterator

import can
import pytest

from tests.conftest import REPO
from virtual_bus import timing
from virtual_bus.bus import HubBus
from virtual_bus.errors import HubConnectionLost, HubInitError, HubNotFoundError, HubTimeoutError
from virtual_bus.hub import Hub, read_hub_stats


def std(arb: int, n: int = 8) -> can.Message:
    return can.Message(arbitration_id=arb, is_extended_id=False, data=bytes(range(n)))


def wait_line(proc: subprocess.Popen[str], timeout: float = 20.0) -> str:
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    assert ready, "no line from the subprocess in time"
    return proc.stdout.readline().strip()


@pytest.fixture
def hub_process(tmp_path: Path) -> Iterator[tuple[str, subprocess.Popen[str], Path]]:
    path = str(tmp_path / "p.sock")
    stats_json = tmp_path / "stats.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "virtual_bus.hub", "--socket", path, "--bitrate", "500000",
         "--timing", "realtime", "--stats-json", str(stats_json)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert wait_line(proc) == f"READY {path}"
        yield path, proc, stats_json
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


RESPONDER = textwrap.dedent("""
    import sys, can
    with can.Bus(interface="hilbus", channel=sys.argv[1], name="responder") as bus:
        print("UP", flush=True)
        while True:
            msg = bus.recv(10.0)
            if msg is None or msg.arbitration_id == 0x7FF:
                break
            bus.send(can.Message(arbitration_id=msg.arbitration_id + 1, is_extended_id=False,
                                 data=bytes(reversed(msg.data))))
""")


def test_back_to_back_across_processes_with_hub_process(
        hub_process: tuple[str, subprocess.Popen[str], Path]) -> None:
    path, hub, stats_json = hub_process
    responder = subprocess.Popen([sys.executable, "-c", RESPONDER, path],
                                 stdout=subprocess.PIPE, text=True)
    try:
        assert wait_line(responder) == "UP"
        with can.Bus(interface="hilbus", channel=path, name="host") as bus:
            assert isinstance(bus, HubBus) and "500000" in bus.channel_info
            for i in range(20):
                bus.send(std(0x100 + 2 * i, 1 + i % 8))
                reply = bus.recv(5.0)
                assert reply is not None and reply.arbitration_id == 0x101 + 2 * i
                assert reply.data == bytes(reversed(range(1 + i % 8)))
                assert reply.is_rx and reply.channel == path
            live = read_hub_stats(path)
            assert live["frames"] == 40 and live["timing"] == "realtime"
            bus.send(std(0x7FF))
        assert responder.wait(10) == 0
    finally:
        if responder.poll() is None:
            responder.kill()
    hub.send_signal(signal.SIGTERM)
    assert hub.wait(10) == 0
    stats = json.loads(stats_json.read_text())
    assert stats["frames"] == 41 and stats["bitrate"] == 500_000
    names = {c["name"]: c for c in stats["clients"]}
    assert names["host"]["tx"] == 21 and names["responder"]["tx"] == 20
    assert names["responder"]["rx"] == 21 and not names["host"]["connected"]
    assert stats["bits"] == sum(timing.frame_bits(std(0, 1 + i % 8)) for i in range(20)) * 2 \
        + timing.frame_bits(std(0x7FF))
    assert not os.path.exists(path)


def test_hub_process_sigint_and_virtual_timing(tmp_path: Path) -> None:
    path = str(tmp_path / "v.sock")
    proc = subprocess.Popen([sys.executable, "-m", "virtual_bus.hub", "--socket", path,
                             "--timing", "virtual", "--fault", "drop:0.5", "--fault", "seed:3"],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert wait_line(proc) == f"READY {path}"
        with HubBus(path, receive_own_messages=True) as bus:
            bus.send(std(0x10))
            echo = bus.recv(5.0)
            assert echo is not None and not echo.is_rx and echo.timestamp == pytest.approx(111e-6)
            assert read_hub_stats(path)["fault_config"]["drop_rate"] == 0.5
        proc.send_signal(signal.SIGINT)
        assert proc.wait(10) == 0  # it could hang in select (the next test says why)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_hub_process_serves_with_its_wake_socket_as_the_signal_wakeup_fd(tmp_path: Path) -> None:
    """A SIGINT or SIGTERM that lands after the hub's loop looked at its stop flag and before its
    select() blocks runs its Python handler only once select returns: on an idle bus, never.
    Beside two realtime demos that hung the hub in 2 of 76 stops (none in 300 since), until
    SIGKILL, with its stats lost; the test above failed so in full runs. The C-level handler now writes to the hub's wake socket
    (signal.set_wakeup_fd). The race cannot be placed on purpose, so this checks the mechanism:
    the wakeup fd is the hub's while it serves, and is reset after."""
    script = textwrap.dedent(f"""
        import signal, sys
        from virtual_bus import hub_cli
        from virtual_bus.hub import Hub

        def serve(self):
            fd = signal.set_wakeup_fd(-1)
            signal.set_wakeup_fd(fd)
            print("serving", fd == self.wakeup_fd, fd >= 0, flush=True)

        Hub.serve_forever = serve
        code = hub_cli.run_hub(["--socket", {str(tmp_path / "w.sock")!r}, "--timing", "virtual"])
        print("after", signal.set_wakeup_fd(-1), flush=True)
        sys.exit(code)
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.splitlines()[1:] == ["serving True True", "after -1"], proc.stdout


def test_bad_fault_spec_exits_with_a_named_error(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "virtual_bus.hub", "--socket",
                           str(tmp_path / "x.sock"), "--fault", "drop:2"],
                          capture_output=True, text=True, timeout=20)
    assert proc.returncode == 2 and "drop_rate" in proc.stderr and "READY" not in proc.stdout


@pytest.fixture
def hub(tmp_path: Path) -> Iterator[Hub]:
    with Hub(str(tmp_path / "t.sock"), timing="virtual") as h:
        yield h


def test_notifier_thread_mode(hub: Hub) -> None:
    with HubBus(hub.socket_path) as rx, HubBus(hub.socket_path) as tx:
        reader = can.BufferedReader()
        notifier = can.Notifier(rx, [reader], timeout=0.05)
        try:
            for i in range(10):
                tx.send(std(0x200 + i))
            got = [reader.get_message(5.0) for _ in range(10)]
        finally:
            notifier.stop()
    assert [m.arbitration_id for m in got if m] == [0x200 + i for i in range(10)]


def test_notifier_asyncio_mode_uses_fileno(hub: Hub) -> None:
    async def run() -> list[int]:
        with HubBus(hub.socket_path) as rx, HubBus(hub.socket_path) as tx:
            reader = can.AsyncBufferedReader()
            notifier = can.Notifier(rx, [reader], loop=asyncio.get_running_loop())
            try:
                assert rx.fileno() in notifier._readers  # select-driven, no thread
                for i in range(5):
                    tx.send(std(0x300 + i))
                return [(await asyncio.wait_for(reader.get_message(), 5.0)).arbitration_id
                        for _ in range(5)]
            finally:
                notifier.stop()

    assert asyncio.run(run()) == [0x300 + i for i in range(5)]


def test_receive_own_messages(hub: Hub) -> None:
    with HubBus(hub.socket_path, receive_own_messages=True) as own, \
            HubBus(hub.socket_path) as other:
        own.send(std(0x55))
        echo, seen = own.recv(5.0), other.recv(5.0)
        assert echo is not None and seen is not None
        assert not echo.is_rx and seen.is_rx and echo.timestamp == seen.timestamp
        other.send(std(0x56))
        assert other.recv(0.05) is None  # no echo without receive_own_messages
        got = own.recv(5.0)
        assert got is not None and got.arbitration_id == 0x56 and got.is_rx


def test_filters_at_open_and_at_runtime(hub: Hub) -> None:
    filters = [{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}]
    with HubBus(hub.socket_path, can_filters=filters) as rx, \
            HubBus(hub.socket_path, receive_own_messages=True) as tx:
        for arb in (0x200, 0x105, 0x10F, 0x110):
            tx.send(std(arb))
        tx.send(can.Message(arbitration_id=0x105, is_extended_id=True))
        for _ in range(5):
            tx.recv(5.0)  # all on the wire
        read_hub_stats(hub.socket_path)
        got = []
        while (m := rx.recv(0)) is not None:
            got.append((m.arbitration_id, m.is_extended_id))
        assert got == [(0x105, False), (0x10F, False)]
        rx.set_filters([{"can_id": 0x200, "can_mask": 0x7FF}])
        tx.send(std(0x105))
        tx.send(std(0x200))
        m = rx.recv(5.0)
        assert m is not None and m.arbitration_id == 0x200
        per = {c["id"]: c for c in read_hub_stats(hub.socket_path)["clients"]}
    assert per[rx.client_id]["rx"] == 3  # the hub filtered, not just the client


def test_error_frames_pass_filters_and_set_state(tmp_path: Path) -> None:
    from virtual_bus.faults import FaultConfig

    path = str(tmp_path / "e.sock")
    with Hub(path, faults=FaultConfig(bus_off_at_s=0.02)):
        with HubBus(path, can_filters=[{"can_id": 0x1, "can_mask": 0x7FF}]) as bus:
            assert bus.state == can.BusState.ACTIVE
            msg = bus.recv(5.0)
            assert msg is not None and msg.is_error_frame
            assert bus.state == can.BusState.ERROR


def test_missing_hub_error_message(tmp_path: Path) -> None:
    path = str(tmp_path / "none.sock")
    with pytest.raises(can.CanInitializationError,
                       match=r"no hub listening at .*none\.sock: start one with `hil bus`"):
        can.Bus(interface="hilbus", channel=path)
    # a stale socket file from a dead hub gives the same clear error
    import socket

    stale = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    stale.bind(path)
    stale.close()
    with pytest.raises(HubNotFoundError, match="no hub listening"):
        HubBus(path)


def test_hub_going_away_raises_instead_of_hanging(tmp_path: Path) -> None:
    path = str(tmp_path / "g.sock")
    hub = Hub(path, timing="virtual").start()
    bus = HubBus(path)
    try:
        hub.stop()
        with pytest.raises(can.CanOperationError, match="went away"):
            bus.recv(5.0)
        with pytest.raises(HubConnectionLost):
            bus.send(std(1))
        assert bus.state == can.BusState.ERROR
    finally:
        bus.shutdown()
        bus.shutdown()  # idempotent
    with pytest.raises(can.CanOperationError, match="shut down"):
        bus.send(std(1))


def test_send_times_out_when_the_hub_cannot_keep_up(tmp_path: Path) -> None:
    path = str(tmp_path / "s.sock")
    # 1 kbit/s and a one-frame TX FIFO: the socket buffer fills and send() must give up
    with Hub(path, bitrate=1_000, tx_fifo_len=1), HubBus(path) as bus:
        with pytest.raises(HubTimeoutError, match="transmit buffer full"):
            for _ in range(100_000):
                bus.send(std(0x100), timeout=0.01)


def test_fd_bus_needs_fd_hub_and_classic_bus_refuses_fd(hub: Hub) -> None:
    with pytest.raises(HubInitError, match="fd=True needs a hub"):
        HubBus(hub.socket_path, fd=True)
    with HubBus(hub.socket_path) as bus:
        with pytest.raises(can.CanOperationError, match="CAN FD frame on a classic bus"):
            bus.send(can.Message(arbitration_id=1, is_fd=True, data=bytes(12)))
        assert bus.protocol == can.CanProtocol.CAN_20


def test_handshake_timeout_is_an_init_error(tmp_path: Path) -> None:
    import socket

    path = str(tmp_path / "mute.sock")
    mute = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    mute.bind(path)
    mute.listen()
    try:
        started = time.monotonic()
        with pytest.raises(HubInitError, match="did not answer the handshake"):
            HubBus(path, connect_timeout=0.2)
        assert time.monotonic() - started < 5.0
    finally:
        mute.close()


_SLOTS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
          "channel", "dlc", "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")


def test_received_messages_are_complete_in_every_slot(tmp_path: Path) -> None:
    """HubBus builds received can.Messages slot by slot: each equals the constructor-made one
    (types too), for every kind of frame, on the receiver and on the sender's echo."""
    from virtual_bus.faults import FaultConfig

    sent = [
        can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02\x03"),
        can.Message(arbitration_id=0x80, is_extended_id=False, data=b""),
        can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=bytes(range(8))),
        can.Message(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True, dlc=1),
        can.Message(arbitration_id=0x10, is_extended_id=False, dlc=13, data=bytes(8)),
        can.Message(arbitration_id=0x3, is_extended_id=False, is_fd=True, bitrate_switch=True,
                    data=bytes(range(12))),
        can.Message(arbitration_id=0x1F, is_extended_id=True, is_fd=True,
                    error_state_indicator=True, data=bytes(range(9))),  # padded to 12
    ]
    path = str(tmp_path / "k.sock")
    with Hub(path, timing="virtual", fd=True), \
            HubBus(path, fd=True, receive_own_messages=True) as tx, HubBus(path, fd=True) as rx:
        for msg in sent:
            tx.send(msg)
        for msg in sent:
            got, echo = rx.recv(5.0), tx.recv(5.0)
            assert got is not None and echo is not None
            data = b"" if msg.is_remote_frame else bytes(msg.data).ljust(
                next(n for n in (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
                     if n >= len(msg.data)) if msg.is_fd else len(msg.data), b"\0")
            for m, is_rx in ((got, True), (echo, False)):
                want = can.Message(
                    timestamp=got.timestamp, arbitration_id=msg.arbitration_id,
                    is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                    is_error_frame=False, channel=path, dlc=len(data) if msg.is_fd else msg.dlc,
                    data=data, is_fd=msg.is_fd, is_rx=is_rx, bitrate_switch=msg.bitrate_switch,
                    error_state_indicator=msg.error_state_indicator)
                for slot in _SLOTS:
                    assert getattr(m, slot) == getattr(want, slot), (slot, m, want)
                    assert type(getattr(m, slot)) is type(getattr(want, slot)), (slot, m)
            assert echo.timestamp == got.timestamp
    path = str(tmp_path / "o.sock")
    with Hub(path, faults=FaultConfig(bus_off_at_s=0.02)), HubBus(path) as rx:
        err = rx.recv(5.0)  # the bus-off error frame, as SocketCAN delivers it
        assert err is not None and err.is_error_frame and err.arbitration_id & 0x40
        assert not err.is_extended_id and not err.is_fd and not err.is_remote_frame
        assert type(err.data) is bytearray and len(err.data) == err.dlc == 8
        assert err.channel == path and err.is_rx and rx.state == can.BusState.ERROR


def test_raw_frames_for_compiled_code(hub: Hub) -> None:
    """send_raw puts a SocketCAN frame on the wire as send does; a compiled reader gets the
    socket and buffer only without filters, and hands back what it read as recv would."""
    from virtual_bus import wire

    with HubBus(hub.socket_path, name="raw") as raw, HubBus(hub.socket_path, name="peer") as peer:
        raw.send_raw(wire.pack(std(0x123, 6)))
        got = peer.recv(5.0)
        assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x123, bytes(range(6)))
        with pytest.raises(can.CanOperationError, match="72-byte datagram is not a frame of this bus"):
            raw.send_raw(wire.pack(can.Message(arbitration_id=1, data=bytes(12), is_fd=True)))
        fd, buf = peer.raw_receiver()
        assert fd == peer.fileno() and len(buf) == 256
        peer.send(std(0x124))
        n = 0
        while not n:
            select.select([raw.fileno()], [], [], 5.0)
            fd_raw, raw_buf = raw.raw_receiver()
            n = os.readv(fd_raw, [memoryview(raw_buf)])
        seq = raw.rx_seq
        msg = raw.take_datagram(n)  # what recv would have returned, the seq counted
        assert msg is not None and msg.arbitration_id == 0x124 and raw.rx_seq == seq + 1
        raw.note_received(raw.rx_seq + 3, 2)  # a compiled reader took three, the hub dropped two
        assert raw.rx_seq == seq + 4 and raw.hub_drops == 2
        peer.set_filters([{"can_id": 0x100, "can_mask": 0x7F0}])
        assert peer.raw_receiver() is None  # the filters are applied in Python: no compiled reader
