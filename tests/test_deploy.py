"""Deployment files cannot drift from the code: configs/hil.service against hil/supervisor.py
and hil/cli.py; docs/deploy.md's TOML snippets against hil.config.parse_config."""
from __future__ import annotations

import configparser
import re
import shlex
import tomllib
from pathlib import Path

import pytest

from hil.cli import build_parser
from hil.config import parse_config
from hil.errors import ConfigError
from hil.supervisor import StopReason

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
UNIT = CONFIGS / "hil.service"
DEPLOY = ROOT / "docs" / "deploy.md"
BASE_CONFIG = CONFIGS / "arm3dof.toml"


def _unit(path: Path) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(interpolation=None, strict=False, empty_lines_in_values=False)
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read_string(path.read_text())
    return parser


@pytest.fixture(scope="module")
def unit() -> configparser.ConfigParser:
    return _unit(UNIT)


def _exec_args(unit: configparser.ConfigParser) -> list[str]:
    return shlex.split(unit["Service"]["ExecStart"])


def test_unit_runs_hil_run_with_arguments_the_cli_accepts(unit) -> None:
    argv = _exec_args(unit)
    assert Path(argv[0]).name == "hil" and argv[1] == "run"
    args = build_parser().parse_args(argv[1:])  # SystemExit on an option the CLI does not have
    assert args.command == "run" and args.priority > 0 and args.cpu is not None
    # the installed config is one of the shipped configs, copied to /etc/hil/
    config = Path(args.config)
    assert config.is_absolute() and config.parent == Path("/etc/hil")
    assert (CONFIGS / config.name).exists(), f"{config.name} is not a config in configs/"
    # the loop's CPU is one the service may run on
    allowed = {int(c) for c in unit["Service"]["CPUAffinity"].split()}
    assert args.cpu in allowed


def test_every_stop_reason_prevents_a_restart(unit) -> None:
    service = unit["Service"]
    assert service["Restart"] == "on-failure"
    prevented = set(service["RestartPreventExitStatus"].split())
    reasons = [r for r in StopReason if r is not StopReason.NONE]
    missing = [f"{r.name}={int(r)}" for r in reasons if str(int(r)) not in prevented]
    assert not missing, f"StopReason exit codes restartable by systemd: {missing}"
    assert str(int(StopReason.NONE)) not in prevented  # 0 is a clean exit, not a failure
    # the exit codes that are not StopReasons but also mean "do not restart into torque"
    assert {"1", "2", "3", "130", "SIGSEGV", "SIGABRT", "SIGKILL"} <= prevented
    assert int(unit["Unit"]["StartLimitBurst"]) <= 10 and int(unit["Unit"]["StartLimitIntervalSec"]) >= 60


def test_unit_has_the_rights_the_loop_needs_and_stops_the_sink_cleanly(unit) -> None:
    service = unit["Service"]
    assert service["User"] and service["User"] != "root"
    assert "CAP_SYS_NICE" in service["AmbientCapabilities"].split()
    assert "CAP_SYS_NICE" in service["CapabilityBoundingSet"].split()
    assert service["LimitMEMLOCK"] == "infinity"
    assert service["KillMode"] == "mixed"  # SIGTERM to the controller only; it finishes the sink child


def test_the_check_fails_when_a_stop_reason_is_missing(tmp_path) -> None:
    text = UNIT.read_text().replace(" 13 ", " ")
    broken = tmp_path / "hil.service"
    broken.write_text(text)
    with pytest.raises(AssertionError, match="FEEDBACK_LOST=13"):
        test_every_stop_reason_prevents_a_restart(_unit(broken))


def test_can0_network_and_link_match_the_docs() -> None:
    network = _unit(CONFIGS / "80-can0.network")
    assert network["Match"]["Name"] == "can0"
    assert network["CAN"]["BitRate"] == "1000000" and network["CAN"]["RestartSec"] == "100ms"
    link = _unit(CONFIGS / "70-can0.link")
    assert int(link["Link"]["TransmitQueueLength"]) == 1000
    doc = DEPLOY.read_text()
    assert "ip link set can0 up type can bitrate 1000000 restart-ms 100" in doc
    assert "txqueuelen 1000" in doc


# ------------------------------------------------------------------ docs/deploy.md TOML snippets
def _toml_blocks() -> list[tuple[int, str]]:
    text = DEPLOY.read_text()
    return [(text[: m.start()].count("\n") + 1, m.group(1))
            for m in re.finditer(r"```toml\n(.*?)```", text, flags=re.S)]


def _complete(snippet: dict) -> dict:
    """A snippet as a whole config: what it does not give comes from configs/arm3dof.toml; a
    snippet with buses but no joints gets the base joints on its first bus; a snippet with one
    joint and no bus is the template of every joint (names and node ids from the base), since
    a bus carries one protocol; MIT joints take the base buses without their CiA 402 SYNC counter."""
    data = tomllib.loads(BASE_CONFIG.read_text())
    if snippet.get("joint") and all(j.get("protocol") == "mit" for j in snippet["joint"]):
        data["bus"] = [{k: v for k, v in b.items() if k != "sync_counter"} for b in data["bus"]]
    merged = {**data, **snippet}
    if "bus" in snippet and "joint" not in snippet:
        first = snippet["bus"][0]["name"]
        merged["joint"] = [{**j, "bus": first} for j in data["joint"]]
    if "joint" in snippet and "bus" not in snippet:
        names = {b["name"] for b in data["bus"]}
        assert all(j["bus"] in names for j in snippet["joint"])
        if len(snippet["joint"]) == 1:
            template = snippet["joint"][0]
            merged["joint"] = [{**template, "name": j["name"], "node_id": j["node_id"]} for j in data["joint"]]
    return merged


def test_deploy_doc_has_the_adapter_snippets() -> None:
    interfaces = set()
    for _, block in _toml_blocks():
        for bus in tomllib.loads(block).get("bus", []):
            interfaces.add(bus.get("interface"))
    assert {"socketcan", "pcan", "kvaser", "slcan", "gs_usb"} <= interfaces


@pytest.mark.parametrize("line,block", _toml_blocks(), ids=lambda v: str(v) if isinstance(v, int) else "")
def test_deploy_doc_toml_snippet_is_a_valid_config(line, block) -> None:
    snippet = tomllib.loads(block)  # a syntax error fails here, naming the line via the id
    assert "bus" in snippet or "joint" in snippet, f"docs/deploy.md:{line}: a toml block without [[bus]] or [[joint]]"
    cfg = parse_config(_complete(snippet), str(CONFIGS / "deploy_doc.toml"))
    for bus in snippet.get("bus", []):
        got = cfg.bus(bus["name"])
        assert got.interface == bus["interface"] and got.channel == bus["channel"]
        assert got.options == bus.get("options", {})


def test_the_snippet_check_can_fail() -> None:
    bad = tomllib.loads('[[bus]]\nname = "can0"\ninterface = "socketcan"\nchannel = "can0"\nbitrate = 2000000\n')
    with pytest.raises(ConfigError, match="bitrate"):
        parse_config(_complete(bad), str(CONFIGS / "deploy_doc.toml"))
