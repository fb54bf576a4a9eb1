"""CANopen (CiA 301) + CiA 402 CST frames as pure functions of bytes.

No bus, no clock. Decoders are strict: a frame whose DLC is not the one the mapping of
DESIGN.md §4 gives raises ProtocolDecodeError naming the COB-ID and both DLCs, so a drive
that was mapped differently is caught on the first frame instead of read as garbage.
"""
from __future__ import annotations

import enum
import struct
from typing import NamedTuple

from drivers.cia402.errors import ProtocolEncodeError
from drivers.errors import ProtocolDecodeError
from drivers.scaling import JointScaling

INT16_MIN, INT16_MAX = -32768, 32767
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1


class Broadcast(enum.IntEnum):
    """COB-IDs that carry no node id."""

    NMT = 0x000
    SYNC = 0x080


class CobBase(enum.IntEnum):
    """Pre-defined connection set: COB-ID = base + node id (CiA 301)."""

    EMCY = 0x080
    TPDO1 = 0x180
    RPDO1 = 0x200
    TPDO2 = 0x280
    RPDO2 = 0x300
    TPDO3 = 0x380
    RPDO3 = 0x400
    TPDO4 = 0x480
    RPDO4 = 0x500
    SDO_TX = 0x580  # server -> client (drive answers)
    SDO_RX = 0x600  # client -> server (host asks)
    HEARTBEAT = 0x700


def cob_id(function: CobBase, node: int) -> int:
    """COB-ID of `function` for node 1..127."""
    if not 1 <= node <= 127:
        raise ProtocolEncodeError(f"CANopen node id must be 1..127, got {node}")
    return int(function) + node


def split_cob_id(can_id: int) -> tuple[CobBase, int] | None:
    """(function, node) of a pre-defined-set COB-ID, None for NMT/SYNC/other ids."""
    node = can_id & 0x7F
    if node == 0 or can_id > 0x7FF:
        return None
    try:
        return CobBase(can_id & 0x780), node
    except ValueError:
        return None


class Od(enum.IntEnum):
    """Object dictionary indices used by the CST drive (CiA 301 / CiA 402)."""

    DEVICE_TYPE = 0x1000
    ERROR_REGISTER = 0x1001
    CONSUMER_HEARTBEAT_TIME = 0x1016
    PRODUCER_HEARTBEAT_TIME = 0x1017
    SYNC_COUNTER_OVERFLOW = 0x1019
    IDENTITY = 0x1018
    RPDO1_COMM = 0x1400
    RPDO2_COMM = 0x1401
    RPDO1_MAPPING = 0x1600
    RPDO2_MAPPING = 0x1601
    TPDO1_COMM = 0x1800
    TPDO2_COMM = 0x1801
    TPDO1_MAPPING = 0x1A00
    TPDO2_MAPPING = 0x1A01
    ABORT_CONNECTION_OPTION = 0x6007
    ERROR_CODE_402 = 0x603F
    CONTROLWORD = 0x6040
    STATUSWORD = 0x6041
    QUICK_STOP_OPTION = 0x605A
    MODES_OF_OPERATION = 0x6060
    MODES_OF_OPERATION_DISPLAY = 0x6061
    POSITION_ACTUAL = 0x6064
    VELOCITY_ACTUAL = 0x606C
    TARGET_TORQUE = 0x6071
    MAX_TORQUE = 0x6072
    RATED_TORQUE = 0x6076
    TORQUE_ACTUAL = 0x6077
    SUPPORTED_DRIVE_MODES = 0x6502


#: 0x6060 value for cyclic synchronous torque.
MODE_CST = 10
#: Low 16 bits of 0x1000 for a CiA 402 drive.
DEVICE_PROFILE_402 = 402


class MappingEntry(NamedTuple):
    """One PDO mapping entry 0xIIIISSLL: object index, subindex, length in bits."""

    index: int
    subindex: int
    bits: int

    @property
    def raw(self) -> int:
        return (self.index << 16) | (self.subindex << 8) | self.bits

    @classmethod
    def from_raw(cls, value: int) -> "MappingEntry":
        return cls((value >> 16) & 0xFFFF, (value >> 8) & 0xFF, value & 0xFF)


# --- NMT, SYNC, heartbeat ---------------------------------------------------------------


class NmtCommand(enum.IntEnum):
    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """Heartbeat state byte (toggle bit 7 masked off)."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class NmtFrame(NamedTuple):
    command: NmtCommand
    node: int  # 0 = all nodes


def encode_nmt(command: NmtCommand, node: int = 0) -> bytes:
    if not 0 <= node <= 127:
        raise ProtocolEncodeError(f"NMT node id must be 0..127 (0 = all), got {node}")
    return bytes((int(command), node))


def decode_nmt(data: bytes) -> NmtFrame:
    _expect_dlc(Broadcast.NMT, data, 2)
    try:
        command = NmtCommand(data[0])
    except ValueError:
        raise ProtocolDecodeError(f"COB-ID 0x000: unknown NMT command 0x{data[0]:02X}") from None
    if data[1] > 127:
        raise ProtocolDecodeError(f"COB-ID 0x000: NMT node id {data[1]} is not 0..127")
    return NmtFrame(command, data[1])


def encode_sync(counter: int | None = None) -> bytes:
    """SYNC payload: empty, or the 1-byte counter of CiA 301 >= 4.1 (1..240)."""
    if counter is None:
        return b""
    if not 1 <= counter <= 240:
        raise ProtocolEncodeError(f"SYNC counter must be 1..240, got {counter}")
    return bytes((counter,))


def encode_heartbeat(state: NmtState) -> bytes:
    return bytes((int(state),))


def decode_heartbeat(can_id: int, data: bytes) -> NmtState:
    _expect_dlc(can_id, data, 1)
    try:
        return NmtState(data[0] & 0x7F)
    except ValueError:
        raise ProtocolDecodeError(
            f"COB-ID 0x{can_id:03X}: unknown heartbeat state 0x{data[0] & 0x7F:02X}"
        ) from None


# --- EMCY ---------------------------------------------------------------------------------

_EMCY = struct.Struct("<HB5s")

#: Exact texts for the codes a CST drive and its host deal with (CiA 301 / CiA 402).
EMCY_TEXT: dict[int, str] = {
    0x0000: "error reset / no error",
    0x1000: "generic error",
    0x2310: "continuous overcurrent",
    0x3210: "DC link overvoltage",
    0x3220: "DC link undervoltage",
    0x4210: "excess temperature device",
    0x5000: "device hardware",
    0x6100: "internal software",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus-off",
    0x8210: "PDO not processed due to length error",
    0x8250: "RPDO timeout",
    0x8611: "following error",
}

#: Fallback texts by error class (code & mask == value), most specific first.
_EMCY_CLASSES: tuple[tuple[int, int, str], ...] = (
    (0xFF00, 0xFF00, "manufacturer specific"),
    (0xFF00, 0x1000, "generic error"),
    (0xF000, 0x2000, "current"),
    (0xF000, 0x3000, "voltage"),
    (0xF000, 0x4000, "temperature"),
    (0xFF00, 0x5000, "device hardware"),
    (0xF000, 0x6000, "device software"),
    (0xFF00, 0x7000, "additional modules"),
    (0xFF00, 0x8100, "communication"),
    (0xFF00, 0x8200, "protocol error"),
    (0xF000, 0x8000, "monitoring"),
    (0xFF00, 0x9000, "external error"),
    (0xFF00, 0xF000, "additional functions"),
)


def emcy_text(code: int) -> str:
    """Human text of an EMCY error code (exact table, then the error class)."""
    if code in EMCY_TEXT:
        return EMCY_TEXT[code]
    for mask, value, text in _EMCY_CLASSES:
        if code & mask == value:
            return text
    return f"unknown error 0x{code:04X}"


def error_register_for(code: int) -> int:
    """Error register 0x1001 bits a drive sets for `code` (0 for an error reset)."""
    if code == 0:
        return 0
    register = 0x01  # generic
    if code & 0xF000 == 0x2000:
        register |= 0x02  # current
    elif code & 0xF000 == 0x3000:
        register |= 0x04  # voltage
    elif code & 0xF000 == 0x4000:
        register |= 0x08  # temperature
    elif code & 0xFF00 in (0x8100, 0x8200):
        register |= 0x10  # communication
    elif code & 0xFF00 == 0x8600:
        register |= 0x20  # device profile specific
    elif code & 0xFF00 == 0xFF00:
        register |= 0x80  # manufacturer specific
    return register


class EmcyFrame(NamedTuple):
    code: int
    register: int
    manufacturer: bytes

    @property
    def text(self) -> str:
        return emcy_text(self.code)

    @property
    def is_reset(self) -> bool:
        return self.code == 0


def encode_emcy(code: int, register: int, manufacturer: bytes = b"") -> bytes:
    if not 0 <= code <= 0xFFFF or not 0 <= register <= 0xFF or len(manufacturer) > 5:
        raise ProtocolEncodeError(
            f"EMCY fields out of range: code 0x{code:X}, register 0x{register:X}, "
            f"{len(manufacturer)} manufacturer bytes (max 5)"
        )
    return _EMCY.pack(code, register, manufacturer)


def decode_emcy(can_id: int, data: bytes) -> EmcyFrame:
    _expect_dlc(can_id, data, 8)
    code, register, manufacturer = _EMCY.unpack(data)
    return EmcyFrame(code, register, manufacturer)


# --- cyclic PDOs of the CST mapping (DESIGN.md §4) -----------------------------------------

_RPDO1 = struct.Struct("<Hh")  # controlword 0x6040, target torque 0x6071
_TPDO1 = struct.Struct("<ii")  # position actual 0x6064, velocity actual 0x606C
_TPDO2 = struct.Struct("<Hh")  # statusword 0x6041, torque actual 0x6077

RPDO1_MAPPING = (MappingEntry(Od.CONTROLWORD, 0, 16), MappingEntry(Od.TARGET_TORQUE, 0, 16))
TPDO1_MAPPING = (MappingEntry(Od.POSITION_ACTUAL, 0, 32), MappingEntry(Od.VELOCITY_ACTUAL, 0, 32))
TPDO2_MAPPING = (MappingEntry(Od.STATUSWORD, 0, 16), MappingEntry(Od.TORQUE_ACTUAL, 0, 16))
TPDO1_TRANSMISSION = 1  # every SYNC
TPDO2_TRANSMISSION = 10  # every 10th SYNC
RPDO1_TRANSMISSION = 1  # synchronous: act at the next SYNC


class Rpdo1(NamedTuple):
    controlword: int
    torque_permille: int


class Tpdo1(NamedTuple):
    position_counts: int
    velocity_counts: int  # counts per second


class Tpdo2(NamedTuple):
    statusword: int
    torque_permille: int


def saturate_int16(value: int) -> int:
    return INT16_MIN if value < INT16_MIN else INT16_MAX if value > INT16_MAX else value


def encode_rpdo1(controlword: int, torque_permille: int) -> bytes:
    """RPDO1 payload; torque is saturated to int16 (a clipped command beats a crash)."""
    if not 0 <= controlword <= 0xFFFF:
        raise ProtocolEncodeError(f"controlword 0x6040 must be 0..0xFFFF, got {controlword}")
    return _RPDO1.pack(controlword, saturate_int16(int(torque_permille)))


def decode_rpdo1(can_id: int, data: bytes) -> Rpdo1:
    _expect_dlc(can_id, data, _RPDO1.size)
    return Rpdo1(*_RPDO1.unpack(data))


def encode_tpdo1(position_counts: int, velocity_counts: int) -> bytes:
    if not (INT32_MIN <= position_counts <= INT32_MAX and INT32_MIN <= velocity_counts <= INT32_MAX):
        raise ProtocolEncodeError(
            f"TPDO1 values must fit int32: position {position_counts}, velocity {velocity_counts}"
        )
    return _TPDO1.pack(position_counts, velocity_counts)


def decode_tpdo1(can_id: int, data: bytes) -> Tpdo1:
    _expect_dlc(can_id, data, _TPDO1.size)
    return Tpdo1(*_TPDO1.unpack(data))


def encode_tpdo2(statusword: int, torque_permille: int) -> bytes:
    if not 0 <= statusword <= 0xFFFF:
        raise ProtocolEncodeError(f"statusword 0x6041 must be 0..0xFFFF, got {statusword}")
    return _TPDO2.pack(statusword, saturate_int16(int(torque_permille)))


def decode_tpdo2(can_id: int, data: bytes) -> Tpdo2:
    _expect_dlc(can_id, data, _TPDO2.size)
    return Tpdo2(*_TPDO2.unpack(data))


# --- SI at the joint -------------------------------------------------------------------------


def tpdo1_to_si(frame: Tpdo1, scaling: JointScaling) -> tuple[float, float]:
    """(rad, rad/s) at the joint, exactly JointScaling.counts_to_rad of the counts."""
    return scaling.counts_to_rad(frame.position_counts), scaling.counts_to_rad(frame.velocity_counts)


def tpdo2_torque_nm(frame: Tpdo2, scaling: JointScaling) -> float:
    return scaling.permille_to_torque(frame.torque_permille)


def torque_permille(torque_nm: float, scaling: JointScaling, max_permille: int | None = None) -> int:
    """Joint N·m -> per mille of rated torque, saturated to ±max_permille (and int16)."""
    permille = scaling.torque_to_permille(torque_nm)
    if max_permille is not None:
        permille = max(-max_permille, min(max_permille, permille))
    return permille


def encode_rpdo1_si(
    controlword: int, torque_nm: float, scaling: JointScaling, max_permille: int | None = None
) -> bytes:
    return encode_rpdo1(controlword, torque_permille(torque_nm, scaling, max_permille))


def _expect_dlc(can_id: int, data: bytes, expected: int) -> None:
    if len(data) != expected:
        raise ProtocolDecodeError(
            f"COB-ID 0x{int(can_id):03X}: expected DLC {expected}, got {len(data)}"
        )
