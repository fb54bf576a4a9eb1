"""`hil bench loop`: the full HIL's wake lateness against cyclictest, measured side by side.

Each run starts hub, plant and controller (`hil demo`); when the controller's first cycles
are reported, cyclictest starts on the loop's CPU at the loop's interval and runs until the
loop ends, so both see the same machine at the same time. Telemetry + recording on and off
alternate (on, off, off, on, ...) so a drift in background load does not favour one of them.
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import threading
from pathlib import Path
from typing import Any

from hil.bench_common import (CYCLICTEST_INSTALL_HINT, Cyclictest, config_variant, cpu_times, loop_numbers,
                              machine_info, ratio, run_hil, steal_share, write_json)
from hil.cpu_waits import WINDOW_AFTER_CYCLES, waits_note
from hil.stats import quota_hint

#: the demo's config: CiA 402 at 1 kHz under the overlapped schedule (docs/performance.md)
DEFAULT_CONFIG = str(Path(__file__).resolve().parent.parent / "configs" / "arm3dof.toml")
DEFAULT_PRIORITY = 80
#: cyclictest starts after this many reported cycles (the loop is then in steady state)
START_AFTER_CYCLES = WINDOW_AFTER_CYCLES  # the floor's window is the CPU waits' (hil.cpu_waits)
#: a run that ended before its schedule (a safety stop after a host stall) is run again this
#: many times; its numbers describe a few cycles, not the configuration, and would make the
#: on/off comparison meaningless
RETRIES = 1


def completed(run: dict[str, Any]) -> bool:
    """Did the run end normally (not on a safety stop or an error)?"""
    return run.get("exit_code") == 0 and run.get("stop_reason") in (None, "NONE")


def default_cpu() -> int:
    """The last CPU we may use: the loop gets it, hub and plant share the rest."""
    cpus = sorted(os.sched_getaffinity(0))
    return cpus[-1]


def one_run(config: str, out: Path, *, duration_s: float, rate_hz: float, priority: int, cpu: int | None,
            with_cyclictest: bool = True, every_cpu: bool = False) -> dict[str, Any]:
    """One HIL run with cyclictest beside it (from cycle START_AFTER_CYCLES to the end);
    every_cpu: a cyclictest thread on each CPU (the hub's and plant's too)."""
    interval_us = max(1, int(round(1e6 / rate_hz)))
    ct_priority = min(99, priority + 1) if priority > 0 else 0
    ct_seconds = max(0.5, duration_s - START_AFTER_CYCLES / rate_hz - 0.3)
    ct = Cyclictest(interval_us=interval_us, duration_s=ct_seconds, priority=ct_priority, cpu=cpu, every_cpu=every_cpu)
    started = threading.Event()

    def on_cycle(done: int) -> None:
        if with_cyclictest and done >= START_AFTER_CYCLES and not started.is_set():
            started.set()
            ct.start()

    ticks = cpu_times()
    result = run_hil(config, out, duration_s=duration_s, priority=priority, cpu=cpu, on_cycle=on_cycle)
    loop = loop_numbers(result)
    loop["steal_share"] = steal_share(ticks, cpu_times())
    # each process's wait for a CPU, measured by the demo over the same window as the floor's
    loop["cpu_waits"] = result.get("cpu_waits")
    floor = ct.result() if started.is_set() else None
    loop["cyclictest"] = floor
    ok = floor is not None and "error" not in floor
    loop["p99_ratio_to_cyclictest"] = ratio(loop["late_us"]["p99"], floor["p99"]) if ok else None
    loop["p999_ratio_to_cyclictest"] = ratio(loop["late_us"]["p999"], floor["p999"]) if ok else None
    return loop


def bench_loop(*, config: str = DEFAULT_CONFIG, duration_s: float = 15.0, rate_hz: float = 1000.0,
               repeat: int = 2, priority: int = DEFAULT_PRIORITY, cpu: int | None = None,
               work_dir: str | None = None, log=print) -> dict[str, Any]:
    """Run the loop with telemetry + recording on and off, `repeat` times each; the report."""
    cpu = default_cpu() if cpu is None else cpu
    have_ct = Cyclictest.available()
    if not have_ct:
        log(f"warning: {CYCLICTEST_INSTALL_HINT}; loop numbers only")
    root = Path(work_dir or tempfile.mkdtemp(prefix="hil-bench-loop-"))
    root.mkdir(parents=True, exist_ok=True)
    configs = {
        "on": config_variant(config, root, name="loop_on", rate_hz=rate_hz, telemetry=True, recording=True),
        "off": config_variant(config, root, name="loop_off", rate_hz=rate_hz, telemetry=False, recording=False),
    }
    order = []
    for r in range(repeat):
        order += ["on", "off"] if r % 2 == 0 else ["off", "on"]
    runs: dict[str, list[dict[str, Any]]] = {"on": [], "off": []}
    incomplete: list[dict[str, Any]] = []  # runs that ended early: reported, not pooled
    for i, which in enumerate(order):
        for attempt in range(1 + RETRIES):
            log(f"run {i + 1}/{len(order)}: telemetry+recording {which}, {duration_s:g} s at {rate_hz:g} Hz, "
                f"SCHED_FIFO {priority} on CPU {cpu}" + (f" (again, try {attempt + 1})" if attempt else ""))
            r = one_run(configs[which], root / f"run{i}-{which}" / f"try{attempt}", duration_s=duration_s,
                        rate_hz=rate_hz, priority=priority, cpu=cpu, with_cyclictest=have_ct)
            ct = r["cyclictest"] or {}
            log(f"    loop late p50/p99/p99.9/max {_fmt(r['late_us'])} µs, missed {r['missed']}/{r['cycles']}, "
                f"missing frames {r['missing_frames']}; cyclictest {_fmt(ct) if 'p99' in ct else ct or '-'}; "
                f"p99 ratio {_num(r['p99_ratio_to_cyclictest'])}"
                + (f"; {r['steal_share']:.1%} of the CPUs' time stolen by the hypervisor" if r.get("steal_share") else "")
                + waits_note(r.get("cpu_waits")))
            if quota_like(r):
                log(f"    {quota_hint(r['stalls'])}")
            if completed(r):
                runs[which].append(r)
                break
            log(f"    ended early ({r.get('stop_reason')}, exit {r.get('exit_code')}) after {r['cycles']} cycles: "
                "left out of the numbers")
            incomplete.append({"telemetry": which, "try": attempt, **r})
    on, off = _pool(runs["on"]), _pool(runs["off"])
    # the cost on p99 of the loop's whole work per cycle (wake-up to the end of the hand-off to
    # the sink): what telemetry + recording add to the loop. The wake lateness is reported too,
    # but with the hybrid wait its p99 is often 0 µs in both, and a ratio of two zeros says nothing.
    pairs = list(zip(runs["on"], runs["off"]))
    cost = [ratio(a["busy_us"]["p99"], b["busy_us"]["p99"]) for a, b in pairs]
    cost_tail = [ratio(a["busy_us"]["p999"], b["busy_us"]["p999"]) for a, b in pairs]
    late_cost = [ratio(a["late_us"]["p99"], b["late_us"]["p99"]) for a, b in pairs
                 if max(a["late_us"]["p99"] or 0, b["late_us"]["p99"] or 0) >= 1]
    report = {
        "bench": "loop", "machine": machine_info(), "rate_hz": rate_hz, "duration_s": duration_s,
        "repeat": repeat, "priority": priority, "cpu": cpu, "config": config,
        "cyclictest_available": have_ct,
        "p99_ratio_to_cyclictest": on["p99_ratio_to_cyclictest"],
        "miss_rate": on["miss_rate"],
        "miss_rate_beyond_machine": on["miss_rate_beyond_machine"],
        "telemetry_recording_p99_cost": _median([c - 1.0 for c in cost if c is not None]),
        "telemetry_recording_p999_cost": _median([c - 1.0 for c in cost_tail if c is not None]),
        "telemetry_recording_late_p99_cost": _median([c - 1.0 for c in late_cost if c is not None]),
        "on": on, "off": off, "runs": runs, "incomplete": incomplete,
        # runs whose stalls had one phase in the 100 ms period: the machine's CPU quota, tripped
        "quota_like_runs": sum(quota_like(r) for which in runs.values() for r in which),
        "targets": {
            "p99_ratio_to_cyclictest<=2": _le(on["p99_ratio_to_cyclictest"], 2.0),
            "miss_rate<=0.001": _le(on["miss_rate"], 0.001),
            "telemetry_recording_p99_cost<=0.10": None,
        },
    }
    report["targets"]["telemetry_recording_p99_cost<=0.10"] = _le(report["telemetry_recording_p99_cost"], 0.10)
    return report


def quota_like(run: dict[str, Any]) -> bool:
    """Did the run's stalls look like a CPU quota's (hil.stats.quota_pattern)?"""
    quota = (run.get("stalls") or {}).get("quota")
    return bool(quota and quota["likely"])


def _pool(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Medians over repeats (with min..max spread) of the numbers that matter."""
    def series(get) -> list[float]:
        return [v for v in (get(r) for r in runs) if v is not None]

    out: dict[str, Any] = {"n_runs": len(runs)}
    for key in ("p50", "p99", "p999", "max"):
        out[f"late_us_{key}"] = _spread(series(lambda r, k=key: r["late_us"][k]))
        out[f"cyclictest_us_{key}"] = _spread(series(lambda r, k=key: (r["cyclictest"] or {}).get(k)))
    out["compute_us_p50"] = _spread(series(lambda r: r["compute_us"]["p50"]))
    out["compute_us_p99"] = _spread(series(lambda r: r["compute_us"]["p99"]))
    out["io_us_p50"] = _spread(series(lambda r: r["io_us"]["p50"]))
    out["io_us_p99"] = _spread(series(lambda r: r["io_us"]["p99"]))
    out["busy_us_p50"] = _spread(series(lambda r: r["busy_us"]["p50"]))
    out["busy_us_p99"] = _spread(series(lambda r: r["busy_us"]["p99"]))
    out["missed"] = sum(r["missed"] for r in runs)
    out["cycles"] = sum(r["cycles"] for r in runs)
    out["missing_frames"] = sum(r["missing_frames"] for r in runs)
    out["miss_rate"] = out["missed"] / out["cycles"] if out["cycles"] else None
    # the machine's own share, from the floor in the same runs: slots cyclictest lost to stalls
    out["machine_lost_slots"] = sum(int((r["cyclictest"] or {}).get("lost_slots", 0)) for r in runs)
    out["miss_rate_beyond_machine"] = (max(0, out["missed"] - out["machine_lost_slots"]) / out["cycles"]
                                       if out["cycles"] else None)
    ratios = series(lambda r: r["p99_ratio_to_cyclictest"])
    out["p99_ratio_to_cyclictest"] = _median(ratios)
    out["p99_ratio_to_cyclictest_spread"] = [min(ratios), max(ratios)] if ratios else None
    return out


def _spread(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def _median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def _le(value: float | None, limit: float) -> bool | None:
    return None if value is None else value <= limit


def _num(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def _fmt(d: dict[str, Any]) -> str:
    return "/".join("-" if d.get(k) is None else f"{d[k]:.0f}" for k in ("p50", "p99", "p999", "max"))


def print_loop_report(rep: dict[str, Any], log=print) -> None:
    m = rep["machine"]
    log(f"machine: {m['nproc']} CPU {m['cpu_model']}, kernel {m['kernel']} ({'PREEMPT_RT' if m['preempt_rt'] else 'no RT'}"
        f"{', preempt=' + m['preempt_boot'] if m.get('preempt_boot') else ''}), load {m['loadavg'][0]:.1f}")
    for d in m.get("damon") or ():
        if not d["paused"] and d["sample_us"]:
            log(f"machine: the kernel's DAMON thread (kdamond.{d['kdamond']}) samples {d['operations']} every "
                f"{d['sample_us'] / 1e6:g} s{' and applies ' + '/'.join(d['actions']) if d.get('actions') else ''}: "
                "on its CPU a SCHED_FIFO loop can wait for it (docs/performance.md)")
    if rep.get("quota_like_runs"):
        n_runs = sum(len(v) for v in rep["runs"].values())
        log(f"machine: in {rep['quota_like_runs']} of {n_runs} runs the loop's stalls ended at one phase of the 100 ms "
            "period, a CPU quota's mark (docs/performance.md, 'The machine')")
    for which in ("on", "off"):
        p = rep[which]
        def med(key: str) -> str:
            v = p.get(key)
            return "-" if not v else f"{v['median']:.0f} [{v['min']:.0f}..{v['max']:.0f}]"
        log(f"telemetry+recording {which}: late p50 {med('late_us_p50')}, p99 {med('late_us_p99')}, "
            f"p99.9 {med('late_us_p999')}, max {med('late_us_max')} µs; misses {p['missed']}/{p['cycles']} "
            f"(the machine lost {p['machine_lost_slots']} slots under cyclictest); "
            f"compute p50 {med('compute_us_p50')} µs, I/O p50 {med('io_us_p50')} µs, "
            f"cycle work p99 {med('busy_us_p99')} µs; "
            f"cyclictest p99 {med('cyclictest_us_p99')} µs; p99 ratio {_num(p['p99_ratio_to_cyclictest'])}")
    for r in rep.get("incomplete", []):
        log(f"left out: a telemetry+recording {r['telemetry']} run that ended after {r['cycles']} cycles "
            f"({r.get('stop_reason')}, exit {r.get('exit_code')})")
    log(f"telemetry+recording cost on the cycle work's p99: {_num(rep['telemetry_recording_p99_cost'])} "
        f"(p99.9 {_num(rep['telemetry_recording_p999_cost'])}, wake lateness p99 "
        f"{_num(rep['telemetry_recording_late_p99_cost'])}); targets: {rep['targets']}")


def register_loop(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("loop", help="full HIL wake lateness, misses, compute/IO, vs cyclictest in the same run")
    p.add_argument("--config", default=DEFAULT_CONFIG, help="service config (default: configs/arm3dof.toml, the demo's)")
    p.add_argument("--duration", type=float, default=15.0, help="seconds per run (default %(default)s)")
    p.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz (default %(default)s)")
    p.add_argument("--repeat", type=int, default=2, help="runs per configuration (default %(default)s)")
    p.add_argument("--priority", type=int, default=DEFAULT_PRIORITY,
                   help="SCHED_FIFO priority of the loop, 0 = off (default %(default)s); cyclictest gets +1")
    p.add_argument("--cpu", type=int, default=None, help="CPU of the loop and cyclictest (default: the last one)")
    p.add_argument("--work-dir", help="keep configs and run directories here (default: a temp dir)")
    p.add_argument("--json", help="write the report here")
    p.set_defaults(func=_cmd_loop)


def _cmd_loop(args: argparse.Namespace) -> int:
    rep = bench_loop(config=args.config, duration_s=args.duration, rate_hz=args.rate, repeat=args.repeat,
                     priority=args.priority, cpu=args.cpu, work_dir=args.work_dir)
    print_loop_report(rep)
    write_json(args.json, rep)
    return 0
