"""The emulated CiA 402 drives' cyclic fast path against canopen's generic object-dictionary path.

TPDOs are packed and RPDOs applied with one precompiled struct per PDO, and OD values read on the
cyclic path are cached; these tests pin that the bytes and the behaviour are those of the generic
path (canopen's encode_raw/decode_raw per entry, the data store read on every access), including
after SDO writes, remapping and resets.
"""
from __future__ import annotations

import itertools
import uuid
from typing import Iterator

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.cia402 import codec
from drivers.cia402.codec import MappingEntry, NmtCommand, Od
from drivers.cia402.objects import Cia402Joint
from drivers.cia402.statemachine import State402
from drivers.scaling import JointScaling
from virtual_bus.cia402_device import Cia402DeviceGroup, _compile_fast, _Drive, _Pdo

from _cia402_rig import virtual_pair

SCALING = JointScaling(gear_ratio=10.0, counts_per_rev=16384, rated_torque_nm=1.0)
#: PDO-mappable objects of the EDS, as (index, bits)
LIVE_TX = [(0x1001, 8), (0x603F, 16), (0x6040, 16), (0x6041, 16), (0x6061, 8), (0x6064, 32), (0x606C, 32),
           (0x6071, 16), (0x6077, 16)]
STORED_TX = [(0x6060, 8), (0x6072, 16)]


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    yield from virtual_pair()


class Step:
    """Every frame the host sends is fed to the group at once; replies are collected."""

    def __init__(self, host: can.BusABC, device: can.BusABC, group: Cia402DeviceGroup) -> None:
        self.host, self.device, self.group = host, device, group

    def send(self, can_id: int, data: bytes = b"") -> list[can.Message]:
        self.host.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        while (frame := self.device.recv(0.0)) is not None:
            if self.group.is_sync(frame):
                self.group.on_sync(0.0)
            else:
                self.group.handle(frame, 0.0)
        out = []
        while (frame := self.host.recv(0.0)) is not None:
            out.append(frame)
        return out

    def write(self, node: int, index: int, sub: int, data: bytes) -> bytes:
        command = {1: 0x2F, 2: 0x2B, 4: 0x23}[len(data)]
        (reply,) = [r for r in self.send(0x600 + node, bytes([command]) + index.to_bytes(2, "little") + bytes([sub])
                                         + data.ljust(4, b"\0")) if r.arbitration_id == 0x580 + node]
        return bytes(reply.data)

    def enable(self, node: int, torque: int = 0) -> None:
        assert self.write(node, 0x6060, 0, b"\x0a")[0] == 0x60
        self.send(0x000, codec.encode_nmt(NmtCommand.START, node))
        for controlword in (0x06, 0x07, 0x0F, 0x0F):
            self.send(0x200 + node, codec.encode_rpdo1(controlword, torque))
            self.send(0x080)


def one_drive(buses, node: int = 1) -> tuple[Step, Cia402DeviceGroup, _Drive]:
    host, device = buses
    group = Cia402DeviceGroup(device, [Cia402Joint("j", node, SCALING)])
    return Step(host, device, group), group, group._drives[0]


def pdo_of(drive: _Drive, objects, *, rx: bool) -> _Pdo:
    entries = tuple((MappingEntry(i, 0, b), drive._resolve(MappingEntry(i, 0, b))) for i, b in objects)
    return _Pdo(1, 0x181, True, 1, 0, entries, sum(b for _, b in objects) // 8, _compile_fast(entries, rx=rx))


TX_MAPPINGS = [m for n in (1, 2, 3) for m in itertools.permutations(LIVE_TX, n) if sum(b for _, b in m) <= 64]


@settings(max_examples=60, deadline=None)
@given(position=st.integers(-(2**31), 2**31 - 1), velocity=st.integers(-(2**31), 2**31 - 1),
       permille=st.integers(-32768, 32767), controlword=st.integers(0, 0xFFFF),
       state=st.sampled_from(list(State402)), error=st.sampled_from([0, 0x8250, 0x2310, 0xFF01]),
       mapping=st.sampled_from(TX_MAPPINGS))
def test_fast_tpdo_bytes_are_canopens(position, velocity, permille, controlword, state, error, mapping) -> None:
    channel = f"fastpath-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as host, can.Bus(interface="virtual", channel=channel) as dev:
        _, _, drive = one_drive((host, dev))
        drive.position_counts, drive.velocity_counts = position, velocity
        drive.applied_permille = drive.target_permille = permille
        drive.controlword, drive.state, drive.error_code = controlword, state, error
        pdo = pdo_of(drive, mapping, rx=False)
        assert pdo.fast is not None
        assert drive.pack_tpdo(pdo) == drive._pack_tpdo_generic(pdo)
        # and canopen's own answer, object by object (the SDO server's path)
        assert drive.pack_tpdo(pdo) == b"".join(drive.node.get_data(i, 0) for i, _ in mapping)


def test_stored_objects_take_the_generic_path(buses) -> None:
    _, _, drive = one_drive(buses)
    for mapping in ([STORED_TX[0]], [LIVE_TX[5], STORED_TX[1]]):
        pdo = pdo_of(drive, mapping, rx=False)
        assert pdo.fast is None
        assert drive.pack_tpdo(pdo) == b"".join(drive.node.get_data(i, 0) for i, _ in mapping)


@settings(max_examples=60, deadline=None)
@given(data=st.binary(min_size=4, max_size=8), swap=st.booleans())
def test_fast_rpdo_apply_is_canopens(data, swap) -> None:
    channel = f"fastpath-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as host, can.Bus(interface="virtual", channel=channel) as dev:
        _, _, drive = one_drive((host, dev))
        mapping = [(Od.CONTROLWORD, 16), (Od.TARGET_TORQUE, 16)]
        pdo = pdo_of(drive, mapping[::-1] if swap else mapping, rx=True)
        assert pdo.fast is not None
        drive._apply_rpdo(pdo, data)
        fast = (drive.controlword, drive.target_permille)
        drive.controlword = drive.target_permille = None
        drive._apply_rpdo(pdo._replace(fast=None), data)
        assert (drive.controlword, drive.target_permille) == fast


def test_cached_od_values_follow_sdo_writes_and_resets(buses) -> None:
    step, group, drive = one_drive(buses)
    step.enable(1, 900)
    assert group.torques()[0] == SCALING.permille_to_torque(900)
    assert step.write(1, 0x6072, 0, (500).to_bytes(2, "little"))[0] == 0x60  # max torque 500 ‰
    step.send(0x201, codec.encode_rpdo1(0x0F, 900))
    step.send(0x080)
    assert group.torques()[0] == SCALING.permille_to_torque(500)
    assert step.write(1, 0x6060, 0, b"\x07")[0] == 0x80  # unsupported mode: aborted, cache unchanged
    step.send(0x201, codec.encode_rpdo1(0x0F, 900))
    step.send(0x080)
    assert group.torques()[0] == SCALING.permille_to_torque(500)
    assert step.write(1, 0x6060, 0, b"\x00")[0] == 0x60  # no mode: no torque at the next SYNC
    step.send(0x201, codec.encode_rpdo1(0x0F, 900))
    step.send(0x080)
    assert group.torques()[0] == 0.0
    step.send(0x000, codec.encode_nmt(NmtCommand.RESET_NODE, 1))  # OD back to the EDS: 0x6072 default
    step.enable(1, 900)
    assert drive._u(Od.MAX_TORQUE) == drive.od[Od.MAX_TORQUE].default
    assert group.torques()[0] == SCALING.permille_to_torque(min(900, drive.od[Od.MAX_TORQUE].default))


def test_rpdo_cob_id_change_while_operational_reroutes(buses) -> None:
    step, group, _ = one_drive(buses)
    step.enable(1, 100)
    assert step.write(1, 0x1400, 1, (0x80000201).to_bytes(4, "little"))[0] == 0x60  # RPDO1 invalid
    group.poll(0.0)  # the drive recompiles its PDOs here
    step.send(0x201, codec.encode_rpdo1(0x0F, 300))
    step.send(0x080)
    assert group.torques()[0] == SCALING.permille_to_torque(100)  # no RPDO1 any more
    assert step.write(1, 0x1400, 1, (0x301).to_bytes(4, "little"))[0] == 0x60  # valid again, on 0x301
    group.poll(0.0)
    step.send(0x201, codec.encode_rpdo1(0x0F, 300))
    step.send(0x080)
    assert group.torques()[0] == SCALING.permille_to_torque(100)
    step.send(0x301, codec.encode_rpdo1(0x0F, 300))
    step.send(0x080)
    assert group.torques()[0] == SCALING.permille_to_torque(300)


def test_sync_sends_every_drives_tpdos_in_arbitration_order_sampled_before_the_latched_commands(buses) -> None:
    """Three drives are three CAN nodes: after a SYNC their TPDOs arbitrate by id, so every
    TPDO1 goes before any TPDO2 (one bus client is one FIFO at the hub: the group orders them)."""
    host, device = buses
    group = Cia402DeviceGroup(device, [Cia402Joint(f"j{n}", n, SCALING) for n in (1, 2, 3)])
    step = Step(host, device, group)
    for n in (1, 2, 3):
        assert step.write(n, 0x6060, 0, b"\x0a")[0] == 0x60
    step.send(0x000, codec.encode_nmt(NmtCommand.START, 0))
    for controlword in (0x06, 0x07, 0x0F):
        for n in (1, 2, 3):
            step.send(0x200 + n, codec.encode_rpdo1(controlword, 0))
        step.send(0x080)
    assert [d.sync_count for d in group._drives] == [3, 3, 3]
    while group._drives[0].sync_count % 10 != 9:  # the next SYNC is a 10th: TPDO2 too
        step.send(0x080)
    for n in (1, 2, 3):
        step.send(0x200 + n, codec.encode_rpdo1(0x0F, 100 * n))
    frames = [(f.arbitration_id, bytes(f.data)) for f in step.send(0x080)]
    assert [i for i, _ in frames] == [0x181, 0x182, 0x183, 0x281, 0x282, 0x283]
    statusword = (0x0627 | 0x0010).to_bytes(2, "little")  # operation enabled + voltage enabled
    for i, data in frames[3:]:
        assert data == statusword + (0).to_bytes(2, "little", signed=True)  # torque before this SYNC's RPDO
    assert group.torques().tolist() == [SCALING.permille_to_torque(100 * n) for n in (1, 2, 3)]


@settings(max_examples=80, deadline=None)
@given(position=st.integers(-(2**31), 2**31 - 1), velocity=st.integers(-(2**31), 2**31 - 1),
       permille=st.integers(-32768, 32767), state=st.sampled_from(list(State402)),
       command=st.tuples(st.integers(0, 0xFFFF), st.integers(-32768, 32767)))
def test_default_mapping_bytes_are_the_host_codecs(position, velocity, permille, state, command) -> None:
    """The drive's compiled TPDO1/TPDO2/RPDO1 and the host's codec agree bit for bit."""
    from drivers.cia402.statemachine import statusword_for

    channel = f"fastpath-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as host, can.Bus(interface="virtual", channel=channel) as dev:
        _, _, drive = one_drive((host, dev))
        drive.compile_pdos()
        tpdo1, tpdo2 = drive.tpdos[0], drive.tpdos[1]
        rpdo1 = drive.rpdos[0]
        assert tpdo1.fast is not None and tpdo2.fast is not None and rpdo1.fast is not None
        drive.position_counts, drive.velocity_counts, drive.applied_permille, drive.state = (
            position, velocity, permille, state)
        assert drive.pack_tpdo(tpdo1) == codec.encode_tpdo1(position, velocity)
        assert drive.pack_tpdo(tpdo2) == codec.encode_tpdo2(statusword_for(state), permille)
        drive._apply_rpdo(rpdo1, codec.encode_rpdo1(*command))
        assert (drive.controlword, drive.target_permille) == command
