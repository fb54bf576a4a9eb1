"""Bad input: every decoder and the config loader fed random and garbled input (hypothesis).

The contract: whatever the bytes or the TOML, only the package's own exceptions escape
(drivers.errors.DriveError, virtual_bus.errors.VirtualBusError, hil.errors.HilError,
controller.errors.ControllerError); never an IndexError, KeyError, struct.error, TypeError...

Sizes: CI by default (a few seconds for the file); nightly with HIL_FUZZ_EXAMPLES=100000
(that many examples per test). The profiles are registered here, applied per test (loading a
profile would change every other module's hypothesis settings).
"""
from __future__ import annotations

import functools
import os
import shutil
import tempfile
import tomllib
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from controller.errors import ControllerError
from drivers.cia402 import codec as cia
from drivers.cia402.statemachine import decode_command as decode_controlword
from drivers.cia402.statemachine import decode_state
from drivers.errors import DriveError
from drivers.mit import codec as mit
from hil.config import load_config, parse_config
from hil.errors import ConfigError, HilError
from hil.readback import read_recording
from hil.recording import McapRecorder
from hil.scenario import parse_scenario
from virtual_bus import wire
from virtual_bus.errors import VirtualBusError

from _hil_records import make_cycles, make_frames
from tests.conftest import CONFIGS

OWN = (DriveError, VirtualBusError, HilError, ControllerError)
NIGHTLY = int(os.environ.get("HIL_FUZZ_EXAMPLES", "0"))
_COMMON = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                                     HealthCheck.function_scoped_fixture], database=None)
settings.register_profile("hil-fuzz-ci", max_examples=150, **_COMMON)
settings.register_profile("hil-fuzz-ci-files", max_examples=40, **_COMMON)  # each example writes/reads a file
settings.register_profile("hil-fuzz-nightly", max_examples=max(NIGHTLY, 1), **_COMMON)
FAST = settings.get_profile("hil-fuzz-nightly" if NIGHTLY else "hil-fuzz-ci")
FILES = settings.get_profile("hil-fuzz-nightly" if NIGHTLY else "hil-fuzz-ci-files")


def only_own(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """Call fn; an own exception is fine (returned as None), anything else fails the test."""
    try:
        return fn(*args, **kwargs)
    except OWN:
        return None


can_ids = st.integers(0, 0x7FF) | st.integers(0, 2**32 - 1)
payloads = st.binary(max_size=72)

# --------------------------------------------------------------------------- CiA 402 codec


@FAST
@given(can_id=can_ids, data=payloads)
def test_cia402_decoders_raise_only_drive_errors(can_id: int, data: bytes) -> None:
    only_own(cia.decode_nmt, data)
    only_own(cia.decode_heartbeat, can_id, data)
    only_own(cia.decode_emcy, can_id, data)
    only_own(cia.decode_rpdo1, can_id, data)
    only_own(cia.decode_tpdo2, can_id, data)
    frame = only_own(cia.decode_tpdo1, can_id, data)
    if frame is not None:  # what the host does with it next
        cia.tpdo1_to_si(frame, cia.JointScaling(gear_ratio=10.0, counts_per_rev=16384))
    only_own(cia.split_cob_id, can_id)


@FAST
@given(word=st.integers(0, 0xFFFF))
def test_cia402_status_and_controlwords_decode_or_raise_drive_errors(word: int) -> None:
    only_own(decode_state, word)
    only_own(decode_controlword, word)


@FAST
@given(code=st.integers(0, 0xFFFF))
def test_every_emcy_code_has_a_text(code: int) -> None:
    assert cia.emcy_text(code)


# --------------------------------------------------------------------------- MIT codec

RANGES = mit.MitRanges.symmetric(12.5, 50.0, 18.0)


@FAST
@given(can_id=st.integers(0, 0x7FF), data=payloads, flavour=st.sampled_from(list(mit.ReplyFlavour)))
def test_mit_decoders_raise_only_drive_errors(can_id: int, data: bytes, flavour: mit.ReplyFlavour) -> None:
    only_own(mit.classify, data, can_id=can_id)
    command = only_own(mit.decode_command, data, RANGES, can_id=can_id)
    reply = only_own(mit.decode_reply, data, RANGES, flavour=flavour, can_id=can_id)
    for decoded in (command, reply):
        if decoded is not None:
            assert all(np.isfinite(x) for x in decoded[:5] if isinstance(x, float))
    if reply is not None:
        assert isinstance(mit.reply_error_text(reply.error, flavour), str)


finite_or_not = st.floats(allow_nan=True, allow_infinity=True) | st.integers(-10**6, 10**6)


@FAST
@given(bounds=st.lists(finite_or_not, min_size=6, max_size=6))
def test_mit_ranges_from_garbage_raise_only_drive_errors(bounds: list[float]) -> None:
    only_own(mit.MitRanges, *bounds)


# --------------------------------------------------------------------------- SocketCAN wire


def _frame_like(size: int) -> st.SearchStrategy[bytes]:
    return st.binary(min_size=size, max_size=size)


@FAST
@given(buf=_frame_like(wire.CAN_MTU) | _frame_like(wire.CANFD_MTU) | _frame_like(wire.RX_CAN_SIZE) | payloads
       | st.binary(max_size=200))
def test_wire_decode_raises_only_wire_errors(buf: bytes) -> None:
    frame = only_own(wire.decode, buf)
    if frame is not None:
        msg = wire.to_message(frame)
        assert wire.pack(msg)[:8] is not None  # a decoded frame encodes again
    if len(buf) >= wire.CAN_MTU:
        only_own(wire.decode, buf, wire.CAN_MTU)  # how the hub calls it: a prefix of its buffer


@FAST
@given(body=st.binary(max_size=300) | st.text(max_size=300).map(str.encode))
@example(body=b"[" * 100_000)  # json's recursion limit: RecursionError is not a ValueError
@example(body=b'{"op": 1}')
@example(body=b"\xff\xfe")
def test_wire_control_decode_raises_only_wire_errors(body: bytes) -> None:
    only_own(wire.decode_control, wire.CONTROL_MAGIC + body)
    only_own(wire.decode_control, body)


# --------------------------------------------------------------------------- MCAP recordings

JOINTS = ["joint1", "joint2", "joint3"]


@functools.lru_cache(maxsize=1)
def real_recording() -> bytes:
    """A small real recording (McapRecorder, several chunks, events, drive status)."""
    path = Path(tempfile.mkdtemp(prefix="hil-fuzz-")) / "run.mcap"
    cycles = make_cycles(60, len(JOINTS))
    frames = make_frames(cycles, len(JOINTS))
    per = 1 + 2 * len(JOINTS)
    with McapRecorder(path, robot="arm", joint_names=JOINTS, bus_names=["can0", "can1"], chunk_size=4000,
                      metadata={"controller": "ismc", "rate_hz": "1000.0", "params": "{}"}) as rec:
        for s in range(0, 60, 6):
            rec.write_cycles(cycles[s:s + 6], frames[s * per:(s + 6) * per])
            rec.write_event("info", "fuzz", f"at {s}", int(cycles["stamp_ns"][s]))
        rec.write_drive_status("joint2", {"state": "FAULT"}, int(cycles["stamp_ns"][-1]))
    data = path.read_bytes()
    assert len(read_recording(path).cycles) == 60
    shutil.rmtree(path.parent)
    return data


def _read(tmp_path: Path, data: bytes) -> None:
    path = tmp_path / "fuzzed.mcap"
    path.write_bytes(data)
    rec = only_own(read_recording, path)
    if rec is not None:
        assert rec.cycles.dtype.names[0] == "seq"
        rec.gaps()


@FILES
@given(cut=st.floats(0.0, 1.0))
def test_recordings_truncated_anywhere_read_or_raise_recording_errors(tmp_path: Path, cut: float) -> None:
    recording = real_recording()
    _read(tmp_path, recording[: int(cut * len(recording))])


@FILES
@given(flips=st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(1, 255)), min_size=1, max_size=8))
@example(flips=[(0.25, 1)])  # inside a zstd chunk: ZstdError is not a ValueError
def test_garbled_recordings_read_or_raise_recording_errors(tmp_path: Path, flips: list[tuple[float, int]]) -> None:
    data = bytearray(real_recording())
    for where, xor in flips:
        data[int(where * len(data))] ^= xor
    _read(tmp_path, bytes(data))


@FILES
@given(data=st.binary(max_size=2000), magic=st.booleans())
def test_random_bytes_read_as_recordings_raise_recording_errors(tmp_path: Path, data: bytes, magic: bool) -> None:
    _read(tmp_path, (b"\x89MCAP0\r\n" if magic else b"") + data)


# --------------------------------------------------------------------------- config and scenario

toml_scalars = (st.booleans() | st.integers(-2**63, 2**63 - 1) | st.floats(allow_nan=True)
                | st.text(max_size=20) | st.sampled_from(["cia402", "mit", "can0", "hilbus", "auto", "ismc"]))
toml_values = st.recursive(toml_scalars, lambda inner: st.lists(inner, max_size=4)
                           | st.dictionaries(st.text(max_size=12), inner, max_size=4), max_leaves=12)


def _real(name: str) -> dict[str, Any]:
    return tomllib.loads((CONFIGS / name).read_text())


def _paths(data: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path in a parsed TOML document (dict keys and list indices)."""
    out = [prefix] if prefix else []
    if isinstance(data, dict):
        for k, v in data.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            out += _paths(v, prefix + (i,))
    return out


def _mutate(doc: dict[str, Any], draw: Any) -> dict[str, Any]:
    """Replace, delete or add a few values of a real document (deep copy)."""
    import copy

    doc = copy.deepcopy(doc)
    paths = _paths(doc)
    for _ in range(draw(st.integers(1, 4))):
        path = draw(st.sampled_from(paths))
        parent = doc
        for key in path[:-1]:
            try:
                parent = parent[key]
            except (KeyError, IndexError, TypeError):
                break
        else:
            action = draw(st.sampled_from(["replace", "delete", "add"]))
            key = path[-1]
            try:
                if action == "replace":
                    parent[key] = draw(toml_values)
                elif action == "delete":
                    del parent[key]
                elif isinstance(parent, dict):
                    parent[draw(st.text(max_size=8))] = draw(toml_values)
            except (KeyError, IndexError, TypeError):
                pass
    return doc


CONFIG_DIR = str(CONFIGS / "fuzzed.toml")  # relative scenario paths resolve next to the real configs
SCENARIO_DIR = str(CONFIGS / "scenarios" / "fuzzed.toml")


@FAST
@given(data=st.data(), name=st.sampled_from(["arm3dof.toml", "arm3dof_mit.toml", "arm3dof_2bus.toml"]))
def test_mutated_configs_parse_or_raise_config_errors(data: st.DataObject, name: str) -> None:
    only_own(parse_config, _mutate(_real(name), data.draw), CONFIG_DIR)


@FAST
@given(data=st.data(), name=st.sampled_from(["arm3dof.toml", "arm3dof_load.toml", "paper2dof.toml"]))
def test_mutated_scenarios_parse_or_raise_config_errors(data: st.DataObject, name: str) -> None:
    doc = tomllib.loads((CONFIGS / "scenarios" / name).read_text())
    only_own(parse_scenario, _mutate(doc, data.draw), SCENARIO_DIR)


@FAST
@given(doc=st.dictionaries(st.text(max_size=10) | st.sampled_from(["robot", "bus", "joint", "controller", "reference",
                                                                    "plant", "model", "safety"]),
                           toml_values, max_size=6))
def test_arbitrary_dicts_parse_or_raise_config_errors(doc: dict[str, Any]) -> None:
    only_own(parse_config, doc, CONFIG_DIR)
    only_own(parse_scenario, doc, SCENARIO_DIR)


@FILES
@given(text=st.text(max_size=400) | st.sampled_from([(CONFIGS / "arm3dof.toml").read_text()]).flatmap(
    lambda real: st.integers(0, len(real)).map(lambda i: real[:i])))
def test_random_text_through_the_loader_raises_config_errors(tmp_path: Path, text: str) -> None:
    scenarios = tmp_path / "scenarios"  # so a (truncated) real config finds its scenario
    if not scenarios.exists():
        scenarios.symlink_to(CONFIGS / "scenarios")
    path = tmp_path / "fuzzed.toml"
    path.write_text(text)
    only_own(load_config, path)


@pytest.mark.parametrize("table,key,value", [("controller", "params", False), ("controller", "params", 1),
                                             ("bus", "options", "fast")])
def test_a_non_table_where_a_table_belongs_is_a_config_error(table: str, key: str, value: Any) -> None:
    """Found by the mutation tests above: dict(False) raised TypeError."""
    doc = _real("arm3dof.toml")
    target = doc[table][0] if isinstance(doc[table], list) else doc[table]
    target[key] = value
    with pytest.raises(ConfigError, match=key):
        parse_config(doc, CONFIG_DIR)
    scenario = tomllib.loads((CONFIGS / "scenarios" / "arm3dof.toml").read_text())
    scenario.setdefault("controller", {})["params"] = value
    with pytest.raises(ConfigError, match="params"):
        parse_scenario(scenario, SCENARIO_DIR)
