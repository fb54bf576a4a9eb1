"""`hil report RUN.mcap --out DIR`: PNG plots and a markdown summary of one recorded run.

Reads the run window by window with hil.readback_stream (so a truncated recording still
reports, and says so, and a long run is never held whole: only the cycle fields the report uses
are kept, ≈ 170 bytes per cycle for 3 joints, and the frames are binned as they come,
hil.report_bus), plots with matplotlib's object API (``Figure``, no pyplot global state, no
display needed), and computes per-joint metrics with controller.metrics.compute_metrics (the
same numbers as ``hil demo --json``). Bus load uses the bus bit rate from the run's config when
it can be found, else ``--bitrate``, else 1 Mbit/s, and the summary says which.
"""
from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import HilError
from hil.report_bus import frame_seconds
from hil.report_read import REPORT_FIELDS, ReportRun, read_for_report
from hil.stats import quota_hint, schedule_stalls
from hil.telemetry import LogLevel

__all__ = ["PLOTS", "REPORT_FIELDS", "ReportRun", "frame_seconds", "make_report", "read_for_report"]

DEFAULT_STEADY_AFTER_S = 2.0
#: At most this many points per plotted line (a stride, not a resampling: each point is a real cycle).
MAX_PLOT_POINTS = 20_000
PERCENTILES = (50, 90, 99, 99.9)
PLOTS = {"tracking_error": "tracking_error.png", "torque": "torque.png", "gain": "gain.png",
         "lateness": "lateness.png", "bus_load": "bus_load.png"}


def timing_stats(rec: ReportRun) -> dict[str, dict[str, float]]:
    """Percentiles [µs] of wake-up lateness, I/O and compute time over every recorded cycle."""
    c = rec.cycles
    out = {}
    for field in ("late_ns", "io_ns", "compute_ns"):
        v = c[field].astype(float) / 1e3
        out[field] = {f"p{p:g}": float(np.percentile(v, p)) for p in PERCENTILES} | {"max": float(v.max())}
    return out


def _stride(n: int) -> int:
    return max(1, int(math.ceil(n / MAX_PLOT_POINTS)))


def _joint_plot(path: Path, t: np.ndarray, series: dict[str, np.ndarray], names: list[str], ylabel: str,
                title: str) -> None:
    from matplotlib.figure import Figure

    n = len(names)
    fig = Figure(figsize=(10, 2.2 * n + 0.8), layout="constrained")
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    step = _stride(len(t))
    for j, ax in enumerate(axes):
        for label, values in series.items():
            ax.plot(t[::step], values[::step, j], label=label, linewidth=0.8)
        ax.set_ylabel(f"{names[j]}\n{ylabel}")
        ax.grid(True, alpha=0.3)
        if len(series) > 1:
            ax.legend(loc="upper right", fontsize="small")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    fig.savefig(path, dpi=100)


def _plots(out: Path, rec: ReportRun, load: dict[str, Any]) -> dict[str, str]:
    from matplotlib.figure import Figure

    c, names = rec.cycles, rec.joint_names
    t = c["t"]
    _joint_plot(out / PLOTS["tracking_error"], t, {"e = q − q_d": c["e"]}, names, "[rad]", "tracking error")
    _joint_plot(out / PLOTS["torque"], t, {"τ cmd (sent)": c["tau_cmd"], "τ ctrl (asked)": c["tau_ctrl"],
                                           "τ measured": c["tau_meas"]}, names, "[N·m]", "joint torque")
    _joint_plot(out / PLOTS["gain"], t, {"K": c["k"]}, names, "K", "switching gain K"
                + (" (this controller has none)" if np.isnan(c["k"]).all() else ""))
    fig = Figure(figsize=(8, 4), layout="constrained")
    ax = fig.subplots()
    late_us = c["late_ns"].astype(float) / 1e3
    ax.hist(late_us, bins=100, log=True)
    for p, style in ((50, "--"), (99, ":")):
        v = float(np.percentile(late_us, p))
        ax.axvline(v, color="k", linestyle=style, linewidth=0.8, label=f"p{p} = {v:.1f} µs")
    ax.legend(loc="upper right")
    ax.set_xlabel("wake-up lateness [µs]")
    ax.set_ylabel("cycles")
    ax.set_title(f"loop lateness ({len(late_us)} cycles, {int(c['overrun'].sum())} overruns)")
    fig.savefig(out / PLOTS["lateness"], dpi=100)
    fig = Figure(figsize=(10, 3.5), layout="constrained")
    ax = fig.subplots()
    centres = load["edges"][:-1] + load["bin_s"] / 2
    for name, b in load["buses"].items():
        ax.step(centres, b["load"] * 100, where="mid", label=f"{name} (mean {b['mean'] * 100:.1f} %)")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"load [%] per {load['bin_s'] * 1e3:g} ms")
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right")
    ax.set_title("bus load (bit time of recorded frames / bin)")
    fig.savefig(out / PLOTS["bus_load"], dpi=100)
    return dict(PLOTS)


def _cell(v: Any, spec: str = ".6g") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    if isinstance(v, float):
        return format(v, spec)
    return str(v).replace("|", "\\|").replace("\n", " ")


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_cell(v) for v in row) + " |" for row in rows]
    return lines + [""]


METRIC_COLUMNS = ("rms_err_ss", "max_err_ss", "max_err", "settle_time", "tv_per_s", "u_rms", "u_max",
                  "K_mean_ss", "K_max")


def make_report(recording: str | os.PathLike[str], out_dir: str | os.PathLike[str], *, bitrate: float | None = None,
                steady_after_s: float | None = None, bin_s: float = 0.1) -> dict[str, Any]:
    """Write report.md, report.json and the PNGs of PLOTS into out_dir; return what was written.

    :raises HilError: the recording cannot be read or has fewer than 2 complete cycles.
    """
    if bin_s <= 0:
        raise HilError(f"--bin: {bin_s} must be > 0 seconds")
    rec, cfg, rate_source = read_for_report(recording, bitrate, bin_s)
    if len(rec.cycles) < 2:
        raise HilError(f"{rec.path}: only {len(rec.cycles)} complete cycle(s) recorded; nothing to report")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    run = rec.metadata.get("hil.run", {})
    if steady_after_s is None:
        steady_after_s = cfg.scenario.steady_after_s if cfg is not None else DEFAULT_STEADY_AFTER_S
    load = rec.load
    timing = timing_stats(rec)
    c = rec.cycles
    try:
        from controller.metrics import compute_metrics

        metrics: dict[str, Any] | None = compute_metrics(c["t"], c["e"], c["tau_cmd"], c["k"],
                                                         steady_after_s=steady_after_s)
    except ImportError:
        metrics = None
    plots = _plots(out, rec, load)

    started = int(c["stamp_ns"][0])
    md = [f"# Run report: {rec.robot}", "", f"Recording: `{rec.path}`", ""]
    info = [("robot", rec.robot), ("scenario", run.get("scenario")), ("controller", run.get("controller")),
            ("clock", run.get("clock")), ("rate [Hz]", run.get("rate_hz")), ("config", run.get("config")),
            ("joints", ", ".join(rec.joint_names)), ("buses", ", ".join(rec.bus_names)),
            ("cycles", len(c)), ("seq", f"{int(c['seq'][0])} … {int(c['seq'][-1])}"),
            ("duration [s]", float(c["t"][-1] - c["t"][0])), ("started (unix ns)", started),
            ("complete file", "yes" if rec.complete else f"no (truncated: {rec.error or 'no footer'})"),
            ("gaps", ", ".join(f"{s}+{n}" for s, n in rec.gaps()) or "none"),
            ("torque-limited cycles", int(((c["flags"] & 0x02) != 0).sum())),
            ("hil version", rec.metadata.get("hil.versions", {}).get("hil"))]
    md += ["## Run", ""] + _table(("field", "value"), info)
    if metrics is not None:
        md += [f"## Per-joint metrics (steady state after {steady_after_s:g} s)", ""]
        md += _table(("joint", *METRIC_COLUMNS),
                     [(name, *(metrics[m][j] if isinstance(metrics[m], list) else metrics[m] for m in METRIC_COLUMNS))
                      for j, name in enumerate(rec.joint_names)])
    else:
        md += ["## Per-joint metrics", "", "controller.metrics is not available in this installation.", ""]
    md += ["## Loop timing [µs]", ""]
    md += _table(("quantity", *(f"p{p:g}" for p in PERCENTILES), "max"),
                 [(field.removesuffix("_ns"), *timing[field].values()) for field in timing])
    line = f"Overruns: {int(c['overrun'].sum())} · cycles with missing feedback: {int((c['missing'] > 0).sum())}"
    stalls = schedule_stalls(c["t"], float(run["rate_hz"]), c["stamp_ns"]) if "rate_hz" in run else None
    if stalls is not None and stalls["skipped"]:
        line += (f" · deadlines skipped in {stalls['stalls']} stall(s) of the loop: {stalls['skipped']} (the "
                 f"longest {stalls['longest_s'] * 1e3:g} ms, before t = {stalls['longest_at_s']:.3f} s)")
    md += [line, ""]
    if (hint := quota_hint(stalls)) is not None:
        md += [f"Stalls: {hint}.", ""]
    md += [f"## Bus load (bit rate: {rate_source})", ""]
    md += _table(("bus", "bitrate [bit/s]", "mean load [%]", f"max load per {bin_s * 1e3:g} ms [%]", "frames tx",
                  "frames rx"),
                 [(name, int(b["bitrate"]), b["mean"] * 100, float(b["load"].max()) * 100, b["frames_tx"], b["frames_rx"])
                  for name, b in load["buses"].items()])
    md += [f"## Events ({len(rec.events)})", ""]
    md += _table(("t [s]", "level", "name", "message"),
                 [((int(e["stamp_ns"]) - started) / 1e9, LogLevel(int(e["level"])).name, e["name"], e["message"])
                  for e in rec.events])
    md += ["## Plots", ""] + [f"![{k}]({v})" for k, v in plots.items()] + [""]
    summary = out / "report.md"
    summary.write_text("\n".join(md))
    result = {"summary": str(summary), "plots": {k: str(out / v) for k, v in plots.items()}, "metrics": metrics,
              "timing_us": timing, "steady_after_s": steady_after_s, "bitrate_source": rate_source,
              "bus": {n: {k: v for k, v in b.items() if k != "load"} for n, b in load["buses"].items()},
              "cycles": len(c), "events": len(rec.events), "complete": rec.complete, "stalls": stalls}
    (out / "report.json").write_text(json.dumps(result, indent=2, default=float))
    return result
