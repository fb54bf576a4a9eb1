"""`hil compare`: several controllers on one scenario, in parallel, one table, one JSON, plots.

Every entry runs the same :func:`hil.sim.run_sim` (same plant, model error and disturbance)
in its own process (concurrent.futures.ProcessPoolExecutor, one worker per core), so a
comparison of seven 10 s runs takes about as long as the slowest few.

An entry is a registry name (``ismc``) or a name with its own settings in parentheses,
separated by ';' (``ismc(delta=0.003)``, ``ismc(K0=5,5,3;lambda=8)``): that is how the
paper's δ = 0.01 vs 0.003 comparison is one command.
"""
from __future__ import annotations

import json
import math
import multiprocessing
import os
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controller.registry import CONTROLLERS
from hil.scenario import Scenario, load_scenario
from hil.sim import Override, SimError, SimOptions, SimResult, json_safe, parse_sets, run_sim

#: The issue's target for the default controller on arm3dof_load (checked per joint).
TARGET = {"rms_err_ss": 0.01, "tv_per_s": 10.0, "settle_time": 1.0}


@dataclass(frozen=True)
class Entry:
    """One row of a comparison: a label, a registry name and its overrides."""

    label: str
    name: str
    overrides: Mapping[str, Override] = field(default_factory=dict)


def split_entries(text: str) -> list[str]:
    """Split 'a,b(x=1,2;y=3),c' on the commas outside parentheses."""
    parts, depth, current = [], 0, []
    for ch in text:
        if ch == "(":
            depth += 1
        elif ch == ")":
            depth -= 1
            if depth < 0:
                raise SimError(f"--controllers {text!r}: unbalanced ')'")
        if ch == "," and depth == 0:
            parts.append("".join(current))
            current = []
        else:
            current.append(ch)
    if depth != 0:
        raise SimError(f"--controllers {text!r}: unbalanced '('")
    parts.append("".join(current))
    return [p.strip() for p in parts if p.strip()]


def parse_entry(text: str) -> Entry:
    """'ismc' or 'ismc(delta=0.003;K0=4)'.

    :raises SimError: unknown controller name or malformed settings.
    """
    name, paren, rest = text.partition("(")
    name = name.strip()
    if name not in CONTROLLERS:
        raise SimError(f"--controllers: unknown controller {name!r}; known: {', '.join(CONTROLLERS)}")
    if not paren:
        return Entry(label=name, name=name)
    if not rest.endswith(")"):
        raise SimError(f"--controllers {text!r}: settings must end with ')'")
    settings = [s for s in rest[:-1].split(";") if s.strip()]
    return Entry(label=text.replace(" ", ""), name=name, overrides=parse_sets(settings))


def parse_entries(text: str | None) -> list[Entry]:
    """Entries from --controllers (None: every registered controller)."""
    if text is None:
        return [Entry(label=name, name=name) for name in CONTROLLERS]
    entries = [parse_entry(part) for part in split_entries(text)]
    if not entries:
        raise SimError("--controllers: no controller given")
    labels = [e.label for e in entries]
    if len(set(labels)) != len(labels):
        raise SimError(f"--controllers: an entry is listed twice ({', '.join(labels)})")
    return entries


def _run(scenario: Scenario, entry: Entry, options: SimOptions) -> SimResult:
    return run_sim(scenario, entry.name, entry.overrides, options, label=entry.label)


def run_entries(scenario: Scenario, entries: Sequence[Entry], options: SimOptions, workers: int | None = None) -> list[SimResult]:
    """Run every entry (in entry order); ``workers`` = 1 runs in this process.

    Controllers are built once here first, so a bad parameter fails before any work starts.
    """
    from hil.sim import build_controller, controller_overrides

    for entry in entries:
        build_controller(scenario, *controller_overrides(scenario, entry.name, entry.overrides))
    n_workers = max(1, min(len(entries), workers or os.cpu_count() or 1))
    if n_workers == 1:
        return [_run(scenario, entry, options) for entry in entries]
    # spawn: workers start clean (no inherited threads or Pinocchio data), same code path as a CLI run
    with ProcessPoolExecutor(max_workers=n_workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_run, scenario, entry, options) for entry in entries]
        return [f.result() for f in futures]


# --- output ----------------------------------------------------------------------------------


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    if isinstance(value, list):
        return " / ".join(_fmt(v, digits) for v in value)
    x = float(value)
    if x == 0.0:
        return "0"
    if abs(x) >= 1000 or abs(x) < 10 ** -(digits):
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}"


def meets_target(metrics: Mapping[str, Any]) -> bool:
    """TARGET on every joint (settled within 1 s, steady RMS ≤ 0.01 rad, TV ≤ 10 N·m/s)."""
    try:
        settle = float(metrics["settle_time"])
        return (math.isfinite(settle) and settle <= TARGET["settle_time"]
                and all(x <= TARGET["rms_err_ss"] for x in metrics["rms_err_ss"])
                and all(x <= TARGET["tv_per_s"] for x in metrics["tv_per_s"]))
    except (KeyError, TypeError, ValueError):
        return False


TABLE_COLUMNS = (
    ("rms_err_ss", "rms e (t>2s) [rad]"), ("max_err_ss", "max e (t>2s) [rad]"), ("settle_time", "settle [s]"),
    ("tv_per_s", "TV τ [N·m/s]"), ("hf_ratio", "HF share >50 Hz"), ("u_max", "max τ [N·m]"),
    ("K_start", "K start"), ("K_max", "K max"), ("K_mean_last", "K last 0.5 s"),
)


def markdown_table(results: Sequence[SimResult]) -> str:
    """One row per controller; per-joint values joined by ' / '."""
    head = ["controller", *(title for _, title in TABLE_COLUMNS), "target"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        cells = [f"`{r.label}`" + (" (failed)" if r.failure else "")]
        cells += [_fmt(r.metrics.get(key)) for key, _ in TABLE_COLUMNS]
        cells.append("yes" if meets_target(r.metrics) and not r.failure else "no")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_outputs(scenario: Scenario, results: Sequence[SimResult], out_dir: str | Path, options: SimOptions) -> dict[str, Path]:
    """compare.md, compare.json, errors.png, torque_zoom.png, gain.png in ``out_dir``."""
    from hil.plots import plot_all

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    duration = options.duration_s or scenario.duration_s
    md = out / "compare.md"
    md.write_text(
        f"# {scenario.name}: controller comparison ({duration:g} s, {scenario.rate_hz:g} Hz)\n\n"
        f"{scenario.description}\n\nPer-joint values are joint 1 / joint 2 / ...; TV and HF share over t > "
        f"{scenario.steady_after_s:g} s. target: settle ≤ {TARGET['settle_time']:g} s, rms ≤ "
        f"{TARGET['rms_err_ss']:g} rad and TV ≤ {TARGET['tv_per_s']:g} N·m/s on every joint.\n\n"
        + markdown_table(results)
    )
    js = out / "compare.json"
    js.write_text(json.dumps(json_safe({
        "scenario": scenario.name, "duration_s": duration, "rate_hz": scenario.rate_hz,
        "results": [r.to_json() | {"meets_target": meets_target(r.metrics)} for r in results],
    }), indent=1))
    errors, zoom, gain = plot_all(results, out)
    return {"markdown": md, "json": js, "errors": errors, "torque_zoom": zoom, "gain": gain}


def run_compare(scenario: Scenario | str, entries: Sequence[Entry] | None = None, options: SimOptions | None = None,
                out_dir: str | Path = "compare", workers: int | None = None) -> tuple[list[SimResult], dict[str, Path]]:
    """Run and write everything; returns the results and the written paths."""
    s = load_scenario(scenario) if isinstance(scenario, str) else scenario
    opts = options or SimOptions()
    results = run_entries(s, entries or parse_entries(None), opts, workers)
    return results, write_outputs(s, results, out_dir, opts)
