"""Bit-exact replay of a recording: the recorded state frames through the same controller and
supervisor, cycle by cycle, and a verdict on whether every torque is the one that was sent.

What is replayed, per cycle k (mirroring hil.runtime.ControlLoop.run):

1. Feedback from the wire, not from the recorded floats: the rx frames of cycle k (TPDO1 for
   CiA 402, replies for MIT) decoded with the drivers' own codecs and scaling, routed and
   filtered as the drivers do (error/remote/extended/unknown/malformed frames ignored, the
   latest frame wins, a joint without a fresh frame keeps its last value). The result must
   equal the recorded q/dq bit for bit, which proves the record is what the wire said.
2. The controller, rebuilt from the recording's metadata (name, resolved parameters, rate)
   on the config's model, steps from its initial state on that feedback and the recorded
   reference (q_d, dq_d, ddq_d: already soft-start-blended) with the loop's dt.
3. The supervisor (limits from the config) checks the feedback with the recorded missing
   count and limits the torque; a stop zeroes tau_cmd as in the loop.
4. tau_ctrl and tau_cmd are compared with the record as float64 bit patterns (two NaNs count
   as equal: JSON carries no NaN payload), and the first command frame per joint of the cycle
   (RPDO1 / MIT command) must equal the bytes re-encoded from the recorded tau_cmd (MIT under
   the overlapped I/O schedule: the previous cycle's tau_cmd, zero in cycle 0; CiA 402 under it
   sends after the compute, and its feedback is the previous SYNC's, read like any other).

A drive fault or bus-off stop is decided from drive status, not from q/dq: a cycle recorded
with the stopping flag that the replayed supervisor did not stop on is replayed as stopped.
A remote gain change (hil.remote) is replayed from its recorded parameters, after the cycle
that applied it, as the loop applied it.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.base import Measurement, Reference
from hil.errors import HilError
from hil.readback_stream import DEFAULT_MARGIN_CYCLES, RunStream
from hil.replay_wire import IGNORED_FLAGS, Cia402Side, MitSide, gather


class ReplayError(HilError):
    """The recording cannot be replayed (no metadata, config gone, model does not fit)."""

    exit_code = 2


@dataclass(frozen=True)
class Divergence:
    cycle: int
    joint: str
    field: str  # q, dq (decoded frames vs record), tau_ctrl, tau_cmd, command_frame, params
    recorded: Any
    replayed: Any

    def as_dict(self) -> dict[str, Any]:
        return {"cycle": self.cycle, "joint": self.joint, "field": self.field,
                "recorded": self.recorded, "replayed": self.replayed}


@dataclass
class ReplayResult:
    identical: bool
    cycles_compared: int
    first_divergence: Divergence | None
    divergent_cycles: int = 0
    recording: str = ""
    config: str = ""
    controller: str = ""
    complete_recording: bool = True
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"identical": self.identical, "cycles_compared": self.cycles_compared,
                "first_divergence": None if self.first_divergence is None else self.first_divergence.as_dict(),
                "divergent_cycles": self.divergent_cycles, "recording": self.recording, "config": self.config,
                "controller": self.controller, "complete_recording": self.complete_recording, "notes": self.notes}


def _jsonable(x: float) -> Any:
    return float(x) if math.isfinite(x) else repr(float(x))


# --------------------------------------------------------------------------- building


def _load_config(meta: dict[str, str], override: str | None, recording: str) -> Any:
    from hil.config import load_config

    path = override or meta.get("config")
    if not path:
        raise ReplayError(f"{recording}: the recording names no config file; pass --config")
    if override is None and not Path(path).exists():
        raise ReplayError(f"{recording}: the recorded config {path} no longer exists; pass --config PATH "
                          "(the same robot, scenario model and limits as the run)")
    return load_config(path)


def _build_controller(cfg: Any, name: str, params: dict[str, Any], rate_hz: float) -> Any:
    from controller.model import RobotModel
    from controller.registry import allowed_keys, make_controller

    s = cfg.scenario
    model = RobotModel.from_urdf(s.model_urdf, mass_scale=s.model_mass_scale)
    allowed = set(allowed_keys(name))
    overrides = {k: v for k, v in params.items() if k in allowed}  # pinned ones are checked after
    return make_controller(name, model, 1.0 / rate_hz, overrides)


def replay(path: str | os.PathLike[str], *, config: str | None = None, faults: tuple[str, ...] = (),
           margin_cycles: int = DEFAULT_MARGIN_CYCLES) -> ReplayResult:
    """Replay a recording written by the HIL loop; see the module doc for what is compared.

    faults: the controller-side --fault specs the run had (nan, joint_limit, saturate), applied
    as hil run applies them; a recording that lists them in its metadata ("faults") uses those.
    The run is read in windows (hil.readback_stream.RunStream, ``margin_cycles``), so memory
    does not grow with its length.

    :raises ReplayError: missing metadata, config gone, joints that do not match.
    :raises RecordingError: the file is not a readable hil recording.
    """
    path = os.fspath(path)
    stream = RunStream(path, margin_cycles=margin_cycles)  # every part of the run, from this one on
    try:
        return _replay_stream(stream, path, config, faults)
    finally:
        stream.close()


def _replay_stream(stream: RunStream, path: str, config: str | None, faults: tuple[str, ...]) -> ReplayResult:
    from controller.registry import as_recorded, params_dict
    from hil.buses import command_lag, group_joints
    from hil.faults import NanAfter, controller_faults, plan_faults
    from hil.pacing import make_pacer
    from hil.recording_parts import PART_METADATA
    from hil.service import make_stale_hold, make_supervisor
    from hil.supervisor import FLAG_STOPPING, StopReason, behind_schedule, controller_step

    part = stream.metadata.get(PART_METADATA)
    if part is not None:  # the controller's state at a later part's start was never recorded
        raise ReplayError(f"{path}: is part {part.get('index')} of a run; replay it from its first part, "
                          f"{part.get('first_part')} (the parts are read in order from there)")
    meta = stream.metadata.get("hil.run")
    if meta is None or "controller" not in meta or "rate_hz" not in meta:
        raise ReplayError(f"{path}: no 'hil.run' metadata (controller, rate_hz, params): not a loop recording")
    cfg = _load_config(meta, config, path)
    if list(cfg.joint_names) != list(stream.joint_names):
        raise ReplayError(f"{path}: recorded joints {stream.joint_names} differ from {cfg.path}'s {list(cfg.joint_names)}")
    name, rate = meta["controller"], float(meta["rate_hz"])
    params = json.loads(meta.get("params", "{}"))
    result = ReplayResult(identical=True, cycles_compared=0, first_divergence=None, recording=path,
                          config=str(cfg.path), controller=name)
    recorded_faults = tuple(json.loads(meta["faults"])) if "faults" in meta else ()
    specs = recorded_faults or tuple(faults)
    injected = controller_faults(plan_faults(specs, cfg.joint_names).controller, cfg.joint_names)
    if specs:
        result.notes.append(f"controller faults applied: {', '.join(specs)}")
    controller = _build_controller(cfg, name, params, rate)
    rebuilt = as_recorded(params_dict(controller), params)  # a parameter added since: at its old value
    if injected.nan_from_s is not None:
        controller = NanAfter(controller, injected.nan_from_s)
    if rebuilt != params:
        bad = sorted(k for k in set(rebuilt) | set(params) if rebuilt.get(k) != params.get(k))
        result.identical = False
        result.first_divergence = Divergence(-1, "", "params", {k: params.get(k) for k in bad},
                                             {k: rebuilt.get(k) for k in bad})
        result.notes.append(f"controller parameters differ from the recorded ones: {', '.join(bad)}")
    supervisor = make_supervisor(cfg, injected)
    swaps: dict[int, list[dict[str, Any]]] = {}  # cycle stamp -> the parameters a remote gain change put in force
    clock = meta.get("clock", "lockstep")
    # overlapped MIT: the command frames of a cycle carry the previous cycle's torque
    schedule = meta.get("io_schedule", "sequential")
    period_ns = make_pacer(clock, 1.0 / rate).period_ns
    dt = period_ns / 1e9  # the loop's dt, exactly

    n = len(cfg.joints)
    groups = group_joints(cfg)
    lagged = {g.bus_index for g in groups if command_lag(g.protocol, schedule)}
    # the buses whose commands the loop holds back when behind: the lagged MIT buses' motors
    # that owe an answer, a CiA 402 bus's whole cycle (Cia402Bus.send_torques)
    holding = lagged | {g.bus_index for g in groups if g.protocol == "cia402"}
    sent = np.zeros(n) if lagged else None  # a lagged bus's command frames carry the previous cycle's torque
    sides = [(g.bus_index, np.array(g.indices), Cia402Side(g) if g.protocol == "cia402" else MitSide(g))
             for g in groups]
    by_bus = {bus: (ix, side) for bus, ix, side in sides}

    state = controller.initial_state()
    q, dq = np.zeros(n), np.zeros(n)
    tau_cmd = np.zeros(n)
    parts = {bus: (np.zeros(len(ix)), np.zeros(len(ix))) for bus, (ix, _) in by_bus.items()}
    names = list(cfg.joint_names)
    hold = make_stale_hold(cfg, controller)  # the command while feedback is missing, as the loop's
    prev_slot = -1  # slot of the controller's last step
    row_slot = -1  # slot of the previous recorded cycle
    # a loop from before the rule stepped on the feedback read right after a stall
    hold_after_stall = meta.get("hold_after_stall") == "1"
    prev_seq: int | None = None
    startup_before = 0
    last_frame_cycle = -1
    stopped = False  # at a missing cycle: the rest of the run is read for its completeness only
    # realtime, the last two cycles overran: the loop held back the commands of MIT motors that
    # still owed their last answer (drivers.mit.accounting, "Behind schedule") and a CiA 402
    # bus's RPDOs (Cia402Bus.send_torques)
    last_overran = before_overran = False
    held = 0
    for window in stream.windows():
        for stamp, changes in _gain_changes(window.events).items():
            swaps.setdefault(stamp, []).extend(changes)
        if stopped:
            continue
        frames = window.frames
        # contiguous and int64: searchsorted on the strided, uint64 field would copy and cast it per cycle (O(n²))
        frame_cycles = frames["cycle"].astype(np.int64)
        cycles = window.cycles
        if len(frame_cycles):
            last_frame_cycle = int(frame_cycles[-1])
        if window.last and not stream.complete and last_frame_cycle >= 0:
            # a torn last chunk may hold part of the last cycles' frames: compare only cycles a
            # later frame proves complete
            cycles = cycles[cycles["seq"] < last_frame_cycle]
            result.notes.append(f"recording is truncated ({stream.error or 'no footer'}): replaying the "
                                f"{result.cycles_compared + len(cycles)} cycles whose frames are all in the file")
        lo = 0
        for row in cycles:
            k = int(row["seq"])
            # The loop tags frames with the record's seq; its schedule slot (deadline base + slot·period)
            # runs ahead of seq when deadlines lost to a stall are skipped, and t = slot·period exactly,
            # so the slot is recovered from t for the clock base and the controller's dt.
            slot = int(round(float(row["t"]) * 1e9 / period_ns))
            if prev_seq is None:
                if k != 0:
                    raise ReplayError(f"{path}: the first recorded cycle is {k}, not 0: "
                                      "the controller state before it is unknown")
                # start-up traffic (NMT, SDO, the enable sequence's RPDO1s) carries cycle tag 0 too; the
                # loop stamps tx frames with time.time_ns() and starts its pacer after start-up, so a tx
                # frame stamped before slot 0's clock base is start-up (realtime: base = stamp(0) - one period)
                base = int(row["stamp_ns"]) - slot * period_ns
                startup_before = base - (period_ns // 2 if clock == "realtime" else 0)
            elif k != prev_seq + 1:
                result.notes.append(f"cycle {prev_seq + 1} is missing from the recording: replay stops there")
                stopped = True
                break
            prev_seq = k
            hi = int(np.searchsorted(frame_cycles, k, side="right"))
            commands: dict[int, bytes] = {}  # joint index -> first cyclic command frame of the cycle
            fed = False
            for fr in frames[lo:hi]:
                entry = by_bus.get(int(fr["bus"]))
                flags = int(fr["flags"])
                if entry is None or flags & IGNORED_FLAGS:
                    continue
                ix, side = entry
                data = bytes(fr["data"][: int(fr["dlc"])])
                can_id = int(fr["can_id"])
                if not fr["tx"]:
                    side.on_rx(can_id, data)  # after this cycle's commands there are none (next cycle's)
                    continue
                j = side.command_joint(can_id)
                if j is None or not side.is_command(data) or int(fr["stamp_ns"]) < startup_before:
                    continue
                # the loop reads feedback before it sends what it computed: freeze it at the first
                # such command (a lagged bus's go out as the cycle opens, before the feedback)
                if not fed and int(fr["bus"]) not in lagged:
                    gather(sides, parts, q, dq)
                    fed = True
                commands.setdefault(int(ix[j]), data)
            if not fed:
                gather(sides, parts, q, dq)
            lo = hi

            diverged = _compare(result, k, names, "q", row["q"], q) | _compare(result, k, names, "dq", row["dq"], dq)
            ref = Reference(q=np.array(row["q_d"]), dq=np.array(row["dq_d"]), ddq=np.array(row["ddq_d"]))
            reason = supervisor.check_feedback(q, dq, int(row["missing"]))
            step_dt = controller_step(int(row["missing"]), slot, prev_slot, dt,
                                      row_slot if hold_after_stall else -1)  # as the loop decides
            row_slot = slot
            if step_dt is None:
                tau_ctrl = hold.torque(q)
            else:
                tau_ctrl, state = controller.step(state, Measurement(q.copy(), dq.copy()), ref, step_dt)
                hold.stepped(tau_ctrl)
                prev_slot = slot
            supervisor.limit_torque(tau_ctrl, tau_cmd)
            stopping = reason is not StopReason.NONE or supervisor.reason is not StopReason.NONE
            if int(row["flags"]) & FLAG_STOPPING and not stopping:
                stopping = True  # drive fault / bus-off: decided from drive status (module doc)
            if stopping:
                tau_cmd[:] = 0.0
            diverged |= _compare(result, k, names, "tau_ctrl", row["tau_ctrl"], np.asarray(tau_ctrl, dtype=float))
            diverged |= _compare(result, k, names, "tau_cmd", row["tau_cmd"], tau_cmd)
            behind = clock == "realtime" and behind_schedule(last_overran, before_overran)
            before_overran, last_overran = last_overran, bool(row["overrun"])
            for bus, ix, side in sides:
                on_wire = sent if bus in lagged else row["tau_cmd"]
                for local, i in enumerate(ix):
                    expected = side.encode(local, float(on_wire[i]))
                    got = commands.get(int(i))
                    if got is None and behind and bus in holding:
                        held += 1
                        continue
                    if got != expected:
                        diverged = True
                        if result.first_divergence is None:
                            result.first_divergence = Divergence(k, names[i], "command_frame",
                                                                 None if got is None else got.hex(), expected.hex())
            if sent is not None:
                sent = np.array(row["tau_cmd"], dtype=float)
            for new_params in swaps.get(int(row["stamp_ns"]), ()):  # applied between cycles, as the loop does
                controller = _build_controller(cfg, name, new_params, rate)
                result.notes.append(f"cycle {k}: remote gain change applied ({len(new_params)} parameters)")
            result.cycles_compared += 1
            if diverged:
                result.divergent_cycles += 1
                result.identical = False
    result.complete_recording = stream.complete
    if held:
        result.notes.append(f"{held} command(s) held back while the loop was behind its schedule (not on the wire)")
    if not result.cycles_compared:
        raise ReplayError(f"{path}: no complete cycle in the recording: nothing to replay")
    return result


def _gain_changes(events: np.ndarray) -> dict[int, list[dict[str, Any]]]:
    """The recorded remote gain changes (hil.remote.PARAMS_EVENT), by the stamp of the cycle
    after which the new controller took over."""
    from hil.remote import PARAMS_EVENT

    out: dict[int, list[dict[str, Any]]] = {}
    for ev in events:
        if str(ev["name"]) == PARAMS_EVENT:
            out.setdefault(int(ev["stamp_ns"]), []).append(json.loads(str(ev["message"])))
    return out


def _compare(result: ReplayResult, cycle: int, names: list[str], name: str, recorded: np.ndarray,
             replayed: np.ndarray) -> bool:
    """Bitwise compare; note the first divergence. True if any joint differs."""
    recorded = np.ascontiguousarray(recorded, dtype=np.float64)
    rec_bits = recorded.view(np.uint64)
    rep = np.ascontiguousarray(replayed, dtype=np.float64)
    same = (rec_bits == rep.view(np.uint64)) | (np.isnan(recorded) & np.isnan(rep))
    if same.all():
        return False
    if result.first_divergence is None:
        j = int(np.argmin(same))
        result.first_divergence = Divergence(cycle, names[j], name, _jsonable(recorded[j]), _jsonable(rep[j]))
    return True
