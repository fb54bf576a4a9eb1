"""Fault injection for `hil demo --fault KIND[:ARGS]`: one parser, routed to where the fault lives.

- bus (the hub):      drop:P  burst:P,N  delay:P,S  corrupt:P  errors:P  babble:ID,HZ[,T0[,DUR]]  busoff:T  seed:N
- drive (the plant):  drive_fault:JOINT,T[,CODE]   (EMCY CODE, default 0x5000, at plant time T)
                      heartbeat_loss:JOINT,T       (the drive goes silent: no heartbeat, no PDOs)
- controller:         nan:T                        (the controller's output becomes NaN from loop time T)
                      joint_limit:JOINT,MAX        (the supervisor's upper position limit of JOINT)
                      saturate:JOINT,TAU           (the torque limit of JOINT, N·m)
- processes:          sigstop:T,SECONDS            (the controller is frozen at loop time T for SECONDS)
                      stall:T,SECONDS[,COUNT[,GAP]] (the whole HIL, hub, plant and controller, is frozen
                                                   at once, as a host stall freezes a VM: COUNT times
                                                   for SECONDS, GAP seconds apart, default 1 and 0.005)
                      kill:T                       (the controller is killed -9 at loop time T)
                      plant_crash:T                (the plant emulator is killed -9 at loop time T)

JOINT is a joint name or index. Every error names the spec and what is wrong.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

from hil.errors import HilError

HUB_KINDS = ("drop", "burst", "delay", "corrupt", "errors", "error", "babble", "busoff", "seed")
PLANT_KINDS = ("drive_fault", "heartbeat_loss")
CONTROLLER_KINDS = ("nan", "joint_limit", "saturate")
PROCESS_KINDS = ("sigstop", "stall", "kill", "plant_crash")
DEFAULT_EMCY_CODE = 0x5000  # device hardware


class FaultSpecError(HilError):
    exit_code = 2


@dataclass(frozen=True)
class ProcessFault:
    kind: str  # sigstop | stall | kill | plant_crash
    at_s: float
    duration_s: float = 0.0
    count: int = 1  # stall: how many times
    gap_s: float = 0.0  # stall: running time between two of them


@dataclass(frozen=True)
class FaultPlan:
    hub: tuple[str, ...] = ()
    plant: tuple[str, ...] = ()
    controller: tuple[str, ...] = ()
    process: tuple[ProcessFault, ...] = field(default_factory=tuple)


def _args(spec: str, kind: str, args: str, names: Sequence[str], required: int) -> list[str]:
    parts = [a.strip() for a in args.split(",")] if args else []
    if not (required <= len(parts) <= len(names)):
        raise FaultSpecError(f"fault {spec!r}: {kind} takes {','.join(names[:required])}"
                             + (f"[,{','.join(names[required:])}]" if len(names) > required else "")
                             + f", got {len(parts)} value(s)")
    return parts


def _number(spec: str, name: str, text: str, *, lo: float = 0.0) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FaultSpecError(f"fault {spec!r}: {name} must be a number, got {text!r}") from None
    if not value >= lo:
        raise FaultSpecError(f"fault {spec!r}: {name} must be >= {lo}, got {text}")
    return value


def joint_index(spec: str, text: str, joint_names: Sequence[str]) -> int:
    if text in joint_names:
        return list(joint_names).index(text)
    if text.isdigit() and int(text) < len(joint_names):
        return int(text)
    raise FaultSpecError(f"fault {spec!r}: no joint {text!r} (joints: {', '.join(joint_names)})")


def plan_faults(specs: Sequence[str], joint_names: Sequence[str]) -> FaultPlan:
    """Validate every spec and say where it goes."""
    hub, plant, controller, process = [], [], [], []
    for spec in specs:
        kind, _, args = spec.strip().partition(":")
        kind = kind.lower()
        if kind in HUB_KINDS:
            from virtual_bus.errors import FaultSpecError as BusFaultSpecError
            from virtual_bus.faults import parse_fault_spec

            try:
                parse_fault_spec(spec)
            except BusFaultSpecError as err:
                raise FaultSpecError(str(err)) from None
            hub.append(spec)
        elif kind == "drive_fault":
            parts = _args(spec, kind, args, ("JOINT", "T", "CODE"), 2)
            joint_index(spec, parts[0], joint_names)
            _number(spec, "T", parts[1])
            if len(parts) > 2:
                try:
                    int(parts[2], 0)
                except ValueError:
                    raise FaultSpecError(f"fault {spec!r}: CODE must be an integer like 0x5000") from None
            plant.append(spec)
        elif kind == "heartbeat_loss":
            parts = _args(spec, kind, args, ("JOINT", "T"), 2)
            joint_index(spec, parts[0], joint_names)
            _number(spec, "T", parts[1])
            plant.append(spec)
        elif kind == "nan":
            _number(spec, "T", _args(spec, kind, args, ("T",), 1)[0])
            controller.append(spec)
        elif kind in ("joint_limit", "saturate"):
            parts = _args(spec, kind, args, ("JOINT", "MAX" if kind == "joint_limit" else "TAU"), 2)
            joint_index(spec, parts[0], joint_names)
            _number(spec, parts[1], parts[1], lo=-1e9 if kind == "joint_limit" else 0.0)
            controller.append(spec)
        elif kind == "sigstop":
            parts = _args(spec, kind, args, ("T", "SECONDS"), 2)
            process.append(ProcessFault(kind, _number(spec, "T", parts[0]), _number(spec, "SECONDS", parts[1])))
        elif kind == "stall":
            parts = _args(spec, kind, args, ("T", "SECONDS", "COUNT", "GAP"), 2)
            count = _number(spec, "COUNT", parts[2], lo=1) if len(parts) > 2 else 1
            if count != int(count):
                raise FaultSpecError(f"fault {spec!r}: COUNT must be a whole number, got {parts[2]}")
            process.append(ProcessFault(kind, _number(spec, "T", parts[0]), _number(spec, "SECONDS", parts[1]),
                                        int(count), _number(spec, "GAP", parts[3]) if len(parts) > 3 else 0.005))
        elif kind in ("kill", "plant_crash"):
            process.append(ProcessFault(kind, _number(spec, "T", _args(spec, kind, args, ("T",), 1)[0])))
        else:
            known = HUB_KINDS[:-1] + PLANT_KINDS + CONTROLLER_KINDS + PROCESS_KINDS
            raise FaultSpecError(f"fault {spec!r}: unknown kind {kind!r} (known: {', '.join(known)})")
    return FaultPlan(tuple(hub), tuple(plant), tuple(controller), tuple(process))


def plant_fault_events(specs: Sequence[str], joint_names: Sequence[str]) -> list:
    from virtual_bus.emulator import DriveFaultEvent

    events = []
    for spec in specs:
        kind, _, args = spec.partition(":")
        parts = [a.strip() for a in args.split(",")]
        index = joint_index(spec, parts[0], joint_names)
        at = float(parts[1])
        if kind == "drive_fault":
            code = int(parts[2], 0) if len(parts) > 2 else DEFAULT_EMCY_CODE
            events.append(DriveFaultEvent(at, index, code))
        else:
            events.append(DriveFaultEvent(at, index, None))
    return events


@dataclass
class ControllerFaults:
    """Controller-side faults, applied by the runtime (pure data, no I/O)."""

    nan_from_s: float | None = None
    position_max: dict[int, float] = field(default_factory=dict)
    torque_limit: dict[int, float] = field(default_factory=dict)


def controller_faults(specs: Sequence[str], joint_names: Sequence[str]) -> ControllerFaults:
    out = ControllerFaults()
    for spec in specs:
        kind, _, args = spec.partition(":")
        parts = [a.strip() for a in args.split(",")]
        if kind == "nan":
            out.nan_from_s = float(parts[0])
        elif kind == "joint_limit":
            out.position_max[joint_index(spec, parts[0], joint_names)] = float(parts[1])
        elif kind == "saturate":
            out.torque_limit[joint_index(spec, parts[0], joint_names)] = float(parts[1])
    return out


class NanAfter:
    """Wraps a controller so its torque is NaN from loop time `t_s` on ("NaN in the model")."""

    def __init__(self, controller: object, t_s: float) -> None:
        self._inner = controller
        self._t_s = t_s
        self._t = 0.0
        self.name = getattr(controller, "name", "controller")
        self.n_joints = getattr(controller, "n_joints", 0)

    def initial_state(self) -> object:
        return self._inner.initial_state()  # type: ignore[attr-defined]

    def step(self, state, measurement, reference, dt):  # noqa: ANN001 - same signature as the wrapped controller
        tau, new_state = self._inner.step(state, measurement, reference, dt)  # type: ignore[attr-defined]
        self._t += dt
        if self._t > self._t_s:
            tau = tau * float("nan")
        return tau, new_state

    def __getattr__(self, name: str) -> object:
        return getattr(self._inner, name)
