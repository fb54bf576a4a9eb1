"""Fidelity: the HIL demo in lockstep over CAN gives the metrics of `hil sim` for the same
scenario, once the delay (one period sequential, two overlapped) and the drives' resolutions are
modelled in the sim.

Tolerance measured and documented in docs/controllers.md ("Fidelity").
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

from controller.metrics import compute_metrics
from hil.config import load_config
from hil.readback import read_recording
from hil.sim import SimOptions, run_sim
from tests.conftest import CONFIGS, REPO

DURATION_S = 2.0
STEADY_AFTER_S = 1.0
#: relative tolerance per metric (docs/controllers.md): the CAN loop adds nothing but delay
#: and quantization, so what is left is the start-up transient of the enable sequence
TOLERANCE = {"rms_err_ss": 0.01, "max_err_ss": 0.01, "tv_per_s": 0.02, "K_mean_ss": 0.01, "u_rms": 0.01}


def test_lockstep_hil_matches_offline_sim(tmp_path: Path) -> None:
    cfg = load_config(CONFIGS / "arm3dof.toml")
    summary = tmp_path / "demo.json"
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--clock", "lockstep", "--duration", str(DURATION_S),
                           "--out", str(tmp_path / "run"), "--json", str(summary), "--zenoh-listen", "tcp/127.0.0.1:0"],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    c = read_recording(json.loads(summary.read_text())["recording"]).cycles
    hil = compute_metrics(c["t"], c["e"], c["tau_cmd"], c["k"], steady_after_s=STEADY_AFTER_S)

    j = cfg.joints[0]
    count = 2 * math.pi / (j.counts_per_rev * j.gear_ratio)  # one encoder count at the joint [rad]
    torque_step = j.rated_torque * j.gear_ratio / 1000.0  # one per mille of rated torque [N·m]
    delay = 2 if cfg.controller.io_schedule == "overlapped" else 1  # sample to actuation, in periods
    sim = run_sim(cfg.scenario, cfg.controller.name, cfg.controller.params,
                  SimOptions(duration_s=DURATION_S, delay_periods=delay, q_quantum=count, dq_quantum=count,
                             tau_quantum=torque_step, torque_limit=[x.torque_limit for x in cfg.joints]),
                  metrics=False)
    ref = compute_metrics(sim.t, sim.e, sim.tau, sim.k, steady_after_s=STEADY_AFTER_S)
    assert c.size == sim.t.size
    for key, tol in TOLERANCE.items():
        a, b = np.asarray(hil[key], dtype=float), np.asarray(ref[key], dtype=float)
        rel = np.abs(a - b) / np.maximum(np.abs(b), 1e-9)
        assert np.all(rel <= tol), f"{key}: HIL {a} vs sim {b} (relative {rel})"
