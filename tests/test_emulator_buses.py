"""The plant emulator on two hilbus buses: one thread waits on both sockets (no reader threads).

Real hubs (threads, virtual timing), real HubBus clients, the real arm and emulated CiA 402
drives; the host is the project's Cia402Bus on each bus.
"""
from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.cia402 import Cia402Bus, Cia402Joint
from drivers.scaling import JointScaling
from hil.plant_main import build_plant
from hil.scenario import load_scenario
from virtual_bus.bus import HubBus
from virtual_bus.cia402_device import Cia402DeviceGroup
from virtual_bus.emulator import EmulatedBus, Emulator, SilenceableBus, _selectable
from virtual_bus.hub import Hub

SCALING = JointScaling(gear_ratio=10.0, counts_per_rev=16384, rated_torque_nm=1.0)
CONFIGS = Path(__file__).resolve().parent.parent / "configs"


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_two_buses_served_from_one_thread(tmp_path: Path, clock: str) -> None:
    plant = build_plant(load_scenario(CONFIGS / "scenarios" / "arm3dof.toml"))
    layout = [("a", (0,), (1,)), ("b", (1, 2), (2, 3))]
    with Hub(str(tmp_path / "a.sock"), timing="virtual") as _, Hub(str(tmp_path / "b.sock"), timing="virtual") as _:
        dev_buses, host_buses, emulated, hosts = [], [], [], []
        try:
            for name, indices, nodes in layout:
                path = str(tmp_path / f"{name}.sock")
                dev, host = HubBus(path, name=f"plant-{name}"), HubBus(path, name=f"host-{name}")
                dev_buses.append(dev)
                host_buses.append(host)
                joints = [Cia402Joint(f"joint{i + 1}", n, SCALING) for i, n in zip(indices, nodes)]
                tx = SilenceableBus(dev)
                emulated.append(EmulatedBus(bus=dev, group=Cia402DeviceGroup(tx, joints), indices=indices,
                                            silencer=tx))
                hosts.append(Cia402Bus(host, joints, name=name))
            assert _selectable(emulated) == [b.fileno() for b in dev_buses]
            emulator = Emulator(plant, emulated, clock=clock, period_s=1e-3)
            errors: list[BaseException] = []

            def serve() -> None:
                try:
                    emulator.run()
                except BaseException as err:  # noqa: BLE001 - surfaced below
                    errors.append(err)

            thread = threading.Thread(target=serve, daemon=True)
            thread.start()
            for host in hosts:
                host.start(timeout=5.0)
            readers = [t for t in threading.enumerate()
                       if getattr(getattr(t, "_target", None), "__func__", None) is Emulator._reader]
            assert readers == []  # one thread waits on both sockets
            q, dq, tau = np.zeros(1), np.zeros(1), np.zeros(1)
            q2, dq2, tau2 = np.zeros(2), np.zeros(2), np.zeros(2)
            for _ in range(30):
                for host in hosts:
                    host.begin_cycle()
                for host in hosts:
                    assert host.collect(time.monotonic() + 1.0) == 0
                hosts[0].feedback(q, dq, tau)
                hosts[1].feedback(q2, dq2, tau2)
                for host in hosts:
                    host.send_torques(np.zeros(len(host.statuses())))
            assert emulator.stats.triggers >= 30
            assert not errors
            # the feedback is the arm's state, quantized by each drive
            expected = [SCALING.counts_to_rad(SCALING.rad_to_counts(v)) for v in plant.q]
            assert abs(q[0] - expected[0]) < 0.05 and np.all(np.abs(q2 - expected[1:]) < 0.05)
            for host in hosts:
                host.stop()
        finally:
            if "emulator" in locals():
                emulator.stop()
                thread.join(timeout=5)
                assert not thread.is_alive()
                emulator.close()
            for b in dev_buses + host_buses:
                b.shutdown()
