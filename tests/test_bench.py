"""`hil bench`: the commands run and write the keys users and CI read. No timing is asserted:
benchmarks measure, they do not pass or fail on a shared machine's speed."""
from __future__ import annotations

import dataclasses
import json
import os
import tomllib
from pathlib import Path

import pytest

from hil.bench_bus import bisect_rate, bus_limit, cycle_frames, sustains
from hil.bench_common import config_variant, cpu_times, dump_toml, histogram_percentiles, lost_slots, steal_share
from hil.bench_loop import completed, quota_like
from hil.cpu_waits import process_schedstat
from hil.cli import main
from hil.config import load_config

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


def test_config_variant_changes_only_what_was_asked(tmp_path: Path) -> None:
    path = config_variant(CONFIGS / "arm3dof.toml", tmp_path, name="v", rate_hz=500.0, telemetry=False,
                          recording=False, bus={"fd": True})
    cfg, orig = load_config(path), load_config(CONFIGS / "arm3dof.toml")
    assert cfg.controller.rate_hz == 500.0
    assert not cfg.telemetry.enabled and not cfg.recording.enabled
    assert all(b.fd for b in cfg.buses)
    assert cfg.joints == orig.joints
    assert cfg.scenario.plant_urdf == orig.scenario.plant_urdf  # relative paths were resolved


def test_dump_toml_round_trips() -> None:
    data = {"a": 1, "b": [1.5, 2.0], "t": {"s": "x\"y", "ok": True, "n": {"k": 3}}, "arr": [{"i": 1}, {"i": 2}]}
    assert tomllib.loads(dump_toml(data)) == data


def test_histogram_percentiles() -> None:
    hist = {1: 900, 10: 90, 100: 9, 1000: 1}
    p = histogram_percentiles(hist, max_us=1000.0)
    assert (p["p50"], p["p99"], p["p999"], p["max"]) == (1.0, 10.0, 100.0, 1000.0)
    assert histogram_percentiles({}, max_us=0.0)["p99"] == 0.0


def test_bus_limits_match_the_frame_arithmetic() -> None:
    # FIELD_NOTES §5: MIT 3 x (8 B cmd 111 bits + 6 B reply 95 bits) = 618 bits -> 1618 Hz at 1 Mbit/s
    mit = bus_limit(load_config(CONFIGS / "arm3dof_mit.toml"))["can0"]
    assert mit["bits_per_cycle"] == 618
    assert mit["limit_hz"] == pytest.approx(1e6 / 618)
    # CiA 402: SYNC with its counter byte 55 + 3 RPDO(4 B) 79 + 3 TPDO1(8 B) 111 + 0.3 TPDO2(4 B) 79 bits
    cfg = load_config(CONFIGS / "arm3dof.toml")
    cia = bus_limit(cfg)["can0"]
    assert cia["bits_per_cycle"] == pytest.approx(55 + 3 * 79 + 3 * 111 + 0.3 * 79)
    plain = dataclasses.replace(cfg, buses=(dataclasses.replace(cfg.buses[0], sync_counter=0),))
    assert bus_limit(plain)["can0"]["bits_per_cycle"] == pytest.approx(47 + 3 * 79 + 3 * 111 + 0.3 * 79)
    fd = bus_limit(load_config(CONFIGS / "arm3dof_mit_fd.toml"))["can0"]
    assert fd["limit_hz"] > 2 * mit["limit_hz"]  # the data phase at 5 Mbit/s
    assert all(f["fd"] for f in fd["frames"])
    two = bus_limit(load_config(CONFIGS / "arm6dof_2bus.toml"))
    assert set(two) == {"can0", "can1"} and two["can0"] == two["can1"] == cia


def test_cycle_frames_only_for_the_bus_joints() -> None:
    cfg = load_config(CONFIGS / "arm3dof_2bus.toml")
    assert [f.per_cycle for f in cycle_frames(cfg, "can0")] == [1, 1, 1, 0.1]
    assert [f.per_cycle for f in cycle_frames(cfg, "can1")] == [1, 2, 2, 0.2]


def test_sustains_needs_few_missing_frames_and_few_misses() -> None:
    ok = {"exit_code": 0, "cycles": 10000, "miss_rate": 0.001, "missing_frames": 10}
    assert sustains(ok)
    assert not sustains(ok | {"missing_frames": 11})
    assert not sustains(ok | {"miss_rate": 0.0011})
    assert not sustains(ok | {"exit_code": 13})


def test_sustains_does_not_charge_the_bus_with_what_the_machine_lost() -> None:
    stalled = {"exit_code": 0, "cycles": 10000, "missed": 25, "miss_rate": 0.0025, "missing_frames": 40}
    assert not sustains(stalled)
    floor = {"cyclictest": {"lost_slots": 15, "p99": 40}}
    assert sustains(stalled | floor)  # 25 - 15 misses, 40 - 15 x 3 missing frames: within 10
    assert not sustains(stalled | {"cyclictest": {"lost_slots": 14}})
    # the plant's CPU stalled, not the loop's: it explains missing frames, not the loop's misses
    other_cpu = {"cyclictest": {"lost_slots": 0, "lost_slots_any_cpu": 15}}
    assert sustains(stalled | {"missed": 10} | other_cpu)
    assert not sustains(stalled | other_cpu)
    assert not sustains(stalled | {"cyclictest": {"error": "failed", "lost_slots": 15}})


def test_the_rate_search_probes_the_target_first_and_brackets_the_stack() -> None:
    """A stack that carries up to `ceiling` Hz: the search asks the target (95 % of the limit)
    first, then bisects on the side it fell; the answer brackets the ceiling either way."""
    limit = 1600.0
    for ceiling, steps in ((1530.0, 4), (1515.0, 4), (1100.0, 5), (1600.0, 3), (300.0, 3)):
        asked: list[float] = []

        def passes(rate: float) -> bool:
            asked.append(rate)
            return rate <= ceiling

        lo, hi = bisect_rate(passes, limit, steps=steps)
        assert lo <= ceiling and (hi > ceiling or lo == hi == limit), (ceiling, lo, hi, asked)
        if 0.5 * limit <= ceiling < limit:
            assert asked[:3] == [0.5 * limit, limit, 0.95 * limit]  # bracket, then the target
            assert len(asked) == 2 + steps
        assert (lo >= 0.95 * limit) == (ceiling >= 0.95 * limit)  # the target's answer is exact
    # no target: a plain bisection, which never lands on 95 %
    plain: list[float] = []
    bisect_rate(lambda r: plain.append(r) or r <= 1530.0, limit, steps=4, target=None)
    assert plain == [800.0, 1600.0, 1200.0, 1400.0, 1500.0, 1550.0]


def test_steal_is_the_share_of_cpu_time_the_hypervisor_took() -> None:
    before = cpu_times("cpu  100 0 50 800 10 0 5 35 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n")
    after = cpu_times("cpu  200 0 100 1500 10 0 5 185 0 0\n")
    assert before == (35, 1000) and after == (185, 2000)  # guest ticks are not added twice
    assert steal_share(before, after) == pytest.approx(0.15)
    assert steal_share(None, after) is None and steal_share(after, after) is None
    assert cpu_times("") is None
    live = cpu_times()  # this machine's own /proc/stat, read the same way
    assert live is not None and 0 <= live[0] <= live[1]


def test_lost_slots_counts_whole_periods_from_the_histogram() -> None:
    hist = {30: 900, 999: 50, 1000: 3, 2500: 2, 9800: 1}
    assert lost_slots(hist, 1000, histogram_us=20000) == 3 + 2 * 2 + 9
    assert lost_slots(hist, 1000, overflows=2, histogram_us=20000) == 16 + 2 * 20


def test_a_loop_run_that_ended_on_a_safety_stop_is_not_a_measurement() -> None:
    assert completed({"exit_code": 0, "stop_reason": "NONE"})
    assert not completed({"exit_code": 12, "stop_reason": "VELOCITY_LIMIT"})
    assert not completed({"exit_code": 1, "stop_reason": None})


def test_a_run_is_quota_like_only_when_its_stalls_shared_a_phase() -> None:
    assert quota_like({"stalls": {"quota": {"likely": True, "alignment": 0.9, "phase_ms": 80.0, "p": 1e-6}}})
    assert not quota_like({"stalls": {"quota": {"likely": False, "alignment": 0.3, "phase_ms": 10.0, "p": 0.4}}})
    assert not quota_like({"stalls": {"quota": None}}) and not quota_like({"stalls": None}) and not quota_like({})


def test_bench_loop_writes_the_report(tmp_path: Path) -> None:
    out = tmp_path / "loop.json"
    code = main(["bench", "loop", "--duration", "1.5", "--repeat", "1", "--priority", "0",
                 "--work-dir", str(tmp_path / "w"), "--json", str(out)])
    assert code == 0
    rep = json.loads(out.read_text())
    assert {"p99_ratio_to_cyclictest", "miss_rate", "on", "off", "machine", "telemetry_recording_p99_cost"} <= set(rep)
    assert rep["on"]["n_runs"] == rep["off"]["n_runs"] == 1
    assert rep["incomplete"] == [] and all(completed(r) for r in rep["runs"]["on"] + rep["runs"]["off"])
    assert 0.0 <= rep["miss_rate_beyond_machine"] <= rep["miss_rate"]
    run = rep["runs"]["on"][0]
    assert {"late_us", "missed", "compute_us", "io_us", "busy_us", "cyclictest", "stalls"} <= set(run)
    assert run["stalls"]["skipped"] >= 0 and rep["quota_like_runs"] == sum(
        quota_like(r) for r in rep["runs"]["on"] + rep["runs"]["off"])
    assert run["busy_us"]["p99"] >= run["compute_us"]["p99"] > 0  # the whole cycle holds its compute
    assert set(run["late_us"]) == {"p50", "p99", "p999", "max"}
    assert_cpu_waits(run["cpu_waits"])


def assert_cpu_waits(waits: dict | None) -> None:
    """A run's CPU waits (hil.cpu_waits): each of its processes ran and was measured."""
    if process_schedstat(os.getpid()) is None:
        assert waits is None  # a kernel without schedstats: nothing to report
        return
    assert waits is not None and {"controller", "plant", "hub-can0", "recorder"} <= set(waits), waits
    for name in ("controller", "plant", "hub-can0", "recorder"):
        w = waits[name]
        assert w["run_ms"] > 0 and w["window_s"] > 0 and 0.0 <= w["waited_share"] <= 1.0, (name, w)


def test_bench_bus_writes_the_report(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    from hil.bench_common import Cyclictest

    monkeypatch.setattr(Cyclictest, "available", staticmethod(lambda: False))  # a machine without rt-tests
    out = tmp_path / "bus.json"
    code = main(["bench", "bus", "--case", "mit", "--steps", "0", "--duration", "1", "--no-two-bus", "--priority", "0",
                 "--schedule", "overlapped", "--work-dir", str(tmp_path / "w"), "--json", str(out)])
    assert code == 0
    rep = json.loads(out.read_text())
    case = rep["cases"]["mit"]
    assert {"achieved_hz", "limit_hz", "achieved_over_limit", "trials"} <= set(case)
    assert case["trials"] and all("sustained" in t for t in case["trials"])
    # the held-back commands are counted, and each is one of the missing frames at most
    assert all(0 <= t["commands_held"] <= t["missing_frames"] for t in case["trials"]), case["trials"]
    assert all(t["steal_share"] is None or 0.0 <= t["steal_share"] <= 1.0 for t in case["trials"])
    for t in case["trials"]:
        assert_cpu_waits(t["cpu_waits"])
    assert 0.0 <= case["achieved_over_limit"] <= 1.0
    assert case["io_schedule"] == "overlapped" and set(case["schedules"]) == {"overlapped"}
    # without cyclictest nothing is discounted, and the bench says so
    assert rep["cyclictest"] is False and all(t["machine_lost_slots"] == 0 for t in case["trials"])
    assert "cyclictest not found" in capsys.readouterr().out


def test_bench_hop_measures_the_hub_beside_a_raw_socket(tmp_path: Path) -> None:
    out = tmp_path / "hop.json"
    assert main(["bench", "hop", "--count", "40", "--work-dir", str(tmp_path / "w"), "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["count"] == 40 and rep["wire_us_per_frame"] == pytest.approx(111.0)  # 8-byte frame at 1 Mbit/s
    raw, hub = rep["raw_round_trip_us"], rep["hub_round_trip_us"]
    assert 0 < raw["p50"] <= raw["p99"] <= raw["max"]
    # a frame through the bit-timed hub cannot beat its wire time, there and back
    assert hub["p50"] >= 2 * rep["wire_us_per_frame"]
    assert rep["ratio_p50_to_raw"] == pytest.approx(rep["hub_round_trip_beyond_wire_us"]["p50"] / raw["p50"])


def test_a_soak_that_skipped_stalled_slots_still_ran_its_whole_schedule(tmp_path: Path) -> None:
    """Realtime keeps the schedule through a stall, so cycles + skipped slots is the schedule;
    a run that stopped early is short of it either way. And a short realtime soak says so."""
    from hil.bench_soak import ran_whole_schedule

    assert ran_whole_schedule(600_000, 0, 600_000)
    assert ran_whole_schedule(598_939, 1061, 600_000)
    assert not ran_whole_schedule(109_354, 0, 600_000)
    assert not ran_whole_schedule(598_939, 0, 600_000)
    assert ran_whole_schedule(599_990, 40, 600_000)  # a stall over the end skipped past the last slot
    out = tmp_path / "soak.json"
    code = main(["bench", "soak", "--duration", "1.5", "--out", str(tmp_path / "run"), "--json", str(out),
                 "--sample-s", "0.2"])
    report = json.loads(out.read_text())
    assert report["cycles_expected"] == 1500 and report["contiguous"]
    # a host stall in the soft start can end a run this short on a safety stop (then it is not ok)
    whole = report["stop_reason"] == "NONE"
    assert (report["cycles"] + report["skipped"] >= 1500) == whole, report
    assert report["ok"] == whole and (code == 0) == whole


def test_damon_monitors_are_read_from_the_kernels_admin_tree(tmp_path: Path) -> None:
    """The kdamond threads that are on, from a tree laid out as /sys/kernel/mm/damon/admin."""
    from hil.bench_common import damon_monitors

    def put(rel: str, text: str) -> None:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text + "\n")

    put("0/state", "on")
    put("0/pid", "344")
    put("0/contexts/0/operations", "paddr")
    put("0/contexts/0/pause", "N")
    put("0/contexts/0/monitoring_attrs/intervals/sample_us", "500000")
    put("0/contexts/0/schemes/0/action", "pageout")
    put("1/state", "off")  # stopped: not listed
    put("1/contexts/0/operations", "vaddr")
    assert damon_monitors(tmp_path) == [{"kdamond": 0, "pid": 344, "operations": "paddr", "sample_us": 500000,
                                         "paused": False, "actions": ["pageout"]}]
    assert damon_monitors(tmp_path / "absent") == []
