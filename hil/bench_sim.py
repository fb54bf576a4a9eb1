"""`hil bench sim`: offline simulation speed as a multiple of real time, per scenario.

A measurement, not a test. Each scenario is simulated ``--repeat`` times under its default
controller (or ``--controller``); the best run is reported (the others measure the machine's
neighbours). The same run splits the time into its two parts, measured separately on the
recorded trajectory: the controller's steps alone and the plant's RK4 sub-steps alone, so a
slow simulation says which half to optimise. The load average is printed beside the numbers
because on a shared 2-vCPU VM it moves them by 2-3x.

Each scenario is run with every plant integrator asked for (default both): "rk4" (ISMC.md's
RK4 on ABA, 40 ABA calls per 1 ms tick, what the plant emulator runs) and "ab4" (same 0.1 ms
sub-step, RK4 start then Adams–Bashforth: 19 calls; accuracy in tests/test_arm.py).

And with every plant backend asked for (default both where the compiled loops are built):
"native" (virtual_bus.arm_native: the sub-steps in compiled code) and "python" (the Python
loops, the baseline measured in the same run; ``speedup_vs_python`` per native row).

Beside each row, the floor of this stack in the same run, plus the controller's steps: for
"python", the integrator's ABA calls per tick at the cost of one bare ``pin.aba`` call (no
Python loop that calls Pinocchio once per evaluation can be faster); for "native", one tick's
compiled hold called bare. ``ceiling_realtime_factor`` is what the simulation would reach if
everything else (the plant's and the simulator's Python around them) cost nothing.
"""
from __future__ import annotations

import argparse
import os
import platform
import time
from typing import Any

import numpy as np
import pinocchio as pin

from controller.base import Measurement
from hil.bench_common import write_json
from hil.plant_main import build_plant, scenario_reference
from hil.scenario import load_scenario
from hil.sim import SimOptions, build_controller, controller_overrides, run_sim
from virtual_bus import arm_native

DEFAULT_SCENARIOS = ("paper2dof", "arm3dof", "arm3dof_load")
DEFAULT_INTEGRATORS = ("rk4", "ab4")
BACKENDS = ("native", "python")


def _machine() -> dict[str, Any]:
    return {"cpus": os.cpu_count(), "python": platform.python_version(), "machine": platform.machine(),
            "loadavg_1m": os.getloadavg()[0]}


def _split(scenario: Any, controller: str | None, result: Any, integrator: str = "rk4",
           native: bool = False) -> tuple[float, float]:
    """(controller-only s, plant-only s) replaying the run's own measurements and torques."""
    s = scenario
    name, overrides = controller_overrides(s, controller, {})
    ctrl = build_controller(s, name, overrides)
    ref = scenario_reference(s)
    plant = build_plant(s, native=native)
    plant.method = integrator
    qs, dqs = [], []
    t0 = time.perf_counter()
    for k in range(result.t.size):  # plant alone, same torques (two state copies per tick included)
        qs.append(plant.q)
        dqs.append(plant.dq)
        plant.advance_to((k + 1) * s.dt, result.tau[k])
    plant_s = time.perf_counter() - t0
    refs = [ref.at(float(t)) for t in result.t]
    state = ctrl.initial_state()
    t0 = time.perf_counter()
    for q, dq, r in zip(qs, dqs, refs):
        _, state = ctrl.step(state, Measurement(q, dq), r, s.dt)
    return time.perf_counter() - t0, plant_s


def aba_calls_per_tick(integrator: str, substeps: int) -> int:
    """ABA evaluations of one held tick (virtual_bus.arm.ArmPlant.advance): four per RK4
    sub-step; AB4 runs RK4 for the first three sub-steps of a hold, then one call each."""
    if integrator == "ab4" and substeps > 3:
        return 4 * 3 + (substeps - 3)
    return 4 * substeps


def bare_aba_us(scenario: Any, calls: int = 20_000) -> float:
    """µs per ``pin.aba`` call on the scenario's plant at its initial state, nothing else in the loop."""
    plant = build_plant(scenario)
    model, data = plant.model.pinocchio_model, plant.model.pinocchio_model.createData()
    q, dq, tau = plant.q, plant.dq, np.zeros(plant.n_joints)
    aba = pin.aba
    t0 = time.perf_counter()
    for _ in range(calls):
        aba(model, data, q, dq, tau)
    return 1e6 * (time.perf_counter() - t0) / calls


def bare_native_hold_us(scenario: Any, integrator: str, holds: int = 2_000) -> float:
    """µs per compiled 1-tick hold (the module's rk4/ab4 called directly, nothing else in the loop)."""
    plant = build_plant(scenario, native=True)
    module = arm_native.select(True, plant.disturbance)
    handle = arm_native.native_model(plant.model.pinocchio_model, module, plant.disturbance)
    run = module.ab4 if integrator == "ab4" else module.rk4
    n_sub = int(np.ceil(scenario.dt / scenario.plant_substep_s - 1e-9))
    q, dq, tau, out = plant.q, plant.dq, np.zeros(plant.n_joints), np.zeros((2, plant.n_joints))
    h = scenario.dt / n_sub
    t0 = time.perf_counter()
    for _ in range(holds):
        run(handle, q, dq, tau, 1.0, h, n_sub, out)
    return 1e6 * (time.perf_counter() - t0) / holds


def bench_sim(scenarios: tuple[str, ...] = DEFAULT_SCENARIOS, controller: str | None = None, duration_s: float = 5.0,
              repeat: int = 2, integrators: tuple[str, ...] = DEFAULT_INTEGRATORS,
              backends: tuple[str, ...] = BACKENDS) -> dict[str, Any]:
    """Rows per (scenario, integrator, backend); "native" is left out where it is not built."""
    unknown = set(backends) - set(BACKENDS)
    if unknown:
        raise ValueError(f"unknown plant backend(s) {', '.join(sorted(unknown))}: choose from {', '.join(BACKENDS)}")
    skipped = [b for b in backends if b == "native" and not arm_native.available()]
    backends = tuple(b for b in backends if b not in skipped)
    rows = []
    for name, integrator, backend in ((n, i, b) for n in scenarios for i in integrators for b in backends):
        s = load_scenario(name)
        native = backend == "native"
        opts = SimOptions(duration_s=duration_s, integrator=integrator, native=native)
        runs = [run_sim(s, controller, {}, opts, metrics=False) for _ in range(repeat)]
        best = min(runs, key=lambda r: r.wall_s)
        ctrl_s, plant_s = _split(s, controller, best, integrator, native)
        simulated = best.t.size * s.dt
        substeps = int(np.ceil(s.dt / s.plant_substep_s - 1e-9))
        calls = aba_calls_per_tick(integrator, substeps)
        aba_us = bare_aba_us(s)
        hold_us = bare_native_hold_us(s, integrator) if native else calls * aba_us
        floor_us = hold_us + 1e6 * ctrl_s / best.t.size
        rows.append({
            "scenario": s.name, "controller": best.controller, "integrator": integrator, "plant_backend": backend,
            "n_joints": s.n_joints,
            "simulated_s": simulated,
            "wall_s": best.wall_s, "wall_s_all": [r.wall_s for r in runs], "realtime_factor": simulated / best.wall_s,
            "controller_us_per_tick": 1e6 * ctrl_s / best.t.size, "plant_us_per_tick": 1e6 * plant_s / best.t.size,
            "substeps_per_tick": substeps, "aba_calls_per_tick": calls, "bare_aba_us": aba_us,
            "bare_hold_us": hold_us, "floor_us_per_tick": floor_us, "ceiling_realtime_factor": 1e6 * s.dt / floor_us,
        })
    _speedups(rows)
    return {"bench": "sim", "machine": _machine(), "duration_s": duration_s, "repeat": repeat, "rows": rows,
            "skipped_backends": skipped}


def _speedups(rows: list[dict[str, Any]]) -> None:
    """speedup_vs_python on each native row that has its python twin in the same run."""
    python = {(r["scenario"], r["integrator"]): r for r in rows if r["plant_backend"] == "python"}
    for r in rows:
        twin = python.get((r["scenario"], r["integrator"]))
        if r["plant_backend"] == "native" and twin is not None:
            r["speedup_vs_python"] = r["realtime_factor"] / twin["realtime_factor"]


def print_report(rep: dict[str, Any]) -> None:
    m = rep["machine"]
    print(f"hil bench sim: {rep['duration_s']:g} s simulated per run, best of {rep['repeat']}; "
          f"{m['cpus']} CPUs, load average {m['loadavg_1m']:.2f}")
    print(f"{'scenario':<14}{'controller':<12}{'plant':<6}{'loops':<8}{'dof':>4}{'x real time':>13}{'wall [s]':>10}"
          f"{'ctrl [us/tick]':>16}{'plant [us/tick]':>17}{'ABA/tick':>10}{'ceiling x':>11}{'vs python':>11}")
    for r in rep["rows"]:
        speedup = f"{r['speedup_vs_python']:.2f}x" if "speedup_vs_python" in r else ""
        print(f"{r['scenario']:<14}{r['controller']:<12}{r.get('integrator', 'rk4'):<6}"
              f"{r.get('plant_backend', 'python'):<8}{r['n_joints']:>4}"
              f"{r['realtime_factor']:>13.2f}{r['wall_s']:>10.2f}"
              f"{r['controller_us_per_tick']:>16.1f}{r['plant_us_per_tick']:>17.1f}"
              f"{r['aba_calls_per_tick']:>10}{r['ceiling_realtime_factor']:>11.1f}{speedup:>11}")
    print("ceiling: the stack's floor in this run plus the controller's steps, nothing else: python = ABA/tick "
          "bare pin.aba calls, native = the compiled hold called bare")
    if rep.get("skipped_backends"):
        print("native: not built here (no C++17 compiler when the package was installed): python loops only")


def _cmd(args: argparse.Namespace) -> int:
    scenarios = tuple(x.strip() for x in args.scenarios.split(",") if x.strip())
    integrators = tuple(x.strip() for x in args.integrators.split(",") if x.strip())
    backends = tuple(x.strip() for x in args.backends.split(",") if x.strip())
    rep = bench_sim(scenarios, args.controller, args.duration, args.repeat, integrators, backends)
    print_report(rep)
    write_json(args.json, rep)
    return 0


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    """Add `sim` to `hil bench`."""
    p = bench_subparsers.add_parser("sim", help="offline simulation speed as a multiple of real time, per scenario")
    p.add_argument("--scenarios", default=",".join(DEFAULT_SCENARIOS), help="comma-separated (default: %(default)s)")
    p.add_argument("--controller", default=None, help="registry name (default: each scenario's)")
    p.add_argument("--duration", type=float, default=5.0, help="simulated seconds per run (default %(default)s)")
    p.add_argument("--repeat", type=int, default=2, help="runs per scenario, best reported (default %(default)s)")
    p.add_argument("--integrators", default=",".join(DEFAULT_INTEGRATORS),
                   help="plant integrators to time, comma-separated (default: %(default)s)")
    p.add_argument("--backends", default=",".join(BACKENDS),
                   help="plant loops to time, comma-separated (default: %(default)s; native where built)")
    p.add_argument("--json", default=None, help="write the report here")
    p.set_defaults(func=_cmd)
