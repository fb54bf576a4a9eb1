"""`hil monitor` and `hil report`: the watching and studying side of the command line.

Registered by hil.cli (``register(subparsers)``); each command is a thin wrapper over
hil.monitor / hil.report so tests call the same functions.
"""
from __future__ import annotations

import argparse
import json
import sys

from hil.zenoh_config import DEFAULT_ENDPOINT


def cmd_monitor(args: argparse.Namespace) -> int:
    from hil.monitor import MAX_REDRAW_HZ, Monitor, run_live, wait_snapshot

    connect = args.connect or (None if args.zenoh_config else DEFAULT_ENDPOINT)
    with Monitor(robot=args.robot, connect=connect, zenoh_config=args.zenoh_config) as monitor:
        if args.once:
            snap = wait_snapshot(monitor, timeout=args.timeout, min_robots=args.min_robots)
            if args.json:
                sys.stdout.write(json.dumps(snap, separators=(",", ":")) + "\n")
            else:
                from rich.console import Console

                from hil.monitor import render

                Console().print(render(snap, f"hil monitor · {monitor.selector}"))
            sys.stdout.flush()
            return 0
        if args.json:  # a stream of snapshots, one JSON object per line, at the redraw rate
            import threading

            stop = threading.Event()
            hz = min(args.rate, MAX_REDRAW_HZ)
            try:
                while not stop.wait(1.0 / hz):
                    sys.stdout.write(json.dumps(monitor.state.snapshot(), separators=(",", ":")) + "\n")
                    sys.stdout.flush()
            except (KeyboardInterrupt, BrokenPipeError):
                pass
            return 0
        run_live(monitor, redraw_hz=args.rate)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from hil.report import make_report

    result = make_report(args.recording, args.out, bitrate=args.bitrate, steady_after_s=args.steady_after,
                         bin_s=args.bin)
    print(result["summary"])
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("monitor", help="live terminal dashboard of one or many robots over Zenoh (read-only)",
                       description="Subscribes to hil/@v1/<robot>/** (or hil/@v1/*/** for --robot all). "
                                   "Default: peer mode, scouting off, connect to " + DEFAULT_ENDPOINT + ".")
    p.add_argument("--connect", metavar="ENDPOINT",
                   help=f"Zenoh endpoint of the robot (default {DEFAULT_ENDPOINT} unless --zenoh-config is given)")
    p.add_argument("--robot", default="all", metavar="NAME|all", help="robot to watch (default: all)")
    p.add_argument("--once", action="store_true", help="wait for one complete snapshot, print it and exit")
    p.add_argument("--json", action="store_true", help="JSON instead of the dashboard (with --once: one object)")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh JSON5 config (peer or client of a router, credentials, TLS); authoritative")
    p.add_argument("--timeout", type=float, default=5.0, help="--once: seconds to wait (default %(default)s)")
    p.add_argument("--min-robots", type=int, default=1,
                   help="--once with --robot all: wait for this many robots (default %(default)s)")
    p.add_argument("--rate", type=float, default=10.0, help="redraw rate in Hz, at most 10 (default %(default)s)")
    p.set_defaults(func=cmd_monitor)

    p = sub.add_parser("report", help="PNG plots and a markdown summary of a recorded run")
    p.add_argument("recording", metavar="RUN.mcap", help="the recording, or its run directory")
    p.add_argument("--out", required=True, metavar="DIR", help="directory for report.md and the PNGs")
    p.add_argument("--bitrate", type=float, default=None,
                   help="nominal bit rate for bus load [bit/s] (default: from the run's config, else 1e6)")
    p.add_argument("--steady-after", type=float, default=None,
                   help="seconds after which metrics count as steady state (default: scenario's, else 2)")
    p.add_argument("--bin", type=float, default=0.1, help="bus-load bin width in seconds (default %(default)s)")
    p.set_defaults(func=cmd_report)
