"""`hil sim` and `hil compare`: the controller study from the command line (registered by hil/cli.py)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _add_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=None, help="seconds to simulate (default: the scenario's)")
    p.add_argument("--delay", type=int, default=0, metavar="PERIODS",
                   help="apply each torque this many control periods late, as the wire does (default 0)")
    p.add_argument("--quantize", default=None, metavar="Q,DQ,TAU",
                   help="measurement/command resolution: rad, rad/s, N·m (e.g. 3.8e-5,1e-3,1e-2; 0 = none)")
    p.add_argument("--integrator", choices=("rk4", "ab4"), default="rk4",
                   help="plant integrator at the 0.1 ms step: rk4 (ISMC.md's reference) or ab4 (RK4-started "
                        "Adams-Bashforth 4, ~1.4x faster, agrees to ~1e-12 rad per tick; default %(default)s)")


def _options(args: argparse.Namespace):
    from hil.sim import SimError, SimOptions

    quanta = (0.0, 0.0, 0.0)
    if args.quantize:
        try:
            quanta = tuple(float(x) for x in args.quantize.split(","))
        except ValueError:
            raise SimError(f"--quantize {args.quantize!r}: expected three numbers Q,DQ,TAU") from None
        if len(quanta) != 3:
            raise SimError(f"--quantize {args.quantize!r}: expected three numbers Q,DQ,TAU, got {len(quanta)}")
    return SimOptions(duration_s=args.duration, delay_periods=args.delay, q_quantum=quanta[0], dq_quantum=quanta[1],
                      tau_quantum=quanta[2], integrator=args.integrator)


def cmd_sim(args: argparse.Namespace) -> int:
    from hil.sim import json_safe, parse_sets, run_sim

    result = run_sim(args.scenario, args.controller, parse_sets(args.set), _options(args))
    doc = json_safe(result.to_json())
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=1))
    if args.plots:
        from hil.plots import plot_all

        plot_all([result], args.plots)
    m = result.metrics
    fmt = lambda xs: " ".join(f"{x:.4g}" for x in xs) if xs else "-"  # noqa: E731
    o = result.options
    print(f"{result.scenario} · {result.label} · {result.t.size} ticks in {result.wall_s:.2f} s · "
          f"plant {o['integrator'].upper()} at {1e3 * o['substep_s']:g} ms, {o['plant_backend']} loops")
    if m:
        print(f"  rms_err_ss [rad] {fmt(m['rms_err_ss'])}   settle_time {m['settle_time']:.3g} s")
        print(f"  tv_per_s [N·m/s] {fmt(m['tv_per_s'])}   u_max [N·m] {fmt(m['u_max'])}")
        print(f"  K start {fmt(m['K_start'])}   K last 0.5 s {fmt(m['K_mean_last'])}")
    if result.failure:
        print(f"hil sim: run stopped early: {result.failure}", file=sys.stderr)
        return 4
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from hil.compare import markdown_table, parse_entries, run_compare

    entries = parse_entries(args.controllers)
    out = args.out or f"compare-{Path(args.scenario).stem}"
    results, paths = run_compare(args.scenario, entries, _options(args), out, workers=args.workers)
    sys.stdout.write(markdown_table(results))
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `sim` and `compare` to the `hil` command line."""
    p = subparsers.add_parser("sim", help="offline simulation of a scenario under one controller (no CAN)")
    p.add_argument("scenario", help="shipped scenario name (paper2dof, arm3dof, arm3dof_load) or a TOML path")
    p.add_argument("--controller", default=None, help="registry name (default: the scenario's [controller])")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="controller parameter, scalar or comma-separated per joint, e.g. K0=5 or lambda=5,5,8 (repeatable)")
    p.add_argument("--json", default=None, metavar="PATH", help='write {"metrics": ..., "params": ...} here')
    p.add_argument("--plots", default=None, metavar="DIR", help="write errors.png, torque_zoom.png, gain.png here")
    _add_options(p)
    p.set_defaults(func=cmd_sim)

    p = subparsers.add_parser("compare", help="several controllers on one scenario, in parallel: table, JSON, plots")
    p.add_argument("scenario", help="shipped scenario name or a TOML path")
    p.add_argument("--controllers", default=None, metavar="A,B(k=v;k=v),...",
                   help="registry names, optionally with settings in parentheses (default: all)")
    p.add_argument("--out", default=None, metavar="DIR", help="output directory (default: compare-SCENARIO)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    _add_options(p)
    p.set_defaults(func=cmd_compare)

