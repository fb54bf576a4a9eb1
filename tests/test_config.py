"""Config errors name the file, the field and the allowed range; good configs load."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from hil.config import load_config
from hil.errors import ConfigError
from hil.scenario import load_scenario
from tests.conftest import CONFIGS

BASE = (CONFIGS / "arm3dof.toml").read_text()


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "robot.toml"
    # the shipped config refers to its scenario relative to configs/
    path.write_text(text.replace('scenario = "scenarios/arm3dof.toml"', f'scenario = "{CONFIGS}/scenarios/arm3dof.toml"'))
    return path


def test_shipped_config_loads() -> None:
    cfg = load_config(CONFIGS / "arm3dof.toml")
    assert cfg.robot == "arm3dof"
    assert cfg.joint_names == ("joint1", "joint2", "joint3")
    assert [j.node_id for j in cfg.joints] == [1, 2, 3]
    assert cfg.scenario.n_joints == 3
    assert cfg.telemetry.listen == ("tcp/127.0.0.1:7447",)
    assert (cfg.recording.part_minutes, cfg.recording.part_mb) == (60.0, 1024.0)  # long services stay bounded


@pytest.mark.parametrize("old,new,field,words", [
    ("node_id = 2", "node_id = 300", "joint[1].node_id", "<= 127"),
    ("node_id = 2", "node_id = 1", "joint[1].node_id", "used twice"),
    ("gear_ratio = 10.0\ncounts_per_rev = 16384\nrated_torque = 1.0\ntorque_limit = 40.0\nvelocity_limit = 10.0\nposition_limits = [-2.5, 2.5]",
     "gear_ratio = -1.0\ncounts_per_rev = 16384\nrated_torque = 1.0\ntorque_limit = 40.0\nvelocity_limit = 10.0\nposition_limits = [-2.5, 2.5]",
     "joint[1].gear_ratio", "> 0.0"),
    ('protocol = "cia402"\nnode_id = 3', 'protocol = "canopen"\nnode_id = 3', "joint[2].protocol", "cia402, mit"),
    ("bitrate = 1000000", "bitrate = 2000000", "bus[0].bitrate", "<= 1000000"),
    ("bitrate = 1000000", "bitrate = 1000000\nbitrat = 5", "bus[0].bitrat", "unknown key"),
    ('bus = "can0"\nprotocol = "cia402"\nnode_id = 3', 'bus = "can9"\nprotocol = "cia402"\nnode_id = 3', "joint[2].bus", "no [[bus]] named 'can9'"),
    ("position_limits = [-3.0, 3.0]", "position_limits = [3.0, -3.0]", "joint[0].position_limits", "min < max"),
    ("decimation = 10", "decimation = 0", "telemetry.decimation", ">= 1"),
    ("sync_counter = 10 ", "sync_counter = 15 ", "bus[0].sync_counter", "multiple of 10"),
    ("sync_counter = 10 ", "sync_counter = 250 ", "bus[0].sync_counter", "<= 240"),
    ('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["localhost"]', "telemetry.listen", "not a Zenoh endpoint"),
    ('name = "arm3dof"', 'name = "arm 3dof"', "robot.name", "Zenoh key chunk"),
    ('io_schedule = "overlapped"', 'io_schedule = "pipelined"', "controller.io_schedule", "sequential, overlapped"),
    ("rate_hz = 1000.0", "rate_hz = 1000.0\ncollect_window = 1.5", "controller.collect_window", "<= 1.0"),
    ('dir = "runs"', 'dir = "runs"\npart_mb = -1', "recording.part_mb", ">= 0.0"),
    ('dir = "runs"', 'dir = "runs"\npart_minutes = "hourly"', "recording.part_minutes", "number"),
])
def test_bad_field_is_named(tmp_path: Path, old: str, new: str, field: str, words: str) -> None:
    assert old in BASE, old
    path = write(tmp_path, BASE.replace(old, new, 1))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert message.startswith(str(path)), message
    assert f": {field}: " in message, message
    assert words in message, message


def test_missing_joint_is_reported_against_scenario(tmp_path: Path) -> None:
    text = BASE[: BASE.index('[[joint]]\nname = "joint3"')] + BASE[BASE.index("[controller]"):]
    with pytest.raises(ConfigError, match="has 3 joints, the config lists 2"):
        load_config(write(tmp_path, text))


def test_syntax_error_names_file(tmp_path: Path) -> None:
    path = write(tmp_path, BASE + "\n[oops\n")
    with pytest.raises(ConfigError, match=r"<syntax>"):
        load_config(path)


def test_a_directory_where_a_file_belongs_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"is a directory"):
        load_config(tmp_path)
    # a bare name that happens to be a directory here (".") is taken as a path, not a shipped name
    path = write(tmp_path, BASE.replace('scenario = "scenarios/arm3dof.toml"', 'scenario = "."', 1))
    with pytest.raises(ConfigError, match=r"robot\.scenario: .*is a directory"):
        load_config(path)


def test_scenario_errors_name_field(tmp_path: Path) -> None:
    text = (CONFIGS / "scenarios" / "arm3dof.toml").read_text().replace("amplitude = [1.0, 0.4, 0.4]", "amplitude = [1.0, 0.4]")
    text = text.replace('"../urdf/', f'"{CONFIGS}/urdf/')
    path = tmp_path / "s.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"reference\.amplitude: must have 3 values"):
        load_scenario(path)


@pytest.mark.parametrize("value, error", [(None, None), ("40.0", None),
                                          ("-1.0", r"plant\.answer_delay_us: .*-1"), ('"fast"', r"plant\.answer_delay_us")])
def test_the_emulated_drives_turnaround_is_read_in_microseconds(tmp_path: Path, value: str | None,
                                                                error: str | None) -> None:
    text = (CONFIGS / "scenarios" / "arm3dof.toml").read_text().replace('"../urdf/', f'"{CONFIGS}/urdf/')
    if value is not None:
        text = text.replace("substep_s = 1e-4", f"substep_s = 1e-4\nanswer_delay_us = {value}")
    path = tmp_path / "s.toml"
    path.write_text(text)
    if error is not None:
        with pytest.raises(ConfigError, match=error):
            load_scenario(path)
        return
    expected = 0.0 if value is None else float(value) * 1e-6
    assert load_scenario(path).plant_answer_delay_s == pytest.approx(expected)


def test_cli_config_error_is_one_line_and_nonzero(tmp_path: Path) -> None:
    path = write(tmp_path, BASE.replace("node_id = 2", "node_id = 0", 1))
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--config", str(path), "--duration", "1"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "joint[1].node_id" in lines[0] and ">= 1" in lines[0]


def test_drive_watchdogs_come_from_the_config(tmp_path: Path) -> None:
    from hil.buses import cia402_joints, group_joints

    text = BASE.replace("rpdo_watchdog_ms = 100 ", "rpdo_watchdog_ms = 20  ", 1)
    text = text.replace("abort_connection_option = 1 ", "abort_connection_option = 3 ", 1)
    cfg = load_config(write(tmp_path, text))
    joints = cia402_joints(group_joints(cfg)[0])
    assert (joints[0].rpdo_watchdog_ms, joints[0].abort_connection_option) == (20, 3)
    assert joints[1].rpdo_watchdog_ms == 100  # the default where the file says nothing
    with pytest.raises(ConfigError, match=r"joint\[0\]\.abort_connection_option: must be <= 3"):
        load_config(write(tmp_path, BASE.replace("abort_connection_option = 1 ", "abort_connection_option = 7 ", 1)))


def test_io_schedule_defaults_and_its_own_collect_window(tmp_path: Path) -> None:
    demo = load_config(CONFIGS / "arm3dof.toml").controller  # the demo's config picks overlapped
    assert (demo.io_schedule, demo.collect_window) == ("overlapped", 0.8)
    cfg = load_config(write(tmp_path, BASE.replace('io_schedule = "overlapped"', "", 1)))
    assert (cfg.controller.io_schedule, cfg.controller.collect_window) == ("sequential", 0.9)  # the default


MIT_BASE = (CONFIGS / "arm3dof_mit.toml").read_text()


@pytest.mark.parametrize("old,new,field,words", [
    # AK80-9: ±12.5 rad, ±50 rad/s, ±18 N·m at the motor output; through gear_ratio 4 at the joint
    ("position_limits = [-3.0, 3.0]", "position_limits = [-3.2, 3.0]", "joint[0].position_limits", "(-3.125, 3.125)"),
    ("velocity_limit = 10.0", "velocity_limit = 12.5", "joint[0].velocity_limit", "below the 12.5 rad/s"),
    ("torque_limit = 40.0", "torque_limit = 80.0", "joint[0].torque_limit", "72 N·m"),
    ('motor_model = "AK80-9"', 'motor_model = "AK99-1"', "joint[0].motor_model", "unknown MIT motor model 'AK99-1'"),
])
def test_mit_limits_must_lie_inside_the_motors_reply_range(tmp_path: Path, old: str, new: str, field: str,
                                                          words: str) -> None:
    """A reading clamped at the end of the MIT range would hide a joint that went beyond it."""
    assert old in MIT_BASE, old
    path = write(tmp_path, MIT_BASE.replace(old, new, 1))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert f": {field}: " in str(info.value) and words in str(info.value), str(info.value)


def test_an_mit_bus_has_no_sync_counter(tmp_path: Path) -> None:
    path = write(tmp_path, MIT_BASE.replace("bitrate = 1000000", "bitrate = 1000000\nsync_counter = 10", 1))
    with pytest.raises(ConfigError, match=r": bus\[0\]\.sync_counter: bus can0 has no CiA 402 drives: MIT motors have no SYNC"):
        load_config(path)
    assert load_config(write(tmp_path, MIT_BASE.replace("bitrate = 1000000", "bitrate = 1000000\nsync_counter = 0", 1)))


def test_shipped_mit_configs_fit_their_motors() -> None:
    for name in ("arm3dof_mit.toml", "arm3dof_mit_fd.toml"):
        assert all(j.protocol == "mit" for j in load_config(CONFIGS / name).joints)


def test_the_loops_delay_reaches_a_controller_that_takes_it(tmp_path: Path) -> None:
    """ismc_plus sizes its default bandwidth for the schedule's delay (1 period sequential, 2 overlapped)."""
    assert load_config(CONFIGS / "arm3dof.toml").controller.params["delay_periods"] == 2
    sequential = load_config(write(tmp_path, BASE.replace('io_schedule = "overlapped"', "", 1))).controller
    assert sequential.params["delay_periods"] == 1
    pinned = BASE.replace('io_schedule = "overlapped"', 'io_schedule = "overlapped"\nparams = { delay_periods = 3 }', 1)
    assert load_config(write(tmp_path, pinned)).controller.params["delay_periods"] == 3  # the file wins
    other = BASE.replace('io_schedule = "overlapped"', 'io_schedule = "overlapped"\nname = "ctpd"', 1)
    assert "delay_periods" not in load_config(write(tmp_path, other)).controller.params
