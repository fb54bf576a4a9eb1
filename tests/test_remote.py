"""Remote commands in the service (hil.remote): the [commands] table, and real Zenoh sessions on
loopback with user/password authentication driving a small real loop (a registry controller on
the arm3dof URDF) through apply_pending."""
from __future__ import annotations

import dataclasses
import json
import queue
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh

from controller.base import Measurement, Reference
from controller.model import RobotModel
from controller.registry import make_controller, params_dict
from hil.commands import CommandRejected, client_zenoh_config, send_command
from hil.errors import ConfigError
from hil.remote import PARAMS_EVENT, CommandsConfig, RemoteControl, parse_commands_table
from hil.validate import Table
from hil.zenoh_config import make_zenoh_config

from _hil_records import free_port

URDF = Path(__file__).resolve().parents[1] / "configs" / "urdf" / "arm3dof.urdf"
JOINTS = ("joint1", "joint2", "joint3")
DT = 1e-3
GAINS = {"K0": (0.5, 20.0), "K_max": (5.0, 200.0)}


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel.from_urdf(URDF)


def _creds(tmp_path: Path, text: str = "operator:correct-horse\n", mode: int = 0o600) -> Path:
    path = tmp_path / "cmd.creds"
    path.write_text(text)
    path.chmod(mode)
    return path


# ---------------------------------------------------------------- [commands] table

def test_table_is_off_by_default():
    cfg = parse_commands_table(Table({}, "/etc/hil/arm.toml", "commands"))
    assert cfg == CommandsConfig(source="/etc/hil/arm.toml") and not cfg.enabled
    assert cfg.listen == ("tcp/127.0.0.1:7450",) and RemoteControl.start(cfg, "arm", JOINTS, controller=None) is None


def test_table_reads_everything(tmp_path):
    _creds(tmp_path)
    cfg = parse_commands_table(Table({"enabled": True, "credentials_file": "cmd.creds", "listen": ["tcp/127.0.0.1:9000"],
                                      "wait_for_enable": True, "queue_depth": 4,
                                      "gains": {"K0": [0.5, 20], "K_max": [5, 200.0]}},
                                     str(tmp_path / "arm.toml"), "commands"))
    assert cfg.credentials_file == str(tmp_path / "cmd.creds")  # relative to the config file
    assert cfg.gains == GAINS and cfg.listen == ("tcp/127.0.0.1:9000",) and cfg.wait_for_enable and cfg.queue_depth == 4


@pytest.mark.parametrize("data,message", [
    ({"enabled": True}, r"arm.toml: commands.credentials_file: is required when enabled"),
    ({"enabled": True, "credentials_file": "missing"}, r"commands.credentials_file: .*missing: credentials_file: no such file"),
    ({"enabled": True, "credentials_file": "world"}, r"commands.credentials_file: .*chmod 600"),
    ({"listen": "tcp/127.0.0.1:7450"}, r"commands.listen: must be a non-empty list"),
    ({"listen": ["udp/127.0.0.1:7450"]}, r"commands.listen: 'udp/127.0.0.1:7450' is not a tcp/"),
    ({"gains": {"K0": [5, 1]}}, r"commands.gains.K0: must be \[min, max\] with min <= max"),
    ({"gains": {"K0": [1, float("inf")]}}, r"commands.gains.K0\[1\]: must be finite"),
    ({"gains": {"K0": 3}}, r"commands.gains.K0: must be \[min, max\], got 3"),
    ({"gains": {"K0": [1, 2, 3]}}, r"commands.gains.K0: must have 2 values"),
    ({"queue_depth": 0}, r"commands.queue_depth: must be >= 1"),
    ({"enable": True}, r"commands.enable: unknown key"),
])
def test_table_errors_name_file_and_field(tmp_path, data, message):
    _creds(tmp_path, mode=0o644).rename(tmp_path / "world")
    with pytest.raises(ConfigError, match=message):
        parse_commands_table(Table(data, str(tmp_path / "arm.toml"), "commands"))


def test_gains_the_controller_does_not_take_are_a_config_error(tmp_path, model):
    cfg = CommandsConfig(enabled=True, credentials_file=str(_creds(tmp_path)), gains={"omega_n": (1.0, 50.0)},
                         source="arm.toml")
    with pytest.raises(ConfigError, match=r"arm.toml: commands.gains.omega_n: controller 'ismc_plus' does not take it"):
        RemoteControl.start(cfg, "arm", JOINTS, controller=make_controller("ismc_plus", model, DT))


# ---------------------------------------------------------------- real sessions, small real loop

class SmallLoop:
    """The part of ControlLoop that matters here: controller, its state, request_stop, one step
    per cycle and apply_pending between cycles."""

    def __init__(self, controller, remote: RemoteControl) -> None:
        self.controller = controller
        self.remote = remote
        self.state = controller.initial_state()
        self.stop_requested = False
        self.k = 0

    def request_stop(self) -> None:
        self.stop_requested = True

    def measurement(self) -> tuple[Measurement, Reference]:
        t = self.k * DT
        q_d = np.array([0.3 * np.sin(t), 0.2, -0.1])
        ref = Reference(q_d, np.array([0.3 * np.cos(t), 0.0, 0.0]), np.array([-0.3 * np.sin(t), 0.0, 0.0]))
        return Measurement(q_d + np.array([0.05, -0.04, 0.03]), np.array([0.1, -0.2, 0.05])), ref

    def cycle(self) -> tuple[np.ndarray, list]:
        meas, ref = self.measurement()
        tau, self.state = self.controller.step(self.state, meas, ref, DT)
        self.k += 1
        return tau, list(self.remote.apply_pending(self, 1_700_000_000_000_000_000 + self.k))


@pytest.fixture
def service(tmp_path, model):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = CommandsConfig(enabled=True, listen=(endpoint,), credentials_file=str(_creds(tmp_path)), gains=GAINS)
    records: queue.Queue = queue.Queue()
    controller = make_controller("ismc_plus", model, DT, {"K0": 5.0})
    remote = RemoteControl.start(cfg, "arm", JOINTS, controller=controller, overrides={"K0": 5.0},
                                 record=lambda *event: records.put(event))
    assert remote is not None
    with remote:
        yield endpoint, remote, SmallLoop(controller, remote), records


def _events(records: queue.Queue) -> list[tuple]:
    out = []
    while True:
        try:
            out.append(records.get_nowait())
        except queue.Empty:
            return out


def test_unauthenticated_sessions_are_refused(service):
    endpoint, remote, loop, _ = service
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(make_zenoh_config(connect=[endpoint], mode="client"))
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(client_zenoh_config([endpoint], "operator", "wrong"))
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(client_zenoh_config([endpoint], "intruder", "correct-horse"))
    assert remote.server.accepted == remote.server.rejected == 0 and len(remote.queue) == 0


def test_authenticated_gain_change_applies_between_cycles_and_keeps_state(service, model):
    endpoint, remote, loop, records = service
    for _ in range(50):  # let the integral and the conditional integrator build up some state
        _, results = loop.cycle()
        assert results == []
    old = loop.controller
    with zenoh.open(client_zenoh_config([endpoint], "operator", "correct-horse")) as client:
        reply = send_command(client, "arm", "gain", {"gains": {"K0": [2.0, 3.0, 4.0], "K_max": 120}})
    assert reply["ok"] and reply["queued"] and reply["applies"] == "next cycle"
    assert loop.controller is old  # nothing changes inside a cycle: only apply_pending swaps
    state_before = loop.state
    expected = make_controller("ismc_plus", model, DT, {"K0": [2.0, 3.0, 4.0], "K_max": [120.0] * 3})
    meas, ref = loop.measurement()
    tau_new, _ = expected.step(state_before, meas, ref, DT)
    tau_old, _ = old.step(state_before, meas, ref, DT)
    assert not np.array_equal(tau_new, tau_old)  # the gain change matters in this state

    tau, results = loop.cycle()  # steps with the old controller, then applies the command
    assert np.array_equal(tau, tau_old)
    assert [r[:3] for r in results] == [(reply["id"], "gain", True)]
    assert loop.controller is not old and type(loop.state) is type(state_before)
    assert loop.controller.params.K0.tolist() == [2.0, 3.0, 4.0] and loop.controller.params.K_max.tolist() == [120.0] * 3
    assert loop.controller.params.I_max.tolist() == pytest.approx([np.log(120.0)] * 3)  # derived default follows
    assert remote.overrides == {"K0": [2.0, 3.0, 4.0], "K_max": [120.0] * 3}

    # the next cycle uses the new gains from the state the old controller left
    state_after_swap = loop.state
    meas, ref = loop.measurement()
    tau_expected, _ = expected.step(state_after_swap, meas, ref, DT)
    tau_next, _ = loop.cycle()
    assert np.array_equal(tau_next, tau_expected)
    events = _events(records)
    assert [e[:2] for e in events] == [("info", "rpc"), ("info", "rpc"), ("info", PARAMS_EVENT)]
    assert "accepted" in events[0][2] and "applied" in events[1][2]
    assert events[1][3] == events[2][3] == 1_700_000_000_000_000_000 + 51  # stamped with the cycle that applied it
    assert json.loads(events[2][2]) == params_dict(expected)  # what hil replay rebuilds the controller from


def test_out_of_range_and_inconsistent_gains_are_refused_with_the_reason(service):
    endpoint, remote, loop, records = service
    old = loop.controller
    with zenoh.open(client_zenoh_config([endpoint], "operator", "correct-horse")) as client:
        with pytest.raises(CommandRejected, match=r"gains.K0\[joint2\] = 50 is out of range \[0.5, 20\]"):
            send_command(client, "arm", "gain", {"gains": {"K0": [1, 50, 1]}})
        # in range for each, but the controller's own cross-check refuses K_max <= K0
        with pytest.raises(CommandRejected, match=r"K_max must be > K0"):
            send_command(client, "arm", "gain", {"gains": {"K0": 15, "K_max": 10}})
    _, results = loop.cycle()
    assert results == [] and loop.controller is old and remote.overrides == {"K0": 5.0}
    assert (remote.server.accepted, remote.server.rejected) == (0, 2)
    events = _events(records)
    assert [e[0] for e in events] == ["warning", "warning"] and "out of range" in events[0][2]
    assert "K_max must be > K0" in events[1][2]


def test_remote_stop_requests_a_clean_stop_and_enable_is_refused_while_running(service):
    endpoint, remote, loop, records = service
    with zenoh.open(client_zenoh_config([endpoint], "operator", "correct-horse")) as client:
        with pytest.raises(CommandRejected, match="cannot be re-enabled remotely"):
            send_command(client, "arm", "enable")
        assert send_command(client, "arm", "stop", {"reason": "operator at the cell"})["ok"]
    assert not loop.stop_requested
    _, results = loop.cycle()
    assert loop.stop_requested and remote.stop_reason == "operator at the cell"
    assert results[0].verb == "stop" and results[0].applied
    assert [e[0] for e in _events(records)] == ["warning", "info", "info"]


def test_wait_for_enable_gates_the_start(service):
    endpoint, remote, loop, records = service
    outcome: queue.Queue = queue.Queue()
    waiter = threading.Thread(target=lambda: outcome.put(remote.wait_for_enable(timeout_s=20.0)))
    waiter.start()
    assert remote.waiting.wait(10.0)
    with zenoh.open(client_zenoh_config([endpoint], "operator", "correct-horse")) as client:
        with pytest.raises(CommandRejected, match="enable takes all joints"):
            send_command(client, "arm", "enable", {"joints": ["joint1"]})
        assert send_command(client, "arm", "enable")["enabled"] == "starting the drives"
        waiter.join(20.0)
        assert outcome.get_nowait() is True
        with pytest.raises(CommandRejected, match="cannot be re-enabled remotely"):
            send_command(client, "arm", "enable")  # once running, enable is refused


def test_stop_while_waiting_aborts_the_start(service):
    endpoint, remote, _, _ = service
    outcome: queue.Queue = queue.Queue()
    waiter = threading.Thread(target=lambda: outcome.put(remote.wait_for_enable(timeout_s=20.0)))
    waiter.start()
    assert remote.waiting.wait(10.0)
    with zenoh.open(client_zenoh_config([endpoint], "operator", "correct-horse")) as client:
        send_command(client, "arm", "stop")
    waiter.join(20.0)
    assert outcome.get_nowait() is False
    assert remote.wait_for_enable(timeout_s=0.0) is False


def test_wrapped_controller_cannot_take_remote_gains(tmp_path, model):
    from hil.faults import NanAfter

    cfg = CommandsConfig(enabled=True, listen=(f"tcp/127.0.0.1:{free_port()}",),
                         credentials_file=str(_creds(tmp_path)), gains=GAINS, source="arm.toml")
    with pytest.raises(ConfigError, match=r"commands.gains: .*cannot be rebuilt"):
        RemoteControl.start(cfg, "arm", JOINTS, controller=NanAfter(make_controller("ismc_plus", model, DT), 1.0))
    # without [commands.gains] it starts (stop and enable only) and serves no gain queryable
    with RemoteControl.start(dataclasses.replace(cfg, gains={}), "arm", JOINTS,
                             controller=NanAfter(make_controller("ismc_plus", model, DT), 1.0)) as remote, \
            zenoh.open(client_zenoh_config(list(cfg.listen), "operator", "correct-horse")) as client:
        with pytest.raises(CommandRejected, match="no reply"):
            send_command(client, "arm", "gain", {"gains": {"K0": 1}}, timeout=0.5)
        assert remote.server.accepted == 0


def test_busy_command_endpoint_is_a_config_error_naming_it(tmp_path, model):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        endpoint = f"tcp/127.0.0.1:{busy.getsockname()[1]}"
        cfg = CommandsConfig(enabled=True, listen=(endpoint,), credentials_file=str(_creds(tmp_path)), source="arm.toml")
        with pytest.raises(ConfigError, match=rf"arm.toml: commands.listen: cannot open the command session on \['{endpoint}'\]"):
            RemoteControl.start(cfg, "arm", JOINTS, controller=make_controller("ismc_plus", model, DT))
