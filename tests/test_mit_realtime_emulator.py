"""The emulated MIT motors in realtime answer first, from the arm predicted to a frame's arrival,
and integrate exactly after the round (virtual_bus/emulator.py): same replies, within a fraction
of their resolution, and the same plant trajectory as an emulator that integrates first.

Deterministic: both emulators get the same frames at the same synthetic times; no bus, no sleep.
"""
from __future__ import annotations

import can
import numpy as np
import pytest

from drivers.mit import MitMotor
from hil.buses import group_joints, mit_motors
from hil.config import load_config
from tests.conftest import CONFIGS

CONFIG = CONFIGS / "arm3dof_mit.toml"


class Capture:
    """The device side's bus: keeps the replies sent (as messages, or as SocketCAN frames)."""

    channel_info = "capture"

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(bytes(msg.data))

    def send_raw(self, frame: bytes | bytearray | memoryview, timeout: float | None = None) -> None:
        self.sent.append(bytes(frame[8:8 + frame[4]]))


def test_answering_first_reports_the_state_integrating_first_would(monkeypatch: pytest.MonkeyPatch) -> None:
    import virtual_bus.emulator as emulator_module
    import virtual_bus.emulator_mit as emulator_mit
    from drivers.mit import MitSpecial, encode_command, special_frame
    from hil.buses import device_group
    from hil.plant_main import build_plant

    cfg = load_config(CONFIG)
    group = group_joints(cfg)[0]
    motors = mit_motors(group)
    rigs = []
    for _ in range(2):
        bus = Capture()
        plant = build_plant(cfg.scenario)
        emu = emulator_module.Emulator(plant, [emulator_module.EmulatedBus(bus=bus, group=device_group(group, bus, lockstep=False),
                                                                           indices=group.indices)],
                                       clock="realtime", period_s=1e-3)
        rigs.append((emu, bus, plant))

    def frame(m: MitMotor, data: bytes) -> can.Message:
        return can.Message(arbitration_id=m.motor_id, data=data, is_extended_id=False)

    def feed(k: int, msgs: list[can.Message], now: float) -> None:
        for i, (emu, _, _) in enumerate(rigs):
            # rig 0 integrates first: no span is short enough to be answered from a prediction
            monkeypatch.setattr(emulator_mit, "MIT_PREDICT_MAX_S", 0.0 if i == 0 else 0.8e-3)
            for j, msg in enumerate(msgs):
                emu.handle(emu.buses[0], msg, now + 125e-6 * j)

    predicted = []
    answer = rigs[1][0]._predicted  # noqa: SLF001

    def counted(*args: object) -> tuple[np.ndarray, np.ndarray]:
        predicted.append(args[3])  # the span
        return answer(*args)

    rigs[1][0]._predicted = counted  # type: ignore[method-assign]  # noqa: SLF001
    t0 = 100.0
    feed(0, [frame(m, special_frame(MitSpecial.ENTER_MOTOR_MODE)) for m in motors], t0)
    exact = rigs[0][2]
    q_hold = exact.q
    for k in range(1, 1500):  # 1.5 s: a PD law on the exact arm, the same torques to both
        now = t0 + 1e-3 * k + 37e-6 * (k % 5)  # the rounds' phase wanders, like a loaded host's
        for emu, _, _ in rigs:  # the run loop's idle calls between rounds
            for idle in (0.45e-3, 0.65e-3, 0.85e-3):
                emu._idle(now - 1e-3 + idle)  # noqa: SLF001 - what run() calls when no frame comes
        tau = exact.model.gravity(exact.q) + 30.0 * (q_hold + 0.3 * np.sin(2e-3 * k) - exact.q) - 1.5 * exact.dq
        feed(k, [frame(m, encode_command(0, 0, 0, 0, float(np.clip(m.motor_torque(t), m.ranges.t_min, m.ranges.t_max)), m.ranges))
                 for m, t in zip(motors, tau)], now)
    (_, a, pa), (_, b, pb) = rigs
    assert len(a.sent) == len(b.sent) == 3 * 1500
    ra, rb = np.frombuffer(b"".join(a.sent), np.uint8).reshape(-1, 6), np.frombuffer(b"".join(b.sent), np.uint8).reshape(-1, 6)
    pos = lambda r: (r[:, 1].astype(int) << 8) | r[:, 2]  # noqa: E731
    vel = lambda r: (r[:, 3].astype(int) << 4) | (r[:, 4] >> 4)  # noqa: E731
    assert np.abs(pos(ra) - pos(rb)).max() <= 1
    dv = np.abs(vel(ra) - vel(rb))
    assert dv.max() <= 1 and dv.mean() < 0.01, (dv.max(), dv.mean())
    assert np.abs(np.ptp(vel(ra))) > 50  # the arm did move: velocity codes span a range
    assert len(predicted) > 0.95 * 3 * 1500 and max(predicted) < 0.8e-3  # rig 1 did answer first
    assert np.allclose(pa.q, pb.q, atol=1e-8) and np.allclose(pa.dq, pb.dq, atol=1e-7)
    assert pa.t == pytest.approx(pb.t)
