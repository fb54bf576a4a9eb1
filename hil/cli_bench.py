"""`hil bench ...`: measurements with their baselines taken in the same run (never timed tests).

loop and bus live here; sim, controller and soak come from their owners' modules when those
exist (each defines `register_bench(bench_subparsers)`), so a missing one just is not listed.
"""
from __future__ import annotations

import importlib
from typing import Any

#: Other people's benches, imported lazily: absent modules are skipped, broken ones raise.
EXTERNAL_BENCHES = ("hil.bench_sim", "hil.bench_controller", "hil.bench_soak", "hil.bench_hop")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("bench", help="benchmarks: loop vs cyclictest, bus-limited rates, ...")
    bench = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    from hil.bench_bus import register_bus
    from hil.bench_loop import register_loop

    register_loop(bench)
    register_bus(bench)
    for module in EXTERNAL_BENCHES:
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as err:
            if err.name != module:
                raise
            continue
        register_bench = getattr(mod, "register_bench", None)
        if register_bench is not None:
            register_bench(bench)

