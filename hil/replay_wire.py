"""The drives' view of recorded frames, for hil.replay: feedback decoded and commands
re-encoded with the drivers' own codecs and scaling, routed and filtered as the drivers do,
so that a replay proves the record is what the wire said (pure: bytes in, numbers out)."""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from hil.record import FRAME_FLAG_ERROR, FRAME_FLAG_EXTENDED, FRAME_FLAG_REMOTE

#: Frames no driver decodes (drivers count them as error/unknown and read nothing from them).
IGNORED_FLAGS = FRAME_FLAG_EXTENDED | FRAME_FLAG_ERROR | FRAME_FLAG_REMOTE


class Cia402Side:
    """TPDO1 -> joint rad, rad/s and RPDO1 re-encoding, exactly as drivers.cia402.drive.Cia402Bus."""

    def __init__(self, group: Any) -> None:
        from drivers.cia402 import codec
        from drivers.cia402.codec import CobBase
        from hil.buses import cia402_joints

        self.codec = codec
        self.group = group
        self.joints = cia402_joints(group)
        self.tpdo1 = {codec.cob_id(CobBase.TPDO1, j.node_id): i for i, j in enumerate(self.joints)}
        self.rpdo1 = {codec.cob_id(CobBase.RPDO1, j.node_id): i for i, j in enumerate(self.joints)}
        self.position = [0] * len(self.joints)
        self.velocity = [0] * len(self.joints)

    def on_rx(self, can_id: int, data: bytes) -> None:
        i = self.tpdo1.get(can_id)
        if i is None:
            return
        from drivers.errors import ProtocolDecodeError

        try:
            frame = self.codec.decode_tpdo1(can_id, data)
        except ProtocolDecodeError:
            return  # the drive counts it malformed and keeps the last value
        self.position[i], self.velocity[i] = frame

    def command_joint(self, can_id: int) -> int | None:
        return self.rpdo1.get(can_id)

    @staticmethod
    def is_command(data: bytes) -> bool:
        return True

    def feedback(self, q: np.ndarray, dq: np.ndarray) -> None:
        for i, joint in enumerate(self.joints):
            q[i] = joint.scaling.counts_to_rad(self.position[i])
            dq[i] = joint.scaling.counts_to_rad(self.velocity[i])

    def encode(self, i: int, tau: float) -> bytes:
        from drivers.cia402.statemachine import Controlword

        joint = self.joints[i]
        permille = self.codec.torque_permille(float(tau), joint.scaling, joint.max_torque_permille)
        return self.codec.encode_rpdo1(Controlword.ENABLE_OPERATION, permille)


class MitSide:
    """Replies -> joint rad, rad/s and command re-encoding, exactly as drivers.mit.drive.MitBus."""

    def __init__(self, group: Any) -> None:
        from drivers.mit.codec import ReplyFlavour, encode_command, prepare
        from hil.buses import mit_flavour, mit_motors

        self.motors = mit_motors(group)
        for m in self.motors:
            prepare(m.ranges)  # the codec's tables: same results as the formulas, per frame far cheaper
        self.flavour = mit_flavour(group)
        self.damiao = self.flavour is ReplyFlavour.DAMIAO
        self.route = {(m.master_id, (m.motor_id & 0xF) if self.damiao else m.motor_id): i
                      for i, m in enumerate(self.motors)}
        self.master_ids = frozenset(m.master_id for m in self.motors)
        self.command_ids = {m.motor_id: i for i, m in enumerate(self.motors)}
        self.templates = [encode_command(0.0, 0.0, 0.0, 0.0, m.ranges.t_min, m.ranges) for m in self.motors]
        self.q = np.zeros(len(self.motors))
        self.dq = np.zeros(len(self.motors))

    def on_rx(self, can_id: int, data: bytes) -> None:
        from drivers.errors import ProtocolDecodeError
        from drivers.mit.codec import REPLY_DLCS, decode_reply

        if can_id not in self.master_ids or len(data) not in REPLY_DLCS:
            return
        i = self.route.get((can_id, (data[0] & 0xF) if self.damiao else data[0]))
        if i is None:
            return
        m = self.motors[i]
        try:
            reply = decode_reply(data, m.ranges, flavour=self.flavour, can_id=can_id)
        except ProtocolDecodeError:
            return
        self.q[i] = m.joint_position(reply.position)
        self.dq[i] = m.joint_velocity(reply.velocity)

    def command_joint(self, can_id: int) -> int | None:
        return self.command_ids.get(can_id)

    def feedback(self, q: np.ndarray, dq: np.ndarray) -> None:
        q[:] = self.q
        dq[:] = self.dq

    def encode(self, i: int, tau: float) -> bytes | None:
        from drivers.mit.codec import T_BITS, float_to_uint

        m = self.motors[i]
        tau = float(tau)
        if not math.isfinite(tau):
            tau = 0.0
        t = m.motor_torque(tau)
        r = m.ranges
        t = min(max(t, r.t_min), r.t_max)
        code = float_to_uint(t, r.t_min, r.t_max, T_BITS)
        tpl = self.templates[i]
        return tpl[:6] + bytes(((tpl[6] & 0xF0) | (code >> 8), code & 0xFF))

    @staticmethod
    def is_command(data: bytes) -> bool:
        from drivers.errors import DriveError
        from drivers.mit.codec import classify

        try:
            return classify(data) is None  # special frames (enter/exit motor mode) are not commands
        except DriveError:
            return False


def gather(sides: list, parts: dict, q: np.ndarray, dq: np.ndarray) -> None:
    """Every bus side's feedback into the joint-order q, dq (``parts``: per-bus scratch)."""
    for bus, ix, side in sides:
        pq, pdq = parts[bus]
        side.feedback(pq, pdq)
        q[ix] = pq
        dq[ix] = pdq
