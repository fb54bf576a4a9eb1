"""MIT motor configuration: per-model ranges from configs/motors.toml, and one motor on a bus.

Pure (reads a TOML file when asked, no bus). Shared by the host drive and the emulated device
so that both scale with the same ranges.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from drivers.errors import ConfigurationError
from drivers.mit.codec import MitRanges, ReplyFlavour
from drivers.scaling import JointScaling

#: The project's table of motor models (configs/motors.toml).
DEFAULT_MOTORS_TOML = Path(__file__).resolve().parents[2] / "configs" / "motors.toml"

MAX_STANDARD_ID = 0x7FF


class UnknownMotorModelError(ConfigurationError, KeyError):
    """A motor model name that the models table does not hold."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""


@dataclass(frozen=True, slots=True)
class MotorModel:
    """One row of the models table."""

    name: str
    vendor: str
    ranges: MitRanges
    reply_flavour: ReplyFlavour
    source: str = ""


def ranges_from_config(cfg: Mapping[str, Any], *, where: str = "ranges") -> MitRanges:
    """MitRanges from a config table.

    Accepts either symmetric maxima (p_max, v_max, t_max, optional kp_max, kd_max) or explicit
    bounds (p_min, p_max, v_min, ...). Missing or non-numeric entries raise naming the key.
    """
    def num(key: str, default: float | None = None) -> float:
        if key not in cfg:
            if default is None:
                raise ConfigurationError(f"{where}: missing '{key}'")
            return default
        value = cfg[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigurationError(f"{where}.{key} must be a number, got {value!r}")
        return float(value)

    explicit = any(k in cfg for k in ("p_min", "v_min", "t_min"))
    try:
        if explicit:
            return MitRanges(
                num("p_min"), num("p_max"), num("v_min"), num("v_max"), num("t_min"), num("t_max"),
                num("kp_min", 0.0), num("kp_max", 500.0), num("kd_min", 0.0), num("kd_max", 5.0),
            )
        return MitRanges.symmetric(num("p_max"), num("v_max"), num("t_max"), num("kp_max", 500.0), num("kd_max", 5.0))
    except ValueError as err:
        raise ConfigurationError(f"{where}: {err}") from err


def load_models(path: Path | str | None = None) -> dict[str, MotorModel]:
    """All models of a motors TOML file (default: configs/motors.toml), by name."""
    file = Path(path) if path is not None else DEFAULT_MOTORS_TOML
    try:
        with open(file, "rb") as fh:
            doc = tomllib.load(fh)
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ConfigurationError(f"cannot read motor models from {file}: {err}") from err
    table = doc.get("models")
    if not isinstance(table, dict):
        raise ConfigurationError(f"{file}: no [models.<name>] tables")
    models: dict[str, MotorModel] = {}
    for name, row in table.items():
        where = f"{file.name}: models.{name}"
        if not isinstance(row, dict):
            raise ConfigurationError(f"{where} must be a table")
        try:
            flavour = ReplyFlavour(row.get("reply", "cubemars"))
        except ValueError as err:
            known = ", ".join(f.value for f in ReplyFlavour)
            raise ConfigurationError(f"{where}.reply = {row.get('reply')!r}; known: {known}") from err
        models[name] = MotorModel(name, str(row.get("vendor", "")), ranges_from_config(row, where=where),
                                  flavour, str(row.get("source", "")))
    return models


def model(name: str, *, path: Path | str | None = None) -> MotorModel:
    """Look a model up by name (case-insensitive).

    :raises UnknownMotorModelError: listing the known models.
    """
    models = load_models(path)
    if name in models:
        return models[name]
    folded = {k.casefold(): v for k, v in models.items()}
    if name.casefold() in folded:
        return folded[name.casefold()]
    raise UnknownMotorModelError(f"unknown MIT motor model {name!r}; known: {', '.join(sorted(models))}")


def ranges_for_model(name: str, *, path: Path | str | None = None) -> MitRanges:
    """The ranges of a model of the table (see ``model``)."""
    return model(name, path=path).ranges


def reply_flavour_for_model(name: str, *, path: Path | str | None = None) -> ReplyFlavour:
    """How a model's replies lay out bytes 0/6/7 (pass it to MitBus / MitDeviceGroup)."""
    return model(name, path=path).reply_flavour


def resolve_ranges(
    model_name: str | None = None, explicit: Mapping[str, Any] | None = None, *, path: Path | str | None = None
) -> MitRanges:
    """Ranges from explicit config if given (they win: the motor's flash may differ from the
    catalogue), else from the model table."""
    if explicit is not None:
        return ranges_from_config(explicit)
    if model_name is None:
        raise ConfigurationError("MIT motor needs a 'model' or explicit 'ranges'")
    return model(model_name, path=path).ranges


@dataclass(frozen=True, slots=True)
class MitMotor:
    """One MIT motor on a bus.

    gear_ratio: motor revolutions per joint revolution, for a motor behind an external gear
        (joint q = direction * p_motor / gear_ratio, joint τ = direction * t_motor * gear_ratio).
        1.0 when the motor's output is the joint (the MIT ranges are at the motor output).
    direction: +1 or -1, sign between motor output and joint.
    master_id: CAN id the motor replies on (Katz CAN_MASTER, Damiao MST_ID; 0 by default).
    """

    name: str
    motor_id: int
    ranges: MitRanges
    gear_ratio: float = 1.0
    direction: int = 1
    master_id: int = 0

    def __post_init__(self) -> None:
        if not self.name:
            raise ConfigurationError("MitMotor needs a joint name")
        if not (isinstance(self.motor_id, int) and 1 <= self.motor_id <= 0xFF):
            raise ConfigurationError(f"MitMotor {self.name}: motor_id must be 1..255 (it is byte0 of replies), got {self.motor_id!r}")
        if not (isinstance(self.master_id, int) and 0 <= self.master_id <= MAX_STANDARD_ID):
            raise ConfigurationError(f"MitMotor {self.name}: master_id must be 0..0x7FF, got {self.master_id!r}")
        if self.master_id == self.motor_id:
            raise ConfigurationError(f"MitMotor {self.name}: master_id equals motor_id 0x{self.motor_id:X}")
        if self.direction not in (1, -1):
            raise ConfigurationError(f"MitMotor {self.name}: direction must be +1 or -1, got {self.direction!r}")
        if not isinstance(self.ranges, MitRanges):
            raise ConfigurationError(f"MitMotor {self.name}: ranges must be MitRanges, got {type(self.ranges).__name__}")
        JointScaling(gear_ratio=self.gear_ratio)  # same validation as every other drive
        if not math.isfinite(self.gear_ratio):
            raise ConfigurationError(f"MitMotor {self.name}: gear_ratio {self.gear_ratio!r}")

    # Motor side <-> joint side. Scale factors are exact for gear_ratio = 1 and direction ±1.
    def joint_position(self, p_motor: float) -> float:
        return self.direction * p_motor / self.gear_ratio

    def joint_velocity(self, v_motor: float) -> float:
        return self.direction * v_motor / self.gear_ratio

    def joint_torque(self, t_motor: float) -> float:
        return self.direction * t_motor * self.gear_ratio

    def motor_position(self, q_joint: float) -> float:
        return self.direction * q_joint * self.gear_ratio

    def motor_velocity(self, dq_joint: float) -> float:
        return self.direction * dq_joint * self.gear_ratio

    def motor_torque(self, tau_joint: float) -> float:
        return self.direction * tau_joint / self.gear_ratio

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any], *, path: Path | str | None = None) -> MitMotor:
        """From a rig table: name, motor_id, model or ranges, optional gear_ratio, direction, master_id."""
        try:
            name = cfg["name"]
            motor_id = cfg["motor_id"]
        except KeyError as err:
            raise ConfigurationError(f"MIT motor config needs '{err.args[0]}': {dict(cfg)!r}") from err
        ranges = resolve_ranges(cfg.get("model"), cfg.get("ranges"), path=path)
        return cls(name, motor_id, ranges, float(cfg.get("gear_ratio", 1.0)), int(cfg.get("direction", 1)),
                   int(cfg.get("master_id", 0)))
