"""The service config (TOML): robot, buses, joints, controller, telemetry, recording, safety.

Validated at load: every error names the file, the field and the allowed range. Nothing is
read from the environment or from dot-files: the file is the whole truth.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.pacing import DEFAULT_SPIN_NS
from hil.scenario import Scenario, load_scenario
from hil.validate import Table, read_toml

PROTOCOLS = ("cia402", "mit")
CLOCKS = ("realtime", "lockstep")
DEFAULT_ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class BusConfig:
    """One CAN bus, opened as `can.Bus(interface=..., channel=..., bitrate=..., fd=...)`.

    interface "hilbus" is the userspace bus; channel "auto" lets `hil demo` start a hub.
    """

    name: str
    interface: str = "hilbus"
    channel: str = "auto"
    bitrate: int = 1_000_000
    fd: bool = False
    data_bitrate: int = 5_000_000
    options: dict[str, Any] = field(default_factory=dict)
    #: CiA 402: how long an enabled drive's heartbeat (0x1017) may be silent before the host faults
    #: it; None = 3 x the drives' heartbeat period, 0 = off (drivers/cia402/heartbeat.py)
    heartbeat_timeout_ms: int | None = None
    #: CiA 402: the heartbeat period [ms] the host writes to every drive's 0x1017 and beats at
    #: itself; None = drivers.cia402.heartbeat.DEFAULT_HEARTBEAT_MS (100)
    heartbeat_ms: int | None = None
    #: CiA 402: SYNC counter overflow value 0x1019 (0 = SYNC without counter); with a counter the
    #: host spreads the drives' TPDO2s over the SYNCs (drivers/cia402/sync.py)
    sync_counter: int = 0

    @property
    def heartbeat_period_ms(self) -> int:
        """The CiA 402 heartbeat period in use (the default when the file does not say)."""
        from drivers.cia402.heartbeat import DEFAULT_HEARTBEAT_MS

        return self.heartbeat_ms or DEFAULT_HEARTBEAT_MS


@dataclass(frozen=True)
class JointConfig:
    name: str
    bus: str
    protocol: str
    node_id: int
    gear_ratio: float = 1.0
    counts_per_rev: int = 16384
    rated_torque: float = 1.0
    torque_limit: float = 20.0
    velocity_limit: float = 10.0
    position_min: float = -3.14
    position_max: float = 3.14
    motor_model: str = ""  # MIT: key into configs/motors.toml
    # CiA 402 drive-side safety, written at every start-up (docs/deploy.md "Drive-side watchdogs")
    rpdo_watchdog_ms: int = 100  # 0x1400:5: no command for this long while enabled -> the drive faults
    heartbeat_consumer_ms: int = 0  # 0x1016:1: the drive watches the host's heartbeat (0 = off)
    abort_connection_option: int = 1  # 0x6007: reaction to a lost host (0 none, 1 fault, 2 disable, 3 quick stop)


IO_SCHEDULES = ("sequential", "overlapped")
#: periods from sample to actuation under each schedule: a controller that takes
#: ``delay_periods`` (ismc_plus, for its default bandwidth) gets it unless the file sets it
LOOP_DELAY_PERIODS = {"sequential": 1, "overlapped": 2}
#: overlapped leaves the rest of the period to the compute that follows the collect
DEFAULT_COLLECT_WINDOW = {"sequential": 0.9, "overlapped": 0.8}
DEFAULT_COMPUTE_LEAD = 0.4
#: [[bus]] keys that only CiA 402 drives use: their value when unset, and what MIT motors lack
_CIA402_BUS_KEYS = {"heartbeat_timeout_ms": (None, "heartbeat"), "heartbeat_ms": (None, "heartbeat"),
                    "sync_counter": (0, "SYNC")}


@dataclass(frozen=True)
class ControllerConfig:
    name: str = "ismc"
    rate_hz: float = 1000.0
    params: dict[str, Any] = field(default_factory=dict)
    #: "sequential": read feedback, compute, send (one period from sample to actuation);
    #: "overlapped": the compute overlaps the wire, at one period more of delay. CiA 402: the
    #: TPDOs read are the previous SYNC's, the RPDOs follow SYNC (latched until the next one),
    #: computed before it where compute_lead allows; MIT: the command computed in a cycle goes
    #: out as the next one opens, before its replies are read (hil.buses.command_lag)
    io_schedule: str = "sequential"
    #: share of the period the loop waits for feedback, from the cycle's start (realtime)
    collect_window: float = 0.9
    #: CiA 402, overlapped: the loop wakes this share of the period before each deadline, takes
    #: the feedback (the previous SYNC's answers) and computes, so that SYNC and the RPDOs go
    #: out back to back on the deadline (0: SYNC on waking, the compute after it)
    compute_lead: float = DEFAULT_COMPUTE_LEAD
    #: realtime: how long before each deadline the loop stops sleeping and spins [µs]
    #: (hil.pacing.DEFAULT_SPIN_NS: the CPU it burns is this times the rate)
    wake_spin_us: float = 60.0


@dataclass(frozen=True)
class TelemetryConfig:
    enabled: bool = True
    listen: tuple[str, ...] = (DEFAULT_ZENOH_ENDPOINT,)
    connect: tuple[str, ...] = ()
    zenoh_config: str = ""  # a Zenoh JSON5 file that replaces the loopback default
    decimation: int = 10


@dataclass(frozen=True)
class RecordingConfig:
    enabled: bool = True
    dir: str = "runs"
    part_minutes: float = 60.0  # a new part file (run-001.mcap, ...) after this much run time; 0: never
    part_mb: float = 1024.0  # ... or once a part reaches this size on disk; 0: no size limit


@dataclass(frozen=True)
class SafetyConfig:
    missing_frame_limit: int = 20  # consecutive cycles without fresh feedback before a fault stop
    soft_start_s: float = 0.0  # blend the reference from the measured pose over this time
    #: stale feedback: hold the last command this many cycles, then decay it toward gravity
    #: with this time constant in cycles (hil.supervisor.StaleHold)
    hold_cycles: int = 3
    hold_decay_cycles: float = 4.0


@dataclass(frozen=True)
class HilConfig:
    path: str
    robot: str
    scenario: Scenario
    buses: tuple[BusConfig, ...]
    joints: tuple[JointConfig, ...]
    controller: ControllerConfig
    telemetry: TelemetryConfig
    recording: RecordingConfig
    safety: SafetyConfig
    commands: Any = None  # hil.remote.CommandsConfig: remote commands, off by default

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    def bus(self, name: str) -> BusConfig:
        for b in self.buses:
            if b.name == name:
                return b
        raise KeyError(name)

    def with_bus_channels(self, channels: dict[str, tuple[str, str]]) -> "HilConfig":
        """Copy with some buses re-pointed: {bus name: (interface, channel)}."""
        buses = tuple(replace(b, interface=channels[b.name][0], channel=channels[b.name][1])
                      if b.name in channels else b for b in self.buses)
        return replace(self, buses=buses)


def load_config(path: str | Path) -> HilConfig:
    path = Path(path)
    return parse_config(read_toml(path), str(path))


def parse_config(data: dict[str, Any], path: str) -> HilConfig:
    root = Table(data, path)
    base = Path(path).resolve().parent

    robot_t = root.table("robot", required=True)
    robot = robot_t.string("name")
    if not robot or any(c in robot for c in "/*$?# "):
        raise robot_t.error("name", f"must be a non-empty Zenoh key chunk (no / * $ ? # or spaces), got {robot!r}")
    scenario_ref = robot_t.string("scenario")
    # a .toml path is relative to this config file; a bare name is a shipped scenario
    scenario_path = str((base / scenario_ref).resolve()) if scenario_ref.endswith(".toml") else scenario_ref
    try:
        scenario = load_scenario(scenario_path)
    except ConfigError as err:
        raise ConfigError(path, robot_t.field("scenario"), str(err)) from None
    robot_t.finish()

    buses = tuple(_bus(t) for t in root.tables("bus"))
    if not buses:
        raise root.error("bus", "at least one [[bus]] is required")
    names = [b.name for b in buses]
    for i, name in enumerate(names):
        if name in names[:i]:
            raise root.error(f"bus[{i}].name", f"duplicate bus name {name!r}")

    joints = tuple(_joint(t, set(names)) for t in root.tables("joint"))
    if len(joints) != scenario.n_joints:
        raise root.error("joint", f"the scenario {scenario.name} has {scenario.n_joints} joints, the config lists {len(joints)}")
    seen: set[tuple[str, int]] = set()
    for i, j in enumerate(joints):
        key = (j.bus, j.node_id)
        if key in seen:
            raise root.error(f"joint[{i}].node_id", f"node id {j.node_id} is used twice on bus {j.bus}")
        seen.add(key)
        protocols = {k.protocol for k in joints if k.bus == j.bus}
        if len(protocols) > 1:
            raise root.error(f"joint[{i}].protocol", f"bus {j.bus} mixes protocols {sorted(protocols)}: use one protocol per bus")
    for i, b in enumerate(buses):
        mit = any(j.protocol != "cia402" for j in joints if j.bus == b.name)
        for key, (unset, what) in _CIA402_BUS_KEYS.items():
            if mit and getattr(b, key) != unset:
                raise root.error(f"bus[{i}].{key}", f"bus {b.name} has no CiA 402 drives: MIT motors have no "
                                 f"{what} (remove the key)")
        for n, j in enumerate(joints):
            if j.bus == b.name and j.heartbeat_consumer_ms and j.heartbeat_consumer_ms <= b.heartbeat_period_ms:
                raise root.error(f"joint[{n}].heartbeat_consumer_ms",
                                 f"must exceed bus {b.name}'s heartbeat period {b.heartbeat_period_ms} ms (the host "
                                 f"beats at that period), got {j.heartbeat_consumer_ms}")

    ctrl_t = root.table("controller")
    name = ctrl_t.string("name", scenario.controller)
    # the scenario's gains belong to the scenario's controller; another controller starts
    # from its own defaults (plus what this file says)
    inherited = scenario.controller_params if name == scenario.controller else {}
    params = {**inherited, **ctrl_t.table("params").data}
    schedule = ctrl_t.string("io_schedule", "sequential", choices=IO_SCHEDULES)
    from controller.errors import ParameterError
    from controller.registry import with_loop_delay

    try:
        params = with_loop_delay(name, params, LOOP_DELAY_PERIODS[schedule])
    except ParameterError:
        pass  # an unknown name is reported where the controller is built, with the known ones
    controller = ControllerConfig(
        name=name,
        rate_hz=ctrl_t.number("rate_hz", scenario.rate_hz, lo=1.0, hi=20000.0),
        params=params,
        io_schedule=schedule,
        collect_window=ctrl_t.number("collect_window", DEFAULT_COLLECT_WINDOW[schedule], lo=0.05, hi=1.0),
        compute_lead=ctrl_t.number("compute_lead", DEFAULT_COMPUTE_LEAD, lo=0.0, hi=0.8),
        wake_spin_us=ctrl_t.number("wake_spin_us", DEFAULT_SPIN_NS / 1000.0, lo=0.0, hi=10000.0),
    )
    ctrl_t.finish()

    tel_t = root.table("telemetry")
    zenoh_file = tel_t.string("zenoh_config", "")
    if zenoh_file:
        zenoh_file = str((base / zenoh_file).resolve())
        if not Path(zenoh_file).exists():
            raise tel_t.error("zenoh_config", f"file {zenoh_file} does not exist")
    telemetry = TelemetryConfig(
        enabled=tel_t.boolean("enabled", True),
        listen=tuple(_endpoints(tel_t, "listen", [DEFAULT_ZENOH_ENDPOINT])),
        connect=tuple(_endpoints(tel_t, "connect", [])),
        zenoh_config=zenoh_file,
        decimation=tel_t.integer("decimation", 10, lo=1, hi=10000),
    )
    tel_t.finish()

    rec_t = root.table("recording")
    recording = RecordingConfig(enabled=rec_t.boolean("enabled", True), dir=rec_t.string("dir", "runs"),
                                part_minutes=rec_t.number("part_minutes", 60.0, lo=0.0, hi=10080.0),
                                part_mb=rec_t.number("part_mb", 1024.0, lo=0.0, hi=1048576.0))
    rec_t.finish()

    saf_t = root.table("safety")
    safety = SafetyConfig(
        missing_frame_limit=saf_t.integer("missing_frame_limit", 20, lo=1, hi=100000),
        soft_start_s=saf_t.number("soft_start_s", 0.0, lo=0.0, hi=60.0),
        hold_cycles=saf_t.integer("hold_cycles", 3, lo=0, hi=100000),
        hold_decay_cycles=saf_t.number("hold_decay_cycles", 4.0, lo=0.0, lo_open=True, hi=100000.0),
    )
    saf_t.finish()
    from hil.remote import parse_commands_table

    commands = parse_commands_table(root.table("commands"))
    root.finish()
    return HilConfig(path=path, robot=robot, scenario=scenario, buses=buses, joints=joints,
                     controller=controller, telemetry=telemetry, recording=recording, safety=safety,
                     commands=commands)


def _bus(t: Table) -> BusConfig:
    from drivers.cia402.heartbeat import DEFAULT_HEARTBEAT_MS, default_heartbeat_timeout_ms
    from drivers.cia402.sync import check_sync_counter
    from drivers.errors import ConfigurationError

    heartbeat_ms = None  # unset: DEFAULT_HEARTBEAT_MS
    if t.raw("heartbeat_ms", None) is not None:
        heartbeat_ms = t.integer("heartbeat_ms", lo=10, hi=65535)
    period = heartbeat_ms or DEFAULT_HEARTBEAT_MS
    heartbeat_timeout_ms = None  # unset: the default, which depends on the drives' heartbeat period
    if t.raw("heartbeat_timeout_ms", None) is not None:
        heartbeat_timeout_ms = t.integer("heartbeat_timeout_ms", lo=0, hi=65535)
        if 0 < heartbeat_timeout_ms <= period:
            raise t.error("heartbeat_timeout_ms", f"must be 0 (off) or more than the drives' heartbeat period "
                          f"{period} ms (0x1017), got {heartbeat_timeout_ms}; unset it for the default "
                          f"{default_heartbeat_timeout_ms(period)} ms")
    cfg = BusConfig(
        name=t.string("name"),
        interface=t.string("interface", "hilbus"),
        channel=t.string("channel", "auto"),
        bitrate=t.integer("bitrate", 1_000_000, lo=10_000, hi=1_000_000),
        fd=t.boolean("fd", False),
        data_bitrate=t.integer("data_bitrate", 5_000_000, lo=1_000_000, hi=8_000_000),
        options=t.table("options").data,
        heartbeat_timeout_ms=heartbeat_timeout_ms,
        heartbeat_ms=heartbeat_ms,
        sync_counter=t.integer("sync_counter", 0, lo=0, hi=240),
    )
    try:
        check_sync_counter(cfg.name, cfg.sync_counter)
    except ConfigurationError as err:
        raise t.error("sync_counter", str(err)) from None
    t.finish()
    return cfg


def _joint(t: Table, bus_names: set[str]) -> JointConfig:
    name = t.string("name")
    bus = t.string("bus")
    if bus not in bus_names:
        raise t.error("bus", f"no [[bus]] named {bus!r} (known: {', '.join(sorted(bus_names))})")
    protocol = t.string("protocol", "cia402", choices=PROTOCOLS)
    node_id = t.integer("node_id", lo=1, hi=127)
    limits = t.numbers("position_limits", [-3.14, 3.14], length=2)
    if limits[0] >= limits[1]:
        raise t.error("position_limits", f"must be [min, max] with min < max, got {limits}")
    motor_model = t.string("motor_model", "")
    if protocol == "mit" and not motor_model:
        raise t.error("motor_model", "is required for protocol 'mit' (e.g. \"AK80-9\", \"DM4310\")")
    cfg = JointConfig(
        name=name, bus=bus, protocol=protocol, node_id=node_id,
        gear_ratio=t.number("gear_ratio", 1.0, lo=0.0, lo_open=True, hi=10000.0),
        counts_per_rev=t.integer("counts_per_rev", 16384, lo=1, hi=2**31 - 1),
        rated_torque=t.number("rated_torque", 1.0, lo=0.0, lo_open=True, hi=10000.0),
        torque_limit=t.number("torque_limit", 20.0, lo=0.0, lo_open=True, hi=10000.0),
        velocity_limit=t.number("velocity_limit", 10.0, lo=0.0, lo_open=True, hi=1000.0),
        position_min=limits[0], position_max=limits[1], motor_model=motor_model,
        rpdo_watchdog_ms=t.integer("rpdo_watchdog_ms", 100, lo=0, hi=65535),
        heartbeat_consumer_ms=t.integer("heartbeat_consumer_ms", 0, lo=0, hi=65535),
        abort_connection_option=t.integer("abort_connection_option", 1, lo=0, hi=3),
    )
    if protocol == "mit":
        _check_mit_ranges(t, cfg)
    t.finish()
    return cfg


def _check_mit_ranges(t: Table, j: JointConfig) -> None:
    """An MIT motor reports position and velocity clamped to its model's range (at the motor
    output, through gear_ratio at the joint): a joint limit outside that range could never be
    seen crossed, since the reading stops at the range's end while the joint moves on. The
    limits must lie strictly inside it, and the torque limit within what the motor can command."""
    from drivers.mit.models import UnknownMotorModelError, model

    try:
        r = model(j.motor_model).ranges
    except UnknownMotorModelError as err:
        raise t.error("motor_model", str(err)) from err
    g = j.gear_ratio
    p_lo, p_hi = r.p_min / g, r.p_max / g
    if not p_lo < j.position_min < j.position_max < p_hi:
        raise t.error("position_limits", f"[{j.position_min:g}, {j.position_max:g}] rad must lie strictly inside the "
                      f"joint range a {j.motor_model} reports through gear_ratio {g:g}: ({p_lo:.4g}, {p_hi:.4g}) rad "
                      f"(motor {r.p_min:g}..{r.p_max:g} rad); beyond it the reading is clamped")
    v_max = min(-r.v_min, r.v_max) / g
    if not j.velocity_limit < v_max:
        raise t.error("velocity_limit", f"{j.velocity_limit:g} rad/s must be below the {v_max:.4g} rad/s a "
                      f"{j.motor_model} reports through gear_ratio {g:g}; beyond it the reading is clamped")
    t_max = min(-r.t_min, r.t_max) * g
    if j.torque_limit > t_max:
        raise t.error("torque_limit", f"{j.torque_limit:g} N·m is more than a {j.motor_model} can command through "
                      f"gear_ratio {g:g}: {t_max:.4g} N·m")


def _endpoints(t: Table, key: str, default: list[str]) -> list[str]:
    value = t.raw(key, default)
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise t.error(key, f"must be a list of Zenoh endpoints like \"{DEFAULT_ZENOH_ENDPOINT}\", got {value!r}")
    for v in value:
        if "/" not in v:
            raise t.error(key, f"{v!r} is not a Zenoh endpoint (expected e.g. \"{DEFAULT_ZENOH_ENDPOINT}\")")
    return value
