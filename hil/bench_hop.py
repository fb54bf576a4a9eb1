"""`hil bench hop`: what one frame costs between processes on the userspace bus, beyond its wire time.

A frame from this process goes through the hub (a process, bit-timed) to an echo process,
which sends one back the same way: round trip minus twice the frame's wire time is what the
emulation adds per two frames (hub wake-ups, socket hops, Python on both ends). The floor is
measured in the same run: a bare SOCK_SEQPACKET ping-pong between the same two kinds of
processes, one hop each way, no hub. Both are reported as p50/p99 and their ratio; nothing
here asserts a time.
"""
from __future__ import annotations

import argparse
import os
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import can

from hil.bench_common import machine_info, write_json
from hil.procs import Child
from virtual_bus.timing import duration_s

ECHO_TIMEOUT_S = 10.0
PAYLOAD = bytes(range(8))


def _percentiles(values_ns: list[int]) -> dict[str, float]:
    s = sorted(values_ns)
    pick = (lambda q: s[min(len(s) - 1, int(q * len(s)))] / 1e3) if s else (lambda q: 0.0)
    return {"p50": pick(0.5), "p99": pick(0.99), "max": s[-1] / 1e3 if s else 0.0,
            "mean": statistics.fmean(s) / 1e3 if s else 0.0}


def _echo(kind: str, address: str) -> int:
    """The child: answer every frame (hub) or datagram (raw) until EOF or a quiet 10 s."""
    if kind == "raw":
        with socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET) as sock:
            sock.connect(address)
            print("READY", flush=True)
            while data := sock.recv(64):
                sock.send(data)
        return 0
    from virtual_bus.bus import HubBus

    with HubBus(address) as bus:
        print("READY", flush=True)
        while (msg := bus.recv(ECHO_TIMEOUT_S)) is not None:
            bus.send(can.Message(arbitration_id=msg.arbitration_id + 1, data=msg.data, is_extended_id=False))
    return 0


def _raw_round_trips(n: int, work: Path) -> list[int]:
    path = str(work / "raw.sock")
    Path(path).unlink(missing_ok=True)  # the previous half's
    with socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET) as server:
        server.bind(path)
        server.listen(1)
        server.settimeout(ECHO_TIMEOUT_S)  # a child that never connects is an error, not a hang
        child = Child.python("echo raw", "hil.bench_hop", ["--echo", "raw", path], log_path=str(work / "raw.log"))
        try:
            conn, _ = server.accept()
            conn.settimeout(ECHO_TIMEOUT_S)
            child.wait_line("READY", ECHO_TIMEOUT_S)
            with conn:
                out = []
                for _ in range(n):
                    t0 = time.perf_counter_ns()
                    conn.send(PAYLOAD)
                    conn.recv(64)
                    out.append(time.perf_counter_ns() - t0)
                conn.shutdown(socket.SHUT_WR)
            return out
        finally:
            child.stop()
            child.close()


def _hub_round_trips(n: int, work: Path, bitrate: int) -> list[int]:
    from virtual_bus.bus import HubBus

    path = str(work / "hub.sock")
    Path(path).unlink(missing_ok=True)
    hub = Child.python("hub", "virtual_bus.hub", ["--socket", path, "--bitrate", str(bitrate), "--timing", "realtime"],
                       log_path=str(work / "hub.log"))
    echo = None
    try:
        hub.wait_line("READY", ECHO_TIMEOUT_S)
        echo = Child.python("echo hub", "hil.bench_hop", ["--echo", "hub", path], log_path=str(work / "echo.log"))
        echo.wait_line("READY", ECHO_TIMEOUT_S)
        out = []
        with HubBus(path) as bus:
            msg = can.Message(arbitration_id=0x100, data=PAYLOAD, is_extended_id=False)
            for _ in range(n):
                t0 = time.perf_counter_ns()
                bus.send(msg)
                reply = bus.recv(ECHO_TIMEOUT_S)
                if reply is None:
                    raise TimeoutError(f"no echo within {ECHO_TIMEOUT_S} s (logs in {work})")
                out.append(time.perf_counter_ns() - t0)
        return out
    finally:
        for child in (echo, hub):
            if child is not None:
                child.stop()
                child.close()


def bench_hop(*, count: int = 2000, bitrate: int = 1_000_000, work_dir: str | None = None) -> dict[str, Any]:
    """Raw ping-pong (the floor) and hub round trips, alternating halves so drift favours neither."""
    work = Path(work_dir or tempfile.mkdtemp(prefix="hil-bench-hop-"))
    work.mkdir(parents=True, exist_ok=True)
    wire_ns = int(duration_s(False, False, len(PAYLOAD), False, bitrate) * 1e9)
    raw, hub = [], []
    half = max(1, count // 2)
    for _ in range(2):
        raw += _raw_round_trips(half, work)
        hub += _hub_round_trips(half, work, bitrate)
    beyond = [t - 2 * wire_ns for t in hub]
    raw_p, beyond_p = _percentiles(raw), _percentiles(beyond)
    return {
        "bench": "hop", "machine": machine_info(), "count": len(hub), "bitrate": bitrate,
        "wire_us_per_frame": wire_ns / 1e3,
        "raw_round_trip_us": raw_p,  # 2 hops between two processes, no hub
        "hub_round_trip_us": _percentiles(hub),
        "hub_round_trip_beyond_wire_us": beyond_p,  # what the emulation adds for 2 frames
        "per_frame_beyond_wire_us": {k: v / 2 for k, v in beyond_p.items()},
        "ratio_p50_to_raw": beyond_p["p50"] / raw_p["p50"] if raw_p["p50"] else None,
    }


def print_hop_report(rep: dict[str, Any], log=print) -> None:
    r, b, f = rep["raw_round_trip_us"], rep["hub_round_trip_beyond_wire_us"], rep["per_frame_beyond_wire_us"]
    log(f"{rep['count']} round trips, {rep['bitrate'] / 1e6:g} Mbit/s, wire {rep['wire_us_per_frame']:.0f} µs per frame; "
        f"load {rep['machine']['loadavg'][0]:.2f}")
    log(f"raw SOCK_SEQPACKET ping-pong (2 hops): p50 {r['p50']:.1f} µs, p99 {r['p99']:.1f} µs")
    log(f"through the hub, beyond 2 x wire:      p50 {b['p50']:.1f} µs, p99 {b['p99']:.1f} µs "
        f"(per frame p50 {f['p50']:.1f} µs; {rep['ratio_p50_to_raw']:.1f} x the raw round trip)")


def register_bench(bench: argparse._SubParsersAction) -> None:
    p = bench.add_parser("hop", help="one frame between processes through the hub, beyond its wire time, vs a raw socket")
    p.add_argument("--count", type=int, default=2000, help="round trips of each kind (default %(default)s)")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="the hub's bitrate (default %(default)s)")
    p.add_argument("--work-dir", help="sockets and child logs here (default: a temp dir)")
    p.add_argument("--json", help="write the report here")
    p.set_defaults(func=_cmd)


def _cmd(args: argparse.Namespace) -> int:
    rep = bench_hop(count=args.count, bitrate=args.bitrate, work_dir=args.work_dir)
    print_hop_report(rep)
    write_json(args.json, rep)
    return 0


if __name__ == "__main__":  # the echo child: python -m hil.bench_hop --echo raw|hub ADDRESS
    if len(sys.argv) == 4 and sys.argv[1] == "--echo":
        sys.exit(_echo(sys.argv[2], sys.argv[3]))
    sys.exit(f"usage: {os.path.basename(sys.argv[0])} --echo raw|hub ADDRESS (run by `hil bench hop`)")
