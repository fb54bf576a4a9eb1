"""Start-up and shut-down of CiA 402 drives: bus options, per-drive configuration over SDO, the
enable walk, and the disable steps at stop.

Apart from drivers.cia402.drive because none of it is the cyclic path: these functions take
one drive's SDO access (`DriveSdo`: the joint, its canopen node, object reads and writes) and
what else they need as arguments, never the bus, so the bus keeps only dispatch and the cycle.

Per drive: NMT pre-operational; check 0x1000 (CiA 402) and 0x6076 (rated torque agrees with
JointScaling); 0x6060 = 10, 0x6071 = 0, optional 0x6072; RPDO1/TPDO1/TPDO2 remapped and read
back; other PDOs disabled; 0x1017, 0x1016:1, 0x6007. Then (after NMT start, by the bus) the
402 enable sequence with per-state timeouts (RPDO1 + SYNC per step, statusword by SDO).
"""
from __future__ import annotations

import time
from typing import Callable, Sequence

from drivers.cia402 import codec
from drivers.cia402.codec import CobBase, MappingEntry, NmtCommand, Od
from drivers.cia402.host_canopen import DriveSdo
from drivers.cia402.objects import Cia402Joint, check_joints
from drivers.cia402.statemachine import Controlword, State402, decode_state, next_controlword
from drivers.errors import ConfigurationError, DriveTimeoutError, ProtocolDecodeError

PDO_NOT_VALID = 0x80000000


def check_bus_options(name: str, joints: Sequence[Cia402Joint], heartbeat_ms: int, master_node_id: int) -> None:
    """Refuse, before any frame, joints and heartbeat settings that cannot work on one bus."""
    check_joints(joints)
    if not 0 < heartbeat_ms <= 0xFFFF:
        raise ConfigurationError(f"bus {name}: heartbeat_ms must be 1..65535, got {heartbeat_ms}")
    if not 1 <= master_node_id <= 127 or master_node_id in {j.node_id for j in joints}:
        raise ConfigurationError(f"bus {name}: master_node_id {master_node_id} must be 1..127 and no drive's")
    for joint in joints:
        if joint.heartbeat_consumer_ms and joint.heartbeat_consumer_ms <= heartbeat_ms:
            raise ConfigurationError(
                f"joint {joint.name!r}: heartbeat_consumer_ms {joint.heartbeat_consumer_ms} must exceed "
                f"the host's heartbeat period {heartbeat_ms} ms"
            )


def configure_drive(sdo: DriveSdo, *, heartbeat_ms: int, master_id: int, sync_counter: int = 0,
                    tpdo2_start: int | None = None) -> None:
    """Configure one drive, leaving it pre-operational and disabled; ConfigurationError names it.

    sync_counter: 0x1019 (SYNC counter overflow value, 0 = SYNC without counter); tpdo2_start:
    TPDO2's SYNC start value 0x1801:6 (drivers.cia402.sync), used with a counter.
    """
    joint, node = sdo.joint, sdo.node
    node.nmt.send_command(NmtCommand.ENTER_PRE_OPERATIONAL)
    device_type = sdo.read(Od.DEVICE_TYPE)
    if device_type & 0xFFFF != codec.DEVICE_PROFILE_402:
        raise ConfigurationError(
            f"node {joint.node_id} ({joint.name}): 0x1000 device type 0x{device_type:08X} is not CiA 402"
        )
    rated = sdo.read(Od.RATED_TORQUE)
    if rated != joint.rated_torque_mnm:
        raise ConfigurationError(
            f"node {joint.node_id} ({joint.name}): 0x6076 rated torque is {rated} mN·m, "
            f"the joint's scaling says {joint.rated_torque_mnm} mN·m"
        )
    sdo.write(Od.MODES_OF_OPERATION, 0, codec.MODE_CST)
    sdo.write(Od.TARGET_TORQUE, 0, 0)
    if joint.max_torque_permille is not None:
        sdo.write(Od.MAX_TORQUE, 0, joint.max_torque_permille)
    if Od.SYNC_COUNTER_OVERFLOW in node.object_dictionary:
        sdo.write(Od.SYNC_COUNTER_OVERFLOW, 0, sync_counter)
    elif sync_counter:
        raise ConfigurationError(
            f"node {joint.node_id} ({joint.name}): its EDS has no 0x1019 (SYNC counter overflow value), "
            f"so it cannot take the SYNC counter {sync_counter}: set the bus's sync_counter = 0"
        )
    map_pdos(sdo, tpdo2_start if sync_counter else None)
    sdo.write(Od.PRODUCER_HEARTBEAT_TIME, 0, heartbeat_ms)
    consumer = (master_id << 16) | joint.heartbeat_consumer_ms if joint.heartbeat_consumer_ms else 0
    sdo.write(Od.CONSUMER_HEARTBEAT_TIME, 1, consumer)
    if Od.ABORT_CONNECTION_OPTION in node.object_dictionary:
        sdo.write(Od.ABORT_CONNECTION_OPTION, 0, joint.abort_connection_option)


def map_pdos(sdo: DriveSdo, tpdo2_start: int | None = None) -> None:
    """RPDO1/TPDO1/TPDO2 as the codec packs them, every other PDO disabled, all read back;
    TPDO2 starting at the SYNC whose counter is tpdo2_start, if given."""
    joint, node = sdo.joint, sdo.node
    wanted = {
        ("rpdo", 1): (codec.RPDO1_MAPPING, codec.RPDO1_TRANSMISSION, joint.rpdo_watchdog_ms),
        ("tpdo", 1): (codec.TPDO1_MAPPING, codec.TPDO1_TRANSMISSION, None),
        ("tpdo", 2): (codec.TPDO2_MAPPING, codec.TPDO2_TRANSMISSION, None),
    }
    if tpdo2_start is not None and 6 not in node.object_dictionary[Od.TPDO2_COMM]:
        raise ConfigurationError(f"node {joint.node_id} ({joint.name}): its EDS has no 0x1801:6 (SYNC start "
                                 "value), so its TPDO2s cannot be spread: set the bus's sync_counter = 0")
    with sdo.errors("PDO mapping write"):
        for kind, maps in (("rpdo", node.rpdo), ("tpdo", node.tpdo)):
            for number, pdo in maps.map.items():
                pdo.cob_id = pdo.predefined_cob_id
                pdo.clear()
                spec = wanted.get((kind, number))
                pdo.enabled = spec is not None
                if spec is not None:
                    entries, pdo.trans_type, pdo.event_timer = spec
                    for entry in entries:
                        pdo.add_variable(entry.index, entry.subindex, entry.bits)
                if (kind, number) == ("tpdo", 2):
                    pdo.sync_start_value = tpdo2_start
                pdo.save()
    for (kind, number), (entries, trans_type, event_timer) in wanted.items():
        base = 0x1400 if kind == "rpdo" else 0x1800
        cob = codec.cob_id(CobBase.RPDO1 if kind == "rpdo" else CobBase.TPDO1, joint.node_id) + (number - 1) * 0x100
        verify_pdo(sdo, f"{kind.upper()}{number}", base + number - 1, cob, trans_type, entries, event_timer)
    if tpdo2_start is not None and (got := sdo.read(Od.TPDO2_COMM, 6)) != tpdo2_start:
        raise ConfigurationError(f"node {joint.node_id} ({joint.name}): TPDO2's SYNC start value 0x1801:6 reads "
                                 f"back as {got}, expected {tpdo2_start}")


def verify_pdo(
    sdo: DriveSdo,
    label: str,
    comm: int,
    cob: int,
    trans_type: int,
    entries: Sequence[MappingEntry],
    event_timer: int | None,
) -> None:
    """Read a PDO's parameters back: a drive that silently ignored a write is caught here."""
    joint = sdo.joint
    mapping = comm + 0x200
    got_cob = sdo.read(comm, 1)
    got_type = sdo.read(comm, 2)
    got_entries = tuple(
        MappingEntry.from_raw(sdo.read(mapping, s))
        for s in range(1, sdo.read(mapping, 0) + 1)
    )
    got_timer = sdo.read(comm, 5) if event_timer is not None else None
    if (got_cob & 0x7FF, bool(got_cob & PDO_NOT_VALID), got_type, got_entries, got_timer) != (
        cob, False, trans_type, tuple(entries), event_timer
    ):
        raise ConfigurationError(
            f"node {joint.node_id} ({joint.name}): {label} (objects 0x{comm:04X}/0x{mapping:04X}) does not "
            f"read back as written: COB-ID 0x{got_cob:08X}, type {got_type}, timer {got_timer}, "
            f"mapping {[hex(e.raw) for e in got_entries]}; expected COB-ID 0x{cob:03X} valid, type "
            f"{trans_type}, timer {event_timer}, mapping {[hex(e.raw) for e in entries]}"
        )


def enable_all(
    drives: Sequence[DriveSdo],
    rpdo_ids: Sequence[int],
    deadline: float,
    *,
    send: Callable[[int, bytes], None],
    send_sync: Callable[[], None],
    on_statusword: Callable[[int, int], None],
    heartbeat: Callable[[], None],
    timeout_single: float,
    timeout_fault: float,
) -> None:
    """Walk every drive to OPERATION ENABLED: RPDO1 (cw, 0) + SYNC, statusword by SDO.

    on_statusword(i, statusword) keeps the bus's view of drive i current; heartbeat() is the
    host's heartbeat producer; a drive stuck in one state longer than timeout_single
    (timeout_fault in FAULT), or past the deadline, is a DriveTimeoutError naming it.
    """
    n = len(drives)
    sent = [0] * n
    since = [time.monotonic()] * n
    seen: list[State402 | None] = [None] * n
    while True:
        for i in range(n):
            statusword = drives[i].read(Od.STATUSWORD)
            try:
                state = decode_state(statusword)
            except ProtocolDecodeError as err:
                joint = drives[i].joint
                raise ConfigurationError(f"node {joint.node_id} ({joint.name}): {err}") from err
            on_statusword(i, statusword)
            if state != seen[i]:
                seen[i], since[i] = state, time.monotonic()
        if all(s == State402.OPERATION_ENABLED for s in seen):
            return
        now = time.monotonic()
        for i, state in enumerate(seen):
            assert state is not None
            limit = timeout_fault if state == State402.FAULT else timeout_single
            if state != State402.OPERATION_ENABLED and (now - since[i] > limit or now > deadline):
                joint = drives[i].joint
                raise DriveTimeoutError(
                    f"node {joint.node_id} ({joint.name}): stuck in {state.label} for "
                    f"{now - since[i]:.2f} s while enabling (last controlword 0x{sent[i]:04X})"
                )
            sent[i] = next_controlword(state, State402.OPERATION_ENABLED, sent[i])
            send(rpdo_ids[i], codec.encode_rpdo1(sent[i], 0))
        send_sync()
        heartbeat()


def disable_all(rpdo_ids: Sequence[int], active: Sequence[bool], *, send: Callable[[int, bytes], None],
                send_sync: Callable[[], None]) -> None:
    """Zero torque (0x0F, 0), then disable (0x06, then 0x00), each step latched by a SYNC.

    Zero torque only to the drives that are active: 0x0F would re-enable a drive in QUICK STOP
    ACTIVE. Raises what `send` raises (can.CanError), for the caller to count.
    """
    steps = (Controlword.ENABLE_OPERATION, Controlword.SHUTDOWN, Controlword.DISABLE_VOLTAGE)
    for step, controlword in enumerate(steps):
        for rpdo_id, is_active in zip(rpdo_ids, active):
            if step == 0 and not is_active:
                continue
            send(rpdo_id, codec.encode_rpdo1(controlword, 0))
        send_sync()
