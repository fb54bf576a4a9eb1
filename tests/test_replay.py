"""`hil replay`: real lockstep demos (hub, plant, controller processes) replayed bit for bit,
and modified copies of their recordings (written with mcap's own writer) caught where the
change is: a torque in the record, a state frame on the wire, the config file."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from hil.readback import read_recording
from hil.replay import replay
from tests.conftest import CONFIGS, REPO

Edit = Callable[[str, Message], bytes | None]


def run_demo(out: Path, config: Path, duration_s: float) -> Path:
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--config", str(config), "--duration", str(duration_s),
                           "--clock", "lockstep", "--out", str(out), "--zenoh-listen", "tcp/127.0.0.1:0"],
                          cwd=REPO, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out / "run.mcap"


@pytest.fixture(scope="module")
def cia402_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return run_demo(tmp_path_factory.mktemp("cia402") / "run", CONFIGS / "arm3dof.toml", 1.0)


@pytest.fixture(scope="module")
def mit_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return run_demo(tmp_path_factory.mktemp("mit") / "run", CONFIGS / "arm3dof_mit.toml", 0.5)


def rewrite(src: Path, dst: Path, edit: Edit = lambda topic, m: None,
            metadata: Callable[[str, dict], dict] = lambda name, d: d) -> None:
    """Copy an MCAP record by record in file order; edit(topic, message) may return new data."""
    topics: dict[int, str] = {}
    with open(src, "rb") as f, open(dst, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="hil", library="tests")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for record in StreamReader(f).records:
            if isinstance(record, Schema):
                schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                topics[record.id] = record.topic
                channel_ids[record.id] = writer.register_channel(record.topic, record.message_encoding,
                                                                 schema_ids[record.schema_id])
            elif isinstance(record, Message):
                data = edit(topics[record.channel_id], record)
                writer.add_message(channel_ids[record.channel_id], record.log_time,
                                   record.data if data is None else data, record.publish_time, record.sequence)
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, metadata(record.name, dict(record.metadata)))
        writer.finish()


def nudge_torque(field: str, cycle: int, joint: int) -> Edit:
    """One ulp up on one torque of one /controller message."""
    def edit(topic: str, m: Message) -> bytes | None:
        if topic != "/controller" or m.sequence != cycle:
            return None
        d = json.loads(m.data)
        d[field][joint] = float(np.nextafter(d[field][joint], np.inf))
        return json.dumps(d).encode()
    return edit


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", "replay", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=120)


def test_cia402_lockstep_demo_replays_bit_identical(cia402_run: Path, tmp_path: Path) -> None:
    result = replay(cia402_run)
    assert result.identical, result.as_dict()
    assert result.cycles_compared == 1000
    assert result.first_divergence is None
    proc = cli(str(cia402_run), "--json", str(tmp_path / "r.json"))
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["identical"] is True and doc["cycles_compared"] == 1000 and doc["first_divergence"] is None


def test_a_copy_without_edits_is_still_identical(cia402_run: Path, tmp_path: Path) -> None:
    """The rewriting helper itself changes nothing replay looks at."""
    copy = tmp_path / "copy.mcap"
    rewrite(cia402_run, copy)
    assert replay(copy).identical


@pytest.mark.parametrize("field,cycle,joint", [("tau_cmd", 500, 1), ("tau_ctrl", 731, 2)])
def test_one_tampered_torque_is_reported_at_its_cycle_and_joint(cia402_run: Path, tmp_path: Path, field: str,
                                                                cycle: int, joint: int) -> None:
    copy = tmp_path / "tampered.mcap"
    rewrite(cia402_run, copy, nudge_torque(field, cycle, joint))
    proc = cli(str(copy), "--json", str(tmp_path / "r.json"))
    assert proc.returncode == 1, proc.stdout + proc.stderr
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["identical"] is False
    assert doc["cycles_compared"] == 1000
    first = doc["first_divergence"]
    assert (first["cycle"], first["joint"], first["field"]) == (cycle, f"joint{joint + 1}", field)
    assert first["recorded"] == float(np.nextafter(first["replayed"], np.inf))
    assert doc["divergent_cycles"] == 1  # the record, not the controller, was changed: nothing carries over


def test_replay_in_small_windows_gives_the_verdict_of_one_window(cia402_run: Path, tmp_path: Path) -> None:
    """The run is read in windows (hil.readback_stream): a margin of 5 cycles, many windows,
    must give exactly the result of reading the whole second in one, clean or tampered."""
    from hil.readback_stream import RunStream

    assert len(list(RunStream(cia402_run, margin_cycles=5).windows())) > 20
    assert replay(cia402_run, margin_cycles=5).as_dict() == replay(cia402_run).as_dict()
    copy = tmp_path / "tampered.mcap"
    rewrite(cia402_run, copy, nudge_torque("tau_cmd", 777, 2))
    small, whole = replay(copy, margin_cycles=5), replay(copy)
    assert small.as_dict() == whole.as_dict()
    assert (small.first_divergence.cycle, small.first_divergence.field) == (777, "tau_cmd")


def test_a_tampered_state_frame_is_caught_by_decoding_the_wire(cia402_run: Path, tmp_path: Path) -> None:
    """Replay decodes TPDO1 (node 3 -> joint3) itself: one count more on the wire is a q mismatch."""
    cycle = 200

    def edit(topic: str, m: Message) -> bytes | None:
        if topic != "/can/frames" or m.sequence != cycle:
            return None
        d = json.loads(m.data)
        if d["dir"] != "rx" or d["id"] != 0x183:
            return None
        data = bytearray(bytes.fromhex(d["data"]))
        data[:4] = (int.from_bytes(data[:4], "little", signed=True) + 1).to_bytes(4, "little", signed=True)
        d["data"] = data.hex()
        return json.dumps(d).encode()

    copy = tmp_path / "frame.mcap"
    rewrite(cia402_run, copy, edit)
    result = replay(copy)
    assert not result.identical
    first = result.first_divergence
    assert (first.cycle, first.joint, first.field) == (cycle, "joint3", "q")


def test_a_tampered_command_frame_is_caught(cia402_run: Path, tmp_path: Path) -> None:
    cycle = 321

    def edit(topic: str, m: Message) -> bytes | None:
        if topic != "/can/frames" or m.sequence != cycle:
            return None
        d = json.loads(m.data)
        if d["dir"] != "tx" or d["id"] != 0x201:
            return None
        data = bytearray(bytes.fromhex(d["data"]))
        data[2] ^= 0x01  # lowest bit of the target torque
        d["data"] = data.hex()
        return json.dumps(d).encode()

    copy = tmp_path / "command.mcap"
    rewrite(cia402_run, copy, edit)
    first = replay(copy).first_divergence
    assert (first.cycle, first.joint, first.field) == (cycle, "joint1", "command_frame")


def test_mit_demo_replays_bit_identical(mit_run: Path, tmp_path: Path) -> None:
    result = replay(mit_run)
    assert result.identical, result.as_dict()
    assert result.cycles_compared == 500
    copy = tmp_path / "tampered.mcap"
    rewrite(mit_run, copy, nudge_torque("tau_cmd", 123, 0))
    first = replay(copy).first_divergence
    assert (first.cycle, first.joint, first.field) == (123, "joint1", "tau_cmd")


def test_controller_faults_are_applied_as_hil_run_applies_them(cia402_run: Path) -> None:
    """A run without faults replayed as if it had `--fault saturate:joint2,5`: the first cycle
    whose joint2 torque exceeds 5 N·m diverges on tau_cmd (the limit), not on tau_ctrl."""
    rec = read_recording(cia402_run).cycles
    first_over = int(np.argmax(np.abs(rec["tau_ctrl"][:, 1]) > 5.0))
    assert abs(rec["tau_ctrl"][first_over, 1]) > 5.0
    result = replay(cia402_run, faults=("saturate:joint2,5",))
    d = result.first_divergence
    assert (d.cycle, d.joint, d.field) == (first_over, "joint2", "tau_cmd")
    assert abs(d.replayed) == 5.0


def test_a_config_that_is_gone_is_one_clear_error_and_config_overrides(cia402_run: Path, tmp_path: Path) -> None:
    gone = str(tmp_path / "deleted" / "arm3dof.toml")
    copy = tmp_path / "moved.mcap"
    rewrite(cia402_run, copy, metadata=lambda name, d: d | {"config": gone} if name == "hil.run" else d)
    proc = cli(str(copy))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and gone in lines[0] and "no longer exists" in lines[0] and "--config" in lines[0]
    assert cli(str(copy), "--config", str(CONFIGS / "arm3dof.toml")).returncode == 0


def test_changed_controller_parameters_are_a_divergence(cia402_run: Path, tmp_path: Path) -> None:
    """Replay builds the controller from the recorded parameters: other gains, other torques;
    a parameter the controller's name pins (ismc: sat switching) is reported as such."""
    def edit_params(change: dict) -> Callable[[str, dict], dict]:
        def edit(name: str, d: dict) -> dict:
            if name != "hil.run":
                return d
            return d | {"params": json.dumps(json.loads(d["params"]) | change)}
        return edit

    gains = tmp_path / "gains.mcap"
    rewrite(cia402_run, gains, metadata=edit_params({"lambda": [10.0, 10.0, 10.0]}))
    first = replay(gains).first_divergence
    assert first is not None and first.field == "tau_ctrl" and first.cycle == 0
    pinned = tmp_path / "pinned.mcap"
    rewrite(cia402_run, pinned, metadata=edit_params({"switching": "sgn"}))
    result = replay(pinned)
    assert not result.identical
    assert result.first_divergence.field == "params"
    assert result.first_divergence.recorded == {"switching": "sgn"}


def test_a_recording_from_before_a_parameter_existed_still_replays(cia402_run: Path, tmp_path: Path) -> None:
    """velocity_filter_hz came later (controller.registry.ADDED_PARAMETERS): a run recorded
    without it ran unfiltered and replays identical; recorded with it on, the filter counts."""
    def edit_params(change: Callable[[dict], dict]) -> Callable[[str, dict], dict]:
        def edit(name: str, d: dict) -> dict:
            return d if name != "hil.run" else d | {"params": json.dumps(change(json.loads(d["params"])))}
        return edit

    assert "velocity_filter_hz" in json.loads(read_recording(cia402_run).metadata["hil.run"]["params"])
    older = tmp_path / "older.mcap"
    rewrite(cia402_run, older, metadata=edit_params(lambda p: {k: v for k, v in p.items() if k != "velocity_filter_hz"}))
    assert replay(older).identical
    filtered = tmp_path / "filtered.mcap"
    rewrite(cia402_run, filtered, metadata=edit_params(lambda p: p | {"velocity_filter_hz": [40.0] * 3}))
    first = replay(filtered).first_divergence
    assert first is not None and first.field in ("tau_ctrl", "tau_cmd") and first.cycle == 1  # the 1st sample is unfiltered


def test_an_unreadable_recording_is_one_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "garbage.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 4)
    proc = cli(str(bad))
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and str(bad) in proc.stderr
