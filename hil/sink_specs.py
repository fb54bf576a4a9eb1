"""Picklable consumer specs for RecordSink: the arguments to build the MCAP recorder and the
Zenoh telemetry publisher inside the consumer (a thread, or the ``python -m hil.sink`` child,
which cannot be handed live objects). CandumpSpec and FoxgloveSpec live with their consumers
(hil.candump, hil.foxglove_live).
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from hil.candump import CandumpSpec
from hil.foxglove_live import FoxgloveSpec


@dataclass(frozen=True)
class RecorderSpec:
    """Picklable McapRecorder arguments (built in the consumer, whichever mode)."""

    path: str
    robot: str
    joint_names: tuple[str, ...]
    bus_names: tuple[str, ...] = ()
    metadata: Mapping[str, object] = field(default_factory=dict)
    chunk_size: int | None = None
    max_chunk_ms: float = 100.0
    part_s: float | None = None  # start a new part file after this much log time (hil.recording_parts)
    part_bytes: int | None = None  # ... or once a part has this many bytes on disk

    def build(self):
        from hil.recording import McapRecorder
        from hil.recording_parts import PartedRecorder

        args = dict(robot=self.robot, joint_names=self.joint_names, bus_names=self.bus_names,
                    metadata=dict(self.metadata), chunk_size=self.chunk_size, max_chunk_ms=self.max_chunk_ms)
        if self.part_s or self.part_bytes:
            return PartedRecorder(self.path, part_s=self.part_s, part_bytes=self.part_bytes, **args)
        return McapRecorder(self.path, **args)


@dataclass(frozen=True)
class TelemetrySpec:
    """Picklable TelemetryPublisher + Zenoh session arguments (the consumer opens the session)."""

    robot: str
    joint_names: tuple[str, ...]
    bus_names: tuple[str, ...] = ()
    decimation: int = 10
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    config_file: str | None = None

    def build(self):
        import zenoh

        from hil.telemetry import TelemetryPublisher
        from hil.zenoh_config import make_zenoh_config

        session = zenoh.open(make_zenoh_config(
            listen=None if self.listen is None else list(self.listen),
            connect=None if self.connect is None else list(self.connect), config_file=self.config_file))
        publisher = TelemetryPublisher(session, self.robot, self.joint_names, decimation=self.decimation,
                                       bus_names=self.bus_names)
        publisher.owned_session = session  # closed with the publisher by the consumer
        return publisher


_SPECS = (RecorderSpec, TelemetrySpec, CandumpSpec, FoxgloveSpec)


def _build(consumer):
    """A spec becomes its consumer here (thread mode builds in the loop's process); a live
    object is used as it is."""
    return consumer.build() if isinstance(consumer, _SPECS) else consumer
