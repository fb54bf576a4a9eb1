"""Remote commands: pure validation, the loop hand-off, and two real Zenoh sessions on loopback
where the server requires user/password authentication."""
from __future__ import annotations

import queue
import threading

import pytest
import zenoh

from hil.commands import (Command, CommandLimits, CommandQueue, CommandRejected, CommandServer, CommandSettings,
                          Verb, check_credentials_file, client_zenoh_config, command_zenoh_config, rpc_key,
                          send_command, start_commands, validate_command)
from hil.errors import ConfigError
from hil.zenoh_config import make_zenoh_config

from _hil_records import free_port

LIMITS = CommandLimits(joint_names=("j1", "j2", "j3"), gains={"K0": (0.0, 20.0), "K_max": (1.0, 100.0)})


def test_validation_accepts_good_commands():
    assert validate_command("stop", b"", LIMITS).args == {"reason": "remote stop"}
    assert validate_command(Verb.STOP, {"reason": "operator"}, LIMITS).args["reason"] == "operator"
    assert validate_command("enable", b'{"joints": ["j3", 0]}', LIMITS).args == {"joints": (0, 2)}
    assert validate_command("enable", None, LIMITS).args == {"joints": (0, 1, 2)}
    cmd = validate_command("gain", '{"gains": {"K0": 8, "K_max": [40, 50.5, 100]}}', LIMITS)
    assert cmd.verb is Verb.GAIN and cmd.args["gains"] == {"K0": (8.0, 8.0, 8.0), "K_max": (40.0, 50.5, 100.0)}


@pytest.mark.parametrize("verb,payload,reason", [
    ("gain", {"gains": {"K0": 25}}, r"gains.K0\[j1\] = 25 is out of range \[0, 20\]"),
    ("gain", {"gains": {"K_max": [40, 0.5, 40]}}, r"gains.K_max\[j2\] = 0.5 is out of range \[1, 100\]"),
    ("gain", {"gains": {"K0": [1, 2]}}, r"2 values for 3 joints"),
    ("gain", {"gains": {"K0": float("nan")}}, r"not a finite number"),
    ("gain", {"gains": {"K0": True}}, r"not a finite number"),
    ("gain", {"gains": {"lam": 3}}, r"gains.lam: not a remotely settable gain"),
    ("gain", {}, r"gains must be a non-empty object"),
    ("enable", {"joints": ["j9"]}, r"'j9' is not one of"),
    ("enable", {"joints": [3]}, r"3 is not one of"),
    ("stop", {"reason": 5}, r"reason must be a string"),
    ("stop", {"why": "x"}, r"unknown field\(s\) \['why'\]"),
    ("stop", b"[1, 2]", r"must be a JSON object"),
    ("stop", b"{oops", r"not JSON"),
    ("stop", b"{" + b" " * 5000 + b"}", r"at most 4096"),
    ("reboot", {}, r"unknown verb"),
])
def test_validation_refuses_with_a_reason(verb, payload, reason):
    with pytest.raises(CommandRejected, match=reason):
        validate_command(verb, payload, LIMITS)


def test_limits_must_be_sane():
    with pytest.raises(ConfigError, match="limits.gains.K0"):
        CommandLimits(joint_names=("a",), gains={"K0": (5.0, 1.0)})


def test_queue_poll_never_blocks_and_refuses_when_full():
    q = CommandQueue(depth=2)
    assert q.poll() is None
    cmd = Command(Verb.STOP, {"reason": "x"})
    q.submit(cmd)
    q.submit(cmd)
    with pytest.raises(CommandRejected, match="busy"):
        q.submit(cmd)
    assert q.poll() is cmd and len(q) == 1


def test_credentials_file_checks(tmp_path):
    path = tmp_path / "creds"
    with pytest.raises(ConfigError, match="no such file"):
        check_credentials_file(path)
    path.write_text("alice:pw\n")
    path.chmod(0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        check_credentials_file(path)
    path.chmod(0o600)
    assert check_credentials_file(path) == str(path)
    path.write_text("alice\n")
    with pytest.raises(ConfigError, match="line 1: expected user:password"):
        check_credentials_file(path)


def test_off_by_default():
    assert CommandSettings().enabled is False
    assert start_commands(CommandSettings(), "arm", {"stop": CommandQueue().submit}, LIMITS) is None
    with pytest.raises(ConfigError, match="credentials_file"):
        start_commands(CommandSettings(enabled=True), "arm", {"stop": CommandQueue().submit}, LIMITS)


@pytest.fixture
def server(tmp_path):
    creds = tmp_path / "creds"
    creds.write_text("operator:correct-horse\n")
    creds.chmod(0o600)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    records: queue.Queue = queue.Queue()
    loop_queue = CommandQueue()
    started = start_commands(CommandSettings(enabled=True, listen=(endpoint,), credentials_file=str(creds)), "arm",
                             {v: loop_queue.submit for v in Verb}, LIMITS,
                             record=lambda *event: records.put(event))
    assert started is not None
    session, srv = started
    yield endpoint, loop_queue, records, srv
    srv.close()
    session.close()


def test_unauthenticated_is_refused_and_authenticated_works(server):
    endpoint, loop_queue, records, srv = server
    # client mode fails at open when its only link is refused: no credentials, wrong password
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(make_zenoh_config(connect=[endpoint], mode="client"))
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(client_zenoh_config([endpoint], "operator", "wrong"))
    with zenoh.open(client_zenoh_config([endpoint], "operator", "correct-horse")) as client:
        reply = send_command(client, "arm", "gain", {"gains": {"K0": [4, 5, 6]}})
        assert reply["ok"] and reply["queued"] and reply["id"] == 1
        with pytest.raises(CommandRejected, match=r"gains.K_max\[j1\] = 500 is out of range \[1, 100\]"):
            send_command(client, "arm", "gain", {"gains": {"K_max": 500}})
        assert send_command(client, "arm", "stop", {"reason": "test"})["ok"]
        # an unauthenticated *peer* that keeps trying never gets a reply either
        with zenoh.open(make_zenoh_config(connect=[endpoint])) as intruder:
            for _ in range(3):
                assert list(intruder.get(rpc_key("arm", "stop"), payload=b"{}", timeout=0.5)) == []
            assert list(intruder.info.peers_zid()) == []
    # the loop side: accepted commands in order, refused one never reached it
    first, second = loop_queue.poll(), loop_queue.poll()
    assert first.verb is Verb.GAIN and first.args["gains"]["K0"] == (4.0, 5.0, 6.0)
    assert second.verb is Verb.STOP and second.args["reason"] == "test" and loop_queue.poll() is None
    assert (srv.accepted, srv.rejected) == (2, 1)
    events = [records.get(timeout=5) for _ in range(3)]
    assert [e[0] for e in events] == ["info", "warning", "info"] and all(e[1] == "rpc" for e in events)
    assert "out of range" in events[1][2] and "remote gain #1" in events[0][2]


def test_handler_can_refuse_and_only_handled_verbs_exist(tmp_path):
    creds = tmp_path / "c"
    creds.write_text("u:p\n")
    creds.chmod(0o600)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    seen = threading.Event()

    def refuse_enable(cmd: Command) -> None:
        seen.set()
        raise CommandRejected("enable", "drive j2 is in FAULT; reset it first")

    with zenoh.open(command_zenoh_config([endpoint], creds)) as s, \
            CommandServer(s, "arm", {"enable": refuse_enable}, LIMITS), \
            zenoh.open(client_zenoh_config([endpoint], "u", "p")) as client:
        with pytest.raises(CommandRejected, match="in FAULT"):
            send_command(client, "arm", "enable")
        assert seen.is_set()
        with pytest.raises(CommandRejected, match="no reply"):
            send_command(client, "arm", "stop", timeout=0.5)  # no stop handler: no queryable
