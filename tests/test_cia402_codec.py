"""CiA 402 CST codec and state machine: golden bytes, round trips, strict decoding."""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.cia402 import codec
from drivers.cia402.codec import CobBase, NmtCommand, NmtState
from drivers.cia402.errors import ProtocolEncodeError, TransitionError
from drivers.cia402.statemachine import (
    Controlword,
    State402,
    decode_state,
    device_transition,
    next_controlword,
    statusword_for,
)
from drivers.errors import ProtocolDecodeError
from drivers.scaling import JointScaling

S = State402


# --- golden vectors (hand-computed) ---------------------------------------------------------


def test_statusword_golden_states() -> None:
    assert decode_state(0x0627) == S.OPERATION_ENABLED
    assert decode_state(0x0640) == S.SWITCH_ON_DISABLED
    assert decode_state(0x0621) == S.READY_TO_SWITCH_ON
    assert decode_state(0x0623) == S.SWITCHED_ON
    assert decode_state(0x0607) == S.QUICK_STOP_ACTIVE
    assert decode_state(0x0608) == S.FAULT
    assert decode_state(0x060F) == S.FAULT_REACTION_ACTIVE
    assert decode_state(0x0000) == S.NOT_READY_TO_SWITCH_ON
    with pytest.raises(ProtocolDecodeError, match="0x0041"):
        decode_state(0x0041)  # switch-on disabled bit with ready-to-switch-on: no state


def test_tpdo1_counts_to_si() -> None:
    # gear 100, 4096 counts/rev: 409600 counts = one joint revolution; -204800 counts/s = -pi rad/s
    scaling = JointScaling(gear_ratio=100.0, counts_per_rev=4096, rated_torque_nm=1.0)
    data = bytes.fromhex("00400600" "00e0fcff")
    frame = codec.decode_tpdo1(0x181, data)
    assert frame == codec.Tpdo1(409600, -204800)
    position, velocity = codec.tpdo1_to_si(frame, scaling)
    assert position == pytest.approx(2 * math.pi, abs=1e-12)
    assert velocity == pytest.approx(-math.pi, abs=1e-12)
    assert codec.encode_tpdo1(409600, -204800) == data


def test_rpdo1_enable_operation_and_minus_1_5_nm() -> None:
    # gear 10, rated 0.25 N·m: -1.5 N·m at the joint = -0.15 N·m motor = -600 ‰ = 0xFDA8
    scaling = JointScaling(gear_ratio=10.0, counts_per_rev=4096, rated_torque_nm=0.25)
    assert codec.encode_rpdo1_si(0x0F, -1.5, scaling) == bytes.fromhex("0f00a8fd")
    assert codec.decode_rpdo1(0x201, bytes.fromhex("0f00a8fd")) == codec.Rpdo1(0x0F, -600)
    assert codec.encode_rpdo1_si(0x0F, -1.5, scaling, max_permille=500) == bytes.fromhex("0f000cfe")  # -500
    assert codec.encode_rpdo1(0x0F, 10**6) == bytes.fromhex("0f00ff7f")  # saturated to int16


def test_tpdo2_statusword_and_torque() -> None:
    scaling = JointScaling(gear_ratio=10.0, counts_per_rev=4096, rated_torque_nm=0.25)
    frame = codec.decode_tpdo2(0x281, bytes.fromhex("3706" "2c01"))
    assert frame == codec.Tpdo2(0x0637, 300)
    assert decode_state(frame.statusword) == S.OPERATION_ENABLED
    assert codec.tpdo2_torque_nm(frame, scaling) == pytest.approx(0.75)


def test_emcy_bytes() -> None:
    frame = codec.decode_emcy(0x083, bytes.fromhex("1023030000000000"))
    assert (frame.code, frame.register, frame.manufacturer) == (0x2310, 0x03, b"\x00" * 5)
    assert "overcurrent" in frame.text
    assert codec.decode_emcy(0x083, bytes.fromhex("5082110102030405")).text == "RPDO timeout"
    assert codec.decode_emcy(0x083, bytes(8)).is_reset
    assert codec.emcy_text(0x8130) == "life guard or heartbeat error"
    assert codec.emcy_text(0xFF42) == "manufacturer specific"
    assert codec.emcy_text(0x2399) == "current"
    assert codec.encode_emcy(0x8250, codec.error_register_for(0x8250)) == bytes.fromhex("5082110000000000")
    assert codec.error_register_for(0x4210) == 0x09


def test_nmt_sync_heartbeat_bytes() -> None:
    assert codec.encode_nmt(NmtCommand.START, 5) == b"\x01\x05"
    assert codec.encode_nmt(NmtCommand.ENTER_PRE_OPERATIONAL) == b"\x80\x00"
    assert codec.decode_nmt(b"\x81\x07") == codec.NmtFrame(NmtCommand.RESET_NODE, 7)
    assert codec.encode_sync() == b"" and codec.encode_sync(3) == b"\x03"
    assert codec.decode_heartbeat(0x705, b"\x85") == NmtState.OPERATIONAL  # toggle bit masked
    assert codec.decode_heartbeat(0x705, b"\x7f") == NmtState.PRE_OPERATIONAL
    assert codec.decode_heartbeat(0x705, b"\x00") == NmtState.BOOT_UP
    assert codec.encode_heartbeat(NmtState.STOPPED) == b"\x04"


def test_cob_ids() -> None:
    assert codec.cob_id(CobBase.TPDO1, 5) == 0x185
    assert codec.cob_id(CobBase.RPDO1, 127) == 0x27F
    assert codec.cob_id(CobBase.HEARTBEAT, 1) == 0x701
    assert codec.split_cob_id(0x285) == (CobBase.TPDO2, 5)
    assert codec.split_cob_id(0x080) is None  # SYNC
    with pytest.raises(ProtocolEncodeError, match="1..127"):
        codec.cob_id(CobBase.EMCY, 0)
    assert codec.MappingEntry.from_raw(0x60710010) == codec.MappingEntry(0x6071, 0, 16)
    assert codec.TPDO2_MAPPING[1].raw == 0x60770010


def test_wrong_dlc_names_cob_id_and_dlcs() -> None:
    with pytest.raises(ProtocolDecodeError, match=r"0x181: expected DLC 8, got 7"):
        codec.decode_tpdo1(0x181, bytes(7))
    with pytest.raises(ProtocolDecodeError, match=r"0x283: expected DLC 4, got 6"):
        codec.decode_tpdo2(0x283, bytes(6))
    with pytest.raises(ProtocolDecodeError, match="unknown NMT command"):
        codec.decode_nmt(b"\x05\x01")


# --- state machine tables -------------------------------------------------------------------


def test_enable_sequence_controlwords() -> None:
    target = S.OPERATION_ENABLED
    assert next_controlword(S.SWITCH_ON_DISABLED, target) == 0x06
    assert next_controlword(S.READY_TO_SWITCH_ON, target) == 0x07
    assert next_controlword(S.SWITCHED_ON, target) == 0x0F
    assert next_controlword(S.OPERATION_ENABLED, target) == 0x0F
    assert next_controlword(S.QUICK_STOP_ACTIVE, target) == 0x0F  # transition 16
    assert next_controlword(S.FAULT, target, previous_controlword=0x00) == 0x80
    assert next_controlword(S.FAULT, target, previous_controlword=0x80) == 0x00  # re-arm the edge
    assert next_controlword(S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED) == 0x00
    with pytest.raises(TransitionError, match="FAULT"):
        next_controlword(S.OPERATION_ENABLED, S.FAULT)


def test_device_fsa() -> None:
    assert device_transition(S.SWITCH_ON_DISABLED, Controlword.SHUTDOWN, 0) == S.READY_TO_SWITCH_ON
    assert device_transition(S.READY_TO_SWITCH_ON, Controlword.SWITCH_ON, 6) == S.SWITCHED_ON
    assert device_transition(S.SWITCHED_ON, Controlword.ENABLE_OPERATION, 7) == S.OPERATION_ENABLED
    assert device_transition(S.OPERATION_ENABLED, Controlword.QUICK_STOP, 15) == S.QUICK_STOP_ACTIVE
    assert device_transition(S.QUICK_STOP_ACTIVE, Controlword.DISABLE_VOLTAGE, 2) == S.SWITCH_ON_DISABLED
    assert device_transition(S.OPERATION_ENABLED, 0x07, 15) == S.SWITCHED_ON  # disable operation
    assert device_transition(S.SWITCH_ON_DISABLED, 0x0F, 0) == S.SWITCH_ON_DISABLED  # no such transition
    assert device_transition(S.FAULT, 0x80, 0x00) == S.SWITCH_ON_DISABLED  # rising edge
    assert device_transition(S.FAULT, 0x80, 0x80) == S.FAULT  # level, no edge
    assert device_transition(S.FAULT, 0x0F, 0x00) == S.FAULT
    assert device_transition(S.OPERATION_ENABLED, 0x8F, 0x0F) == S.OPERATION_ENABLED  # bit 7: no command


@pytest.mark.parametrize("state", list(S))
def test_statusword_for_decodes_back(state: S) -> None:
    assert decode_state(statusword_for(state)) == state


@pytest.mark.parametrize("start", [s for s in S if s not in (S.NOT_READY_TO_SWITCH_ON, S.FAULT_REACTION_ACTIVE)])
@pytest.mark.parametrize(
    "target", [S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE]
)
def test_host_table_drives_device_fsa_to_target(start: S, target: S) -> None:
    """The host's next_controlword and the drive's device_transition agree on every path."""
    state, previous = start, 0x00
    for _ in range(8):
        if state == target:
            break
        controlword = next_controlword(state, target, previous)
        state = device_transition(state, controlword, previous)
        previous = controlword
    assert state == target


# --- properties -----------------------------------------------------------------------------

u16 = st.integers(0, 0xFFFF)
i16 = st.integers(-32768, 32767)
i32 = st.integers(-(2**31), 2**31 - 1)


@given(u16, i16)
def test_rpdo1_tpdo2_round_trip(word: int, torque: int) -> None:
    assert codec.decode_rpdo1(0x201, codec.encode_rpdo1(word, torque)) == (word, torque)
    assert codec.decode_tpdo2(0x281, codec.encode_tpdo2(word, torque)) == (word, torque)


@given(i32, i32)
def test_tpdo1_round_trip(position: int, velocity: int) -> None:
    assert codec.decode_tpdo1(0x181, codec.encode_tpdo1(position, velocity)) == (position, velocity)


@given(u16, st.integers(0, 255), st.binary(max_size=5))
def test_emcy_round_trip(code: int, register: int, extra: bytes) -> None:
    frame = codec.decode_emcy(0x81, codec.encode_emcy(code, register, extra))
    assert (frame.code, frame.register, frame.manufacturer) == (code, register, extra.ljust(5, b"\x00"))
    assert isinstance(frame.text, str) and frame.text


@given(st.sampled_from(list(NmtCommand)), st.integers(0, 127))
def test_nmt_round_trip(command: NmtCommand, node: int) -> None:
    assert codec.decode_nmt(codec.encode_nmt(command, node)) == (command, node)


_DECODERS = [
    lambda d: codec.decode_tpdo1(0x181, d),
    lambda d: codec.decode_tpdo2(0x281, d),
    lambda d: codec.decode_rpdo1(0x201, d),
    lambda d: codec.decode_emcy(0x081, d),
    lambda d: codec.decode_heartbeat(0x701, d),
    codec.decode_nmt,
]


@settings(max_examples=300)
@given(st.sampled_from(range(len(_DECODERS))), st.binary(max_size=8))
def test_only_protocol_decode_error_escapes(which: int, data: bytes) -> None:
    try:
        _DECODERS[which](data)
    except ProtocolDecodeError:
        pass


@given(u16)
def test_decode_state_total_or_protocol_error(statusword: int) -> None:
    try:
        assert isinstance(decode_state(statusword), S)
    except ProtocolDecodeError:
        pass


@given(st.floats(allow_nan=True, allow_infinity=True), st.one_of(st.none(), st.integers(1, 32767)))
def test_torque_permille_is_saturated(torque: float, limit: int | None) -> None:
    scaling = JointScaling(gear_ratio=7.0, counts_per_rev=4096, rated_torque_nm=0.3)
    permille = codec.torque_permille(torque, scaling, limit)
    bound = 32767 if limit is None else limit
    assert -bound - 1 <= permille <= bound
    codec.encode_rpdo1(0x0F, permille)
