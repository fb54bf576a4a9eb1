"""JSON Schemas of the MCAP channels (foxglove.* copied from foxglove-sdk schemas/jsonschema,
trimmed to the fields we write; hil.* are ours).

Every message a McapRecorder writes validates against the schema of its channel
(tests/test_recording.py checks that with a small validator). Non-finite floats have no JSON
spelling: hil.* arrays carry ``null`` for them; foxglove.JointStates omits the field instead
(position/velocity/effort are optional there).
"""
from __future__ import annotations

import json
import re

SCHEMA_VERSION = "1"

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
    "required": ["sec", "nsec"],
}

_NUM_OR_NULL = {"type": ["number", "null"]}


def _vector(description: str) -> dict:
    return {"type": "array", "items": _NUM_OR_NULL, "description": description}


JOINT_STATES = {
    "title": "foxglove.JointStates",
    "description": "The state of a set of joints at a given time.",
    "type": "object",
    "properties": {
        "timestamp": dict(_TIME, description="Timestamp of the joint states"),
        "joints": {
            "type": "array",
            "items": {
                "title": "foxglove.JointState",
                "type": "object",
                "properties": {
                    "name": {"type": "string", "description": "Joint name"},
                    "position": {"type": "number", "description": "rad"},
                    "velocity": {"type": "number", "description": "rad/s"},
                    "acceleration": {"type": "number", "description": "rad/s^2"},
                    "effort": {"type": "number", "description": "N·m, measured (absent if the drive reported none)"},
                },
                "required": ["name"],
            },
            "description": "Joint states",
        },
    },
    "required": ["timestamp", "joints"],
}

LOG = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": dict(_TIME, description="Timestamp of log message"),
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [{"title": t, "const": i} for i, t in
                      enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}

CONTROLLER_STATE = {
    "title": "hil.ControllerState",
    "description": "ISMC internals of one cycle; arrays are per joint in /joint_states order.",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "seq": {"type": "integer", "minimum": 0, "description": "cycle number"},
        "t": {"type": "number", "description": "s since run start, loop clock"},
        "q_d": _vector("desired position [rad]"),
        "dq_d": _vector("desired velocity [rad/s]"),
        "ddq_d": _vector("desired acceleration [rad/s^2]"),
        "e": _vector("q - q_d [rad]"),
        "s": _vector("sliding variable"),
        "k": _vector("switching gain"),
        "integral": _vector("ISMC integral term"),
        "tau_ctrl": _vector("controller output [N·m]"),
        "tau_cmd": _vector("sent after the supervisor [N·m]"),
        "flags": {"type": "integer", "minimum": 0,
                  "description": "supervisor flags: bit0 soft start, bit1 limit hit, bit2 stopping"},
    },
    "required": ["timestamp", "seq", "t", "q_d", "dq_d", "ddq_d", "e", "s", "k", "integral",
                 "tau_ctrl", "tau_cmd", "flags"],
}

CYCLE_TIMING = {
    "title": "hil.CycleTiming",
    "description": "Accounting of one loop cycle.",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "seq": {"type": "integer", "minimum": 0},
        "t": {"type": "number"},
        "late_ns": {"type": "integer", "description": "wake-up lateness vs the absolute deadline"},
        "io_ns": {"type": "integer", "description": "send/receive time"},
        "compute_ns": {"type": "integer", "description": "controller + supervisor time"},
        "missing": {"type": "integer", "minimum": 0, "description": "joints without fresh feedback"},
        "overrun": {"type": "boolean", "description": "finished after the next deadline"},
    },
    "required": ["timestamp", "seq", "t", "late_ns", "io_ns", "compute_ns", "missing", "overrun"],
}

CAN_FRAME = {
    "title": "hil.CanFrame",
    "description": "One raw CAN frame seen by the controller.",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "seq": {"type": "integer", "minimum": 0, "description": "loop cycle of the frame"},
        "bus": {"type": "string", "description": "bus name from the config"},
        "dir": {"enum": ["tx", "rx"]},
        "id": {"type": "integer", "minimum": 0, "maximum": 0x1FFFFFFF},
        "extended": {"type": "boolean"},
        "fd": {"type": "boolean"},
        "brs": {"type": "boolean"},
        "error": {"type": "boolean"},
        "remote": {"type": "boolean"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 64, "description": "payload length in bytes"},
        "data": {"type": "string", "pattern": "^([0-9a-f]{2})*$", "description": "payload, lowercase hex"},
    },
    "required": ["timestamp", "seq", "bus", "dir", "id", "extended", "fd", "brs", "error", "remote",
                 "dlc", "data"],
}

DRIVE_STATUS = {
    "title": "hil.DriveStatus",
    "description": "Status of one drive (state machine, statusword, fault); extra keys allowed.",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "joint": {"type": "string"},
        "state": {"type": "string"},
        "statusword": {"type": "integer", "minimum": 0},
        "fault_code": {"type": "integer", "minimum": 0},
        "fault_text": {"type": "string"},
    },
    "required": ["timestamp", "joint"],
}

#: topic -> (schema). The recorder registers exactly these.
CHANNELS: dict[str, dict] = {
    "/joint_states": JOINT_STATES,
    "/controller": CONTROLLER_STATE,
    "/timing": CYCLE_TIMING,
    "/can/frames": CAN_FRAME,
    "/events": LOG,
    "/drives": DRIVE_STATUS,
}


def schema_bytes(schema: dict) -> bytes:
    return json.dumps(schema, separators=(",", ":")).encode()


def validate(instance: object, schema: dict, path: str = "$") -> list[str]:
    """A small JSON Schema subset validator (type, properties, required, items, enum, const,
    oneOf, minimum, maximum, pattern): returns the problems found, empty if valid.

    Enough for our schemas; the point is that tests catch a message drifting from its schema
    without adding a dependency.
    """
    problems: list[str] = []
    types = schema.get("type")
    if types is not None:
        allowed = [types] if isinstance(types, str) else list(types)
        if not any(_is_type(instance, t) for t in allowed):
            return [f"{path}: {instance!r} is not of type {allowed}"]
    if "const" in schema and instance != schema["const"]:
        problems.append(f"{path}: {instance!r} != const {schema['const']!r}")
    if "enum" in schema and instance not in schema["enum"]:
        problems.append(f"{path}: {instance!r} not in {schema['enum']!r}")
    if "oneOf" in schema:
        matches = sum(not validate(instance, sub, path) for sub in schema["oneOf"])
        if matches != 1:
            problems.append(f"{path}: {instance!r} matches {matches} of oneOf (need exactly 1)")
    if isinstance(instance, (int, float)) and not isinstance(instance, bool):
        if "minimum" in schema and instance < schema["minimum"]:
            problems.append(f"{path}: {instance} < minimum {schema['minimum']}")
        if "maximum" in schema and instance > schema["maximum"]:
            problems.append(f"{path}: {instance} > maximum {schema['maximum']}")
    if isinstance(instance, str) and "pattern" in schema and not re.search(schema["pattern"], instance):
        problems.append(f"{path}: {instance!r} does not match {schema['pattern']!r}")
    if isinstance(instance, dict):
        for key in schema.get("required", ()):
            if key not in instance:
                problems.append(f"{path}: missing required {key!r}")
        for key, sub in schema.get("properties", {}).items():
            if key in instance:
                problems.extend(validate(instance[key], sub, f"{path}.{key}"))
    if isinstance(instance, list) and "items" in schema:
        for i, item in enumerate(instance):
            problems.extend(validate(item, schema["items"], f"{path}[{i}]"))
    return problems


_PY_TYPES = {"string": str, "boolean": bool, "object": dict, "array": list, "null": type(None)}


def _is_type(value: object, name: str) -> bool:
    if name == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if name == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, _PY_TYPES[name])
