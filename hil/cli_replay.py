"""`hil replay RUN.mcap`: does the controller, fed the recorded frames, send the recorded torques?

Exit 0 when every torque is bit-identical, 1 when one is not, 2 with one error line when the
recording cannot be replayed (unreadable file, config gone, parameters the controller refuses).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

EXIT_IDENTICAL, EXIT_DIVERGED, EXIT_ERROR = 0, 1, 2


def cmd_replay(args: argparse.Namespace) -> int:
    from controller.errors import ControllerError
    from drivers.errors import DriveError
    from hil.errors import HilError
    from hil.replay import replay

    try:
        result = replay(args.recording, config=args.config, faults=tuple(args.fault))
    except (HilError, ControllerError, DriveError) as err:
        print(f"hil replay: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    out = result.as_dict()
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    if result.identical:
        print(f"identical: {result.cycles_compared} cycles of {result.controller} replayed bit for bit "
              f"(feedback decoded from the frames, tau_ctrl, tau_cmd, command frames)")
        return EXIT_IDENTICAL
    d = result.first_divergence
    where = "parameters" if d.cycle < 0 else f"cycle {d.cycle}, joint {d.joint}"
    print(f"DIVERGED: {result.divergent_cycles} of {result.cycles_compared} cycles differ; first at {where}, "
          f"{d.field}: recorded {d.recorded}, replayed {d.replayed}")
    return EXIT_DIVERGED


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("replay", help="replay a recording's frames through the controller: bit-identical torques?")
    p.add_argument("recording", help="run.mcap written by hil run / hil demo, or its run directory")
    p.add_argument("--json", help="write {identical, cycles_compared, first_divergence, ...} here")
    p.add_argument("--config", help="service config to rebuild from (default: the one the recording names)")
    p.add_argument("--fault", action="append", default=[], metavar="KIND[:ARGS]",
                   help="a controller-side fault the run had (nan:T, joint_limit:J,MAX, saturate:J,TAU); repeatable")
    p.set_defaults(func=cmd_replay)
