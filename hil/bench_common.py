"""What every `hil bench` needs: the machine, config variants, the cyclictest floor, demo runs.

Benchmarks are measurements, never tests: nothing here asserts a time. Numbers that matter
are ratios taken in the same run (the loop against cyclictest, on against off), because the
absolute values on a shared 2-vCPU VM move with whatever else runs.
"""
from __future__ import annotations

import io
import json
import os
import platform
import shutil
import subprocess
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

from hil.errors import HilError

#: cyclictest's histogram range (µs); later samples only show in its max
HISTOGRAM_US = 20000
CYCLICTEST_INSTALL_HINT = "cyclictest not found: install Debian's rt-tests (apt-get install -y rt-tests)"


class BenchError(HilError):
    """A benchmark could not run (a config, a child process); the message says which."""


# --- the machine --------------------------------------------------------------------------

def machine_info() -> dict[str, Any]:
    """Where the numbers came from: CPUs, model, kernel (PREEMPT_RT? its boot preemption model), load."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    uname = platform.uname()
    cmdline = _read("/proc/cmdline")
    preempt = _read("/sys/kernel/realtime").strip() == "1" or "PREEMPT_RT" in uname.version
    return {
        "nproc": os.cpu_count(), "cpu_model": model, "kernel": uname.release, "kernel_version": uname.version,
        "preempt_rt": preempt, "isolcpus": next((w for w in cmdline.split() if w.startswith("isolcpus")), None),
        # a PREEMPT_DYNAMIC kernel's model is chosen at boot: "preempt=none" lets a SCHED_FIFO
        # wake-up wait for whatever kernel code runs on its CPU to reach a scheduling point
        "preempt_boot": next((w.split("=", 1)[1] for w in cmdline.split() if w.startswith("preempt=")), None),
        "loadavg": list(os.getloadavg()), "python": platform.python_version(),
        "hypervisor": "hypervisor" in _read("/proc/cpuinfo"),
        "damon": damon_monitors(),
    }


DAMON_ADMIN = Path("/sys/kernel/mm/damon/admin/kdamonds")


def damon_monitors(root: Path = DAMON_ADMIN) -> list[dict[str, Any]]:
    """The kernel's running DAMON monitors (kdamond threads) and how often each samples: on
    this project's VM one ran 1-9 ms every 0.5 s on either CPU, and with preempt=none that
    delays a SCHED_FIFO loop on its CPU by as much (docs/performance.md)."""
    out = []
    for kd in sorted(root.glob("[0-9]*")) if root.is_dir() else ():
        if _read(str(kd / "state")).strip() != "on":
            continue
        for ctx in sorted((kd / "contexts").glob("[0-9]*")):
            sample = _read(str(ctx / "monitoring_attrs" / "intervals" / "sample_us")).strip()
            out.append({"kdamond": int(kd.name), "pid": int(_read(str(kd / "pid")).strip() or 0) or None,
                        "operations": _read(str(ctx / "operations")).strip() or None,
                        "sample_us": int(sample) if sample.isdigit() else None,
                        "paused": _read(str(ctx / "pause")).strip() == "Y",
                        # what it does to the regions it finds cold ("pageout": drops their pages,
                        # which a process then faults back in from disk)
                        "actions": [_read(str(a)).strip() for a in sorted((ctx / "schemes").glob("[0-9]*/action"))]})
    return out


def cpu_times(stat: str | None = None) -> tuple[int, int] | None:
    """(steal, total) clock ticks of all CPUs so far (/proc/stat's "cpu" line), or None."""
    text = _read("/proc/stat") if stat is None else stat
    for line in text.splitlines():
        fields = line.split()
        if fields and fields[0] == "cpu" and len(fields) >= 9:
            ticks = [int(x) for x in fields[1:9]]  # user nice system idle iowait irq softirq steal
            return ticks[7], sum(ticks)
    return None


def steal_share(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """Share of the CPUs' time the hypervisor gave to others between two cpu_times (a guest's
    vCPUs that wait for a host CPU: every process here, the floor too, runs late meanwhile)."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return (after[0] - before[0]) / (after[1] - before[1])


def _read(path: str) -> str:
    try:
        return Path(path).read_text()
    except OSError:
        return ""


# --- config variants ----------------------------------------------------------------------

def config_variant(src: str | Path, dest_dir: str | Path, *, name: str, rate_hz: float | None = None,
                   telemetry: bool | None = None, recording: bool | None = None,
                   bus: Mapping[str, Any] | None = None, controller: str | None = None,
                   io_schedule: str | None = None, compute_lead: float | None = None) -> str:
    """A copy of a service config with a few fields changed, written under dest_dir.

    Paths in the original are relative to its directory, so they are made absolute first; the
    copy goes through the same validation as any config when the demo loads it.
    """
    src = Path(src).resolve()
    data = tomllib.loads(src.read_text())
    base = src.parent
    robot = data.setdefault("robot", {})
    scenario = robot.get("scenario", "")
    if scenario.endswith(".toml"):
        robot["scenario"] = str((base / scenario).resolve())
    tel = data.setdefault("telemetry", {})
    if tel.get("zenoh_config"):
        tel["zenoh_config"] = str((base / tel["zenoh_config"]).resolve())
    if rate_hz is not None:
        data.setdefault("controller", {})["rate_hz"] = float(rate_hz)
    if controller is not None:  # the scenario's and the config's gains belong to their own controller:
        section = data.setdefault("controller", {})  # start from the defaults of this one
        section["name"] = controller
        section.pop("params", None)
    if io_schedule is not None:
        data.setdefault("controller", {})["io_schedule"] = io_schedule
    if compute_lead is not None:
        data.setdefault("controller", {})["compute_lead"] = float(compute_lead)
    if telemetry is not None:
        tel["enabled"] = telemetry
    if recording is not None:
        data.setdefault("recording", {})["enabled"] = recording
    if bus:
        for b in data.get("bus", []):
            b.update(bus)
    path = Path(dest_dir) / f"{name}.toml"
    path.write_text(dump_toml(data))
    return str(path)


def dump_toml(data: Mapping[str, Any]) -> str:
    """Enough TOML for service configs: scalars, lists of scalars, tables, arrays of tables."""
    out = io.StringIO()
    scalars = {k: v for k, v in data.items() if not isinstance(v, (dict, list)) or _scalar_list(v)}
    for k, v in scalars.items():
        out.write(f"{k} = {_value(v)}\n")
    for k, v in data.items():
        if k in scalars:
            continue
        if isinstance(v, dict):
            _table(out, k, v, array=False)
        else:
            for item in v:
                _table(out, k, item, array=True)
    return out.getvalue()


def _table(out: io.StringIO, key: str, table: Mapping[str, Any], *, array: bool) -> None:
    out.write(f"\n[[{key}]]\n" if array else f"\n[{key}]\n")
    nested = {}
    for k, v in table.items():
        if isinstance(v, dict):
            nested[k] = v
        else:
            out.write(f"{k} = {_value(v)}\n")
    for k, v in nested.items():
        _table(out, f"{key}.{k}", v, array=False)


def _scalar_list(v: Any) -> bool:
    return isinstance(v, list) and all(not isinstance(x, (dict, list)) for x in v)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise BenchError(f"config variant: cannot write a {type(v).__name__} value as TOML")


# --- cyclictest: the machine's floor ------------------------------------------------------

@dataclass
class Cyclictest:
    """cyclictest running beside the loop: same interval, same CPU, one priority above it.

    One priority above, so it is never held up by the loop's final spin (which would measure
    our spin, not the machine); it wakes for a few µs per period, a small cost to the loop.
    """

    interval_us: int
    duration_s: float
    priority: int = 0
    cpu: int | None = None
    #: also one thread on every other CPU (-S): what the machine took from the emulated
    #: hardware's CPUs too; the distribution reported is still `cpu`'s thread
    every_cpu: bool = False
    _proc: subprocess.Popen | None = None
    _dir: str = ""

    @staticmethod
    def available() -> bool:
        return shutil.which("cyclictest") is not None

    def start(self) -> bool:
        if not self.available():
            return False
        self._dir = tempfile.mkdtemp(prefix="hil-ct-")
        loops = max(1, int(self.duration_s * 1e6 / self.interval_us))
        args = ["cyclictest", "-m", "-q", f"-i{self.interval_us}", f"-l{loops}", "-h", str(HISTOGRAM_US),
                f"--json={self._dir}/ct.json"]
        if self.priority > 0:
            args.append(f"-p{self.priority}")
        if self.every_cpu:
            args.append("-S")
        elif self.cpu is not None:
            args.append(f"-a{self.cpu}")
        self._proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        return True

    def result(self, timeout: float = 30.0) -> dict[str, Any] | None:
        """Wait for it; its latency distribution in µs (p50/p99/p999/max), or None if it failed."""
        if self._proc is None:
            return None
        try:
            _, err = self._proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            _, err = self._proc.communicate()
        try:
            data = json.loads(Path(self._dir, "ct.json").read_text())
            threads = list(data["thread"].values())
            thread = next((t for t in threads if t.get("cpu") == self.cpu), threads[0]) if self.every_cpu \
                else data["thread"]["0"]
        except (OSError, ValueError, KeyError, IndexError):
            return {"error": (err or "").strip()[-300:] or f"cyclictest exited with {self._proc.returncode}"}
        finally:
            shutil.rmtree(self._dir, ignore_errors=True)
        stats = self._thread_stats(thread)
        if self.every_cpu:
            per_cpu = {int(t.get("cpu", i)): self._thread_stats(t)["lost_slots"] for i, t in enumerate(threads)}
            stats.update(lost_slots_per_cpu=per_cpu, lost_slots_any_cpu=sum(per_cpu.values()))
        return stats

    def _thread_stats(self, thread: Mapping[str, Any]) -> dict[str, Any]:
        hist = {int(k): int(v) for k, v in thread["histogram"].items()}
        stats: dict[str, Any] = dict(histogram_percentiles(hist, max_us=float(thread["max"])))
        cycles = int(thread["cycles"])
        stats.update(cycles=cycles, interval_us=self.interval_us, priority=self.priority,
                     cpu=thread.get("cpu", self.cpu), misses=sum(v for k, v in hist.items() if k > self.interval_us),
                     lost_slots=lost_slots(hist, self.interval_us, overflows=cycles - sum(hist.values()),
                                           histogram_us=HISTOGRAM_US))
        return stats


def lost_slots(hist: Mapping[int, int], interval_us: int, *, overflows: int = 0, histogram_us: int) -> int:
    """Whole periods a thread at cyclictest's priority lost to the machine: a wake-up L µs late
    swallowed L // interval deadlines (a sample beyond the histogram counts as its edge)."""
    lost = sum(count * (us // interval_us) for us, count in hist.items() if us >= interval_us)
    return int(lost + max(0, overflows) * (histogram_us // interval_us))


def histogram_percentiles(hist: Mapping[int, int], *, max_us: float) -> dict[str, float]:
    """p50/p99/p999 of a {µs bin: count} histogram (cyclictest's, where overflow shows in max)."""
    total = sum(hist.values())
    out = {"p50": 0.0, "p99": 0.0, "p999": 0.0, "max": max_us}
    if not total:
        return out
    for name, q in (("p50", 0.5), ("p99", 0.99), ("p999", 0.999)):
        target, seen = q * total, 0
        for us in sorted(hist):
            seen += hist[us]
            if seen >= target:
                out[name] = float(us)
                break
        else:
            out[name] = max_us
    return out


# --- one HIL run --------------------------------------------------------------------------

def run_hil(config_path: str, out_dir: str | Path, *, duration_s: float, clock: str = "realtime",
            priority: int = 0, cpu: int | None = None,
            on_cycle: Callable[[int], None] | None = None) -> dict[str, Any]:
    """One `hil demo` run, quietly; the demo result plus the controller's own loop summary.

    priority: the loop's SCHED_FIFO priority; the demo gives the hub and plant 10 less (the
    emulated hardware must not wait for a CPU either).
    """
    from rich.console import Console

    from hil.config import load_config
    from hil.demo import DemoOptions, run_demo

    cfg = load_config(config_path)
    out = Path(out_dir)
    opts = DemoOptions(clock=clock, duration_s=duration_s, out_dir=str(out), priority=priority, cpu=cpu,
                       on_cycle=on_cycle)
    result = run_demo(cfg, opts, console=Console(stderr=True, quiet=True))
    result["emulator_priority"] = {"priority": max(0, priority - 10)}
    summary_path = out / "controller.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    result["controller_summary"] = summary
    return result


def loop_numbers(result: Mapping[str, Any]) -> dict[str, Any]:
    """The loop's timing from a run: lateness, misses, compute and I/O per cycle."""
    loop = result.get("controller_summary", {}).get("loop", {})
    cycles = int(loop.get("cycles", 0))
    missed = int(loop.get("missed", 0))
    return {
        "cycles": cycles, "rate_hz": loop.get("rate_hz"),
        "late_us": {"p50": loop.get("late_us_p50"), "p99": loop.get("late_us_p99"),
                    "p999": loop.get("late_us_p999"), "max": loop.get("late_us_max")},
        "missed": missed, "miss_rate": missed / cycles if cycles else 1.0,
        "missing_frames": int(loop.get("missing_frames", 0)),
        "compute_us": {"p50": loop.get("compute_us_p50"), "p99": loop.get("compute_us_p99")},
        "io_us": {"p50": loop.get("io_us_p50"), "p99": loop.get("io_us_p99")},
        "busy_us": {"p50": loop.get("busy_us_p50"), "p99": loop.get("busy_us_p99"), "p999": loop.get("busy_us_p999")},
        "exit_code": result.get("exit_code"), "stop_reason": result.get("stop_reason"),
        "bus_load": result.get("bus", {}).get("loads"),
        "stalls": result.get("stalls"),  # hil.stats.schedule_stalls, with its CPU-quota test
        # MIT commands held back while the loop was behind (drivers.mit.accounting): each makes
        # at most one of the missing frames above
        "commands_held": sum(int((c.get("extra") or {}).get("commands_held", 0))
                             for c in (result.get("bus", {}).get("counters") or {}).values()),
    }


def ratio(a: float | None, b: float | None) -> float | None:
    """a / b, with a floor of 1 µs under b (cyclictest's p99 is never below a few µs anyway)."""
    if a is None or b is None:
        return None
    return float(a) / max(float(b), 1.0)


def write_json(path: str | None, obj: Any) -> None:
    if path:
        Path(path).write_text(json.dumps(obj, indent=2))


