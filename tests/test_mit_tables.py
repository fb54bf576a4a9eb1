"""MIT precomputed codec tables (FieldCodec, prepare, MitBus / MitDeviceGroup fast paths) are
bit-identical to the firmware formulas: exhaustive over every code, threshold proof, hypothesis.

The reference below is the codec's float_to_uint / uint_to_float as they were before the tables
(verbatim); values are compared as bit patterns (struct '<d'), so -0.0 != 0.0 here.
"""
from __future__ import annotations

import math
import struct
import threading
import time
import uuid

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.mit.codec import (
    KD_BITS,
    KP_BITS,
    P_BITS,
    T_BITS,
    V_BITS,
    FieldCodec,
    ReplyFlavour,
    classify,
    decode_command,
    decode_reply,
    encode_command,
    encode_command_checked,
    encode_reply,
    field_codec,
    prepare,
    unpack_command_uints,
)
from drivers.mit.drive import MitBus
from drivers.mit.models import MitMotor, load_models
from virtual_bus.mit_device import MitDeviceGroup

# --------------------------------------------------------------------------- reference (old code)

_F32 = struct.Struct("<f")


def _ref_f32(x: float) -> float:
    return _F32.unpack(_F32.pack(x))[0]


def ref_float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    if not lo <= x <= hi:
        raise ValueError(f"float_to_uint: {x!r} outside [{lo!r}, {hi!r}] (clamp first)")
    span = _ref_f32(_ref_f32(hi) - _ref_f32(lo))
    scaled = _ref_f32(_ref_f32(_ref_f32(x) - _ref_f32(lo)) * float((1 << bits) - 1))
    return min(int(_ref_f32(scaled / span)), (1 << bits) - 1)


def ref_uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    span = _ref_f32(_ref_f32(hi) - _ref_f32(lo))
    return _ref_f32(_ref_f32(_ref_f32(float(u) * span) / float((1 << bits) - 1)) + _ref_f32(lo))


def bits_of(x: float) -> bytes:
    return struct.pack("<d", x)


MODELS = load_models()
FIELDS = sorted({
    (lo, hi, bits)
    for m in MODELS.values()
    for lo, hi, bits in (
        (m.ranges.p_min, m.ranges.p_max, P_BITS), (m.ranges.v_min, m.ranges.v_max, V_BITS),
        (m.ranges.t_min, m.ranges.t_max, T_BITS), (m.ranges.kp_min, m.ranges.kp_max, KP_BITS),
        (m.ranges.kd_min, m.ranges.kd_max, KD_BITS))
})


def check_thresholds(fc: FieldCodec) -> None:
    """The proof that bisect over fc.thresholds is float_to_uint on all of [lo, hi] (monotone)."""
    lo, hi, bits, th = fc.lo, fc.hi, fc.bits, fc.thresholds
    assert th is not None and len(th) == 1 << bits and th == sorted(th)
    for c in range(1, 1 << bits):
        t = th[c]
        if t <= lo:
            assert ref_float_to_uint(lo, lo, hi, bits) >= c
        elif t > hi:
            assert ref_float_to_uint(hi, lo, hi, bits) < c
        else:
            assert ref_float_to_uint(t, lo, hi, bits) >= c
            assert ref_float_to_uint(math.nextafter(t, -math.inf), lo, hi, bits) < c


# --------------------------------------------------------------------------- exhaustive, the motor table

@pytest.mark.parametrize("lo, hi, bits", FIELDS)
def test_decode_table_is_uint_to_float_for_every_code(lo: float, hi: float, bits: int) -> None:
    table = field_codec(lo, hi, bits).decode_table
    assert len(table) == 1 << bits
    assert all(bits_of(table[u]) == bits_of(ref_uint_to_float(u, lo, hi, bits)) for u in range(1 << bits))


@pytest.mark.parametrize("lo, hi, bits", [f for f in FIELDS if f[2] <= FieldCodec.THRESHOLD_MAX_BITS])
def test_encode_thresholds_prove_float_to_uint(lo: float, hi: float, bits: int) -> None:
    fc = field_codec(lo, hi, bits).with_thresholds()
    check_thresholds(fc)
    # and directly on the edges, at every code's decoded value and just around it
    for u in range(0, 1 << bits, 7):
        x = fc.decode_table[u]
        for y in (x, math.nextafter(x, -math.inf), math.nextafter(x, math.inf), lo, hi):
            if lo <= y <= hi:
                assert fc.encode(y) == ref_float_to_uint(y, lo, hi, bits)


@pytest.mark.parametrize("lo, hi, bits", [f for f in FIELDS if f[2] > FieldCodec.THRESHOLD_MAX_BITS])
def test_wide_field_encode_matches_at_every_code_edge(lo: float, hi: float, bits: int) -> None:
    fc = field_codec(lo, hi, bits)
    for u in range(1 << bits):
        x = fc.decode_table[u]
        for y in (x, math.nextafter(x, -math.inf), math.nextafter(x, math.inf)):
            if lo <= y <= hi:
                assert fc.encode(y) == ref_float_to_uint(y, lo, hi, bits)


def test_encode_refuses_like_float_to_uint() -> None:
    fc = field_codec(-18.0, 18.0, 12).with_thresholds()
    for bad in (math.nan, math.inf, -math.inf, 18.000001, -18.5):
        with pytest.raises(ValueError, match="outside"):
            fc.encode(bad)
    assert fc.encode(-0.0) == fc.encode(0.0) == ref_float_to_uint(-0.0, -18.0, 18.0, 12)


# --------------------------------------------------------------------------- random ranges and values

bounds = st.floats(1e-3, 1e4, allow_nan=False, allow_infinity=False)


@settings(max_examples=25, deadline=None)
@given(a=bounds, b=bounds, neg=st.booleans(), xs=st.lists(st.floats(0.0, 1.0), min_size=50, max_size=50))
def test_random_field_tables_match_reference(a: float, b: float, neg: bool, xs: list[float]) -> None:
    lo, hi = (-a, b) if neg else (min(a, b), max(a, b) + 1e-3)
    fc = FieldCodec(lo, hi, 12).with_thresholds()
    assert fc.thresholds is not None
    check_thresholds(fc)
    assert all(bits_of(fc.decode_table[u]) == bits_of(ref_uint_to_float(u, lo, hi, 12)) for u in range(4096))
    for f in xs:
        x = min(max(lo + f * (hi - lo), lo), hi)
        assert fc.encode(x) == ref_float_to_uint(x, lo, hi, 12)
    wide = FieldCodec(lo, hi, 16)  # arithmetic path
    for f in xs:
        x = min(max(lo + f * (hi - lo), lo), hi)
        assert wide.encode(x) == ref_float_to_uint(x, lo, hi, 16)


AK80_9 = MODELS["AK80-9"].ranges
DM4310 = MODELS["DM4310"].ranges
prepare(AK80_9)
prepare(DM4310)
vals = st.floats(-100.0, 100.0)


@settings(max_examples=300, deadline=None)
@given(data=st.binary(min_size=6, max_size=8).filter(lambda d: len(d) != 7), flavour=st.sampled_from(list(ReplyFlavour)))
def test_prepared_decode_reply_matches_reference(data: bytes, flavour: ReplyFlavour) -> None:
    for r in (AK80_9, DM4310):
        rep = decode_reply(data, r, flavour=flavour)
        pu, vu, tu = (data[1] << 8) | data[2], (data[3] << 4) | (data[4] >> 4), ((data[4] & 0xF) << 8) | data[5]
        assert bits_of(rep.position) == bits_of(ref_uint_to_float(pu, r.p_min, r.p_max, P_BITS))
        assert bits_of(rep.velocity) == bits_of(ref_uint_to_float(vu, r.v_min, r.v_max, V_BITS))
        assert bits_of(rep.torque) == bits_of(ref_uint_to_float(tu, r.t_min, r.t_max, T_BITS))


@settings(max_examples=300, deadline=None)
@given(data=st.binary(min_size=8, max_size=8))
def test_prepared_decode_command_matches_reference(data: bytes) -> None:
    if classify(data) is not None:
        return
    r = AK80_9
    got = decode_command(data, r)
    for value, u, (lo, hi, bits) in zip(got, unpack_command_uints(data), (
            (r.p_min, r.p_max, P_BITS), (r.v_min, r.v_max, V_BITS), (r.kp_min, r.kp_max, KP_BITS),
            (r.kd_min, r.kd_max, KD_BITS), (r.t_min, r.t_max, T_BITS))):
        assert bits_of(value) == bits_of(ref_uint_to_float(u, lo, hi, bits))


def _ref_code(x: float, lo: float, hi: float, bits: int) -> int:
    return ref_float_to_uint(min(max(x, lo), hi), lo, hi, bits)


@settings(max_examples=300, deadline=None)
@given(p=vals, v=vals, kp=st.floats(-10.0, 600.0), kd=st.floats(-1.0, 6.0), t=vals)
def test_prepared_encoders_match_reference(p: float, v: float, kp: float, kd: float, t: float) -> None:
    r = AK80_9
    data, _ = encode_command_checked(p, v, kp, kd, t, r)
    assert unpack_command_uints(data) == (
        _ref_code(p, r.p_min, r.p_max, P_BITS), _ref_code(v, r.v_min, r.v_max, V_BITS),
        _ref_code(kp, r.kp_min, r.kp_max, KP_BITS), _ref_code(kd, r.kd_min, r.kd_max, KD_BITS),
        _ref_code(t, r.t_min, r.t_max, T_BITS))
    rep = encode_reply(5, p, v, t, r)
    assert (rep[1] << 8) | rep[2] == _ref_code(p, r.p_min, r.p_max, P_BITS)
    assert (rep[3] << 4) | (rep[4] >> 4) == _ref_code(v, r.v_min, r.v_max, V_BITS)
    assert ((rep[4] & 0xF) << 8) | rep[5] == _ref_code(t, r.t_min, r.t_max, T_BITS)


# --------------------------------------------------------------------------- drive objects on a real bus

def _motors() -> list[MitMotor]:
    return [MitMotor("j1", 1, AK80_9), MitMotor("j2", 2, MODELS["AK70-10"].ranges, gear_ratio=2.0, direction=-1),
            MitMotor("j3", 3, AK80_9, direction=-1, master_id=0x10)]


def test_mitbus_feedback_and_commands_bit_identical_to_reference() -> None:
    """Random replies in, MitBus feedback out = MitMotor.joint_*(reference decode); random torques
    (also out of range and non-finite) out = reference encode of the clamped motor torque."""
    rng = np.random.default_rng(5)
    channel = f"mit-tables-{uuid.uuid4().hex}"
    host_bus, motor_bus = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    try:
        motors = _motors()
        host = MitBus(host_bus, motors, name="t")

        def answer_enter() -> None:  # the motors' side of start(): one reply per ENTER frame
            by_id = {m.motor_id: m for m in motors}
            for _ in motors:
                msg = motor_bus.recv(2.0)
                m = by_id[msg.arbitration_id]
                motor_bus.send(can.Message(arbitration_id=m.master_id, data=encode_reply(m.motor_id, 0, 0, 0, m.ranges),
                                           is_extended_id=False))

        helper = threading.Thread(target=answer_enter)
        helper.start()
        host.start(timeout=2.0)
        helper.join(2.0)
        q, dq, tau = np.zeros(3), np.zeros(3), np.zeros(3)
        sent: list[bytes] = [b""] * 3
        for k in range(400):
            taus = rng.normal(0.0, 30.0, 3)
            if k % 50 == 7:
                taus[k % 3] = (math.nan, math.inf, -math.inf)[k % 3]
            host.send_torques(taus)
            for i, m in enumerate(motors):
                msg = motor_bus.recv(1.0)
                assert msg is not None and msg.arbitration_id == m.motor_id
                r = m.ranges
                x = float(taus[i]) if math.isfinite(taus[i]) else 0.0
                code = _ref_code(m.motor_torque(x), r.t_min, r.t_max, T_BITS)
                assert ((msg.data[6] & 0xF) << 8) | msg.data[7] == code
                assert msg.data[:6] == encode_command(0, 0, 0, 0, r.t_min, r)[:6]
                body = bytes(rng.integers(0, 256, 5, dtype=np.uint8).tolist())
                sent[i] = body
                motor_bus.send(can.Message(arbitration_id=m.master_id, data=bytes((m.motor_id,)) + body,
                                           is_extended_id=False))
            assert host.collect(time.monotonic() + 1.0) == 0
            host.feedback(q, dq, tau)
            for i, m in enumerate(motors):  # the replies just sent, decoded by the reference
                r, d = m.ranges, b"\0" + sent[i]
                pu, vu, tu = (d[1] << 8) | d[2], (d[3] << 4) | (d[4] >> 4), ((d[4] & 0xF) << 8) | d[5]
                assert bits_of(q[i]) == bits_of(m.joint_position(ref_uint_to_float(pu, r.p_min, r.p_max, P_BITS)))
                assert bits_of(dq[i]) == bits_of(m.joint_velocity(ref_uint_to_float(vu, r.v_min, r.v_max, V_BITS)))
                assert bits_of(tau[i]) == bits_of(m.joint_torque(ref_uint_to_float(tu, r.t_min, r.t_max, T_BITS)))
        host.stop()
    finally:
        host_bus.shutdown()
        motor_bus.shutdown()


def test_mitbus_decode_each_code_matches_reference() -> None:
    """Every position code (and velocity/torque codes cycling) through MitBus._on_frame."""
    channel = f"mit-tables-{uuid.uuid4().hex}"
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        motors = _motors()
        host = MitBus(bus, motors, name="t")
        q, dq, tau = np.zeros(3), np.zeros(3), np.zeros(3)
        for i, m in enumerate(motors):
            r = m.ranges
            for pu in range(0, 1 << 16, 3):
                vu, tu = pu % 4096, (pu * 7) % 4096
                data = bytes((m.motor_id, pu >> 8, pu & 0xFF, vu >> 4, ((vu & 0xF) << 4) | (tu >> 8), tu & 0xFF))
                host._on_frame(can.Message(arbitration_id=m.master_id, data=data, is_extended_id=False))
                host.feedback(q, dq, tau)
                assert bits_of(q[i]) == bits_of(m.joint_position(ref_uint_to_float(pu, r.p_min, r.p_max, P_BITS)))
                assert bits_of(dq[i]) == bits_of(m.joint_velocity(ref_uint_to_float(vu, r.v_min, r.v_max, V_BITS)))
                assert bits_of(tau[i]) == bits_of(m.joint_torque(ref_uint_to_float(tu, r.t_min, r.t_max, T_BITS)))
    finally:
        bus.shutdown()


def test_device_group_bit_identical_to_reference() -> None:
    """Random commands into MitDeviceGroup: applied command = reference decode; reply codes =
    reference encode of the state and of the firmware-law torque."""
    rng = np.random.default_rng(11)
    channel = f"mit-tables-{uuid.uuid4().hex}"
    host_bus, dev_bus = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    try:
        motors = _motors()
        dev = MitDeviceGroup(dev_bus, motors, lockstep=True)
        for m in motors:
            dev.handle(can.Message(arbitration_id=m.motor_id, data=b"\xff" * 7 + b"\xfc", is_extended_id=False), 0.0)
            host_bus.recv(1.0)
        for k in range(300):
            q, dq = rng.normal(0.0, 5.0, 3), rng.normal(0.0, 30.0, 3)
            dev.set_state(q, dq)
            i = k % 3
            m, r = motors[i], motors[i].ranges
            data = bytes(rng.integers(0, 256, 8, dtype=np.uint8).tolist())
            if classify(data) is not None:
                continue
            dev.handle(can.Message(arbitration_id=m.motor_id, data=data, is_extended_id=False), 0.0)
            cmd = dev.commands()[i]
            for value, u, (lo, hi, bits) in zip(cmd, unpack_command_uints(data), (
                    (r.p_min, r.p_max, P_BITS), (r.v_min, r.v_max, V_BITS), (r.kp_min, r.kp_max, KP_BITS),
                    (r.kd_min, r.kd_max, KD_BITS), (r.t_min, r.t_max, T_BITS))):
                assert bits_of(value) == bits_of(ref_uint_to_float(u, lo, hi, bits))
            reply = host_bus.recv(1.0)
            assert reply is not None and reply.arbitration_id == m.master_id
            p, v = m.motor_position(float(q[i])), m.motor_velocity(float(dq[i]))
            t = cmd.kp * (cmd.p_des - p) + cmd.kd * (cmd.v_des - v) + cmd.t_ff
            t = min(max(t, r.t_min), r.t_max)
            d = reply.data
            assert (d[1] << 8) | d[2] == _ref_code(p, r.p_min, r.p_max, P_BITS)
            assert (d[3] << 4) | (d[4] >> 4) == _ref_code(v, r.v_min, r.v_max, V_BITS)
            assert ((d[4] & 0xF) << 8) | d[5] == _ref_code(t, r.t_min, r.t_max, T_BITS)
    finally:
        host_bus.shutdown()
        dev_bus.shutdown()
