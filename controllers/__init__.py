"""Controllers of the A-axis: each sees a Measurement and returns the motor torque τ_m (Nm).

No MuJoCo here, so the same objects could drive the real machine. Build one with
``make(kind, params, nominal=NominalPlant(...), dt=0.01)``; see docs/architecture.md,
"Controller protocol", and docs/controllers.md for the laws.
"""
from __future__ import annotations

from typing import Any, Callable, Mapping

from .base import ControllerConfigError, Controller, Measurement, NominalPlant, check_dt
from .fsmc import FSMC
from .fuzzy import FuzzyBasis
from .open_loop import OpenLoop
from .pid import PID
from .smc import TSMC

__all__ = ["Measurement", "NominalPlant", "ControllerConfigError", "Controller", "make", "KINDS", "VARIANTS",
           "PID", "TSMC", "FSMC", "OpenLoop", "FuzzyBasis"]

_FACTORIES: dict[str, Callable[..., Controller]] = {
    "pid": PID,
    "tsmc_sign": lambda params, **kw: TSMC(params, saturation=False, **kw),
    "tsmc_sat": lambda params, **kw: TSMC(params, saturation=True, **kw),
    "fsmc": FSMC,
    "open_loop": OpenLoop,
}
# Named variants: a kind with preset parameters; the scenario's parameters override them.
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    # docs/fsmc.md: the smallest change found that gives the paper's ranking on the twin
    "fsmc_worm_layer": ("fsmc", {"u_is_worm_torque": True, "fuzzy_inside_layer_only": True,
                                 "integral_inside_layer_only": True}),
}
KINDS: tuple[str, ...] = tuple(_FACTORIES) + tuple(VARIANTS)


def make(kind: str, params: Mapping[str, Any] | None, *, nominal: NominalPlant,
         dt: float) -> Controller:
    """A controller of `kind` with `params` (missing ones take the paper's defaults).

    Raises ControllerConfigError with `.key` = "kind" for an unknown kind, "dt" for a bad
    control period, or the name of the bad parameter.
    """
    if isinstance(kind, str) and kind in VARIANTS:
        kind, preset = VARIANTS[kind]
        params = {**preset, **dict(params or {})} if isinstance(params, Mapping) or params is None \
            else params
    if not isinstance(kind, str) or kind not in _FACTORIES:
        raise ControllerConfigError("kind", f"unknown controller {kind!r} (known: {', '.join(KINDS)})")
    if params is not None and not isinstance(params, Mapping):
        raise ControllerConfigError("params", f"must be a table of parameters, got {type(params).__name__}")
    if not isinstance(nominal, NominalPlant):
        raise TypeError(f"nominal must be a NominalPlant, got {type(nominal).__name__}")
    return _FACTORIES[kind](params, nominal=nominal, dt=check_dt(dt))
