"""The `hil` command line: parses arguments, builds objects, calls into the package.

Thin on purpose: every subcommand is a function of the package that tests call directly.
Errors of the package become one clear line on stderr and a non-zero exit code.
"""
from __future__ import annotations

import argparse
import sys
from typing import Sequence

from hil.config import CLOCKS, HilConfig, load_config
from hil.errors import HilError

DEFAULT_CONFIG = "configs/arm3dof.toml"


def _config(args: argparse.Namespace) -> HilConfig:
    from pathlib import Path

    path = args.config
    if path == DEFAULT_CONFIG and not Path(path).exists():
        path = str(Path(__file__).resolve().parent.parent / DEFAULT_CONFIG)
    cfg = load_config(path)
    if getattr(args, "bus", None):
        from hil.demo import parse_bus_override

        overrides = {}
        for text in args.bus:
            name, interface, channel = parse_bus_override(text)
            overrides[name or cfg.buses[0].name] = (interface, channel)
        unknown = set(overrides) - {b.name for b in cfg.buses}
        if unknown:
            raise HilError(f"--bus: no bus named {sorted(unknown)[0]!r} in {cfg.path} "
                           f"(buses: {', '.join(b.name for b in cfg.buses)})")
        cfg = cfg.with_bus_channels(overrides)
    return cfg


def _add_common(p: argparse.ArgumentParser, *, clock: bool = True) -> None:
    p.add_argument("--config", default=DEFAULT_CONFIG, help="service config TOML (default: %(default)s)")
    p.add_argument("--bus", action="append", default=[], metavar="[NAME=]INTERFACE:CHANNEL",
                   help="re-point a bus, e.g. socketcan:vcan0 or can0=hilbus:/tmp/hub.sock (repeatable)")
    if clock:
        p.add_argument("--clock", choices=CLOCKS, default="realtime",
                       help="realtime: wall-clock HIL; lockstep: plant advances one period per cycle")


def cmd_demo(args: argparse.Namespace) -> int:
    from rich.console import Console

    from hil.demo import DemoOptions, run_demo
    from hil.demo_summary import print_summary

    cfg = _config(args)
    console = Console(stderr=True)
    result = run_demo(cfg, DemoOptions(clock=args.clock, duration_s=args.duration, out_dir=args.out, json_path=args.json,
                                       bus_overrides=tuple(args.bus), faults=tuple(args.fault),
                                       zenoh_listen=args.zenoh_listen, priority=args.priority, cpu=args.cpu,
                                       candump=args.candump),
                      console=console)
    print_summary(result, Console())
    return int(result.get("exit_code", 0))


def cmd_run(args: argparse.Namespace) -> int:
    from hil.service import RunOptions, run_service

    cfg = _config(args)

    def progress(done: int, total: int) -> None:
        sys.stdout.write(f"PROGRESS {done} {total}\n")
        sys.stdout.flush()

    opts = RunOptions(clock=args.clock, duration_s=args.duration, out_dir=args.out, summary_json=args.summary_json,
                      zenoh_listen=(args.zenoh_listen,) if args.zenoh_listen else None,
                      progress=progress if args.progress else None, realtime_priority=args.priority, cpu=args.cpu,
                      lock_memory=args.mlock,
                      faults=tuple(args.fault), candump=args.candump, foxglove=args.foxglove,
                      foxglove_port=args.foxglove_port)
    return run_service(cfg, opts)


def cmd_plant(args: argparse.Namespace) -> int:
    from hil.plant_main import print_ready, run_plant

    return run_plant(_config(args), clock=args.clock, ready=print_ready, stats_json=args.stats_json,
                     faults=tuple(args.fault), priority=args.priority)


def cmd_bus(args: argparse.Namespace) -> int:
    from virtual_bus.hub_cli import run_hub

    return int(run_hub(args.hub_args) or 0)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hil", description="Hardware-in-the-loop CAN drive service for robot arms")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="emulated arm under ISMC: hub, plant and controller as processes")
    _add_common(p)
    p.add_argument("--duration", type=float, default=10.0, help="seconds of control (default %(default)s)")
    p.add_argument("--out", help="run directory (default: runs/<time>-<robot>)")
    p.add_argument("--json", help="write the summary as one JSON object here")
    p.add_argument("--fault", action="append", default=[], metavar="KIND[:ARGS]",
                   help="inject a fault (repeatable): bus drop:P burst:P,N delay:P,S corrupt:P errors:P "
                        "babble:ID,HZ busoff:T; drive drive_fault:JOINT,T[,CODE] heartbeat_loss:JOINT,T; "
                        "controller nan:T joint_limit:JOINT,MAX saturate:JOINT,TAU; processes sigstop:T,S "
                        "stall:T,S[,COUNT[,GAP]] "
                        "kill:T plant_crash:T")
    p.add_argument("--zenoh-listen", help="telemetry endpoint (default: the config's, or a free loopback port if busy)")
    p.add_argument("--candump", metavar="PATH", help="also write the bus traffic as .log (candump -L), .asc or .blf")
    p.add_argument("--priority", type=int, default=None,
                   help="SCHED_FIFO priority of the controller's loop, the hub and the plant get 10 less "
                        "(default in realtime: 80 where permitted, else 0; 0 = off)")
    p.add_argument("--cpu", type=int, default=None,
                   help="pin the controller's loop to this CPU (default in realtime with SCHED_FIFO: the last CPU)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("run", help="the controller alone, against drives on the configured buses")
    _add_common(p)
    p.add_argument("--duration", type=float, default=None, help="seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--out", help="run directory for the recording")
    p.add_argument("--summary-json", help="write loop/bus statistics here at exit")
    p.add_argument("--zenoh-listen", help="telemetry endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--progress", action="store_true", help="print PROGRESS lines (used by hil demo)")
    p.add_argument("--priority", type=int, default=0, help="SCHED_FIFO priority for the loop (0 = off)")
    p.add_argument("--cpu", type=int, default=None, help="pin the loop to this CPU")
    p.add_argument("--mlock", action="store_true", help="lock the process's memory (mlockall) before the loop")
    p.add_argument("--fault", action="append", default=[], metavar="KIND[:ARGS]",
                   help="controller fault: nan:T, joint_limit:JOINT,MAX, saturate:JOINT,TAU (repeatable)")
    p.add_argument("--candump", metavar="PATH", help="also write the bus traffic as .log (candump -L), .asc or .blf")
    p.add_argument("--foxglove", action="store_true", help="live Foxglove WebSocket server on 127.0.0.1 (docs/foxglove.md)")
    p.add_argument("--foxglove-port", type=int, default=8765, metavar="N")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("plant", help="the emulated arm and its drives alone")
    _add_common(p)
    p.add_argument("--stats-json", help="write emulator statistics here at exit")
    p.add_argument("--fault", action="append", default=[], metavar="KIND[:ARGS]",
                   help="drive fault: drive_fault:JOINT,T[,CODE] or heartbeat_loss:JOINT,T (repeatable)")
    p.add_argument("--priority", type=int, default=0, help="SCHED_FIFO priority of the emulator (0 = normal)")
    p.set_defaults(func=cmd_plant)

    p = sub.add_parser("bus", help="the userspace CAN hub alone (arguments as python -m virtual_bus.hub)")
    p.add_argument("hub_args", nargs=argparse.REMAINDER)
    p.set_defaults(func=cmd_bus)
    for register in _extensions():
        try:
            register(sub)
        except ImportError as err:
            print(f"hil: warning: a subcommand is unavailable: {err}", file=sys.stderr)
    return parser


def _extensions() -> list:
    """Subcommands that live in their own modules (sim, compare, bench, replay, ...)."""
    found = []
    import importlib

    for module in ("hil.cli_study", "hil.cli_tools", "hil.cli_bench", "hil.cli_replay"):
        try:
            found.append(importlib.import_module(module).register)
        except ModuleNotFoundError as err:
            if err.name != module:  # a broken subcommand must not take `hil demo` down with it
                print(f"hil: warning: {module} unavailable: {err}", file=sys.stderr)
    return found


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["bus"]:  # the hub has its own argument parser: hand it everything after `bus`
        from virtual_bus.hub_cli import run_hub

        return int(run_hub(argv[1:]) or 0)
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except HilError as err:
        print(f"hil {args.command}: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print(f"hil {args.command}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError) as err:
        print(f"hil {args.command}: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
