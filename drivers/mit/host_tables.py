"""What MitBus precomputes per motor so that a cycle is lookups: reply routes, the pure-torque
command template and the joint-side reply tables.

Pure (no bus, no clock), and bit-identical to the codec by construction: the template is an
``encode_command`` frame, the tables are built with ``uint_to_float`` and ``MitMotor.joint_*``.
"""
from __future__ import annotations

from typing import Sequence

from drivers.errors import DriveError
from drivers.mit.codec import FieldCodec, ReplyFlavour, encode_command, prepare
from drivers.mit.models import MitMotor

__all__ = ["JointTables", "TorqueTemplate", "joint_tables", "reply_routes", "torque_command", "torque_templates"]

#: (position, velocity, torque) joint-side values indexed by reply code.
JointTables = tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]
#: The 6 fixed bytes, byte6's fixed high nibble, the torque encoder, t_min, t_max.
TorqueTemplate = tuple[bytes, int, FieldCodec, float, float]


def reply_routes(bus_name: str, motors: Sequence[MitMotor], flavour: ReplyFlavour) -> dict[tuple[int, int], int]:
    """Replies are routed by (arbitration id, byte0 key) to the motor's index: all motors usually
    answer on id 0, so byte0 (the motor id; for Damiao only its low nibble) must tell them apart.

    :raises DriveError: a joint name or motor id used twice, or two motors that would share a route.
    """
    seen_names: set[str] = set()
    seen_ids: set[int] = set()
    seen_keys: dict[tuple[int, int], str] = {}
    damiao = flavour is ReplyFlavour.DAMIAO
    for m in motors:
        if m.name in seen_names:
            raise DriveError(f"MitBus {bus_name}: joint name {m.name!r} used twice")
        if m.motor_id in seen_ids:
            raise DriveError(f"MitBus {bus_name}: motor id 0x{m.motor_id:X} used twice ({m.name})")
        key = (m.master_id, (m.motor_id & 0xF) if damiao else m.motor_id)
        if key in seen_keys:
            raise DriveError(
                f"MitBus {bus_name}: {m.name} and {seen_keys[key]} reply on id 0x{m.master_id:X} with the same "
                f"Damiao id nibble 0x{key[1]:X}; give them different master ids")
        seen_names.add(m.name)
        seen_ids.add(m.motor_id)
        seen_keys[key] = m.name
    return {(m.master_id, (m.motor_id & 0xF) if damiao else m.motor_id): i for i, m in enumerate(motors)}


def torque_templates(motors: Sequence[MitMotor]) -> list[TorqueTemplate]:
    """Per motor, the pure-torque command (p = v = kp = kd = 0) as a template: bytes 0-5 and
    byte6's high nibble are fixed, only the 12 torque bits change per cycle; the torque encoder
    is float_to_uint by threshold table (bit-identical: drivers.mit.fields.FieldCodec)."""
    templates = [encode_command(0.0, 0.0, 0.0, 0.0, m.ranges.t_min, m.ranges) for m in motors]
    return [(tpl[:6], tpl[6] & 0xF0, prepare(m.ranges).t.with_thresholds(), m.ranges.t_min, m.ranges.t_max)
            for tpl, m in zip(templates, motors)]


def torque_command(template: TorqueTemplate, t: float) -> tuple[bytes, float]:
    """The command bytes for a finite motor-side torque `t` from its motor's template, and `t`
    as sent: clamped to the T range (float_to_uint's own clamp, made visible to count it)."""
    head, nibble, enc, t_min, t_max = template
    t = t_min if t < t_min else t_max if t > t_max else t
    code = enc.encode(t)  # float_to_uint(t, t_min, t_max, T_BITS)
    return head + bytes((nibble | (code >> 8), code & 0xFF)), t


_JOINT_TABLES: dict[tuple[object, ...], JointTables] = {}


def joint_tables(m: MitMotor) -> JointTables:
    """Reply code -> joint-side value tables, i.e. m.joint_position(uint_to_float(u, ...)) for
    every code u (built with those very functions, so decoding is a lookup; shared per process)."""
    key = (m.ranges, m.gear_ratio, m.direction)
    tables = _JOINT_TABLES.get(key)
    if tables is None:
        rc = prepare(m.ranges)
        tables = (tuple(m.joint_position(x) for x in rc.p.decode_table),
                  tuple(m.joint_velocity(x) for x in rc.v.decode_table),
                  tuple(m.joint_torque(x) for x in rc.t.decode_table))
        if len(_JOINT_TABLES) >= 32:
            _JOINT_TABLES.clear()
        _JOINT_TABLES[key] = tables
    return tables
