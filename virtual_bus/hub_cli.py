"""`python -m virtual_bus.hub` (and `hil bus`): the hub as a process, with its arguments."""
from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import sys
from typing import Sequence

from virtual_bus import hub as _hub  # its docstring is the --help description
from virtual_bus.hub import DEFAULT_SPIN_S, Hub
from virtual_bus.errors import VirtualBusError
from virtual_bus.faults import FaultConfig


def run_hub(argv: Sequence[str] | None = None) -> int:
    """`python -m virtual_bus.hub`: READY line on stdout, run until SIGINT/SIGTERM, stats JSON."""
    p = argparse.ArgumentParser(prog="python -m virtual_bus.hub", description=_hub.__doc__.split("\n")[0])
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
                   help="realtime: poll instead of sleeping at most this long before each end of frame "
                        "(the spin follows the overshoot of the hub's own sleeps: virtual_bus/spin.py)")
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
    # A signal that lands after the loop's last look at its stop flag and before its select()
    # runs its Python handler only once select returns: on an idle bus, never (the hub hung
    # until SIGKILL, its stats lost). The C-level handler writes to the wake socket instead,
    # so that select returns and the handler runs.
    signal.set_wakeup_fd(hub.wakeup_fd, warn_on_full_buffer=False)
    # the start-up objects go to the permanent generation: a full collection in the middle of
    # a frame would hold the bus for milliseconds
    gc.collect()
    gc.freeze()
    print(f"READY {hub.socket_path}", flush=True)
    try:
        hub.serve_forever()
    finally:
        signal.set_wakeup_fd(-1)  # before close() closes the socket the handler writes to
        stats = hub.stats()
        hub.close()
        if args.stats_json:
            with open(args.stats_json, "w", encoding="utf-8") as fh:
                json.dump(stats, fh, indent=2)
    return 0
