"""hil compare: entry parsing, parallel runs, and the files it writes (read back)."""
from __future__ import annotations

import json

import pytest

from controller.metrics import METRIC_KEYS
from controller.registry import CONTROLLERS
from hil.cli import main
from hil.compare import Entry, parse_entries, parse_entry, run_compare, run_entries, split_entries
from hil.scenario import load_scenario
from hil.sim import SimError, SimOptions

PNG = b"\x89PNG\r\n\x1a\n"


def test_split_and_parse_entries():
    assert split_entries("ismc, smc ,ismc(K0=5,5;lambda=8)") == ["ismc", "smc", "ismc(K0=5,5;lambda=8)"]
    e = parse_entry("ismc(K0=5,4;lambda=8)")
    assert e == Entry(label="ismc(K0=5,4;lambda=8)", name="ismc", overrides={"K0": [5.0, 4.0], "lambda": 8.0})
    assert [x.name for x in parse_entries(None)] == list(CONTROLLERS)


@pytest.mark.parametrize("text, needle", [
    ("ismc,nope", "unknown controller 'nope'"), ("ismc(K0=5", "unbalanced '('"), ("ismc)", "unbalanced ')'"),
    ("ismc,ismc", "listed twice"), ("ismc(K0)", "expected key=value"), (",", "no controller given"),
])
def test_entry_errors(text, needle):
    with pytest.raises(SimError) as err:
        parse_entries(text)
    assert needle in str(err.value)


def test_bad_parameter_fails_before_any_run():
    with pytest.raises(SimError, match="does not take parameter 'K'"):
        run_entries(load_scenario("paper2dof"), parse_entries("smc,ismc(K=3)"), SimOptions(duration_s=0.1), workers=1)


def test_compare_writes_table_json_and_plots_in_parallel(tmp_path):
    entries = parse_entries("ismc,ismc(delta=0.003),ctpd")
    options = SimOptions(duration_s=2.3)
    results, paths = run_compare("paper2dof", entries, options, tmp_path / "out", workers=2)
    assert [r.label for r in results] == ["ismc", "ismc(delta=0.003)", "ctpd"]

    doc = json.loads(paths["json"].read_text())  # strict JSON: NaN written as null
    assert doc["scenario"] == "paper2dof" and doc["duration_s"] == 2.3
    assert [r["label"] for r in doc["results"]] == ["ismc", "ismc(delta=0.003)", "ctpd"]
    for r in doc["results"]:
        assert set(r["metrics"]) == set(METRIC_KEYS) and r["params"] and r["failure"] is None
        assert isinstance(r["meets_target"], bool)
    assert doc["results"][1]["params"]["delta"] == [0.003, 0.003]
    assert doc["results"][2]["metrics"]["K_start"] == [None, None]  # ctpd has no gain

    rows = [ln for ln in paths["markdown"].read_text().splitlines() if ln.startswith("| `")]
    assert [row.split("`")[1] for row in rows] == ["ismc", "ismc(delta=0.003)", "ctpd"]
    assert all(row.count("|") == rows[0].count("|") for row in rows)

    for key in ("errors", "torque_zoom", "gain"):
        assert paths[key].read_bytes()[:8] == PNG and paths[key].stat().st_size > 5000

    # a worker process computes exactly what this process computes
    (serial,) = run_entries(load_scenario("paper2dof"), entries[1:2], options, workers=1)
    assert json.dumps(serial.metrics) == json.dumps(results[1].metrics)


def test_cli_compare(tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["compare", "arm3dof", "--controllers", "blsmc,ismc_plus", "--duration", "0.3", "--out", str(out),
                 "--workers", "1"]) == 0
    assert "| `ismc_plus` |" in capsys.readouterr().out
    assert {p.name for p in out.iterdir()} == {"compare.md", "compare.json", "errors.png", "torque_zoom.png", "gain.png"}


def test_cli_compare_error(capsys):
    assert main(["compare", "paper2dof", "--controllers", "ismc,bogus"]) != 0
    err = capsys.readouterr().err.strip()
    assert err.startswith("hil compare: error:") and "bogus" in err and len(err.splitlines()) == 1
