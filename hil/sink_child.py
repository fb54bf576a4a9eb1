"""The record sink's consumer process (``python -m hil.sink`` runs ``_child_main``): the
pickled setup arrives on stdin, which then stays open as the stop/liveness channel, so a
parent that dies (even by kill -9) still leaves a finished recording behind.
"""
from __future__ import annotations

import os
import pickle
import select
import struct
import sys
import time
from multiprocessing import shared_memory

from hil.errors import RecordingError
from hil.sink_drain import SINK_EVENT_NAME, _Block, _Drainer, _summary
from hil.telemetry import LogLevel


def _read_exact(fd: int, n: int) -> bytes:
    """Unbuffered read of exactly n bytes (a buffered read could swallow the stop byte)."""
    out = b""
    while len(out) < n:
        chunk = os.read(fd, n - len(out))
        if not chunk:
            raise RecordingError("record sink process: setup truncated (parent gone?)")
        out += chunk
    return out


def _child_main() -> int:
    """Consumer process (``python -m hil.sink``): read the pickled setup from stdin, attach to
    the block, build the consumers, say ready on stdout, then drain every period until stdin
    reaches EOF (the parent closed it, or the parent died: either way finish cleanly)."""
    from multiprocessing import resource_tracker

    stdin = sys.stdin.buffer
    fd = stdin.fileno()
    (size,) = struct.unpack("<I", _read_exact(fd, 4))
    shm_name, layout, recorder, telemetry, candump, foxglove, period_s = pickle.loads(_read_exact(fd, size))
    shm = shared_memory.SharedMemory(name=shm_name)
    # the parent owns (and unlinks) the block: keep this process's tracker from unlinking it
    resource_tracker.unregister(shm._name, "shared_memory")  # noqa: SLF001 - no track=False before 3.13
    block = _Block(*layout, buffer=shm.buf, initialize=False)
    drainer = _Drainer(block, None, None)
    data = b""
    try:
        drainer._call("recorder", lambda: setattr(drainer, "recorder", recorder.build() if recorder else None))
        drainer._call("telemetry", lambda: setattr(drainer, "telemetry", telemetry.build() if telemetry else None))
        drainer._call("candump", lambda: setattr(drainer, "candump", candump.build() if candump else None))
        drainer._call("foxglove", lambda: setattr(drainer, "foxglove", foxglove.build() if foxglove else None))
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        while True:
            readable, _, _ = select.select([stdin], [], [], period_s)
            if readable:
                data = os.read(fd, 64)
                if not data or b"S" in data:
                    break
            drainer.drain()
        if not data or b"S" not in data:  # EOF without a stop byte: the parent died
            drainer.drain()
            drainer.event(int(LogLevel.ERROR), SINK_EVENT_NAME,
                          "controller process disappeared; recording finished by the sink process",
                          drainer._last_stamp or time.time_ns())
        while drainer.drain():
            pass
        drainer.close_consumers(_summary(block))
    finally:
        drainer.block = None  # type: ignore[assignment]
        block.release()
        shm.close()
    return 0
