"""`hil bench bus`: the highest rate the loop sustains on the bit-timed hub, next to the wire's limit.

The limit is physics: the sum of one cycle's frame times at the bitrate(s) (virtual_bus.timing,
nominal stuffing as the hub models it) -- at 100 % load, no host latency. The achieved rate is
found by bisection with short realtime runs; "sustains" = misses and missing frames <= 0.1 %
of the cycles beyond what the machine took away in the same run (cyclictest beside the loop),
and the run ended normally. Both are reported as achieved / limit, for each I/O schedule
(hil.config [controller] io_schedule): "sequential" has the host's compute inside the chain
of frames every cycle, "overlapped" computes while the bus carries the frames (one period
more of delay) -- only the latter can approach the wire's limit.
"""
from __future__ import annotations

import argparse
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

from hil.bench_common import CYCLICTEST_INSTALL_HINT, Cyclictest, config_variant, machine_info, write_json
from hil.bench_loop import DEFAULT_PRIORITY, default_cpu, one_run
from hil.cpu_waits import waits_note
from hil.config import HilConfig, load_config
from virtual_bus.timing import duration_s, phase_bits

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
CASES = {"cia402": "arm3dof.toml", "mit": "arm3dof_mit.toml", "mit_fd": "arm3dof_mit_fd.toml"}
TWO_BUS_CONFIG = "arm6dof_2bus.toml"
MAX_MISS_RATE = 0.001
#: issue 5's target: >= 95 % of the bus-limited rate (probed first by the rate search)
TARGET_OVER_LIMIT = 0.95
#: CiA 402 TPDO2 (statusword + torque) goes out every 10th SYNC (drivers.cia402.codec)
TPDO2_EVERY = 10


class FrameKind(NamedTuple):
    """One kind of frame in a cycle: wire format, payload bytes, and how many per cycle."""

    label: str
    fd: bool
    length: int
    per_cycle: float


def cycle_frames(cfg: HilConfig, bus_name: str) -> list[FrameKind]:
    """The frames one control cycle puts on a bus (the drivers' cyclic traffic, nothing else)."""
    joints = [j for j in cfg.joints if j.bus == bus_name]
    if not joints:
        return []
    n = len(joints)
    bus = cfg.bus(bus_name)
    if joints[0].protocol == "cia402":
        sync = FrameKind("SYNC + counter", False, 1, 1) if bus.sync_counter else FrameKind("SYNC", False, 0, 1)
        return [sync, FrameKind("RPDO1 cw+torque", False, 4, n),
                FrameKind("TPDO1 pos+vel", False, 8, n), FrameKind("TPDO2 sw+torque", False, 4, n / TPDO2_EVERY)]
    from drivers.mit.codec import ReplyFlavour
    from drivers.mit.models import reply_flavour_for_model

    reply = 8 if reply_flavour_for_model(joints[0].motor_model) is ReplyFlavour.DAMIAO else 6
    return [FrameKind("MIT command", bus.fd, 8, n), FrameKind("MIT reply", bus.fd, reply, n)]


def bus_limit(cfg: HilConfig) -> dict[str, Any]:
    """Per bus: bits and µs of one cycle, and the highest rate the wire carries (100 % load)."""
    out: dict[str, Any] = {}
    for b in cfg.buses:
        frames = cycle_frames(cfg, b.name)
        if not frames:
            continue
        data_rate = b.data_bitrate if b.fd else None
        t = sum(f.per_cycle * duration_s(f.fd, False, f.length, f.fd, b.bitrate, data_rate) for f in frames)
        t_worst = sum(f.per_cycle * duration_s(f.fd, False, f.length, f.fd, b.bitrate, data_rate, True) for f in frames)
        bits = sum(f.per_cycle * sum(phase_bits(f.fd, False, f.length)) for f in frames)
        out[b.name] = {"frames": [f._asdict() for f in frames], "bits_per_cycle": bits,
                       "us_per_cycle": t * 1e6, "us_per_cycle_worst": t_worst * 1e6,
                       "limit_hz": 1.0 / t, "limit_hz_worst_stuffing": 1.0 / t_worst,
                       "bitrate": b.bitrate, "data_bitrate": data_rate}
    return out


BENCH_CONTROLLER = "ismc"


def sustains(loop: dict[str, Any], n_joints: int = 3) -> bool:
    """Misses and missing feedback frames both at most MAX_MISS_RATE of the cycles, normal end.

    What the machine itself took away in the same run is not charged to the bus: the slots
    cyclictest (beside the loop at its period, one priority above) lost on the loop's CPU are
    subtracted from the misses, and one missing frame per joint for each slot lost on any CPU
    (a stalled hub or plant answers late).
    """
    if loop["exit_code"] != 0 or loop["cycles"] <= 0:
        return False
    allowed = MAX_MISS_RATE * loop["cycles"]
    missed = loop.get("missed", loop["miss_rate"] * loop["cycles"])
    return (missed - machine_lost_slots(loop) <= allowed
            and loop["missing_frames"] - n_joints * machine_lost_slots(loop, any_cpu=True) <= allowed)


def machine_lost_slots(loop: dict[str, Any], *, any_cpu: bool = False) -> int:
    """Slots the floor (cyclictest in the same run) lost on the loop's CPU (or on any); 0 without it."""
    floor = loop.get("cyclictest") or {}
    if "error" in floor:
        return 0
    return int(floor.get("lost_slots_any_cpu", floor.get("lost_slots", 0)) if any_cpu else floor.get("lost_slots", 0))


def _machine_note(loop: dict[str, Any]) -> str:
    """The floor's own wake lateness beside the loop's, and the CPU time the hypervisor took (a
    machine whose idle CPUs wake late fails every rate, and the log should say so)."""
    floor = loop.get("cyclictest") or {}
    parts = [f"cyclictest {floor['p99']:g} µs"] if isinstance(floor.get("p99"), (int, float)) else []
    if loop.get("steal_share"):
        parts.append(f"{loop['steal_share']:.1%} stolen")
    return f" ({', '.join(parts)})" if parts else ""


SCHEDULES = ("sequential", "overlapped")


def trial(config: str, root: Path, rate: float, *, duration_s: float, priority: int, cpu: int | None,
          tag: str, schedule: str = "sequential", controller: str | None = BENCH_CONTROLLER) -> dict[str, Any]:
    """One run at ``rate``; ``controller`` None keeps the config's (the rate search uses the
    paper's ismc: at low rates ismc_plus's softer layer lets the scenario's initial-error
    transient exceed the 10 rad/s velocity limit, and VELOCITY_LIMIT would end the trial, not
    the bus; the 6-DOF run at 1 kHz uses its config's ismc_plus, since ismc's light wrist
    chatters with the overlapped schedule's two periods of delay)."""
    variant = config_variant(config, root, name=f"{tag}_{rate:.0f}", rate_hz=rate, controller=controller,
                             io_schedule=schedule)
    loop = one_run(variant, root / f"{tag}-{rate:.0f}", duration_s=duration_s, rate_hz=rate, priority=priority,
                   cpu=cpu, with_cyclictest=Cyclictest.available(), every_cpu=True)
    loop["machine_lost_slots"] = machine_lost_slots(loop)
    loop["machine_lost_slots_any_cpu"] = machine_lost_slots(loop, any_cpu=True)
    loop["sustained"] = sustains(loop, len(load_config(variant).joints))
    return loop


def bisect_rate(passes: Callable[[float], bool], limit: float, *, steps: int,
                target: float | None = TARGET_OVER_LIMIT) -> tuple[float, float]:
    """(highest rate that passed, lowest that failed) between half the wire's limit (halved
    while it fails, down to ~50 Hz, then 0) and the limit itself (which cannot be exceeded).

    The first of the `steps` probes inside that bracket is `target` (a fraction of the limit)
    when it lies inside: the bench's question is whether the target is met, and a plain
    bisection from half the limit lands on 93.75 % and 96.875 %, never on 95 %.
    """
    lo, hi = 0.5 * limit, limit
    while not passes(lo):
        hi, lo = lo, lo / 2
        if lo < 50:
            lo = 0.0
            break
    if lo > 0 and passes(hi):
        return hi, hi
    aim = None if target is None else target * limit
    for step in range(steps):
        mid = aim if step == 0 and aim is not None and lo < aim < hi else (lo + hi) / 2
        if passes(mid):
            lo = mid
        else:
            hi = mid
    return lo, hi


def search_rate(config: str, root: Path, *, duration_s: float, steps: int, priority: int, cpu: int | None,
                tag: str, schedule: str = "sequential", tries: int = 2, target: float | None = TARGET_OVER_LIMIT,
                log=print) -> dict[str, Any]:
    """The highest rate that sustains (bisect_rate), its trials, and the limit."""
    cfg = load_config(config)
    limits = bus_limit(cfg)
    limit = min(v["limit_hz"] for v in limits.values())
    trials: list[dict[str, Any]] = []

    def run(rate: float) -> bool:
        # a stall of the host inside a short trial can fail a rate the stack carries: a rate
        # passes if one of `tries` trials sustains it (a rate it cannot carry fails them all)
        for attempt in range(tries):
            t = trial(config, root, rate, duration_s=duration_s, priority=priority, cpu=cpu,
                      tag=f"{tag}{'-' + str(attempt) if attempt else ''}", schedule=schedule)
            t["rate_hz"] = rate
            t["attempt"] = attempt
            trials.append(t)
            log(f"    {tag}: {rate:7.0f} Hz ({rate / limit:5.1%} of the limit): "
                f"{'sustained' if t['sustained'] else 'NOT sustained'} (missed {t['missed']}/{t['cycles']}, "
                f"missing frames {t['missing_frames']}, commands held {t.get('commands_held', 0)}, machine lost {t['machine_lost_slots']} slots "
                f"({t['machine_lost_slots_any_cpu']} on any CPU), "
                f"late p99 {t['late_us']['p99']} µs{_machine_note(t)}, stop {t['stop_reason']}{waits_note(t.get('cpu_waits'))})")
            if t["sustained"]:
                return True
        return False

    lo, hi = bisect_rate(run, limit, steps=steps, target=target)
    return {"config": config, "io_schedule": schedule, "limit_hz": limit, "buses": limits, "achieved_hz": lo,
            "achieved_over_limit": lo / limit, "resolution_hz": hi - lo, "target_over_limit": target,
            "trials": trials}


def bench_bus(*, cases: tuple[str, ...] = tuple(CASES), duration_s: float = 3.0, steps: int = 4,
              two_bus: bool = True, two_bus_duration_s: float = 10.0, priority: int = DEFAULT_PRIORITY,
              cpu: int | None = None, work_dir: str | None = None, schedules: tuple[str, ...] = SCHEDULES,
              tries: int = 2, log=print) -> dict[str, Any]:
    cpu = default_cpu() if cpu is None else cpu
    root = Path(work_dir or tempfile.mkdtemp(prefix="hil-bench-bus-"))
    root.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"bench": "bus", "machine": machine_info(), "priority": priority, "cpu": cpu,
                              "trial_duration_s": duration_s, "tries": tries, "max_miss_rate": MAX_MISS_RATE,
                              "cyclictest": Cyclictest.available(), "cases": {}}
    if not report["cyclictest"]:  # the rule then charges the bus with every slot the machine lost too
        log(f"warning: {CYCLICTEST_INSTALL_HINT}; no trial discounts the slots the machine lost")
    for name in cases:
        config = str(CONFIG_DIR / CASES[name])
        per_schedule = {}
        for schedule in schedules:
            log(f"{name}, {schedule}: searching the highest sustained rate ({config})")
            per_schedule[schedule] = search_rate(config, root, duration_s=duration_s, steps=steps, priority=priority,
                                                 cpu=cpu, tag=f"{name}-{schedule}", schedule=schedule,
                                                 tries=tries, log=log)
        best = max(per_schedule.values(), key=lambda c: c["achieved_hz"])
        report["cases"][name] = {**best, "schedules": per_schedule}
    if two_bus:
        config = str(CONFIG_DIR / TWO_BUS_CONFIG)
        limits = bus_limit(load_config(config))
        report["two_bus_1khz"] = {"config": config, "buses": limits,
                                  "load_at_1khz": {k: 1000.0 / v["limit_hz"] for k, v in limits.items()}, "schedules": {}}
        for schedule in schedules:
            log(f"6-DOF over two buses at 1 kHz, {schedule} ({config}, {two_bus_duration_s:g} s)")
            t = trial(config, root, 1000.0, duration_s=two_bus_duration_s, priority=priority, cpu=cpu,
                      tag=f"arm6dof-{schedule}", schedule=schedule, controller=None)
            report["two_bus_1khz"]["schedules"][schedule] = t
            log(f"    sustained {t['sustained']}: missed {t['missed']}/{t['cycles']}, missing frames "
                f"{t['missing_frames']}, late p99 {t['late_us']['p99']} µs, compute p50 {t['compute_us']['p50']} µs")
        report["two_bus_1khz"]["loop"] = max(report["two_bus_1khz"]["schedules"].values(),
                                             key=lambda t: (t["sustained"], -t["miss_rate"]))
    ratios = [c["achieved_over_limit"] for c in report["cases"].values()]
    report["min_achieved_over_limit"] = min(ratios) if ratios else None
    report["targets"] = {f"achieved_over_limit>={TARGET_OVER_LIMIT:g}": {
        k: c["achieved_over_limit"] >= TARGET_OVER_LIMIT for k, c in report["cases"].items()}}
    return report


def print_bus_report(rep: dict[str, Any], log=print) -> None:
    for name, case in rep["cases"].items():
        for schedule, c in case["schedules"].items():
            b = next(iter(c["buses"].values()))
            log(f"{name:7s} {schedule:10s}: achieved {c['achieved_hz']:.0f} Hz / limit {c['limit_hz']:.0f} Hz = "
                f"{c['achieved_over_limit']:.1%} (±{c['resolution_hz']:.0f} Hz); wire {b['us_per_cycle']:.0f} µs/cycle "
                f"({b['bits_per_cycle']:.0f} bits)")
    if "two_bus_1khz" in rep:
        t = rep["two_bus_1khz"]
        loads = ", ".join(f"{k} {v:.0%}" for k, v in t["load_at_1khz"].items())
        for schedule, loop in t["schedules"].items():
            log(f"6-DOF, 2 buses, 1 kHz, {schedule}: sustained {loop['sustained']} (missed {loop['missed']}/"
                f"{loop['cycles']}, missing frames {loop['missing_frames']}); wire load {loads}")


def register_bus(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bus", help="highest sustained rate vs the frame-bit limit: CiA 402, MIT, CAN FD; 6-DOF on 2 buses")
    p.add_argument("--case", action="append", choices=tuple(CASES), help="only these cases (repeatable; default all)")
    p.add_argument("--duration", type=float, default=3.0, help="seconds per bisection run (default %(default)s)")
    p.add_argument("--steps", type=int, default=4, help="bisection steps after the bracket (default %(default)s)")
    p.add_argument("--no-two-bus", action="store_true", help="skip the 6-DOF two-bus run")
    p.add_argument("--two-bus-duration", type=float, default=10.0, help="seconds of the 6-DOF run (default %(default)s)")
    p.add_argument("--priority", type=int, default=DEFAULT_PRIORITY, help="SCHED_FIFO priority of the loop (default %(default)s)")
    p.add_argument("--cpu", type=int, default=None, help="CPU of the loop (default: the last one)")
    p.add_argument("--work-dir", help="keep configs and run directories here (default: a temp dir)")
    p.add_argument("--tries", type=int, default=2,
                   help="trials per rate; a rate passes if one sustains it (default %(default)s)")
    p.add_argument("--schedule", action="append", choices=SCHEDULES,
                   help="only these I/O schedules (repeatable; default both)")
    p.add_argument("--json", help="write the report here")
    p.set_defaults(func=_cmd_bus)


def _cmd_bus(args: argparse.Namespace) -> int:
    rep = bench_bus(cases=tuple(args.case or CASES), duration_s=args.duration, steps=args.steps,
                    two_bus=not args.no_two_bus, two_bus_duration_s=args.two_bus_duration, priority=args.priority,
                    cpu=args.cpu, work_dir=args.work_dir, schedules=tuple(args.schedule or SCHEDULES),
                    tries=args.tries)
    print_bus_report(rep)
    write_json(args.json, rep)
    return 0
