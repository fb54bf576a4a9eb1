"""CPU waits per process (hil.cpu_waits): real processes competing for one CPU, a realtime demo's
own measurement, and the lookups of kernel threads and the recorder on a tree laid out like /proc."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil.cpu_waits import (WINDOW_AFTER_CYCLES, CpuWaits, children_of, kernel_threads, parse_schedstat,
                           process_schedstat, thread_schedstat, waits_note)

REPO = Path(__file__).resolve().parent.parent

HAVE_SCHEDSTAT = process_schedstat(os.getpid()) is not None

BUSY = """
import os, sys, time
os.sched_setaffinity(0, {%d})
print("go", flush=True)
sys.stdin.readline()
end = time.monotonic() + %f
while time.monotonic() < end:
    pass
print("done", flush=True)
sys.stdin.readline()
"""


def test_schedstat_fields_are_parsed_and_junk_is_not() -> None:
    assert parse_schedstat("12345 678 9\n") == (12345, 678, 9)
    assert parse_schedstat("12 34") is None
    assert parse_schedstat("a b c") is None


@pytest.mark.skipif(not HAVE_SCHEDSTAT, reason="this kernel keeps no schedstats (/proc/<pid>/task/*/schedstat)")
def test_two_processes_on_one_cpu_each_wait_about_half_and_a_sleeper_does_not() -> None:
    cpu = sorted(os.sched_getaffinity(0))[0]
    busy_s = 0.4
    procs = {name: subprocess.Popen([sys.executable, "-c", BUSY % (cpu, busy_s)], stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, text=True) for name in ("a", "b")}
    sleeper = subprocess.Popen([sys.executable, "-c", "import sys; print('go', flush=True); sys.stdin.readline()"],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        for p in (*procs.values(), sleeper):
            assert p.stdout.readline().strip() == "go"
        waits = CpuWaits()
        waits.watch({**{n: p.pid for n, p in procs.items()}, "sleeper": sleeper.pid})
        waits.start()
        for p in procs.values():  # both spin from here, on the same CPU
            p.stdin.write("\n")
            p.stdin.flush()
        for p in procs.values():
            assert p.stdout.readline().strip() == "done"
        waits.sample()
        result = waits.result()
    finally:
        for p in (*procs.values(), sleeper):
            p.stdin.close()
            p.wait(10)
    assert result is not None and {"a", "b", "sleeper"} <= set(result), result
    for name in ("a", "b"):  # each spun busy_s of wall time but shared the CPU with the other
        assert result[name]["waited_share"] > 0.2, result
        assert result[name]["run_ms"] > 0.2 * busy_s * 1e3, result
    assert result["sleeper"]["run_ms"] < 50 and result["sleeper"]["waited_share"] < 0.05, result
    assert "a " in waits_note(result) and "sleeper" in waits_note(result)


def test_kernel_threads_and_the_recorder_are_found_in_the_process_tree(tmp_path: Path) -> None:
    def proc_entry(pid: int, comm: str, cmdline: list[str], stat: str = "100 20 3", children: str = "") -> None:
        task = tmp_path / str(pid) / "task" / str(pid)
        task.mkdir(parents=True)
        (tmp_path / str(pid) / "comm").write_text(comm + "\n")
        (tmp_path / str(pid) / "cmdline").write_bytes(b"\0".join(a.encode() for a in cmdline) + b"\0")
        (task / "schedstat").write_text(stat + "\n")
        (task / "children").write_text(children)

    proc_entry(344, "kdamond.0", [], "5000000 0 10")
    proc_entry(10, "python", ["python", "-m", "hil.cli", "run"], "1000000 2000 50", children="11 12 ")
    proc_entry(11, "python", ["python", "-c", "from multiprocessing.resource_tracker import main;main(5)"])
    proc_entry(12, "python", ["python", "-m", "hil.sink"], "300000 40000 5")
    assert kernel_threads(proc=str(tmp_path)) == {"kdamond.0": 344}
    assert children_of(10, proc=str(tmp_path)) == [11, 12]
    assert process_schedstat(12, proc=str(tmp_path)) == (300000, 40000, 5)
    assert process_schedstat(99, proc=str(tmp_path)) is None
    second = tmp_path / "12" / "task" / "13"  # a second thread: its CPU counts, its wait does not
    second.mkdir()
    (second / "schedstat").write_text("100000 900000 1\n")
    assert process_schedstat(12, proc=str(tmp_path)) == (400000, 940000, 6)
    assert thread_schedstat(12, proc=str(tmp_path)) == (300000, 40000, 5)
    waits = CpuWaits(proc=str(tmp_path))
    waits.watch({"controller": 10})
    waits.sample()  # before the window: nothing is read
    waits.at_cycle(WINDOW_AFTER_CYCLES - 1)  # start-up is not measured
    assert waits.result() is None
    waits.at_cycle(WINDOW_AFTER_CYCLES)  # the window opens: the first reading
    assert waits.result() is None  # one reading is no window
    (tmp_path / "12" / "task" / "12" / "schedstat").write_text("900000 540000 9\n")
    waits.at_cycle(WINDOW_AFTER_CYCLES + 100)
    result = waits.result()
    # the recorder is found among the controller's children (not the resource tracker); a
    # reading that did not change still makes a window of zero work
    assert result is not None and set(result) == {"controller", "recorder", "kdamond.0"}, result
    assert result["recorder"]["run_ms"] == pytest.approx(0.6) and result["recorder"]["slices"] == 4
    assert result["recorder"]["waited_ms"] == pytest.approx(0.5)  # the main thread's
    assert "kdamond.0 ran" in waits_note(result)


@pytest.mark.skipif(not HAVE_SCHEDSTAT, reason="this kernel keeps no schedstats (/proc/<pid>/task/*/schedstat)")
def test_a_realtime_demo_reports_what_each_of_its_processes_waited(tmp_path: Path) -> None:
    summary = tmp_path / "demo.json"
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--clock", "realtime", "--duration", "1.5",
                           "--out", str(tmp_path / "run"), "--json", str(summary), "--zenoh-listen", "tcp/127.0.0.1:0"],
                          cwd=REPO, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    waits = json.loads(summary.read_text())["cpu_waits"]
    assert {"controller", "plant", "hub-can0", "recorder"} <= set(waits), waits
    for name in ("controller", "plant", "hub-can0", "recorder"):
        w = waits[name]  # from cycle 100 (0.1 s) to the last progress line, ~0.1 s before the end
        assert 0.5 < w["window_s"] < 1.5 and w["run_ms"] > 0 and 0.0 <= w["waited_share"] <= 1.0, (name, w)
    assert "cpu    waited for a CPU: controller" in proc.stdout, proc.stdout[-2000:]
