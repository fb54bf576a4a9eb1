"""`hil demo`: hub(s), plant and controller as separate processes, one scenario, one summary.

Every child is started with a READY handshake and always stopped, whatever happens; the
summary's numbers come from the recording read back, so a demo also proves the recording.
"""
from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from hil.config import HilConfig
from hil.cpu_waits import CpuWaits
from hil.demo_faults import ProcessFaultInjector
from hil.demo_summary import demo_result, killed_summary
from hil.errors import HilError
from hil.procs import Child
from hil.service import run_dir

HUB_READY_TIMEOUT_S = 20.0
PLANT_READY_TIMEOUT_S = 60.0
#: after a controller failure, how long the emulated arm keeps running (> the drives' watchdogs)
WATCHDOG_GRACE_S = 0.5
#: SCHED_FIFO priority of the controller in a realtime demo where permitted (hub, plant: 70)
DEFAULT_PRIORITY = 80
#: An MIT plant's priority above the hub's: each command is answered at once (compiled,
#: virtual_bus/mit_server.py, ~10-20 µs) and the answer is in the wire's chain, so a command the
#: hub delivers is answered without waiting for the hub's spin to the next end of frame (the
#: hub's late hand-out changes no modelled time: arrivals are kernel-stamped). Measured at the
#: MIT limits: the gap before a reply that follows a command, p50 60-80 -> 0 µs on CAN FD at
#: 1751 Hz; MIT at 1517 Hz 93-180 -> 30-31 misses in 7585 cycles. CiA 402 (a Python plant that
#: integrates after each SYNC) keeps the hub's priority: above it, 57-329 -> 79-412 at 1445 Hz.
MIT_PLANT_ABOVE_HUB = 5


@dataclass(frozen=True)
class DemoOptions:
    clock: str = "realtime"
    duration_s: float = 10.0
    out_dir: str | None = None
    json_path: str | None = None
    bus_overrides: tuple[str, ...] = ()  # "can0=socketcan:vcan0"
    faults: tuple[str, ...] = ()
    zenoh_listen: str | None = None
    priority: int | None = None  # SCHED_FIFO of the controller (hub, plant: 10 less); None = auto, 0 = off
    cpu: int | None = None  # pin the controller to this CPU (`hil run --cpu`); None = auto (the last, in realtime)
    on_cycle: Callable[[int], None] | None = None  # called with the cycle count at each PROGRESS line
    candump: str | None = None  # also write the bus traffic as .log / .asc / .blf
    on_started: Callable[[dict[str, int]], None] | None = None  # pids of the children once all run


def default_loop_cpu() -> int | None:
    """The last CPU this process may use, when there are at least two (the hub and the plant
    keep the others); None on one CPU (pinning would only take the emulator's CPU away)."""
    cpus = sorted(os.sched_getaffinity(0))
    return cpus[-1] if len(cpus) >= 2 else None


def port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class PortClaim:
    """An exclusive flock on /tmp/hil-zenoh-<port>.lock, held for a whole demo.

    Checking that a port is free and binding it are seconds apart (the controller binds when
    its recording process starts): two demos started together would both see 7447 free. The
    lock closes that race between demos; the bind check still catches anything else on it.
    """

    def __init__(self, port: int) -> None:
        self.path = Path(tempfile.gettempdir()) / f"hil-zenoh-{port}.lock"
        self._file: Any = None

    def acquire(self) -> bool:
        f = open(self.path, "a+")
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            return False
        self._file = f
        return True

    def release(self) -> None:
        if self._file is not None:
            self._file.close()  # closing drops the lock
            self._file = None


def choose_zenoh_listen(cfg: HilConfig, requested: str | None, warn: Callable[[str], None],
                        claims: list[PortClaim] | None = None) -> str | None:
    """The configured endpoint, or a free loopback port if another run already holds it (or
    claimed it: `claims` receives the PortClaim to hold until the run ends)."""
    if requested:
        return requested
    if not cfg.telemetry.enabled or cfg.telemetry.zenoh_config or not cfg.telemetry.listen:
        return None
    endpoint = cfg.telemetry.listen[0]
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto != "tcp" or not port.isdigit():
        return None
    claim = PortClaim(int(port))
    if claim.acquire() and port_free(host.strip("[]"), int(port)):
        if claims is not None:
            claims.append(claim)
        else:
            claim.release()
        return None
    claim.release()
    alternative = f"tcp/127.0.0.1:{free_port()}"
    warn(f"{endpoint} is in use (another hil run?): telemetry listens on {alternative} instead")
    return alternative


def parse_bus_override(text: str) -> tuple[str, str, str]:
    """'can0=socketcan:vcan0' -> ('can0', 'socketcan', 'vcan0'); 'socketcan:vcan0' applies to the first bus."""
    name, _, rest = text.rpartition("=")
    interface, sep, channel = rest.partition(":")
    if not sep or not interface or not channel:
        raise ValueError(f"--bus {text!r}: expected [BUS=]INTERFACE:CHANNEL, e.g. socketcan:vcan0 or can0=hilbus:/tmp/hub.sock")
    return name, interface, channel


def run_demo(cfg: HilConfig, opts: DemoOptions, *, console: Any = None) -> dict[str, Any]:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    console = console or Console(stderr=True)
    out = run_dir(cfg, opts.out_dir)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    sockets = Path(tempfile.mkdtemp(prefix="hil-", dir="/tmp"))
    children: list[Child] = []
    claims: list[PortClaim] = []  # the telemetry port, held until the run ends
    overrides: dict[str, tuple[str, str]] = {}
    for text in opts.bus_overrides:
        name, interface, channel = parse_bus_override(text)
        overrides[name or cfg.buses[0].name] = (interface, channel)
    from hil.faults import plan_faults
    from hil.pacing import realtime_permitted

    plan = plan_faults(opts.faults, cfg.joint_names)
    priority = opts.priority
    if priority is None:  # a realtime HIL wants its emulated hardware never to wait for a CPU
        priority = DEFAULT_PRIORITY if opts.clock == "realtime" and realtime_permitted() else 0
    emulator_priority = max(0, priority - 10)
    mit_only = all(j.protocol == "mit" for j in cfg.joints)
    plant_priority = emulator_priority + MIT_PLANT_ABOVE_HUB if emulator_priority and mit_only else emulator_priority
    bus_faults = list(plan.hub)
    restore = _terminate_as_error(out)
    try:
        for b in cfg.buses:
            interface, channel = overrides.get(b.name, (b.interface, b.channel))
            if interface == "hilbus" and channel == "auto":
                path = str(sockets / f"{b.name}.sock")
                args = ["--socket", path, "--bitrate", str(b.bitrate),
                        "--timing", "virtual" if opts.clock == "lockstep" else "realtime",
                        "--stats-json", str(out / f"hub-{b.name}.json")]
                if b.fd:
                    args += ["--fd", "--data-bitrate", str(b.data_bitrate)]
                for f in bus_faults:
                    args += ["--fault", f]
                if emulator_priority:
                    args += ["--priority", str(emulator_priority)]
                hub = Child.python(f"hub {b.name}", "virtual_bus.hub", args, log_path=str(logs / f"hub-{b.name}.log"))
                children.append(hub)
                hub.wait_line("READY", HUB_READY_TIMEOUT_S)
                overrides[b.name] = ("hilbus", path)
        bus_args = [a for name, (i, c) in overrides.items() for a in ("--bus", f"{name}={i}:{c}")]
        plant_faults = [a for f in plan.plant for a in ("--fault", f)]
        plant = Child.python("plant", "hil.cli", ["plant", "--config", cfg.path, "--clock", opts.clock,
                                                  "--stats-json", str(out / "plant.json"), *bus_args, *plant_faults,
                                                  "--priority", str(plant_priority)],
                             log_path=str(logs / "plant.log"))
        children.append(plant)
        plant.wait_line("READY", PLANT_READY_TIMEOUT_S)
        listen = choose_zenoh_listen(cfg, opts.zenoh_listen, lambda m: console.print(f"[yellow]warning:[/] {m}"),
                                     claims)
        run_args = ["run", "--config", cfg.path, "--clock", opts.clock, "--duration", str(opts.duration_s),
                    "--out", str(out), "--summary-json", str(out / "controller.json"), "--progress", *bus_args]
        if listen:
            run_args += ["--zenoh-listen", listen]
        for f in plan.controller:
            run_args += ["--fault", f]
        if opts.candump:
            run_args += ["--candump", str(Path(opts.candump).resolve())]
        if priority > 0:
            run_args += ["--priority", str(priority)]
        cpu = opts.cpu
        if cpu is None and priority > 0:  # auto: the loop on the last CPU (measured: 5-12 % -> 0.6-1.4 % missed)
            cpu = default_loop_cpu()
        if cpu is not None:
            run_args += ["--cpu", str(cpu)]
        ctrl = Child.python("controller", "hil.cli", run_args, log_path=str(logs / "controller.log"))
        children.append(ctrl)
        hubs = {f"hub-{c.name.split(' ', 1)[1]}": c.proc.pid for c in children if c.name.startswith("hub ")}
        pids = {"controller": ctrl.proc.pid, "plant": plant.proc.pid, **hubs}
        waits = CpuWaits()  # what each process waited for a CPU (the summary's cpu line)
        waits.watch(pids)
        if opts.on_started is not None:
            opts.on_started(pids)
        total = int(round(opts.duration_s * cfg.controller.rate_hz))
        with Progress(TextColumn(f"[bold]{cfg.robot}[/] {opts.clock}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                      TextColumn("{task.fields[status]}"), TimeRemainingColumn(), console=console, transient=True) as bar:
            task = bar.add_task("run", total=total, status="starting drives")

            def on_line(line: str) -> None:
                if line.startswith("PROGRESS "):
                    done = int(line.split()[1])
                    bar.update(task, completed=done, status=f"cycle {done}")
                    waits.at_cycle(done)
                    if opts.on_cycle is not None:
                        opts.on_cycle(done)
                    injector.at(done / cfg.controller.rate_hz)

            injector = ProcessFaultInjector(plan.process, controller=ctrl, plant=plant, console=console,
                                            hubs=[c for c in children if c.name.startswith("hub ")])
            code = ctrl.stream_lines(on_line)
            injector.cancel()
        if code != 0:
            # the arm outlives its controller: give the drives' own watchdogs time to act before
            # the emulator is stopped, so the recording of the plant shows what they did
            try:
                plant.proc.wait(timeout=WATCHDOG_GRACE_S)
            except subprocess.TimeoutExpired:
                pass
        plant.stop()
        for c in children:
            c.stop()
        summary_path = out / "controller.json"
        if not summary_path.exists():
            if not injector.killed_controller:
                raise DemoError(f"the controller exited with code {code} without a summary{_tail(ctrl)}")
            summary = killed_summary(cfg, out)
        else:
            summary = json.loads(summary_path.read_text())
        if summary["loop"]["cycles"] == 0:
            last = [line for line in ctrl.stderr_text().strip().splitlines() if line.startswith("hil run:")]
            raise DemoError(f"the controller stopped before its first cycle (exit {code}): "
                            f"{last[-1] if last else _tail(ctrl)} (logs: {logs})")
        result = demo_result(cfg, opts, out, summary)
        result["cpu_waits"] = waits.result()
        result["zenoh_listen"] = listen or (cfg.telemetry.listen[0] if cfg.telemetry.listen else None)
        result["realtime"] = {"priority": priority, "emulator_priority": emulator_priority,
                              "plant_priority": plant_priority, "controller_cpu": cpu}
        result["exit_code"] = code
        result["faults"] = list(opts.faults)
        plant_stats = out / "plant.json"
        result["plant"] = json.loads(plant_stats.read_text()) if plant_stats.exists() else None
        if code != 0:
            result["error"] = summary.get("stop_detail") or _tail(ctrl).strip()
        if opts.json_path:
            Path(opts.json_path).write_text(json.dumps(result, indent=2))
        return result
    finally:
        # the controller first: its stop sequence (zero torque, drives disabled, the recording
        # finished) still has its bus and drives; then the plant, then the hubs
        for c in reversed(children):
            c.close()
        for claim in claims:
            claim.release()
        shutil.rmtree(sockets, ignore_errors=True)
        restore()


class DemoError(HilError):
    """A demo child process failed; the message quotes its log."""


class DemoTerminated(HilError):
    """SIGTERM (or SIGHUP) reached the demo: its processes were stopped, controller first."""

    exit_code = 143  # 128 + SIGTERM, as a shell reports a process that SIGTERM ended


def _terminate_as_error(out: Path) -> Callable[[], None]:
    """Make SIGTERM and SIGHUP raise DemoTerminated in the demo's main thread, so that its
    `finally` stops the hub, plant and controller it started (their default action would end
    the demo alone and leave them running); returns what puts the old handlers back. Where
    signals cannot be set (not the main thread), nothing changes."""
    fired = []

    def raise_terminated(signum: int, _frame: object) -> None:
        if fired:  # a second signal must not cut the stopping short
            return
        fired.append(signum)
        raise DemoTerminated(f"{signal.Signals(signum).name}: the demo's processes were stopped, "
                             f"controller first; the run directory is {out}")

    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {sig: signal.signal(sig, raise_terminated) for sig in (signal.SIGTERM, signal.SIGHUP)}

    def restore() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return restore


def _tail(child: Child) -> str:
    lines = child.stderr_text().strip().splitlines()[-15:]
    return (":\n    " + "\n    ".join(lines)) if lines else ""
