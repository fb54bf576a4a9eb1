"""`hil run`: the controller process. Builds the model, the controller, the drives, the
recording and the telemetry from a config, runs the loop, and stops safely on every exit path.
"""
from __future__ import annotations

import dataclasses
import json
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from controller.model import RobotModel
from controller.registry import make_controller, params_dict
from drivers.errors import DriveError
from hil import keys
from hil.buses import BusOpenError, close_all, command_lag, group_joints, host_cyclic_bus, open_bus
from hil.config import HilConfig
from hil.errors import HilError, StartFailed
from hil.pacing import make_pacer, prepare_realtime
from hil.plant_main import scenario_reference
from hil.frames import FrameBuffer, FrameCollector
from hil.runtime import ControlLoop, JointMap, LoopResult
from hil.supervisor import JointLimits, StaleHold, StopReason, Supervisor
from virtual_bus.timing import frame_duration_s

#: How long a lockstep cycle waits for the plant's frames before counting them missing.
LOCKSTEP_COLLECT_TIMEOUT_S = 1.0
#: Exit code when a SIGINT/SIGTERM ended the run (the stop itself was clean).
EXIT_INTERRUPTED = 0
EXIT_START_FAILED = 4


@dataclass(frozen=True)
class RunOptions:
    clock: str = "realtime"
    duration_s: float | None = None
    out_dir: str | None = None
    summary_json: str | None = None
    zenoh_listen: tuple[str, ...] | None = None
    progress: Callable[[int, int], None] | None = None
    realtime_priority: int = 0
    cpu: int | None = None
    lock_memory: bool = False  # mlockall: no page fault on the hot path (needs CAP_IPC_LOCK / memlock limit)
    sink_mode: str = "process"
    faults: tuple[str, ...] = ()  # controller-side --fault specs: nan, joint_limit, saturate
    candump: str | None = None  # also write the bus traffic as .log (candump -L), .asc or .blf
    foxglove: bool = False  # live Foxglove WebSocket server (loopback)
    foxglove_port: int = 8765
    foxglove_host: str = "127.0.0.1"


class _NotEnabled(Exception):
    """A stop (or nothing) came instead of the remote enable the config waits for."""


def build_controller(cfg: HilConfig) -> Any:
    s = cfg.scenario
    model = RobotModel.from_urdf(s.model_urdf, mass_scale=s.model_mass_scale)
    if tuple(model.joint_names) != cfg.joint_names:
        raise HilError(f"{cfg.path}: joint names {list(cfg.joint_names)} do not match the URDF's "
                       f"{list(model.joint_names)} ({s.model_urdf})")
    return make_controller(cfg.controller.name, model, 1.0 / cfg.controller.rate_hz, cfg.controller.params)


def make_stale_hold(cfg: HilConfig, controller: Any) -> StaleHold:
    """The command on stale feedback (hil.supervisor.StaleHold), toward the controller's model's gravity."""
    model = getattr(controller, "model", None)
    gravity = getattr(model, "gravity", None)
    return StaleHold(len(cfg.joints), gravity, hold_cycles=cfg.safety.hold_cycles,
                     decay_cycles=cfg.safety.hold_decay_cycles)


def make_supervisor(cfg: HilConfig, faults: Any = None) -> Supervisor:
    j = cfg.joints
    limits = JointLimits(torque=np.array([x.torque_limit for x in j]), velocity=np.array([x.velocity_limit for x in j]),
                         position_min=np.array([x.position_min for x in j]),
                         position_max=np.array([x.position_max for x in j]))
    if faults is not None:  # injected: a limit the arm will reach, a torque it will saturate
        for i, value in faults.position_max.items():
            limits.position_max[i] = value
        for i, value in faults.torque_limit.items():
            limits.torque[i] = value
    return Supervisor(limits, missing_frame_limit=cfg.safety.missing_frame_limit, joint_names=cfg.joint_names)


def run_dir(cfg: HilConfig, out_dir: str | None) -> Path:
    if out_dir:
        path = Path(out_dir)
    else:
        path = Path(cfg.recording.dir) / f"{time.strftime('%Y%m%d-%H%M%S')}-{cfg.robot}"
    path.mkdir(parents=True, exist_ok=True)
    return path


def run_service(cfg: HilConfig, opts: RunOptions) -> int:
    """Run the controller; returns the process exit code (0, or a StopReason value on a fault)."""
    from hil.sink import RecorderSpec, RecordSink, TelemetrySpec

    from hil.faults import NanAfter, controller_faults, plan_faults

    plan = plan_faults(opts.faults, cfg.joint_names)
    if plan.hub or plan.plant or plan.process:
        raise HilError("hil run --fault takes controller faults only (nan, joint_limit, saturate)")
    injected = controller_faults(plan.controller, cfg.joint_names)
    controller = build_controller(cfg)
    if injected.nan_from_s is not None:
        controller = NanAfter(controller, injected.nan_from_s)
    reference = scenario_reference(cfg.scenario).at
    rate = cfg.controller.rate_hz
    spin_ns = int(cfg.controller.wake_spin_us * 1000)  # the pacer's, also in the recording
    n_cycles = None if opts.duration_s is None else int(round(opts.duration_s * rate))
    out = run_dir(cfg, opts.out_dir)
    mcap_path = out / "run.mcap"
    metadata = {"robot": cfg.robot, "config": str(Path(cfg.path).resolve()), "scenario": cfg.scenario.name,
                "controller": cfg.controller.name, "clock": opts.clock, "rate_hz": str(rate),
                "io_schedule": cfg.controller.io_schedule,
                "hold_after_stall": "1",  # hil.supervisor.controller_step's rule since 2026-12-13
                **({"wake_spin_us": str(spin_ns / 1000)} if opts.clock == "realtime" else {}),
                "params": json.dumps(params_dict(controller)),
                "faults": json.dumps(list(opts.faults))}  # injected controller faults: replay needs them
    recorder = RecorderSpec(path=str(mcap_path), robot=cfg.robot, joint_names=cfg.joint_names,
                            bus_names=tuple(b.name for b in cfg.buses), metadata=metadata,
                            part_s=60.0 * cfg.recording.part_minutes or None,
                            part_bytes=int(cfg.recording.part_mb * 1024 * 1024) or None) if cfg.recording.enabled else None
    telemetry = None
    if cfg.telemetry.enabled:
        listen = tuple(opts.zenoh_listen) if opts.zenoh_listen is not None else tuple(cfg.telemetry.listen)
        telemetry = TelemetrySpec(robot=cfg.robot, joint_names=cfg.joint_names, bus_names=tuple(b.name for b in cfg.buses),
                                  decimation=cfg.telemetry.decimation, listen=listen or None,
                                  connect=tuple(cfg.telemetry.connect) or None,
                                  config_file=cfg.telemetry.zenoh_config or None)
    # the recorder and the Zenoh session live in a child process fed through shared memory:
    # a zstd chunk flush or a slow subscriber never stalls the loop (FIELD_NOTES §8)
    candump = None
    if opts.candump:
        from hil.candump import CandumpSpec

        candump = CandumpSpec(path=str(Path(opts.candump).resolve()), bus_names=tuple(b.name for b in cfg.buses))
    try:
        foxglove = None
        if opts.foxglove:
            from hil.foxglove_live import FoxgloveSpec

            foxglove = FoxgloveSpec(robot=cfg.robot, joint_names=cfg.joint_names, host=opts.foxglove_host,
                                    port=opts.foxglove_port, decimation=cfg.telemetry.decimation)
        sink = RecordSink(len(cfg.joints), recorder=recorder, telemetry=telemetry, candump=candump, foxglove=foxglove,
                          mode=opts.sink_mode)
    except HilError as err:
        raise StartFailed(f"recording/telemetry could not start: {err}") from err
    remote = None
    if cfg.commands is not None and cfg.commands.enabled:
        from hil.remote import RemoteControl

        try:
            remote = RemoteControl.start(cfg.commands, cfg.robot, cfg.joint_names, controller=controller,
                                         overrides=cfg.controller.params, record=sink.submit_event)
        except HilError as err:
            sink.close(raise_errors=False)
            raise StartFailed(f"remote commands could not start: {err}") from err
    frames = FrameBuffer()
    rates = [(b.bitrate, b.data_bitrate if b.fd else None) for b in cfg.buses]
    frames.use_wire_time(lambda msg, i: frame_duration_s(msg, rates[i][0], rates[i][1] if msg.is_fd else None))
    frames.sink = sink
    groups = group_joints(cfg)
    buses: list[Any] = []
    cyclic: list[Any] = []
    result = LoopResult()
    exit_code = 0
    start_error: Exception | None = None
    started = False
    try:
        for g in groups:
            bus = open_bus(g.bus)
            buses.append(bus)
            cyclic.append(host_cyclic_bus(g, bus, FrameCollector(g.bus_index, frames),
                                         io_schedule=cfg.controller.io_schedule,
                                         lockstep_period_s=1.0 / rate if opts.clock == "lockstep" else None))
        sink.submit_event("info", "start", f"starting {len(cyclic)} bus(es), {len(cfg.joints)} joints, "
                   f"{cfg.controller.name} at {rate:g} Hz, clock {opts.clock}", time.time_ns())
        if remote is not None and cfg.commands.wait_for_enable and not remote.wait_for_enable(None):
            raise _NotEnabled()
        # everything slow (gc freeze, RT set-up, building the loop) happens before the drives are
        # enabled: from their enable on, the drives' RPDO deadline runs and the loop must cycle
        warnings = prepare_realtime(priority=opts.realtime_priority, cpu=opts.cpu, lock_memory=opts.lock_memory) \
            if opts.clock == "realtime" else []
        if opts.clock == "realtime" and opts.cpu is not None and (w := sink.keep_off_cpu(opts.cpu)) is not None:
            warnings.append(w)
        for w in warnings:
            sink.submit_event("warning", "realtime", w, time.time_ns())
        pacer = make_pacer(opts.clock, 1.0 / rate, spin_ns=spin_ns)
        loop = ControlLoop(buses=cyclic, joint_map=JointMap(tuple(g.indices for g in groups)), controller=controller,
                           reference=reference, supervisor=make_supervisor(cfg, injected), pacer=pacer,
                           sink=sink, frames=frames, n_joints=len(cfg.joints),
                           collect_timeout_s=LOCKSTEP_COLLECT_TIMEOUT_S, lockstep=opts.clock == "lockstep",
                           progress=opts.progress, soft_start_s=cfg.safety.soft_start_s, remote=remote,
                           command_lag=tuple(command_lag(g.protocol, cfg.controller.io_schedule) for g in groups),
                           stale_hold=make_stale_hold(cfg, controller),
                           collect_window=cfg.controller.collect_window, compute_lead=cfg.controller.compute_lead)
        try:
            # every bus configured before any drive is enabled: an enabled joint at zero torque
            # sags while it waits, and configuring a bus (SDO) takes far longer than enabling it
            for c in cyclic:
                configure = getattr(c, "configure", None)
                if configure is not None:
                    configure()
            for c in cyclic:
                c.start()
        except DriveError as err:
            sink.submit_event("error", "start", f"drive start-up failed: {err}", time.time_ns())
            raise
        started = True
        previous = {sig: signal.signal(sig, lambda *_: loop.request_stop()) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            result = loop.run(n_cycles)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        if result.stop_reason is not StopReason.NONE:
            sink.submit_event("error", "supervisor", f"safety stop: {result.stop_reason.name}: {result.stop_detail}",
                       time.time_ns())
            exit_code = int(result.stop_reason)
        elif result.interrupted:
            why = f"stopped by remote command: {remote.stop_reason}" if remote and remote.stop_reason else "stopped by signal"
            sink.submit_event("info", "stop", why, time.time_ns())
            exit_code = EXIT_INTERRUPTED
    except _NotEnabled:
        sink.submit_event("info", "start", "start aborted: no remote enable", time.time_ns())
    except (DriveError, BusOpenError) as err:
        sink.submit_event("error", "drive" if isinstance(err, DriveError) else "bus", str(err), time.time_ns())
        if started:  # a drive failed mid-run: the stop below zeroes and disables the rest
            exit_code = int(StopReason.DRIVE_FAULT)
            result.stop_detail = str(err)
        else:
            exit_code = EXIT_START_FAILED
            start_error = err
    finally:
        frames.after_last_cycle()
        for c in cyclic:
            try:
                c.stop()
            except Exception as err:  # noqa: BLE001 - keep stopping the others, and say so
                sink.submit_event("error", "stop", f"bus {c.name}: stop failed: {err}", time.time_ns())
        frames.flush()  # the stop sequence's frames
        statuses = [s for c in cyclic for s in c.statuses()]
        counters = {c.name: dataclasses.asdict(c.counters) for c in cyclic}
        if remote is not None:
            remote.close()  # before the sink: its last rpc events belong in the recording
        sink.submit_event("info", "finish", f"{result.cycles} cycles", time.time_ns())
        sink_stats = sink.close(raise_errors=False)._asdict()
        close_all(buses)
        summary = loop_summary(cfg, opts, result, frames, counters, statuses, sink_stats,
                               str(mcap_path) if recorder else None, exit_code)
        if opts.summary_json:
            Path(opts.summary_json).write_text(json.dumps(summary, indent=2))
    if start_error is not None:
        raise StartFailed(str(start_error)) from start_error
    return exit_code


def loop_summary(cfg: HilConfig, opts: RunOptions, res: LoopResult, frames: FrameBuffer, counters: dict[str, Any],
                 statuses: list[Any], sink_stats: Any, recording: str | None, exit_code: int) -> dict[str, Any]:
    rate = cfg.controller.rate_hz
    run_time = max(res.cycles / rate, 1e-9)
    # load as the controller saw it: the bit time of every frame on each wire / run time
    # (start-up SDO traffic included, so short runs read slightly high)
    loads = {b.name: float(frames.busy_by_bus[i]) / run_time for i, b in enumerate(cfg.buses)}
    return {
        "exit_code": exit_code,
        "stop_reason": res.stop_reason.name,
        "stop_detail": res.stop_detail,
        "torque_limited_cycles": res.torque_limited_cycles,
        "loop": {
            "rate_hz": rate,
            "cycles": res.cycles,
            "elapsed_s": res.elapsed_s,
            "late_us_p50": res.late.percentile_us(50),
            "late_us_p99": res.late.percentile_us(99),
            "late_us_p999": res.late.percentile_us(99.9),
            "late_us_max": res.late.max_ns / 1000.0,
            "compute_us_p50": res.compute.percentile_us(50),
            "compute_us_p99": res.compute.percentile_us(99),
            "io_us_p50": res.io.percentile_us(50),
            "io_us_p99": res.io.percentile_us(99),
            "busy_us_p50": res.busy.percentile_us(50),
            "busy_us_p99": res.busy.percentile_us(99),
            "busy_us_p999": res.busy.percentile_us(99.9),
            "missed": res.missed_deadlines,
            "skipped": res.skipped_cycles,
            "computed_before_sync": res.computed_before_sync,
            "missing_frames": res.missing_frames,
        },
        "bus": {
            "load": max(loads.values()),
            "loads": loads,
            "frames_tx": frames.tx_total,
            "frames_rx": frames.rx_total,
            "counters": counters,
        },
        "drives": [{"joint": s.joint, "node_id": s.node_id, "state": s.state, "fault": s.fault,
                    "fault_text": s.fault_text} for s in statuses],
        "recording": recording,
        "candump": opts.candump,
        "recording_stats": sink_stats,
        "telemetry": keys.prefix(cfg.robot) if cfg.telemetry.enabled else None,
    }
