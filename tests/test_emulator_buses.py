"""The plant emulator on two hilbus buses: one thread waits on both sockets (no reader threads).

Real hubs (threads, virtual timing), real HubBus clients, the real arm and emulated CiA 402
drives; the host is the project's Cia402Bus on each bus.
"""
from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.cia402 import Cia402Bus, Cia402Joint, codec
from drivers.scaling import JointScaling
from hil.plant_main import build_plant
from hil.scenario import load_scenario
from virtual_bus.bus import HubBus
from virtual_bus.cia402_device import Cia402DeviceGroup
from virtual_bus.emulator import EmulatedBus, Emulator, SilenceableBus, _selectable
from virtual_bus.hub import Hub

from _cia402_rig import serving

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
            with serving(emulator) as errors:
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
            for b in dev_buses + host_buses:
                b.shutdown()


def test_realtime_two_sync_buses_answer_first_and_integrate_once_both_answered() -> None:
    """Each SYNC is answered at once from the arm as integrated so far; the period is integrated
    after the second bus answered, from the first SYNC (the cycle boundary)."""
    plant = build_plant(load_scenario(CONFIGS / "scenarios" / "arm3dof.toml"))
    layout = [((0,), (1,)), ((1, 2), (2, 3))]
    pairs, emulated, hosts = [], [], []
    try:
        for indices, nodes in layout:
            channel = f"emu2-{uuid.uuid4().hex}"
            dev, host = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
            pairs.append((dev, host))
            joints = [Cia402Joint(f"joint{i + 1}", n, SCALING) for i, n in zip(indices, nodes)]
            tx = SilenceableBus(dev)
            emulated.append(EmulatedBus(bus=dev, group=Cia402DeviceGroup(tx, joints), indices=indices, silencer=tx))
            hosts.append(Cia402Bus(host, joints, name=channel))
        emulator = Emulator(plant, emulated, clock="realtime", period_s=1e-3)
        thread = threading.Thread(target=emulator.run, daemon=True)
        thread.start()
        try:
            for host in hosts:
                host.start(timeout=5.0)
            for _ in range(3):  # the first SYNC with the drives enabled starts the arm's clock
                for host in hosts:
                    host.begin_cycle()
                for host in hosts:
                    assert host.collect(time.monotonic() + 1.0) == 0
                    host.send_torques(np.zeros(len(host.statuses())))
        finally:
            emulator.stop()
            thread.join(timeout=5)
        assert not thread.is_alive() and emulator._released
        for _, host_bus in pairs:
            while host_bus.recv(0.0) is not None:
                pass
        sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
        if emulator._answered:  # the reader threads' order let one bus's SYNC open a round: close it
            emulator._integrate_cycle()
        t_sync = emulator._t0 + plant.t + 2e-3  # SYNC two periods after the arm's time
        t_before, q_before = plant.t, plant.q
        emulator.handle(emulated[0], sync, t_sync)
        (first,) = [m for m in iter(lambda: pairs[0][1].recv(0.0), None) if m.arbitration_id == 0x181]
        assert plant.t == t_before  # answered, not integrated: the other bus has not answered yet
        emulator.handle(emulated[1], sync, t_sync + 50e-6)
        second = {m.arbitration_id: m for m in iter(lambda: pairs[1][1].recv(0.0), None)}
        assert {0x182, 0x183} <= set(second)
        # both buses sampled the same arm state, and the arm then ran to the first SYNC + a period
        state = [codec.decode_tpdo1(m.arbitration_id, m.data).position_counts
                 for m in (first, second[0x182], second[0x183])]
        assert state == [SCALING.rad_to_counts(float(q)) for q in q_before]
        assert plant.t == pytest.approx(t_sync - emulator._t0 + 1e-3, abs=1e-9)
    finally:
        for dev, host in pairs:
            dev.shutdown()
            host.shutdown()


def test_realtime_sync_far_behind_the_arm_is_answered_from_the_arm_caught_up() -> None:
    """A SYNC that finds the arm integrated more than SYNC_ANSWER_MAX_LAG_PERIODS behind it (the
    emulator itself was stalled) is answered from the arm at the SYNC, integrated on the torques
    that held, not from the arm as of the stall; the next period follows as usual."""
    from virtual_bus.emulator import SYNC_ANSWER_MAX_LAG_PERIODS

    plant = build_plant(load_scenario(CONFIGS / "scenarios" / "arm3dof.toml"))
    twin = build_plant(load_scenario(CONFIGS / "scenarios" / "arm3dof.toml"))
    channel = f"emu-lag-{uuid.uuid4().hex}"
    dev, host_bus = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    try:
        joints = [Cia402Joint(f"joint{i + 1}", i + 1, SCALING) for i in range(3)]
        tx = SilenceableBus(dev)
        eb = EmulatedBus(bus=dev, group=Cia402DeviceGroup(tx, joints), indices=(0, 1, 2), silencer=tx)
        emulator = Emulator(plant, [eb], clock="realtime", period_s=1e-3)
        host = Cia402Bus(host_bus, joints, name=channel)
        thread = threading.Thread(target=emulator.run, daemon=True)
        thread.start()
        try:
            host.start(timeout=5.0)
            for _ in range(3):  # the first SYNC with the drives enabled starts the arm's clock
                host.begin_cycle()
                assert host.collect(time.monotonic() + 1.0) == 0
                host.send_torques(np.zeros(3))
        finally:
            emulator.stop()
            thread.join(timeout=5)
        assert not thread.is_alive() and emulator._released
        while host_bus.recv(0.0) is not None:
            pass
        lag = (SYNC_ANSWER_MAX_LAG_PERIODS + 6) * 1e-3
        twin.reset(plant.q, plant.dq, t=plant.t)
        twin.advance(np.zeros(3), lag)  # the drives hold zero torque
        q_stalled = plant.q
        emulator.handle(eb, can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),
                        emulator._t0 + plant.t + lag)
        answers = {m.arbitration_id: m for m in iter(lambda: host_bus.recv(0.0), None)}
        counts = [codec.decode_tpdo1(0x181 + i, answers[0x181 + i].data).position_counts for i in range(3)]
        assert counts == [SCALING.rad_to_counts(float(q)) for q in twin.q]
        assert counts != [SCALING.rad_to_counts(float(q)) for q in q_stalled]  # the arm fell meanwhile
        assert plant.t == pytest.approx(twin.t + 1e-3, abs=1e-9)
    finally:
        dev.shutdown()
        host_bus.shutdown()
