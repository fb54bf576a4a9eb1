"""`hil bench soak`: the full HIL (hub, plant, controller processes) for a long realtime run,
watching the controller's memory and proving afterwards that no cycle went missing.

Why its own orchestration instead of hil.demo.run_demo: run_demo reads the whole recording
back into memory for its metrics (millions of frames after ten minutes), and it does not hand
out the controller's pid. The children are started exactly as run_demo starts them.

Memory is the VmRSS line of /proc/<pid>/status (no psutil), sampled every ``sample_s``. The
first ``warmup_s`` are left out of the growth numbers: imports, the Zenoh session, the sink's
rings and numpy's first allocations all land there. Growth is reported two ways: last minus
first sample after the warm-up, and the least-squares slope in MB/min (robust to the
sawtooth of the allocator).

Sequence check: the recording is streamed record by record (never held in memory); every
cycle channel must carry sequence numbers 0, 1, 2, ... without a gap or a repeat, each cycle
must have its frames, and the file must end with a footer (clean stop).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import HilError

CYCLE_TOPICS = ("/joint_states", "/controller", "/timing")
FRAME_TOPIC = "/can/frames"
DEFAULT_SAMPLE_S = 1.0
DEFAULT_WARMUP_S = 60.0


class SoakError(HilError):
    """The soak could not run (a child failed to start, the recording is missing)."""


@dataclass(frozen=True)
class SoakOptions:
    duration_s: float
    out_dir: str | None = None
    json_path: str | None = None
    sample_s: float = DEFAULT_SAMPLE_S
    warmup_s: float | None = None  # None: min(60 s, a fifth of the run)
    priority: int | None = None  # the controller's SCHED_FIFO (hub, plant: 10 less); None = the demo's default
    clock: str = "realtime"  # lockstep: as fast as the plant answers (memory and sequences, no timing)


def read_rss_kb(pid: int) -> int | None:
    """VmRSS of a process in kB, None once it is gone (or a kernel thread without one)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def memory_growth(samples: list[tuple[float, int]], warmup_s: float) -> dict[str, Any]:
    """Growth after the warm-up from (seconds since start, RSS kB) samples."""
    if not samples:
        return {"samples": 0}
    t = np.array([s[0] for s in samples], dtype=float)
    mb = np.array([s[1] for s in samples], dtype=float) / 1024.0
    after = t >= warmup_s
    out: dict[str, Any] = {"samples": int(len(t)), "rss_mb_start": float(mb[0]), "rss_mb_max": float(mb.max()),
                           "rss_mb_end": float(mb[-1]), "warmup_s": warmup_s, "samples_after_warmup": int(after.sum())}
    if after.sum() >= 2:
        ta, ma = t[after], mb[after]
        slope = float(np.polyfit(ta / 60.0, ma, 1)[0])
        out |= {"rss_mb_after_warmup": float(ma[0]), "growth_mb": float(ma[-1] - ma[0]),
                "growth_mb_per_min": float((ma[-1] - ma[0]) / max((ta[-1] - ta[0]) / 60.0, 1e-9)),
                "slope_mb_per_min": slope, "window_s": float(ta[-1] - ta[0])}
    return out


def check_sequences(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Stream an MCAP recording, every part of it (hil.recording_parts): per cycle channel, are
    the sequences 0..N-1 without gaps?"""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Footer, Message, Metadata
    from mcap.stream_reader import StreamReader

    from hil.recording_parts import next_part_of

    expect = {topic: 0 for topic in CYCLE_TOPICS}
    gaps = {topic: 0 for topic in CYCLE_TOPICS}
    first_gap: dict[str, Any] = {}
    frame_count = 0
    frame_backwards = 0
    frame_last = 0
    frame_cycles_seen = 0  # distinct cycles that carried at least one frame
    complete = True
    error = ""
    parts: list[str] = []
    part: str | None = os.fspath(path)
    while part is not None and not error:
        parts.append(part)
        channels: dict[int, str] = {}
        next_part = None
        footer = False
        try:
            with open(part, "rb") as f:
                for record in StreamReader(f, validate_crcs=True).records:
                    if isinstance(record, Message):
                        topic = channels.get(record.channel_id)
                        seq = record.sequence
                        if topic == FRAME_TOPIC:
                            frame_count += 1
                            if seq < frame_last:
                                frame_backwards += 1
                            elif seq > frame_last or frame_cycles_seen == 0:
                                frame_cycles_seen += 1
                                frame_last = seq
                        elif topic in expect:
                            if seq != expect[topic]:
                                gaps[topic] += 1
                                first_gap.setdefault(topic, {"expected": expect[topic], "got": seq, "part": part})
                            expect[topic] = seq + 1
                    elif isinstance(record, Channel):
                        channels[record.id] = record.topic
                    elif isinstance(record, Metadata) and record.name == "hil.recording.end":
                        next_part = next_part_of(record.metadata, part)
                    elif isinstance(record, Footer):
                        footer = True
        except OSError as err:
            raise SoakError(f"{part}: cannot read the recording: {err}") from err
        except (McapError, ValueError, EOFError) as err:
            error = f"{part}: {type(err).__name__}: {err}"
        complete = complete and footer
        part = next_part
    counts = {topic: expect[topic] for topic in CYCLE_TOPICS}
    cycles = counts["/timing"]
    # the stop sequence's frames carry the seq after the last cycle (hil.frames.FrameBuffer.after_last_cycle)
    stop_tag = 1 if frame_cycles_seen and frame_last == cycles else 0
    contiguous = (not any(gaps.values()) and len(set(counts.values())) == 1 and frame_backwards == 0
                  and frame_cycles_seen - stop_tag == cycles and complete and not error)
    return {"contiguous": contiguous, "complete": complete, "cycles": cycles, "counts": counts, "gaps": gaps,
            "first_gap": first_gap or None, "frames": frame_count, "frame_cycles": frame_cycles_seen,
            "frame_seq_backwards": frame_backwards, "error": error, "parts": parts}


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()[:200]
    except OSError:
        return ""


def child_pids(pid: int) -> list[int]:
    """Direct children of pid, from the ppid field of /proc/*/stat."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2:].split()  # after "pid (comm) ": state ppid ...
        if len(fields) > 1 and fields[1] == str(pid):
            out.append(int(entry))
    return sorted(out)


class _Sampler:
    """RSS of named pids every sample_s until stopped (a thread; waits on an Event, never sleeps).

    The controller's own children are found each sample: "record-sink" (the RecordSink consumer
    process: MCAP writer and Zenoh session), "resource-tracker" (multiprocessing's), others as
    "controller-child<N>".
    """

    def __init__(self, pids: dict[str, int], sample_s: float, *, children_of: str | None = "controller") -> None:
        self.children_of = children_of
        self._child_names: dict[int, str] = {}
        self.pids = pids
        self.sample_s = sample_s
        self.samples: dict[str, list[tuple[float, int]]] = {name: [] for name in pids}
        self.commands: dict[str, str] = {name: _cmdline(pid) for name, pid in pids.items()}
        self.stop = threading.Event()
        self.t0 = time.monotonic()
        self.thread = threading.Thread(target=self._run, name="soak-rss", daemon=True)

    def _run(self) -> None:
        while True:
            now = time.monotonic() - self.t0
            if self.children_of in self.pids:
                for child in child_pids(self.pids[self.children_of]):
                    if child not in self._child_names:
                        cmd = _cmdline(child)
                        name = ("record-sink" if "hil.sink" in cmd else "resource-tracker" if "resource_tracker" in cmd
                                else f"{self.children_of}-child{len(self._child_names) + 1}")
                        self._child_names[child] = name
                        self.pids[name] = child
                        self.samples[name] = []
                        self.commands[name] = _cmdline(child)
            for name, pid in list(self.pids.items()):
                if not self.commands.get(name):
                    self.commands[name] = _cmdline(pid)
                rss = read_rss_kb(pid)
                if rss is not None:
                    self.samples[name].append((now, rss))
            if self.stop.wait(self.sample_s):
                return


def run_soak(cfg: Any, opts: SoakOptions, *, log: Any = None) -> dict[str, Any]:
    """Run hub(s) + plant + controller in realtime for opts.duration_s; the report as a dict."""
    from rich.console import Console

    from hil.demo import DemoOptions, run_demo
    from hil.errors import HilError
    from hil.service import run_dir

    say = log or (lambda m: print(m, file=sys.stderr))
    if opts.clock not in ("realtime", "lockstep"):
        raise SoakError(f"clock must be realtime or lockstep, got {opts.clock!r}")
    if not opts.duration_s > 0:
        raise SoakError(f"--duration must be > 0 s, got {opts.duration_s}")
    warmup = opts.warmup_s if opts.warmup_s is not None else min(DEFAULT_WARMUP_S, opts.duration_s / 5.0)
    out = run_dir(cfg, opts.out_dir)
    holder: dict[str, _Sampler] = {}

    def started(pids: dict[str, int]) -> None:
        holder["sampler"] = sampler = _Sampler(pids, opts.sample_s)
        sampler.thread.start()
        say(f"soak: {opts.duration_s:g} s {opts.clock}, controller pid {pids['controller']}, recording in {out}")

    # the whole service as `hil demo` runs it (telemetry on a port the OS picks: a fixed one
    # races with other runs on a shared machine)
    demo = DemoOptions(clock=opts.clock, duration_s=opts.duration_s, out_dir=str(out), priority=opts.priority,
                       zenoh_listen="tcp/127.0.0.1:0", on_started=started)
    try:
        result = run_demo(cfg, demo, console=Console(stderr=True, quiet=True))
        code = int(result.get("exit_code", 0))
    except HilError as err:
        raise SoakError(str(err)) from err
    finally:
        if "sampler" in holder:
            holder["sampler"].stop.set()
            holder["sampler"].thread.join(timeout=5.0)
    if "sampler" not in holder:
        raise SoakError("the controller never started")
    sampler = holder["sampler"]
    summary_path = out / "controller.json"
    if not summary_path.exists():
        raise SoakError(f"the controller exited with code {code} without a summary (see {out / 'logs' / 'controller.log'})")
    summary = json.loads(summary_path.read_text())
    recording = summary.get("recording")
    if not recording or not Path(recording).exists():
        raise SoakError(f"no recording was written (controller exit code {code})")
    sequences = check_sequences(recording)
    loop = summary["loop"]
    rate = float(loop["rate_hz"])
    expected = int(round(opts.duration_s * rate))
    memory = {name: memory_growth(s, warmup) for name, s in sampler.samples.items()}
    report = {
        "duration_s": opts.duration_s,
        "config": cfg.path,
        "rate_hz": rate,
        "clock": opts.clock,
        "wall_s": sampler.samples["controller"][-1][0] if sampler.samples["controller"] else None,
        "priority": opts.priority,
        "recording": recording,
        "exit_code": code,
        "stop_reason": summary.get("stop_reason"),
        "cycles": loop["cycles"],
        "cycles_expected": expected,
        "skipped": int(loop.get("skipped", 0)),  # realtime: slots lost to stalls, no cycle ran in them
        "missed": loop["missed"],
        "missing_frames": loop["missing_frames"],
        "late_us_p50": loop["late_us_p50"],
        "late_us_p99": loop["late_us_p99"],
        "late_us_max": loop["late_us_max"],
        "compute_us_p99": loop["compute_us_p99"],
        "recording_stats": summary.get("recording_stats"),
        "memory": memory,
        "processes": dict(sampler.commands),
        "sequences": sequences,
        "contiguous": bool(sequences["contiguous"] and sequences["cycles"] == loop["cycles"]),
        "machine": {"cpus": os.cpu_count(), "loadavg_end": list(os.getloadavg())},
    }
    report["ok"] = bool(report["contiguous"] and code == 0
                        and ran_whole_schedule(loop["cycles"], report["skipped"], expected))
    if opts.json_path:
        Path(opts.json_path).write_text(json.dumps(report, indent=2))
    return report


def ran_whole_schedule(cycles: int, skipped: int, expected: int) -> bool:
    """Every slot of the schedule had its cycle, or (realtime) was lost to a stall and skipped:
    a realtime loop keeps its schedule through a stall, so it runs fewer cycles than slots (a
    stall at the very end may skip past the last slot)."""
    return cycles <= expected <= cycles + skipped


def format_report(r: dict[str, Any]) -> str:
    c = r["memory"].get("controller", {})
    sink = r["memory"].get("record-sink", {})
    s = r["sequences"]
    lines = [
        f"soak   {r['duration_s']:g} s · {r['cycles']}/{r['cycles_expected']} cycles"
        + (f" ({r['skipped']} slots skipped after stalls)" if r.get("skipped") else "")
        + f" · stop {r['stop_reason']} · "
        f"missed {r['missed']} · "
        f"missing frames {r['missing_frames']} · late p99 {r['late_us_p99']:.0f} µs, max {r['late_us_max']:.0f} µs",
        f"memory controller RSS {c.get('rss_mb_start', float('nan')):.1f} -> {c.get('rss_mb_end', float('nan')):.1f} MB; "
        f"after {c.get('warmup_s', 0):g} s warm-up: {c.get('growth_mb', float('nan')):+.2f} MB "
        f"({c.get('slope_mb_per_min', float('nan')):+.3f} MB/min fitted); its child (record sink) "
        f"{sink.get('growth_mb', float('nan')):+.2f} MB ({sink.get('slope_mb_per_min', float('nan')):+.3f} MB/min)",
        f"record {s['cycles']} cycles, {s['frames']} frames, contiguous {s['contiguous']}, complete {s['complete']}"
        + (f", gaps {s['gaps']}" if any(s["gaps"].values()) else ""),
    ]
    return "\n".join(lines)


def cmd_soak(args: argparse.Namespace) -> int:
    from hil.cli import _config

    cfg = _config(args)
    report = run_soak(cfg, SoakOptions(duration_s=args.duration, out_dir=args.out, json_path=args.json,
                                       sample_s=args.sample_s, warmup_s=args.warmup_s, priority=args.priority,
                                       clock=args.clock))
    print(format_report(report))
    return 0 if report["ok"] else 1


def register_bench(bench_subparsers: Any) -> None:
    """Add `soak` to the `hil bench` subcommands (called by hil.cli_bench)."""
    p = bench_subparsers.add_parser("soak", help="long realtime HIL run: memory growth, contiguous recording")
    p.add_argument("--config", default="configs/arm3dof.toml", help="service config TOML (default: %(default)s)")
    p.add_argument("--duration", type=float, required=True, help="seconds of realtime control")
    p.add_argument("--out", help="run directory (default: runs/<time>-<robot>)")
    p.add_argument("--json", help="write the report as one JSON object here")
    p.add_argument("--sample-s", type=float, default=DEFAULT_SAMPLE_S, help="RSS sampling period (default %(default)s s)")
    p.add_argument("--warmup-s", type=float, default=None,
                   help="leave the first seconds out of the growth numbers (default: min(60, duration/5))")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime",
                   help="realtime (default): the HIL as deployed; lockstep: as fast as possible, memory and "
                        "sequences only (--duration is then simulated seconds)")
    p.add_argument("--priority", type=int, default=None,
                   help="the controller's SCHED_FIFO priority, hub and plant 10 less (default: the demo's; 0 = off)")
    p.set_defaults(func=cmd_soak)


def main(argv: list[str] | None = None) -> int:
    """`python -m hil.bench_soak soak ...` (the same command, for when hil bench is not there)."""
    parser = argparse.ArgumentParser(prog="hil bench")
    sub = parser.add_subparsers(dest="bench", required=True)
    register_bench(sub)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except HilError as err:
        print(f"hil bench soak: error: {err}", file=sys.stderr)
        return err.exit_code
    except (ValueError, OSError) as err:
        print(f"hil bench soak: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
