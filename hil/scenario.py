"""Scenarios as TOML files: the arm, the reference, the initial error, the model mismatch and
the disturbance, so anyone can rerun exactly what a result came from (ISMC.md, "Scenarios").
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.validate import Table, read_toml

#: Where the shipped scenarios live; `hil sim arm3dof` finds configs/scenarios/arm3dof.toml.
SCENARIO_DIR = Path(__file__).resolve().parent.parent / "configs" / "scenarios"


@dataclass(frozen=True)
class ReferenceSpec:
    """q_d,i(t) = offset_i + amplitude_i * sin(omega_i * t + phase_i)."""

    offset: tuple[float, ...]
    amplitude: tuple[float, ...]
    omega: tuple[float, ...]
    phase: tuple[float, ...]


@dataclass(frozen=True)
class DisturbanceSpec:
    """D_i(t) = amplitude * sin((omega0 + omega_step*i) t + phase_step*i) + step_torque*[t >= step_time_s]."""

    amplitude: float = 0.0
    omega0: float = 0.0
    omega_step: float = 0.0
    phase_step: float = 0.0
    step_torque: float = 0.0
    step_time_s: float = 0.0

    @property
    def active(self) -> bool:
        return self.amplitude != 0.0 or self.step_torque != 0.0


@dataclass(frozen=True)
class Scenario:
    name: str
    path: str
    description: str
    n_joints: int
    duration_s: float
    rate_hz: float
    steady_after_s: float
    plant_urdf: str
    plant_substep_s: float
    model_urdf: str
    model_mass_scale: tuple[float, ...] | None
    reference: ReferenceSpec
    initial_error: tuple[float, ...]
    initial_velocity_error: tuple[float, ...]
    disturbance: DisturbanceSpec
    controller: str = "ismc"
    controller_params: dict[str, Any] = field(default_factory=dict)
    #: the emulated drives' turnaround: a request's end of frame to its answer ready for the wire
    #: (0: at once, as the bus-limited rate assumes; the plant process's wake-up is not it)
    plant_answer_delay_s: float = 0.0

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz


def resolve_scenario_path(name_or_path: str) -> Path:
    """A path to a TOML file, or the name of a shipped scenario (`arm3dof`)."""
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.exists():
        return candidate
    shipped = SCENARIO_DIR / f"{name_or_path}.toml"
    if shipped.exists():
        return shipped
    known = ", ".join(sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")))
    raise ConfigError(name_or_path, "scenario", f"no such file or shipped scenario (shipped: {known})")


def load_scenario(name_or_path: str | Path) -> Scenario:
    path = resolve_scenario_path(str(name_or_path))
    return parse_scenario(read_toml(path), str(path))


def parse_scenario(data: dict[str, Any], path: str) -> Scenario:
    root = Table(data, path)
    base = Path(path).resolve().parent

    def urdf(table: Table) -> str:
        value = table.string("urdf")
        resolved = (base / value).resolve()
        if not resolved.exists():
            raise table.error("urdf", f"file {resolved} does not exist")
        return str(resolved)

    name = root.string("name", Path(path).stem)
    description = root.string("description", "")
    duration = root.number("duration_s", 10.0, lo=0.0, lo_open=True, hi=86400.0)
    rate = root.number("rate_hz", 1000.0, lo=1.0, hi=20000.0)
    steady = root.number("steady_after_s", 2.0, lo=0.0, hi=86400.0)

    ref_t = root.table("reference", required=True)
    offset = ref_t.numbers("offset")
    n = len(offset)
    if n < 1:
        raise ref_t.error("offset", "must list one value per joint")
    reference = ReferenceSpec(
        offset=tuple(offset),
        amplitude=tuple(ref_t.numbers("amplitude", length=n)),
        omega=tuple(ref_t.numbers("omega", length=n)),
        phase=tuple(ref_t.numbers("phase", [0.0] * n, length=n)),
    )
    ref_t.finish()

    plant_t = root.table("plant", required=True)
    plant_urdf = urdf(plant_t)
    substep = plant_t.number("substep_s", 1e-4, lo=1e-6, hi=1e-4)
    answer_delay_us = plant_t.number("answer_delay_us", 0.0, lo=0.0, hi=1000.0)
    plant_t.finish()

    model_t = root.table("model", required=True)
    model_urdf = urdf(model_t)
    scale = model_t.raw("mass_scale", None)
    mass_scale = None if scale is None else tuple(model_t.numbers("mass_scale", lo=0.01, hi=100.0))
    model_t.finish()

    init_t = root.table("initial")
    initial_error = tuple(init_t.numbers("error", [0.0] * n, length=n))
    initial_velocity_error = tuple(init_t.numbers("velocity_error", [0.0] * n, length=n))
    init_t.finish()

    dist_t = root.table("disturbance")
    disturbance = DisturbanceSpec(
        amplitude=dist_t.number("amplitude", 0.0),
        omega0=dist_t.number("omega0", 0.0),
        omega_step=dist_t.number("omega_step", 0.0),
        phase_step=dist_t.number("phase_step", 0.0),
        step_torque=dist_t.number("step_torque", 0.0),
        step_time_s=dist_t.number("step_time_s", 0.0, lo=0.0),
    )
    dist_t.finish()

    ctrl_t = root.table("controller")
    controller = ctrl_t.string("name", "ismc")
    params = ctrl_t.table("params").data
    ctrl_t.finish()
    root.finish()
    return Scenario(
        name=name, path=path, description=description, n_joints=n, duration_s=duration, rate_hz=rate,
        steady_after_s=steady, plant_urdf=plant_urdf, plant_substep_s=substep, model_urdf=model_urdf,
        model_mass_scale=mass_scale, reference=reference, initial_error=initial_error,
        initial_velocity_error=initial_velocity_error, disturbance=disturbance, controller=controller,
        controller_params=params, plant_answer_delay_s=answer_delay_us * 1e-6,
    )
