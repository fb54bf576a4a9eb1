"""PDOs of the emulated CiA 402 drives: the mapping in the object dictionary compiled to records.

Apart from the drive (virtual_bus/cia402_drive_model.py) because this is logic on the OD alone:
what a PDO carries, whether an SDO write to its parameters is allowed, and the one-struct fast
path that packs a TPDO / applies an RPDO with the same bytes as canopen's per-entry
encode_raw/decode_raw. The generic per-entry path is here too, for mappings the fast path
does not cover (tests/test_cia402_device_fastpath.py pins that both agree).
"""
from __future__ import annotations

import logging
import struct
from operator import attrgetter
from typing import TYPE_CHECKING, Any, Callable, NamedTuple

from canopen import objectdictionary as cod
from canopen.sdo import SdoAbortedError

from drivers.cia402.codec import MappingEntry, Od, error_register_for
from drivers.cia402.statemachine import statusword_for

if TYPE_CHECKING:
    from virtual_bus.cia402_drive_model import EmulatedDrive

#: the drives' log, under the name it had before the PDO code left cia402_device.py
logger = logging.getLogger("virtual_bus.cia402_device")

PDO_NOT_VALID = 0x80000000

#: reads a decoded OD value by (index, subindex): the drive's cached reader
OdReader = Callable[[int, int], int]


class Pdo(NamedTuple):
    number: int
    cob_id: int
    enabled: bool
    trans_type: int
    event_timer_ms: int
    entries: tuple[tuple[MappingEntry, cod.ODVariable], ...]
    nbytes: int
    #: the cyclic fast path compiled from `entries`, None where the generic path is needed:
    #: TPDO (struct pack, per entry a getter of the live value); RPDO (struct unpack_from,
    #: per entry the drive attribute it sets)
    fast: tuple[Callable[..., Any], tuple[Any, ...]] | None = None
    #: TPDO: SYNC start value (sub 6): with the SYNC counter on, the SYNC whose counter equals
    #: it is this PDO's first (0: counted from the drive's start, as without a counter)
    sync_start: int = 0


#: Objects whose value lives in the drive, not in the OD's data store (the read callback's
#: answers): a function of the drive per index, whatever the subindex.
LIVE: dict[int, Callable[["EmulatedDrive"], int]] = {
    Od.STATUSWORD: lambda d: statusword_for(d.state),
    Od.POSITION_ACTUAL: attrgetter("position_counts"),
    Od.VELOCITY_ACTUAL: attrgetter("velocity_counts"),
    Od.TORQUE_ACTUAL: attrgetter("applied_permille"),
    Od.CONTROLWORD: attrgetter("controlword"),
    Od.TARGET_TORQUE: attrgetter("target_permille"),
    Od.MODES_OF_OPERATION_DISPLAY: lambda d: d._u(Od.MODES_OF_OPERATION),
    Od.ERROR_CODE_402: attrgetter("error_code"),
    Od.ERROR_REGISTER: lambda d: error_register_for(d.error_code),
}
#: RPDO entries the drive keeps as attributes (applied at SYNC without the OD's set_data)
RPDO_ATTRS = {Od.CONTROLWORD: "controlword", Od.TARGET_TORQUE: "target_permille"}


def struct_code(var: cod.ODVariable) -> str | None:
    """The struct code canopen's encode_raw/decode_raw use for `var`, if a plain one with no
    range to warn about (else the PDO takes the generic path, which does what canopen does)."""
    packer = var.STRUCT_TYPES.get(var.data_type)
    if not isinstance(packer, struct.Struct) or var.min is not None or var.max is not None:
        return None
    return packer.format.lstrip("<>=!@")


def compile_fast(entries: tuple[tuple[MappingEntry, cod.ODVariable], ...], *, rx: bool
                 ) -> tuple[Callable[..., Any], tuple[Any, ...]] | None:
    """One struct for a whole PDO when every entry is a drive value (TPDO: a live object; RPDO:
    controlword or target torque) of a plain struct type whose size is the entry's: the same
    bytes as canopen's per-entry encode_raw/decode_raw, in one call. None otherwise."""
    codes = []
    for entry, var in entries:
        code = struct_code(var)
        if code is None or entry.subindex != 0 or struct.calcsize("<" + code) * 8 != entry.bits:
            return None
        if (entry.index not in RPDO_ATTRS) if rx else (entry.index not in LIVE):
            return None
        codes.append(code)
    layout = struct.Struct("<" + "".join(codes))
    if rx:
        return layout.unpack_from, tuple(RPDO_ATTRS[e.index] for e, _ in entries)
    return layout.pack, tuple(LIVE[e.index] for e, _ in entries)


def resolve(od: cod.ObjectDictionary, entry: MappingEntry) -> cod.ODVariable | None:
    """The OD variable a mapping entry names, None if the OD has none."""
    obj = od.get(entry.index)
    if obj is None:
        return None
    if isinstance(obj, cod.ODVariable):
        return obj if entry.subindex == 0 else None
    return obj.get(entry.subindex)


def compile_pdo(od: cod.ObjectDictionary, read: OdReader, comm_base: int, n: int) -> Pdo:
    """PDO n+1 (0-based `n`) from its communication (comm_base + n) and mapping parameters."""
    comm, mapping = comm_base + n, comm_base + 0x200 + n
    cob = read(comm, 1)
    event_timer = read(comm, 5) if 5 in od[comm] else 0
    entries = []
    for i in range(1, read(mapping, 0) + 1):
        entry = MappingEntry.from_raw(read(mapping, i))
        var = resolve(od, entry)
        if var is not None:
            entries.append((entry, var))
    return Pdo(
        number=n + 1,
        cob_id=cob & 0x7FF,
        enabled=not cob & PDO_NOT_VALID,
        trans_type=read(comm, 2),
        event_timer_ms=event_timer,
        entries=tuple(entries),
        nbytes=sum(e.bits for e, _ in entries) // 8,
        fast=compile_fast(tuple(entries), rx=comm_base == 0x1400),
        sync_start=read(comm, 6) if 6 in od[comm] else 0,
    )


def check_pdo_write(od: cod.ObjectDictionary, read: OdReader, index: int, subindex: int, value: int) -> None:
    """Refuse an SDO write to a PDO parameter (0x1400-0x1BFF) as CiA 301 says: SdoAbortedError."""
    is_mapping = 0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF
    is_rx = index < 0x1800
    if not is_mapping:
        if subindex == 2 and not (value <= 240 or value in (254, 255)):
            raise SdoAbortedError(0x06090030)
        return
    comm = index - 0x200
    if not read(comm, 1) & PDO_NOT_VALID:
        raise SdoAbortedError(0x08000022)  # mapping of a valid PDO cannot change
    if subindex == 0:
        if value > 8:
            raise SdoAbortedError(0x06090030)
        bits = sum(MappingEntry.from_raw(read(index, i)).bits for i in range(1, value + 1))
        if bits > 64:
            raise SdoAbortedError(0x06040042)  # PDO length exceeded
        return
    if value == 0:
        return
    entry = MappingEntry.from_raw(value)
    var = resolve(od, entry)
    if var is None:
        raise SdoAbortedError(0x06020000)  # object does not exist
    mappable = var.pdo_mappable and (var.writable if is_rx else var.readable)
    if not mappable or entry.bits != len(var):
        raise SdoAbortedError(0x06040041)  # object cannot be mapped to the PDO


def pack_generic(drive: EmulatedDrive, pdo: Pdo) -> bytes:
    """What canopen does per entry: the live value encoded, else the stored bytes."""
    out = bytearray()
    for entry, var in pdo.entries:
        live = drive._on_read(entry.index, entry.subindex, var)
        out += var.encode_raw(live) if live is not None else drive.node.get_data(entry.index, entry.subindex)
    return bytes(out)


def apply_generic(drive: EmulatedDrive, pdo: Pdo, data: bytes) -> None:
    """What canopen does per entry: the drive's own objects set, the others stored in the OD
    (an entry the OD refuses is logged and skipped, as a drive would)."""
    offset = 0
    for entry, var in pdo.entries:
        size = entry.bits // 8
        chunk = data[offset : offset + size]
        offset += size
        if entry.index == Od.CONTROLWORD:
            drive.controlword = var.decode_raw(chunk)
        elif entry.index == Od.TARGET_TORQUE:
            drive.target_permille = var.decode_raw(chunk)
        else:
            try:
                drive.node.set_data(entry.index, entry.subindex, chunk)
            except SdoAbortedError as err:
                logger.info("node %d: RPDO%d entry %s rejected: %s", drive.joint.node_id, pdo.number, entry, err)


def wrap_int32(value: int) -> int:
    """Encoders roll over; an int32 object wraps like the drive's register would."""
    return (value + 2**31) % 2**32 - 2**31
