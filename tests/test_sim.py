"""hil sim: the offline simulator and its command line (real scenarios, plant and controllers)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from controller.base import Measurement
from controller.metrics import METRIC_KEYS
from controller.model import RobotModel
from controller.registry import CONTROLLERS, make_controller
from hil.cli import main
from hil.plant_main import build_plant, scenario_reference
from hil.scenario import load_scenario
from hil.sim import SimError, SimOptions, parse_sets, parse_value, run_sim

SHORT = SimOptions(duration_s=0.3)


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper2dof")


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_every_controller_runs_and_reports_its_params(paper, name):
    r = run_sim(paper, name, {}, SHORT)
    assert r.failure is None
    assert r.t.size == 300 and r.tau.shape == (300, 2) and r.e.shape == (300, 2)
    assert np.all(np.isfinite(r.tau)) and np.all(np.isfinite(r.q))
    assert set(r.metrics) == set(METRIC_KEYS)
    assert r.params  # every parameter in use, defaults resolved
    assert all(v is None or isinstance(v, (float, str, list)) for v in r.params.values())
    # the tracking error of the record is the plant's, not made up: e = q - q_d at each tick
    np.testing.assert_allclose(r.e, r.q - r.q_d, atol=1e-12)


def test_sim_is_the_same_plant_and_controller_as_a_hand_written_zoh_loop(paper):
    """run_sim adds nothing of its own: ArmPlant + registry controller + ZOH at dt."""
    r = run_sim(paper, "ismc", {}, SimOptions(duration_s=0.05))
    plant = build_plant(paper)
    ctrl = make_controller("ismc", RobotModel.from_urdf(paper.model_urdf, mass_scale=paper.model_mass_scale), paper.dt)
    ref, state = scenario_reference(paper), ctrl.initial_state()
    for k in range(50):
        tau, state = ctrl.step(state, Measurement(plant.q, plant.dq), ref.at(k * paper.dt), paper.dt)
        np.testing.assert_array_equal(r.tau[k], tau)
        plant.advance_to((k + 1) * paper.dt, tau)
    assert r.options["substep_s"] <= 1e-4


def test_same_inputs_give_identical_metrics(paper):
    a = run_sim(paper, "ismc", {"K0": 4.0}, SimOptions(duration_s=2.2))
    b = run_sim(paper, "ismc", {"K0": 4.0}, SimOptions(duration_s=2.2))
    assert json.dumps(a.metrics) == json.dumps(b.metrics)
    np.testing.assert_array_equal(a.tau, b.tau)


def test_one_period_delay_applies_zero_first_then_the_previous_torque(paper):
    plain = run_sim(paper, "ctpd", {}, SimOptions(duration_s=0.01))
    late = run_sim(paper, "ctpd", {}, SimOptions(duration_s=0.01, delay_periods=1))
    np.testing.assert_array_equal(plain.tau[0], late.tau[0])  # same first measurement
    plant = build_plant(paper)
    plant.advance_to(paper.dt, np.zeros(2))  # what the delayed run applied over the first tick
    np.testing.assert_array_equal(late.q[1], plant.q)
    plant.advance_to(2 * paper.dt, late.tau[0])  # then the torque computed one tick earlier
    np.testing.assert_array_equal(late.q[2], plant.q)
    assert np.max(np.abs(plain.q[1] - late.q[1])) > 1e-5


def test_quantization_is_what_the_controller_sees(paper):
    quantum = 0.01
    r = run_sim(paper, "ismc", {}, SimOptions(duration_s=0.05, q_quantum=quantum))
    seen = r.e + r.q_d  # the position the controller used
    np.testing.assert_allclose(seen / quantum, np.round(seen / quantum), atol=1e-9)
    assert not np.allclose(seen, r.q)


def test_torque_limit_clips_the_command(paper):
    r = run_sim(paper, "smc", {}, SimOptions(duration_s=0.05, torque_limit=3.0))
    assert np.max(np.abs(r.tau)) == pytest.approx(3.0)


def test_scenario_controller_params_apply_to_its_own_controller_only(tmp_path):
    shipped = load_scenario("paper2dof")
    text = open(shipped.path).read().replace('"../urdf/paper2dof.urdf"', json.dumps(shipped.plant_urdf))
    path = tmp_path / "p.toml"
    text = text.split("[controller]")[0] + '\n[controller]\nname = "ismc"\nparams = { K0 = 3.0 }\n'
    path.write_text(text)
    s = load_scenario(str(path))
    assert run_sim(s, None, {}, SimOptions(duration_s=0.01)).params["K0"] == [3.0, 3.0]
    assert run_sim(s, "ismc", {"K0": 4.0}, SimOptions(duration_s=0.01)).params["K0"] == [4.0, 4.0]  # --set wins
    assert run_sim(s, "ismc_sgn", {}, SimOptions(duration_s=0.01)).params["K0"] == [5.0, 5.0]  # registry default


# --- --set parsing ---------------------------------------------------------------------------


def test_parse_values():
    assert parse_value("5") == 5.0
    assert parse_value(" 5, 6 ,7.5") == [5.0, 6.0, 7.5]
    assert parse_value("window") == "window"
    assert parse_sets(["lambda=5", "K0=5,5,3", "integral_mode=window"]) == {
        "lambda": 5.0, "K0": [5.0, 5.0, 3.0], "integral_mode": "window"}


@pytest.mark.parametrize("items, needle", [
    (["K0"], "expected key=value"), (["=5"], "expected key=value"), (["K0="], "expected key=value"),
    (["K0=1", "K0=2"], "given twice"), (["K0=1,abc"], "mixes numbers"),
])
def test_parse_set_errors(items, needle):
    with pytest.raises(SimError, match=needle):
        parse_sets(items)


# --- command line ----------------------------------------------------------------------------


def test_cli_sim_integrator_choice_reaches_the_plant(tmp_path, capsys, monkeypatch):
    from virtual_bus import arm_native

    docs = {}
    for method in ("rk4", "ab4"):
        out = tmp_path / f"{method}.json"
        assert main(["sim", "arm3dof", "--duration", "0.3", "--integrator", method, "--json", str(out)]) == 0
        docs[method] = json.loads(out.read_text())
    assert docs["rk4"]["sim"]["integrator"] == "rk4" and docs["ab4"]["sim"]["integrator"] == "ab4"
    loops = "native" if arm_native.available() else "python"
    assert docs["rk4"]["sim"]["plant_backend"] == loops
    assert f"plant AB4 at 0.1 ms, {loops} loops" in capsys.readouterr().out
    monkeypatch.setenv("HIL_PLANT_NATIVE", "0")
    assert main(["sim", "arm3dof", "--duration", "0.05"]) == 0
    assert "plant RK4 at 0.1 ms, python loops" in capsys.readouterr().out
    rms = [np.array(docs[m]["metrics"]["u_rms"], dtype=float) for m in ("rk4", "ab4")]
    assert np.allclose(rms[0], rms[1], rtol=1e-6) and not np.array_equal(rms[0], rms[1])


def test_cli_sim_writes_metrics_and_params(tmp_path, capsys):
    out = tmp_path / "r.json"
    code = main(["sim", "paper2dof", "--controller", "ismc", "--duration", "2.1", "--set", "K0=4",
                 "--set", "lambda=5,6", "--set", "delta=0.003", "--json", str(out), "--plots", str(tmp_path / "p")])
    assert code == 0
    doc = json.loads(out.read_text())
    assert set(doc["metrics"]) == set(METRIC_KEYS)
    assert all(len(doc["metrics"][k]) == 2 for k in METRIC_KEYS if k != "settle_time")
    p = doc["params"]
    assert p["K0"] == [4.0, 4.0] and p["lambda"] == [5.0, 6.0] and p["delta"] == [0.003, 0.003]
    assert p["psi"] == pytest.approx([0.015, 0.018])  # ψ = λδ, resolved and reported
    assert len(p["phi"]) == 2 and {"K_max", "I_min", "I_max", "integral_mode"} <= set(p)
    for name in ("errors.png", "torque_zoom.png", "gain.png"):
        assert (tmp_path / "p" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "rms_err_ss" in capsys.readouterr().out


def test_cli_fixed_gain_key(tmp_path):
    out = tmp_path / "r.json"
    assert main(["sim", "arm3dof", "--controller", "smc", "--duration", "0.05", "--set", "K=20,30,10",
                 "--json", str(out)]) == 0
    assert json.loads(out.read_text())["params"]["K"] == [20.0, 30.0, 10.0]


@pytest.mark.parametrize("argv, needle", [
    (["--controller", "ismc", "--set", "bogus=1"], "does not take parameter 'bogus'"),
    (["--controller", "ismc", "--set", "K0=abc"], "K0 must be a number"),
    (["--controller", "ismc", "--set", "K0=1,2,3"], "K0 has 3 values"),
    (["--controller", "ismc", "--set", "lambda=-1"], "lambda must be > 0"),
    (["--controller", "ismc", "--set", "K0=60"], "K_max must be > K0"),
    (["--controller", "smc", "--set", "K0=5"], "does not take parameter 'K0'"),
    (["--controller", "nope"], "unknown controller 'nope'"),
    (["--controller", "ismc", "--set", "K0"], "expected key=value"),
    (["--duration", "-1"], "duration must be finite and > 0"),
    (["--quantize", "1,2"], "expected three numbers"),
])
def test_cli_errors_are_one_line_and_non_zero(capsys, argv, needle):
    code = main(["sim", "paper2dof", *argv])
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert needle in err and len(err.splitlines()) == 1 and err.startswith("hil sim: error:")


def test_cli_unknown_scenario(capsys):
    assert main(["sim", "no_such_scenario"]) != 0
    assert "no such file or shipped scenario" in capsys.readouterr().err


def test_ab4_integrator_is_as_accurate_as_rk4_in_closed_loop(paper) -> None:
    """SimOptions(integrator="ab4") (19 instead of 40 ABA calls per tick, same 0.1 ms sub-step)
    against ISMC.md's RK4, both judged by RK4 at a 10x finer sub-step, in closed loop through
    the disturbance's 0.5 N·m step at 5 s.

    Before the step the two agree to ~1e-11 rad (ab4's own error, measured 1e-11). At 5 s the
    step falls on a tick boundary: RK4's last stage of the tick before samples D(5 s) and lets
    h/6 of the step leak into it, ab4 (which samples only sub-step starts) does not, and the
    law's discontinuous boost sgn(|e| − δ) amplifies either difference to ~1e-7 rad; there
    ab4 is the closer one (measured 2e-8 vs 2e-7 rad)."""
    opts = dict(duration_s=5.2)
    fine = run_sim(paper, None, {}, SimOptions(**opts, substep_s=1e-5))
    rk4 = run_sim(paper, None, {}, SimOptions(**opts))
    ab4 = run_sim(paper, None, {}, SimOptions(**opts, integrator="ab4"))
    assert rk4.options["integrator"] == "rk4" and ab4.options["integrator"] == "ab4"
    assert ab4.failure is None and ab4.t.size == rk4.t.size
    before = rk4.t < 5.0
    assert np.max(np.abs(ab4.q[before] - rk4.q[before])) < 1e-10
    err_ab4, err_rk4 = np.max(np.abs(ab4.q - fine.q)), np.max(np.abs(rk4.q - fine.q))
    assert err_ab4 <= err_rk4 and err_ab4 < 1e-7
    for key in ("rms_err_ss", "max_err_ss", "tv_per_s", "K_mean_ss", "u_rms"):  # fidelity allows 1e-2
        np.testing.assert_allclose(ab4.metrics[key], fine.metrics[key], rtol=1e-4, err_msg=key)
    with pytest.raises(SimError, match="integrator"):
        SimOptions(integrator="euler")


def test_bench_sim_reports_the_split_for_each_integrator_and_backend(capsys) -> None:
    """A smoke run of `hil bench sim` (numbers are measurements, never asserted on)."""
    from hil.bench_sim import bench_sim, print_report
    from virtual_bus import arm_native

    rep = bench_sim(("paper2dof",), None, 0.02, 1)
    backends = ["native", "python"] if arm_native.available() else ["python"]
    assert [(r["integrator"], r["plant_backend"]) for r in rep["rows"]] == [
        (i, b) for i in ("rk4", "ab4") for b in backends]
    assert rep["skipped_backends"] == ([] if arm_native.available() else ["native"])
    for r in rep["rows"]:
        assert r["controller_us_per_tick"] > 0.0 and r["plant_us_per_tick"] > 0.0 and r["realtime_factor"] > 0.0
        assert r["bare_aba_us"] > 0.0 and r["bare_hold_us"] > 0.0
        assert r["floor_us_per_tick"] > r["controller_us_per_tick"]
        assert ("speedup_vs_python" in r) == (r["plant_backend"] == "native")
    assert {r["integrator"]: r["aba_calls_per_tick"] for r in rep["rows"]} == {"rk4": 40, "ab4": 19}
    print_report(rep)
    assert "ab4" in capsys.readouterr().out
    with pytest.raises(ValueError, match="unknown plant backend"):
        bench_sim(("paper2dof",), None, 0.02, 1, backends=("cuda",))


@pytest.mark.parametrize("integrator", ["rk4", "ab4"])
@pytest.mark.parametrize("substeps", [1, 3, 4, 10])
def test_the_bench_floor_counts_the_aba_calls_the_plant_makes(monkeypatch, integrator, substeps) -> None:
    import pinocchio

    from hil.bench_sim import aba_calls_per_tick

    plant = build_plant(load_scenario("arm3dof"), native=False)  # the Python loops call pin.aba
    plant.method = integrator
    calls = []
    real_aba = pinocchio.aba
    monkeypatch.setattr(pinocchio, "aba", lambda *a: calls.append(1) or real_aba(*a))
    plant.advance(np.array([0.5, -0.2, 0.1]), substeps * plant.substep_s)
    assert len(calls) == aba_calls_per_tick(integrator, substeps)
