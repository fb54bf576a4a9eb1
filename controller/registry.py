"""Controllers by name, built from a model, a design period and user overrides.

Override keys are the public parameter names (``lambda``, ``K0``, ``delta``, ``psi``, ``phi``,
``K_max``, ``K``, ``omega_n``, ``k1``, ``k2``, ...); each controller accepts only its own
(:func:`allowed_keys`). :func:`params_dict` gives back every parameter in use under the same
keys, so a run record can be fed again as overrides.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from controller.base import Controller
from controller.ctpd import CTPD_KEYS, ComputedTorquePD, CTPDParams
from controller.errors import ParameterError
from controller.ismc import ISMC, ISMC_KEYS, ISMCParams
from controller.ismc_plus import ISMC_PLUS_KEYS, ISMCPlus, ISMCPlusParams  # project variant (docs/controllers.md)
from controller.model import RobotModel
from controller.params import Switching, to_json
from controller.plestan import PLESTAN_KEYS, PlestanParams, PlestanSMC
from controller.smc import SMC_KEYS, FixedGainSMC, SMCParams
from controller.sta import STA_KEYS, STAParams, SuperTwistingSMC

Override = float | Sequence[float] | str


@dataclass(frozen=True)
class ControllerSpec:
    """How a named controller is built: its class, params class, keys, fixed settings."""

    cls: Callable[..., Any]
    params_cls: Callable[..., Any]
    keys: Mapping[str, str]  # params field -> public key
    fixed: Mapping[str, Any]  # params fields the name pins (not overridable)
    summary: str

    @property
    def allowed(self) -> tuple[str, ...]:
        return tuple(key for name, key in self.keys.items() if name not in self.fixed)


CONTROLLERS: dict[str, ControllerSpec] = {
    "ismc": ControllerSpec(ISMC, ISMCParams, ISMC_KEYS, {"switching": Switching.SAT},
                           "the paper's adaptive exponential-integral gain, boundary layer sat(S/phi)"),
    "ismc_sgn": ControllerSpec(ISMC, ISMCParams, ISMC_KEYS, {"switching": Switching.SGN},
                               "the paper's adaptive gain with sgn(S)"),
    "smc": ControllerSpec(FixedGainSMC, SMCParams, SMC_KEYS, {"switching": Switching.SGN},
                          "classic SMC, sgn(S), fixed K (50)"),
    "blsmc": ControllerSpec(FixedGainSMC, SMCParams, SMC_KEYS, {"switching": Switching.SAT},
                            "boundary-layer SMC, sat(S/phi), fixed K (50)"),
    "ctpd": ControllerSpec(ComputedTorquePD, CTPDParams, CTPD_KEYS, {}, "computed-torque PD, Kp = wn^2, Kd = 2 wn"),
    "sta": ControllerSpec(SuperTwistingSMC, STAParams, STA_KEYS, {}, "super-twisting SMC on S, through M_hat"),
    "plestan": ControllerSpec(PlestanSMC, PlestanParams, PLESTAN_KEYS, {},
                              "adaptive-gain SMC of Plestan et al. 2010 (sgn by default)"),
    # project variant, not the paper's law (docs/controllers.md):
    "ismc_plus": ControllerSpec(ISMCPlus, ISMCPlusParams, ISMC_PLUS_KEYS, {},
                                "ISMC gain, layer through M_hat at omega_s, conditional integral against payloads"),
}


def allowed_keys(name: str) -> tuple[str, ...]:
    """Override keys the named controller takes."""
    return _spec(name).allowed


def with_loop_delay(name: str, params: Mapping[str, Override], delay_periods: int) -> dict[str, Override]:
    """``params`` plus the loop's delay from sample to actuation, for a controller that takes
    ``delay_periods`` (ismc_plus sizes its default bandwidth by it) and was not given one.

    :raises ParameterError: unknown controller name (listing the known ones).
    """
    out = dict(params)
    if "delay_periods" not in out and "delay_periods" in allowed_keys(name):
        out["delay_periods"] = delay_periods
    return out


def _spec(name: str) -> ControllerSpec:
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise ParameterError(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}") from None


def make_controller(name: str, model: RobotModel, dt: float, overrides: Mapping[str, Override] | None = None) -> Controller:
    """Build the named controller on ``model`` (the controller's own estimate) for period ``dt``.

    :raises ParameterError: unknown name, a key this controller does not take, a bad value.
    """
    spec = _spec(name)
    field_of = {key: field for field, key in spec.keys.items() if field not in spec.fixed}
    kwargs: dict[str, Any] = dict(spec.fixed)
    for key, value in (overrides or {}).items():
        if key not in field_of:
            raise ParameterError(
                f"controller {name!r} does not take parameter {key!r}; allowed: {', '.join(spec.allowed)}"
            )
        kwargs[field_of[key]] = value
    return spec.cls(model, spec.params_cls(**kwargs), dt, name=name)


#: Parameters added after runs were recorded, with the value that reproduces how those runs
#: ran: a record without the key ran as if it had this value (see :func:`as_recorded`).
ADDED_PARAMETERS: dict[str, float] = {"velocity_filter_hz": 0.0}


def as_recorded(params: Mapping[str, object], recorded: Mapping[str, object]) -> dict[str, object]:
    """``params`` without the ADDED_PARAMETERS that ``recorded`` lacks and that are at their
    neutral value, so a run recorded before a parameter existed compares equal."""
    out = dict(params)
    for key, neutral in ADDED_PARAMETERS.items():
        value = out.get(key)
        if key not in recorded and value is not None:
            values = value if isinstance(value, list) else [value]
            if all(v == neutral for v in values):
                del out[key]
    return out


def params_dict(controller: Controller) -> dict[str, object]:
    """Every parameter the controller uses (defaults resolved), JSON-serialisable, by public key."""
    keys = getattr(controller, "PARAM_KEYS", None)
    params = getattr(controller, "params", None)
    if keys is None or params is None:
        raise ParameterError(f"{type(controller).__name__} does not describe its parameters")
    return to_json(params, keys)
