"""`hil plant`: the emulated arm of a config's scenario behind emulated drives on its buses."""
from __future__ import annotations

import gc
import json
import signal
import sys
from pathlib import Path
from typing import Any

import numpy as np

from controller.model import RobotModel
from controller.trajectory import Sinusoid
from hil.buses import close_all, device_group, group_joints, open_bus
from hil.config import HilConfig
from hil.errors import HilError
from hil.scenario import Scenario
from virtual_bus.arm import ArmPlant
from virtual_bus.disturbance import ScenarioDisturbance
from virtual_bus.emulator import EmulatedBus, Emulator, SilenceableBus


def scenario_reference(s: Scenario) -> Sinusoid:
    r = s.reference
    return Sinusoid(offset=np.array(r.offset), amplitude=np.array(r.amplitude), omega=np.array(r.omega),
                    phase=np.array(r.phase))


def build_plant(s: Scenario, *, native: bool | None = None) -> ArmPlant:
    """The scenario's arm at q_d(0) + initial error, with its disturbance; ``native`` as
    :class:`ArmPlant` takes it (None: the compiled sub-step loops where they are built)."""
    model = RobotModel.from_urdf(s.plant_urdf)
    ref0 = scenario_reference(s).at(0.0)
    q0 = ref0.q + np.array(s.initial_error)
    dq0 = ref0.dq + np.array(s.initial_velocity_error)
    d = s.disturbance
    disturbance = ScenarioDisturbance(amplitude=d.amplitude, omega0=d.omega0, omega_step=d.omega_step,
                                      phase_step=d.phase_step, step_torque=d.step_torque,
                                      step_time_s=d.step_time_s, n_joints=s.n_joints) if d.active else None
    return ArmPlant(model, q0, dq0, substep_s=s.plant_substep_s, disturbance=disturbance, native=native)


def run_plant(cfg: HilConfig, *, clock: str, ready: Any = None, stats_json: str | None = None,
              faults: tuple[str, ...] = (), priority: int = 0) -> int:
    """Serve the emulated drives until SIGINT/SIGTERM. `ready(text)` is called once listening.

    faults: drive-side `--fault` specs (drive_fault:JOINT,T[,CODE], heartbeat_loss:JOINT,T).
    """
    from hil.faults import plan_faults, plant_fault_events

    plan = plan_faults(faults, cfg.joint_names)
    if plan.hub or plan.controller or plan.process:
        raise HilError("hil plant --fault takes drive faults only (drive_fault, heartbeat_loss)")
    events = plant_fault_events(plan.plant, cfg.joint_names)
    if priority > 0:  # the emulated drives are hardware: they must not wait for a CPU
        from hil.pacing import set_fifo

        if (warning := set_fifo(priority)) is not None:
            sys.stderr.write(f"hil plant: warning: {warning}\n")
    plant = build_plant(cfg.scenario)
    groups = group_joints(cfg)
    opened = []
    emulated = []
    try:
        for g in groups:
            bus = open_bus(g.bus)
            opened.append(bus)
            tx = SilenceableBus(bus)
            group = device_group(g, tx, lockstep=clock == "lockstep",
                                 answer_delay_s=cfg.scenario.plant_answer_delay_s)
            emulated.append(EmulatedBus(bus=bus, group=group, indices=g.indices, silencer=tx))
        emulator = Emulator(plant, emulated, clock=clock, period_s=1.0 / cfg.controller.rate_hz, faults=events)
        previous = {sig: signal.signal(sig, lambda *_: emulator.stop()) for sig in (signal.SIGINT, signal.SIGTERM)}
        # Everything built so far (Pinocchio model, object dictionaries, ~40 000 objects) lives for
        # the whole run: out of the collector's reach, a full collection cannot stall the drives
        # for the 15-25 ms it takes to walk them.
        gc.collect()
        gc.freeze()
        if ready is not None:
            ready(f"READY plant {cfg.robot} {clock} " + " ".join(g.bus.name for g in groups))
        try:
            stats = emulator.run()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            emulator.close()
        if stats_json:
            Path(stats_json).write_text(json.dumps({
                "frames": stats.frames, "triggers": stats.triggers, "plant_time_s": stats.plant_time_s,
                "integrator": plant.method, "substep_s": plant.substep_s, "plant_backend": plant.backend,
                "faults_fired": [{"at_s": f.at_s, "joint": cfg.joint_names[f.index], "code": f.code}
                                 for f in emulator.fired],
                "braked": [bool(b) for b in emulator.braked],
                # the first time each brake engaged: how long after that drive's last command
                "brake_latency_s": {cfg.joint_names[i]: lat for i, lat, _ in reversed(emulator.brake_log)},
                "brake_log": [[cfg.joint_names[i], lat, t] for i, lat, t in emulator.brake_log],
                "q": plant.q.tolist(), "dq": plant.dq.tolist(),
                # MIT: commands answered the compiled way (virtual_bus/_mit_native.cpp, mit_server.py)
                "mit_compiled_commands": sum(getattr(getattr(eb.group, "counters", None), "compiled", 0)
                                             for eb in emulated),
                # CiA 402: RPDOs and SYNCs served the compiled way (virtual_bus/cia402_server.py)
                "cia402_compiled_frames": stats.compiled_frames,
            }, indent=2))
        return 0
    finally:
        close_all(opened)


def print_ready(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()
