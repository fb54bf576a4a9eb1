"""`hil bench controller`: one control step per controller at 3, 6 and 7 DOF, against the raw
Pinocchio calls measured in the same run (a measurement, not a test).

The 3-DOF model is the shipped arm3dof (with the scenario's model mismatch). example-robot-data
(UR5, Panda) is not a dependency, so the 6- and 7-DOF models come from :func:`serial_chain_urdf`,
a generator of plausible serial arms (UR-like axes z y y z y z; Panda-like z y z y z y z, masses
and lengths shrinking toward the tool). Step cost depends on the DOF and the joint types, not
on the exact geometry, so this measures what a UR5 or a Panda would cost.

Baselines per DOF: ``computeAllTerms`` (M, C·q̇, g, Jacobians, energies: more than any law
needs), ``rnea`` (one inverse-dynamics pass) and ``crba + computeCoriolisMatrix +
computeGeneralizedGravity`` (exactly the three calls the sliding-mode laws make). The ratio
step / those three calls is the Python overhead of the law itself.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from controller.base import Measurement, Reference
from controller.model import RobotModel
from controller.registry import CONTROLLERS, make_controller
from hil.bench_common import write_json
from hil.scenario import load_scenario

DOFS = (3, 6, 7)
AXES = {6: "zyyzyz", 7: "zyzyzyz"}
_AXIS = {"x": "1 0 0", "y": "0 1 0", "z": "0 0 1"}


def serial_chain_urdf(n: int, axes: str | None = None) -> str:
    """URDF text of an n-joint serial arm: link i has length 0.4·0.85^i m along x (z for the first),
    mass 4·0.8^i kg, COM at mid-link, rod-like inertia; revolute joints about ``axes``."""
    axes = axes or AXES.get(n) or ("zy" * n)[:n]
    parts = ['<?xml version="1.0"?>', f'<robot name="chain{n}">', '  <link name="base_link"/>']
    parent, offset = "base_link", "0 0 0"
    for i in range(n):
        length, mass = 0.4 * 0.85**i, 4.0 * 0.8**i
        com = f"0 0 {length / 2}" if i == 0 else f"{length / 2} 0 0"
        rod = mass * length**2 / 12.0
        thin = max(mass * 0.03**2 / 2.0, 1e-5)
        ixx, iyy, izz = (rod, rod, thin) if i == 0 else (thin, rod, rod)
        parts += [
            f'  <link name="link{i + 1}">',
            f'    <inertial><origin xyz="{com}"/><mass value="{mass:.6g}"/>'
            f'<inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/></inertial>',
            "  </link>",
            f'  <joint name="joint{i + 1}" type="revolute"><parent link="{parent}"/><child link="link{i + 1}"/>',
            f'    <origin xyz="{offset}"/><axis xyz="{_AXIS[axes[i]]}"/>',
            '    <limit lower="-3.14159" upper="3.14159" effort="150" velocity="10"/></joint>',
        ]
        parent = f"link{i + 1}"
        offset = f"0 0 {length}" if i == 0 else f"{length} 0 0"
    parts.append("</robot>")
    return "\n".join(parts) + "\n"


def _models(work: Path) -> dict[int, RobotModel]:
    s = load_scenario("arm3dof")
    models = {3: RobotModel.from_urdf(s.model_urdf, mass_scale=s.model_mass_scale)}
    for n in DOFS:
        if n != 3:
            path = work / f"chain{n}.urdf"
            path.write_text(serial_chain_urdf(n))
            models[n] = RobotModel.from_urdf(path)
    return models


def _time_per_call(fn: Callable[[int], Any], calls: int, repeat: int) -> float:
    """Best-of-``repeat`` mean time per call [µs]; fn(i) uses sample i % len(samples)."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter_ns()
        for i in range(calls):
            fn(i)
        best = min(best, (time.perf_counter_ns() - t0) / calls / 1e3)
    return best


def bench_controller(controllers: tuple[str, ...] = tuple(CONTROLLERS), calls: int = 2000, repeat: int = 3) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp:
        models = _models(Path(tmp))
        rows: list[dict[str, Any]] = []
        for n, model in models.items():
            samples = 64
            q = rng.uniform(-2.0, 2.0, (samples, n))
            dq = rng.uniform(-1.0, 1.0, (samples, n))
            ddq = rng.uniform(-1.0, 1.0, (samples, n))
            meas = [Measurement(q[i], dq[i]) for i in range(samples)]
            refs = [Reference(q[i] + 0.01, dq[i], ddq[i]) for i in range(samples)]
            pm, pd = model.pinocchio_model, model.pinocchio_model.createData()
            row: dict[str, Any] = {"dof": n, "model": Path(model.source).name, "us": {}}
            row["us"]["computeAllTerms"] = _time_per_call(
                lambda i: pin.computeAllTerms(pm, pd, q[i % samples], dq[i % samples]), calls, repeat)
            row["us"]["rnea"] = _time_per_call(
                lambda i: pin.rnea(pm, pd, q[i % samples], dq[i % samples], ddq[i % samples]), calls, repeat)
            row["us"]["M+C+g (3 calls)"] = _time_per_call(
                lambda i: model.dynamics(q[i % samples], dq[i % samples]), calls, repeat)
            for name in controllers:
                ctrl = make_controller(name, model, 1e-3)
                state = [ctrl.initial_state()]

                def step(i: int, ctrl: Any = ctrl, state: list = state) -> None:
                    _, state[0] = ctrl.step(state[0], meas[i % samples], refs[i % samples], 1e-3)

                row["us"][name] = _time_per_call(step, calls, repeat)
            rows.append(row)
    return {"bench": "controller", "calls": calls, "repeat": repeat, "cpus": os.cpu_count(),
            "loadavg_1m": os.getloadavg()[0], "rows": rows}


def print_report(rep: dict[str, Any]) -> None:
    print(f"hil bench controller: µs per call, best of {rep['repeat']} x {rep['calls']} calls, "
          f"load average {rep['loadavg_1m']:.2f}")
    names = list(rep["rows"][0]["us"])
    print(f"{'':<18}" + "".join(f"{r['dof']:>8} DOF" for r in rep["rows"]) + "   step / (M+C+g) at each DOF")
    for name in names:
        vals = [r["us"][name] for r in rep["rows"]]
        ratios = [r["us"][name] / r["us"]["M+C+g (3 calls)"] for r in rep["rows"]]
        print(f"{name:<18}" + "".join(f"{v:>12.1f}" for v in vals) + "   " + " ".join(f"{x:5.2f}" for x in ratios))


def _cmd(args: argparse.Namespace) -> int:
    names = tuple(x.strip() for x in args.controllers.split(",")) if args.controllers else tuple(CONTROLLERS)
    rep = bench_controller(names, args.calls, args.repeat)
    print_report(rep)
    write_json(args.json, rep)
    return 0


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    """Add `controller` to `hil bench`."""
    p = bench_subparsers.add_parser("controller", help="step time per controller at 3/6/7 DOF vs raw Pinocchio calls")
    p.add_argument("--controllers", default=None, help="comma-separated registry names (default: all)")
    p.add_argument("--calls", type=int, default=2000, help="calls per measurement (default %(default)s)")
    p.add_argument("--repeat", type=int, default=3, help="measurements, best kept (default %(default)s)")
    p.add_argument("--json", default=None, help="write the report here")
    p.set_defaults(func=_cmd)
