"""Open the configured python-can buses and build the protocol objects that run on them.

Real or virtual is chosen by config (interface/channel), never by code: the same function
opens a hub socket, vcan0 or a PCAN adapter.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import can

from drivers.scaling import JointScaling
from hil.config import BusConfig, HilConfig, JointConfig
from hil.errors import HilError


class BusOpenError(HilError):
    """A configured bus could not be opened; the message names it and the interface."""


def open_bus(cfg: BusConfig, *, receive_own_messages: bool = False) -> can.BusABC:
    if cfg.channel == "auto":
        raise BusOpenError(f"bus {cfg.name}: channel 'auto' needs `hil demo` (or `hil bus`) to start a hub; "
                           f"give the hub socket path with --bus {cfg.name}=hilbus:PATH")
    kwargs: dict[str, Any] = dict(cfg.options)
    if cfg.interface not in ("socketcan", "hilbus", "virtual"):
        kwargs.setdefault("bitrate", cfg.bitrate)
    if cfg.fd:
        kwargs["fd"] = True
        if cfg.interface not in ("socketcan", "hilbus", "virtual"):
            kwargs.setdefault("data_bitrate", cfg.data_bitrate)
    if cfg.interface == "socketcan":
        kwargs.setdefault("receive_own_messages", receive_own_messages)
    try:
        return can.Bus(interface=cfg.interface, channel=cfg.channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as err:
        raise BusOpenError(f"bus {cfg.name}: cannot open {cfg.interface}:{cfg.channel}: {err}") from err


def joint_scaling(j: JointConfig) -> JointScaling:
    return JointScaling(gear_ratio=j.gear_ratio, counts_per_rev=j.counts_per_rev, rated_torque_nm=j.rated_torque)


@dataclass(frozen=True)
class BusGroup:
    """The joints of one protocol on one bus, with their indices in the arm's joint vector."""

    bus: BusConfig
    bus_index: int
    protocol: str
    joints: tuple[JointConfig, ...]
    indices: tuple[int, ...]


def group_joints(cfg: HilConfig) -> list[BusGroup]:
    groups: list[BusGroup] = []
    for b_index, b in enumerate(cfg.buses):
        members = [(i, j) for i, j in enumerate(cfg.joints) if j.bus == b.name]
        if not members:
            continue
        groups.append(BusGroup(bus=b, bus_index=b_index, protocol=members[0][1].protocol,
                               joints=tuple(j for _, j in members), indices=tuple(i for i, _ in members)))
    return groups


def cia402_joints(group: BusGroup) -> list[Any]:
    from drivers.cia402.drive import Cia402Joint

    return [Cia402Joint(name=j.name, node_id=j.node_id, scaling=joint_scaling(j), rpdo_watchdog_ms=j.rpdo_watchdog_ms,
                        heartbeat_consumer_ms=j.heartbeat_consumer_ms,
                        abort_connection_option=j.abort_connection_option) for j in group.joints]


def mit_motors(group: BusGroup) -> list[Any]:
    from drivers.mit.drive import MitMotor
    from drivers.mit.models import ranges_for_model

    return [MitMotor(name=j.name, motor_id=j.node_id, ranges=ranges_for_model(j.motor_model), gear_ratio=j.gear_ratio)
            for j in group.joints]


def mit_flavour(group: BusGroup) -> Any:
    """Reply layout of the bus's motors (Damiao and CubeMars differ in byte 0); one per bus."""
    from drivers.mit.models import reply_flavour_for_model

    flavours = {reply_flavour_for_model(j.motor_model) for j in group.joints}
    if len(flavours) > 1:
        raise HilError(f"bus {group.bus.name}: motors of different reply flavours {sorted(f.name for f in flavours)}; "
                       "put CubeMars and Damiao motors on separate buses")
    return flavours.pop()


def host_cyclic_bus(group: BusGroup, bus: can.BusABC, frame_sink: Any, *, io_schedule: str = "sequential",
                    lockstep_period_s: float | None = None) -> Any:
    """The host side (drivers.base.CyclicBus) of one bus group.

    CiA 402 under the sequential schedule runs pipelined (SYNC right after the commands, its
    TPDOs read at the next cycle's start); under the overlapped one the SYNC opens the cycle
    and the TPDOs read are the previous SYNC's (drivers.cia402.sync.SYNC_MODES). Its heartbeats
    count lockstep_period_s per cycle when the plant runs in lockstep (drivers/cia402/heartbeat.py).
    """
    if group.protocol == "cia402":
        from drivers.cia402.drive import Cia402Bus

        return Cia402Bus(bus, cia402_joints(group), name=group.bus.name, frame_sink=frame_sink,
                         sync="ahead" if io_schedule == "overlapped" else "after_commands",
                         heartbeat_ms=group.bus.heartbeat_period_ms, heartbeat_timeout_ms=group.bus.heartbeat_timeout_ms,
                         lockstep_period_s=lockstep_period_s, sync_counter=group.bus.sync_counter)
    from drivers.mit.drive import MitBus

    return MitBus(bus, mit_motors(group), name=group.bus.name, frame_sink=frame_sink, fd=group.bus.fd,
                  reply_flavour=mit_flavour(group), commands_ahead=bool(command_lag("mit", io_schedule)))


def command_lag(protocol: str, io_schedule: str) -> int:
    """How many cycles after its compute a command's frames go out on a bus of this protocol.

    1 for MIT under the overlapped schedule: the previous cycle's command goes out as the cycle
    opens, on its deadline, before the replies to the last ones are read (MitBus
    commands_ahead); the compute follows. 0 otherwise: CiA 402 overlaps the other
    way round (the feedback is the previous SYNC's; the commands go out after the compute and are
    latched until the next SYNC). Either way overlapped is one period more from sample to
    actuation than sequential.
    """
    return 1 if io_schedule == "overlapped" and protocol == "mit" else 0


def device_group(group: BusGroup, bus: can.BusABC, *, lockstep: bool, answer_delay_s: float = 0.0) -> Any:
    """The emulated drives (device side) of one bus group, for the plant emulator; their
    answers are ready `answer_delay_s` after the frame they answer, where the bus takes ready
    times (virtual_bus.bus.HubBus.takes_ready_at)."""
    if group.protocol == "cia402":
        from virtual_bus.cia402_device import Cia402DeviceGroup

        return Cia402DeviceGroup(bus, cia402_joints(group), answer_delay_s=answer_delay_s)
    from drivers.mit.codec import ReplyFlavour
    from virtual_bus.mit_device import MitDeviceGroup

    flavour = mit_flavour(group)
    return MitDeviceGroup(bus, mit_motors(group), lockstep=lockstep, reply_flavour=flavour,
                          reply_length=8 if flavour is ReplyFlavour.DAMIAO else 6, answer_delay_s=answer_delay_s)


def close_all(buses: Sequence[can.BusABC]) -> None:
    for b in buses:
        try:
            b.shutdown()
        except Exception:  # noqa: BLE001 - shutting down: report nothing more, lose nothing
            pass
