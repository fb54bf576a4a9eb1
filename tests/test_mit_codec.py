"""MIT codec: golden byte vectors, clamping, strict DLCs, round-trip properties, model table."""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.errors import ConfigurationError, ProtocolDecodeError
from drivers.mit.codec import (
    Clamped,
    MitEncodeError,
    MitRanges,
    MitSpecial,
    ReplyFlavour,
    classify,
    decode_command,
    decode_reply,
    encode_command,
    encode_command_checked,
    encode_reply,
    float_to_uint,
    special_frame,
    uint_to_float,
)
from drivers.mit.models import (
    MitMotor,
    UnknownMotorModelError,
    load_models,
    model,
    ranges_for_model,
    reply_flavour_for_model,
    resolve_ranges,
)

AK80_9 = MitRanges.symmetric(12.5, 50.0, 18.0)  # kp 0..500, kd 0..5


# --------------------------------------------------------------------------- special frames

@pytest.mark.parametrize("kind, hex_", [
    (MitSpecial.ENTER_MOTOR_MODE, "ff ff ff ff ff ff ff fc"),
    (MitSpecial.EXIT_MOTOR_MODE, "ff ff ff ff ff ff ff fd"),
    (MitSpecial.SET_ZERO, "ff ff ff ff ff ff ff fe"),
    (MitSpecial.CLEAR_ERROR, "ff ff ff ff ff ff ff fb"),
])
def test_special_frames_bytes_and_classify(kind: MitSpecial, hex_: str) -> None:
    assert special_frame(kind) == bytes.fromhex(hex_)
    assert classify(bytes.fromhex(hex_)) is kind


def test_classify_command_and_near_specials() -> None:
    assert classify(bytes(8)) is None
    assert classify(b"\xff" * 8) is None  # all-max command, not a special frame
    assert classify(b"\xff" * 6 + b"\xfe\xfc") is None  # one byte off the prefix


@pytest.mark.parametrize("n", [0, 5, 6, 7, 9, 64])
def test_classify_wrong_dlc_names_id_and_dlc(n: int) -> None:
    with pytest.raises(ProtocolDecodeError, match=rf"0x003.*DLC {n}"):
        classify(bytes(n), can_id=3)


def test_decode_command_refuses_special_frame() -> None:
    with pytest.raises(ProtocolDecodeError, match="ENTER_MOTOR_MODE"):
        decode_command(special_frame(MitSpecial.ENTER_MOTOR_MODE), AK80_9, can_id=1)


# --------------------------------------------------------------------------- commands

def test_command_at_min_is_all_zero() -> None:
    assert encode_command(-12.5, -50.0, 0.0, 0.0, -18.0, AK80_9) == bytes(8)


def test_command_at_max_is_all_ones() -> None:
    assert encode_command(12.5, 50.0, 500.0, 5.0, 18.0, AK80_9) == b"\xff" * 8


def test_pure_zero_torque_command() -> None:
    # p=0 -> 32767, v=0 -> 2047, kp=kd=0 -> 0, t=0 -> 2047 (truncation of 2047.5)
    assert encode_command(0.0, 0.0, 0.0, 0.0, 0.0, AK80_9) == bytes.fromhex("7f ff 7f f0 00 00 07 ff")


def test_zero_torque_truncates_to_2047_and_decodes_negative() -> None:
    assert float_to_uint(0.0, -18.0, 18.0, 12) == 2047
    assert uint_to_float(2047, -18.0, 18.0, 12) == pytest.approx(-0.0043956, abs=1e-6)
    assert uint_to_float(32767, -12.5, 12.5, 16) == pytest.approx(-0.00019, abs=1e-5)
    assert decode_command(encode_command(0, 0, 0, 0, 0, AK80_9), AK80_9).t_ff == pytest.approx(-0.0043956, abs=1e-6)


def test_mid_command_golden() -> None:
    # p 35388=0x8A3C, v 1965=0x7AD, kp 81=0x051, kd 409=0x199, t 2388=0x954 (hand computed)
    assert encode_command(1.0, -2.0, 10.0, 0.5, 3.0, AK80_9) == bytes.fromhex("8a 3c 7a d0 51 19 99 54")
    cmd = decode_command(bytes.fromhex("8a 3c 7a d0 51 19 99 54"), AK80_9)
    assert cmd.p_des == pytest.approx(1.0, abs=AK80_9.step("p"))
    assert cmd.kd == pytest.approx(0.5, abs=AK80_9.step("kd"))


def test_out_of_range_command_is_clamped_and_reported() -> None:
    data, clamped = encode_command_checked(100.0, -100.0, 600.0, -1.0, 50.0, AK80_9)
    assert data == bytes.fromhex("ff ff 00 0f ff 00 0f ff")
    assert clamped == Clamped.P | Clamped.V | Clamped.KP | Clamped.KD | Clamped.T
    assert encode_command_checked(0, 0, 0, 0, -18.0, AK80_9)[1] == Clamped.NONE
    assert encode_command_checked(0, 0, 0, 0, -18.01, AK80_9) == (bytes.fromhex("7f ff 7f f0 00 00 00 00"), Clamped.T)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nonfinite_command_raises(bad: float) -> None:
    with pytest.raises(MitEncodeError, match="t_ff"):
        encode_command(0, 0, 0, 0, bad, AK80_9)


def test_float_to_uint_refuses_out_of_range() -> None:
    with pytest.raises(ValueError, match="clamp"):
        float_to_uint(18.5, -18.0, 18.0, 12)


# --------------------------------------------------------------------------- replies

def test_reply_6_bytes_golden() -> None:
    assert encode_reply(1, 0.0, 0.0, 0.0, AK80_9) == bytes.fromhex("01 7f ff 7f f7 ff")
    r = decode_reply(bytes.fromhex("02 80 00 80 08 00"), AK80_9)
    assert r.motor_id == 2 and r.temperature is None and r.error is None
    assert r.position == pytest.approx(0.00019074, abs=1e-7)
    assert r.velocity == pytest.approx(0.012210, abs=1e-5)
    assert r.torque == pytest.approx(0.0043956, abs=1e-6)


def test_reply_8_bytes_cubemars() -> None:
    data = encode_reply(5, 12.5, -50.0, 18.0, AK80_9, temperature=-5, error=2, length=8)
    assert data == bytes.fromhex("05 ff ff 00 0f ff fb 02")
    r = decode_reply(data, AK80_9, flavour=ReplyFlavour.CUBEMARS)
    assert (r.motor_id, r.temperature, r.error) == (5, -5.0, 2)
    assert (r.position, r.velocity, r.torque) == (12.5, -50.0, 18.0)


def test_reply_8_bytes_damiao() -> None:
    data = encode_reply(0x13, -12.5, 0.0, -18.0, AK80_9, temperature=35, temperature_driver=40, error=1,
                        length=8, flavour=ReplyFlavour.DAMIAO)
    assert data == bytes.fromhex("13 00 00 7f f0 00 28 23")  # state 1 | id nibble 3; T_MOS 40, T_rotor 35
    r = decode_reply(data, AK80_9, flavour=ReplyFlavour.DAMIAO)
    assert (r.motor_id, r.error, r.temperature, r.temperature_driver) == (3, 1, 35.0, 40.0)
    # the same bytes read as CubeMars: id 0x13, temperature 40, error 35
    assert decode_reply(data, AK80_9).motor_id == 0x13


def test_reply_6_bytes_damiao_keeps_state_nibble() -> None:
    r = decode_reply(bytes.fromhex("b1 7f ff 7f f7 ff"), AK80_9, flavour=ReplyFlavour.DAMIAO)
    assert (r.motor_id, r.error, r.temperature) == (1, 0xB, None)


@pytest.mark.parametrize("n", [0, 1, 5, 7, 9, 12])
def test_reply_wrong_dlc_names_id_and_dlc(n: int) -> None:
    with pytest.raises(ProtocolDecodeError, match=rf"0x000.*DLC {n}"):
        decode_reply(bytes(n), AK80_9, can_id=0)


def test_encode_reply_checks() -> None:
    with pytest.raises(MitEncodeError):
        encode_reply(1, 0, 0, 0, AK80_9, length=7)
    with pytest.raises(MitEncodeError):
        encode_reply(1, 0, 0, 0, AK80_9, length=8, flavour=ReplyFlavour.DAMIAO, error=16)
    with pytest.raises(MitEncodeError):
        encode_reply(1, math.nan, 0, 0, AK80_9)


# --------------------------------------------------------------------------- properties

def _ranges() -> st.SearchStrategy[MitRanges]:
    mx = st.floats(0.5, 200.0)
    return st.builds(MitRanges.symmetric, mx, mx, mx, st.floats(1.0, 1000.0), st.floats(0.1, 100.0))


def _within(x: float, lo: float, hi: float, step: float, decoded: float) -> bool:
    x = min(max(x, lo), hi)
    tol = 1e-5 * max(abs(lo), abs(hi))  # float32 arithmetic
    return x - step - tol <= decoded <= x + tol


@settings(max_examples=300, deadline=None)
@given(r=_ranges(), fp=st.floats(-1.2, 1.2), fv=st.floats(-1.2, 1.2), fkp=st.floats(-0.1, 1.1),
       fkd=st.floats(-0.1, 1.1), ft=st.floats(-1.2, 1.2))
def test_command_round_trip_within_one_step(r: MitRanges, fp: float, fv: float, fkp: float, fkd: float, ft: float) -> None:
    p, v, t = fp * r.p_max, fv * r.v_max, ft * r.t_max
    kp, kd = fkp * r.kp_max, fkd * r.kd_max
    data = encode_command(p, v, kp, kd, t, r)
    assert len(data) == 8
    if classify(data) is not None:  # the one code that collides with a special frame
        return
    c = decode_command(data, r)
    assert _within(p, r.p_min, r.p_max, r.step("p"), c.p_des)
    assert _within(v, r.v_min, r.v_max, r.step("v"), c.v_des)
    assert _within(kp, r.kp_min, r.kp_max, r.step("kp"), c.kp)
    assert _within(kd, r.kd_min, r.kd_max, r.step("kd"), c.kd)
    assert _within(t, r.t_min, r.t_max, r.step("t"), c.t_ff)


@settings(max_examples=300, deadline=None)
@given(r=_ranges(), mid=st.integers(1, 15), fp=st.floats(-1.2, 1.2), fv=st.floats(-1.2, 1.2),
       ft=st.floats(-1.2, 1.2), length=st.sampled_from([6, 8]), flavour=st.sampled_from(list(ReplyFlavour)))
def test_reply_round_trip_within_one_step(r: MitRanges, mid: int, fp: float, fv: float, ft: float, length: int,
                                          flavour: ReplyFlavour) -> None:
    p, v, t = fp * r.p_max, fv * r.v_max, ft * r.t_max
    rep = decode_reply(encode_reply(mid, p, v, t, r, length=length, flavour=flavour, temperature=30, error=1), r,
                       flavour=flavour)
    assert rep.motor_id == mid
    assert _within(p, r.p_min, r.p_max, r.step("p"), rep.position)
    assert _within(v, r.v_min, r.v_max, r.step("v"), rep.velocity)
    assert _within(t, r.t_min, r.t_max, r.step("t"), rep.torque)
    if length == 8:
        assert rep.temperature == 30.0 and rep.error == 1


@settings(max_examples=500, deadline=None)
@given(data=st.binary(min_size=0, max_size=64), flavour=st.sampled_from(list(ReplyFlavour)))
def test_random_bytes_only_protocol_decode_error_escapes(data: bytes, flavour: ReplyFlavour) -> None:
    for fn in (lambda: classify(data, can_id=1), lambda: decode_command(data, AK80_9, can_id=1),
               lambda: decode_reply(data, AK80_9, flavour=flavour, can_id=0)):
        try:
            fn()
        except ProtocolDecodeError:
            pass


# --------------------------------------------------------------------------- ranges, models

@pytest.mark.parametrize("kwargs, field", [
    (dict(p_min=1.0, p_max=1.0), "p"), (dict(v_min=5.0, v_max=-5.0), "v"), (dict(t_max=math.nan), "t"),
    (dict(kp_min=10.0, kp_max=0.0), "kp"), (dict(kd_max=-1.0), "kd"),
])
def test_ranges_validated(kwargs: dict[str, float], field: str) -> None:
    base = dict(p_min=-1.0, p_max=1.0, v_min=-1.0, v_max=1.0, t_min=-1.0, t_max=1.0)
    base.update(kwargs)
    with pytest.raises(MitEncodeError, match=rf"MitRanges\.{field}:"):
        MitRanges(**base)


def test_models_table() -> None:
    models = load_models()
    assert {"AK10-9", "AK60-6", "AK70-10", "AK80-6", "AK80-9", "AK80-64",
            "DM4310", "DM4340", "DM8009", "DM10010"} <= set(models)
    assert models["AK80-9"].ranges == AK80_9
    assert models["DM4310"].ranges == MitRanges.symmetric(12.5, 30.0, 10.0)
    assert models["DM4310"].reply_flavour is ReplyFlavour.DAMIAO
    assert models["AK80-64"].ranges.t_max == 144.0
    assert all(m.source for m in models.values())
    assert model("ak80-9").name == "AK80-9"
    assert ranges_for_model("DM8009") == MitRanges.symmetric(12.5, 25.0, 54.0)
    assert reply_flavour_for_model("AK60-6") is ReplyFlavour.CUBEMARS


def test_unknown_model_lists_known() -> None:
    with pytest.raises(UnknownMotorModelError, match=r"'AK99'.*AK80-9.*DM4310"):
        model("AK99")


def test_explicit_ranges_win_and_bad_tables_are_named(tmp_path) -> None:
    assert resolve_ranges("AK80-9", {"p_max": 95.5, "v_max": 30, "t_max": 18}).p_max == 95.5
    with pytest.raises(ConfigurationError, match="missing 't_max'"):
        resolve_ranges(None, {"p_max": 1, "v_max": 1})
    bad = tmp_path / "motors.toml"
    bad.write_text('[models.X]\np_max = 12.5\nv_max = "fast"\nt_max = 1\n')
    with pytest.raises(ConfigurationError, match=r"models\.X\.v_max"):
        load_models(bad)


def test_mit_motor_validation_and_conversions() -> None:
    m = MitMotor("j", 1, AK80_9, gear_ratio=2.0, direction=-1)
    assert m.joint_position(1.0) == -0.5 and m.motor_torque(4.0) == -2.0 and m.joint_torque(-2.0) == 4.0
    for kwargs in (dict(motor_id=0), dict(direction=2), dict(gear_ratio=0.0), dict(master_id=1), dict(motor_id=300)):
        args = dict(name="j", motor_id=1, ranges=AK80_9) | kwargs
        with pytest.raises(ConfigurationError):
            MitMotor(**args)
    assert MitMotor.from_config({"name": "j1", "motor_id": 2, "model": "DM4340"}).ranges.t_max == 28.0
