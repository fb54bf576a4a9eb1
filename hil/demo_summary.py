"""What `hil demo` reports: per-joint metrics and loop, bus, recording and telemetry numbers,
read back from the run's recording (every part of it, window by window: hil.report_read, so a
long demo is never held whole) and the children's own summaries."""
from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hil.config import HilConfig
from hil.cpu_waits import waits_text
from hil.stats import quota_hint, schedule_stalls

if TYPE_CHECKING:
    from hil.demo import DemoOptions


def killed_summary(cfg: HilConfig, out: Path) -> dict[str, Any]:
    """What can be said of a controller killed -9: its recording, read up to the last chunk."""
    from hil.report_read import read_for_report

    rec, _, _ = read_for_report(out / "run.mcap", None, 1.0)  # every part, the last one up to its last chunk
    c = rec.cycles
    late_us = c["late_ns"] / 1000.0 if c.size else np.zeros(1)
    return {
        "stop_reason": "KILLED", "stop_detail": "the controller was killed (SIGKILL)",
        "loop": {"rate_hz": cfg.controller.rate_hz, "cycles": int(c.size),
                 "late_us_p50": float(np.percentile(late_us, 50)), "late_us_p99": float(np.percentile(late_us, 99)),
                 "late_us_max": float(late_us.max()), "missed": int(c["overrun"].sum()) if c.size else 0,
                 "compute_us_p50": float(np.percentile(c["compute_ns"], 50) / 1000.0) if c.size else 0.0,
                 "missing_frames": int(c["missing"].sum()) if c.size else 0},
        "bus": {"load": float("nan"), "frames_tx": sum(b["frames_tx"] for b in rec.load["buses"].values()),
                "frames_rx": sum(b["frames_rx"] for b in rec.load["buses"].values())},
        "recording": str(out / "run.mcap"), "recording_complete": rec.complete,
        "telemetry": None,
    }


def demo_result(cfg: HilConfig, opts: DemoOptions, out: Path, summary: dict[str, Any]) -> dict[str, Any]:
    """The --json object: per-joint metrics from the recording, loop, bus, recording, telemetry."""
    from controller.metrics import compute_metrics
    from hil.report_read import read_for_report

    joints: list[dict[str, Any]] = []
    recording = summary.get("recording")
    # the scenario's steady window (t > 2 s) does not exist in a short run: use its second half
    steady_after = cfg.scenario.steady_after_s
    if opts.duration_s < steady_after + 0.5:
        steady_after = opts.duration_s / 2
    metrics: dict[str, Any] = {}
    rec = read_for_report(recording, None, 1.0)[0] if recording and Path(recording).exists() else None
    if rec is not None and rec.cycles.size >= 2:
        c = rec.cycles
        metrics = compute_metrics(c["t"], c["e"], c["tau_cmd"], c["k"], steady_after_s=steady_after)
        for i, name in enumerate(cfg.joint_names):
            joints.append({"name": name, "rms_err_ss": metrics["rms_err_ss"][i], "max_err_ss": metrics["max_err_ss"][i],
                           "tv_per_s": metrics["tv_per_s"][i], "K_mean_ss": metrics["K_mean_ss"][i]})
    stalls = schedule_stalls(rec.cycles["t"], cfg.controller.rate_hz, rec.cycles["stamp_ns"]) \
        if rec is not None and rec.cycles.size else None
    loop = summary["loop"]
    bus = dict(summary["bus"])
    hub_loads = []
    hub_faults: dict[str, dict[str, int]] = {}
    answers: dict[str, dict[str, int]] = {}  # frames sent with a ready time (the emulated drives')
    for b in cfg.buses:
        hub_stats = out / f"hub-{b.name}.json"
        if hub_stats.exists():
            stats = json.loads(hub_stats.read_text())
            if stats.get("fault_config"):
                hub_faults[b.name] = dict(stats.get("faults", {}))
            if "load" in stats and stats.get("timing") == "realtime":  # a virtual clock is always busy
                hub_loads.append(stats["load"])
                stamped = sum(c.get("ready_stamped", 0) for c in stats.get("clients", ()))
                if stamped:
                    clients = stats.get("clients", ())
                    answers[b.name] = {"stamped": stamped, "late": sum(c.get("ready_late", 0) for c in clients),
                                       "idle": sum(c.get("ready_idle", 0) for c in clients),
                                       "idle_s": sum(c.get("ready_idle_s", 0.0) for c in clients)}
    return {
        "robot": cfg.robot,
        "scenario": cfg.scenario.name,
        "controller": cfg.controller.name,
        "clock": opts.clock,
        "joints": joints,
        "steady_after_s": steady_after,
        "metrics": metrics,
        "loop": {k: loop[k] for k in ("rate_hz", "cycles", "late_us_p50", "late_us_p99", "late_us_max", "missed")}
        | {"compute_us_p50": loop["compute_us_p50"], "missing_frames": loop["missing_frames"],
           "computed_before_sync": loop.get("computed_before_sync", 0)},
        "bus": {"load": bus["load"], "loads": bus.get("loads"), "frames_tx": bus["frames_tx"], "frames_rx": bus["frames_rx"],
                "hub_load": hub_loads or None, "counters": bus.get("counters"),
                "injected": hub_faults or None, "answers": answers or None},
        "stalls": stalls,
        "recording": recording,
        "recording_parts": rec.parts if rec is not None else [],
        "recording_cycles": int(rec.cycles.size) if rec is not None else 0,
        "telemetry": summary.get("telemetry"),
        "stop_reason": summary.get("stop_reason"),
        "stop_detail": summary.get("stop_detail"),
        "recording_complete": summary.get("recording_complete", True),
    }


def print_summary(result: dict[str, Any], console: Any) -> None:
    from rich.table import Table

    table = Table(title=f"{result['robot']} · {result['scenario']} · {result['controller']} · {result['clock']}")
    for col in ("joint", "rms err ss [rad]", "max err ss [rad]", "TV [N·m/s]", "K mean ss"):
        table.add_column(col, justify="right")
    for j in result["joints"]:
        table.add_row(j["name"], f"{j['rms_err_ss']:.4f}", f"{j['max_err_ss']:.4f}", f"{j['tv_per_s']:.2f}",
                      f"{j['K_mean_ss']:.2f}")
    console.print(table)
    lp, bus = result["loop"], result["bus"]
    console.print(f"loop   {lp['cycles']} cycles at {lp['rate_hz']:g} Hz · wake late p50 {lp['late_us_p50']:.0f} µs, "
                  f"p99 {lp['late_us_p99']:.0f} µs, max {lp['late_us_max']:.0f} µs · missed {lp['missed']} · "
                  f"missing frames {lp['missing_frames']} · compute p50 {lp['compute_us_p50']:.0f} µs"
                  + (f", {lp['computed_before_sync'] / lp['cycles']:.1%} before the SYNC"
                     if lp.get("computed_before_sync") and lp["cycles"] else ""))
    stalls = result.get("stalls")
    if stalls and stalls["skipped"]:
        console.print(f"gaps   {stalls['skipped']} deadline(s) skipped in {stalls['stalls']} stall(s) of the loop, the "
                      f"longest {stalls['longest_s'] * 1e3:g} ms (before t = {stalls['longest_at_s']:.3f} s); "
                      "the schedule was kept")
        if (hint := quota_hint(stalls)) is not None:
            console.print(f"       {hint}")
    console.print(f"bus    load {bus['load'] * 100:.1f} % · {bus['frames_tx']} frames sent, {bus['frames_rx']} received")
    for name, a in (bus.get("answers") or {}).items():
        if a.get("idle"):  # late on an idle wire: the plant's latency, not the model, placed them
            console.print(f"       {name}: {a['idle']} of {a['stamped']} emulated answers came late to an idle wire "
                          f"({a['idle_s'] * 1e3:.1f} ms of wire time in all): there the plant emulator's own latency "
                          f"set their place on the wire ({a['late']} came more than a frame time after their "
                          "modelled turnaround)")
    for name, c in (bus.get("counters") or {}).items():
        if held := (c.get("extra") or {}).get("commands_held"):  # MIT: drivers.mit.accounting; CiA: Cia402Bus
            console.print(f"       {name}: {held} command(s) held back while the loop was behind its schedule: those "
                          "joints kept their last command a period more and the wire caught up")
    plant = result.get("plant") or {}
    if "plant_backend" in plant:  # the emulated arm's integration (absent on real drives)
        console.print(f"plant  {plant['integrator'].upper()} at {plant['substep_s'] * 1e3:g} ms on its "
                      f"{plant['plant_backend']} loops · {plant['plant_time_s']:.2f} s of arm time")
    if result.get("clock") == "realtime" and (text := waits_text(result.get("cpu_waits"))):
        console.print(f"cpu    {text}")  # hil.cpu_waits: from cycle 100 to the last progress line
    parts = len(result.get("recording_parts") or ())
    more = f" and {parts - 1} more part(s) (hil.recording_parts)" if parts > 1 else ""
    console.print(f"record {result['recording']}{more}")
    if result.get("telemetry"):
        default = result.get("zenoh_listen") in (None, "tcp/127.0.0.1:7447")
        watch = "uv run hil monitor" + ("" if default else f" --connect {result['zenoh_listen']}")
        console.print(f"zenoh  {result['telemetry']}/**  (watch with: {watch})")
    if result.get("exit_code"):
        console.print(f"[red]stopped: {result.get('stop_reason')}: {result.get('error', '')}[/]")
