"""Live Foxglove (``hil run --foxglove``): a Foxglove WebSocket server fed by RecordSink's consumer.

Same channels, schemas and payloads as the MCAP recording (hil.recording.CycleEncoder,
hil.mcap_schemas), so a Foxglove layout made for a recording works live, and the other way round:

=================  ====================  ==============================================
topic              schema                messages
=================  ====================  ==============================================
/joint_states      foxglove.JointStates  every ``decimation``-th cycle (seq % decimation == 0)
/controller        hil.ControllerState   same cycles
/timing            hil.CycleTiming       same cycles
/events            foxglove.Log          every event (not decimated)
=================  ====================  ==============================================

Raw CAN frames and drive status stay in the recording (and on Zenoh): at 1 kHz they would be
most of the traffic for little live value.

Where it runs: in RecordSink's consumer (the ``python -m hil.sink`` child in process mode), never
in the loop's thread; the sdk serves clients from its own (Rust) threads. A cycle is encoded only
when a client is subscribed to its channel (``Channel.has_sinks``), so an idle server costs one
check per batch. A slow client drops old data-plane messages (the sdk's per-client backlog,
``message_backlog_size``), it never backs up the consumer.

Bound to ``127.0.0.1:8765`` by default: to watch from another machine, forward the port
(``ssh -L 8765:127.0.0.1:8765 robot``) rather than binding a LAN address; the server has no
authentication (the sdk offers TLS only). foxglove-sdk 0.30 speaks the subprotocol
``foxglove.sdk.v1`` (it refuses a client that offers only ``foxglove.websocket.v1``); current
Foxglove apps offer it. Connect with *Open connection → Foxglove WebSocket →
ws://127.0.0.1:8765*.
"""
from __future__ import annotations

import ipaddress
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hil import mcap_schemas
from hil.errors import RecordingError
from hil.telemetry import LogLevel, as_level

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: 1 kHz loop / 10 = 100 Hz, plenty for plots and the 3D panel.
DEFAULT_DECIMATION = 10
#: WebSocket subprotocol of the installed sdk (checked by tests/test_foxglove_live.py).
SUBPROTOCOL = "foxglove.sdk.v1"
#: topic -> schema of what is served live (a subset of the MCAP channels, same schemas).
LIVE_CHANNELS = {topic: mcap_schemas.CHANNELS[topic] for topic in ("/joint_states", "/controller", "/timing", "/events")}


def is_loopback(host: str) -> bool:
    """True for localhost and 127.0.0.0/8 / ::1."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class FoxgloveSpec:
    """Picklable FoxgloveLive arguments (built in RecordSink's consumer, whichever mode).

    ``port`` 0 lets the OS choose (tests; the chosen one is ``FoxgloveLive.port``).
    """

    robot: str
    joint_names: tuple[str, ...]
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    decimation: int = DEFAULT_DECIMATION

    def __post_init__(self) -> None:
        if not self.host:
            raise RecordingError("--foxglove: host must not be empty (default 127.0.0.1)")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise RecordingError(f"--foxglove-port {self.port!r}: must be an integer 0..65535")
        if isinstance(self.decimation, bool) or not isinstance(self.decimation, int) or self.decimation < 1:
            raise RecordingError(f"--foxglove decimation {self.decimation!r}: must be an integer >= 1")
        if not self.joint_names:
            raise RecordingError("--foxglove: no joint names")

    def build(self) -> FoxgloveLive:
        return FoxgloveLive(self.robot, self.joint_names, host=self.host, port=self.port,
                            decimation=self.decimation)


class FoxgloveLive:
    """The WebSocket server and its four channels; the RecordSink consumer calls
    ``publish_cycles`` (cycle batches), ``write_event`` and ``finish``."""

    def __init__(self, robot: str, joint_names: Sequence[str], *, host: str = DEFAULT_HOST,
                 port: int = DEFAULT_PORT, decimation: int = DEFAULT_DECIMATION) -> None:
        import foxglove  # here, not at import: the loop's process never loads the sdk

        from hil.recording import CycleEncoder

        self.robot = robot
        self.decimation = int(decimation)
        self.host = host
        self._encoder = CycleEncoder(joint_names, ())
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=f"hil {robot}", host=host, port=port, context=self._context)
        except (RuntimeError, ValueError, OSError) as err:
            raise RecordingError(f"--foxglove {host}:{port}: cannot start the WebSocket server: {err}") from err
        self.port = self._server.port
        self._channels = {
            topic: foxglove.Channel(topic, message_encoding="json", context=self._context,
                                    schema=foxglove.Schema(name=schema["title"], encoding="jsonschema",
                                                           data=mcap_schemas.schema_bytes(schema)))
            for topic, schema in LIVE_CHANNELS.items()}
        self.cycles_published = 0
        self.events_published = 0
        self.finished = False

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def publish_cycles(self, records: np.ndarray) -> None:
        """Publish the records of a batch whose seq is a multiple of ``decimation`` (a fixed grid,
        as Zenoh telemetry), encoded only for channels someone subscribed to."""
        if self.finished or len(records) == 0:
            return
        rows = records[records["seq"] % self.decimation == 0]
        if len(rows) == 0:
            return
        chans = self._channels
        wanted = [chans[t].has_sinks() for t in ("/joint_states", "/controller", "/timing")]
        if not any(wanted):
            return
        stamps = rows["stamp_ns"].tolist()
        for channel, want, payloads in zip((chans["/joint_states"], chans["/controller"], chans["/timing"]),
                                           wanted, self._encoder.cycle_messages(rows)):
            if want:
                for stamp, payload in zip(stamps, payloads):
                    channel.log(payload, log_time=stamp)
        self.cycles_published += len(rows)

    def write_event(self, level: int | str | LogLevel, name: str, message: str, stamp_ns: int) -> None:
        """One foxglove.Log on /events (every event: faults, remote commands, lost records)."""
        if self.finished:
            return
        self._channels["/events"].log(self._encoder.log_message(as_level(level), name, message, stamp_ns),
                                      log_time=int(stamp_ns))
        self.events_published += 1

    def finish(self, summary: object = None) -> None:
        """Stop the server (idempotent): clients see the connection close."""
        if self.finished:
            return
        self.finished = True
        for channel in self._channels.values():
            channel.close()
        self._server.stop()
