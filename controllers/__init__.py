"""Controllers of the A-axis: each sees a Measurement and returns the motor torque τ_m (Nm).

No MuJoCo here, so the same objects could drive the real machine. Build one with
``make(kind, params, nominal=NominalPlant(...), dt=0.01)``; see docs/architecture.md,
"Controller protocol", and docs/controllers.md for the laws.
"""
from __future__ import annotations

from typing import Any, Callable, Mapping

from .base import ControllerConfigError, Controller, Measurement, NominalPlant, check_dt
from .cascade import Cascade
from .fsmc import FSMC, VARIANTS
from .fuzzy import FuzzyBasis
from .open_loop import OpenLoop
from .pid import PID
from .smc import TSMC

__all__ = ["Measurement", "NominalPlant", "ControllerConfigError", "Controller", "make", "KINDS", "VARIANTS",
           "PID", "TSMC", "FSMC", "OpenLoop", "FuzzyBasis", "Cascade"]

def fsmc_class() -> type:
    """The class ``make`` builds the FSMC kinds with: the compiled law
    (controllers.fsmc_fast.CompiledFSMC) when numba is installed (the ``fast`` extra) and
    A_AXIS_NUMBA is not 0, else FSMC (numpy). Decided at the first FSMC made: numba is only
    imported then."""
    global _FSMC_CLASS
    if _FSMC_CLASS is None:
        from . import fsmc_fast
        _FSMC_CLASS = fsmc_fast.CompiledFSMC if fsmc_fast.available() else FSMC
    return _FSMC_CLASS


_FSMC_CLASS = None


def _fsmc(params, **kw):
    return fsmc_class()(params, **kw)


_FACTORIES: dict[str, Callable[..., Controller]] = {
    "pid": PID,
    "tsmc_sign": lambda params, **kw: TSMC(params, saturation=False, **kw),
    "tsmc_sat": lambda params, **kw: TSMC(params, saturation=True, **kw),
    "fsmc": _fsmc,
    "open_loop": OpenLoop,
    "cascade": Cascade,
}
# Named variants (controllers.fsmc.VARIANTS, docs/fsmc.md): a base kind with a structural
# reading and preset parameters; the scenario's parameters override the presets.
for _name in VARIANTS:
    _FACTORIES[_name] = lambda params, _n=_name, **kw: fsmc_class().variant(_n, params, **kw)
KINDS: tuple[str, ...] = tuple(_FACTORIES)


def make(kind: str, params: Mapping[str, Any] | None, *, nominal: NominalPlant,
         dt: float) -> Controller:
    """A controller of `kind` with `params` (missing ones take the paper's defaults).

    Raises ControllerConfigError with `.key` = "kind" for an unknown kind, "dt" for a bad
    control period, or the name of the bad parameter.
    """
    if not isinstance(kind, str) or kind not in _FACTORIES:
        raise ControllerConfigError("kind", f"unknown controller {kind!r} (known: {', '.join(KINDS)})")
    if params is not None and not isinstance(params, Mapping):
        raise ControllerConfigError("params", f"must be a table of parameters, got {type(params).__name__}")
    if not isinstance(nominal, NominalPlant):
        raise TypeError(f"nominal must be a NominalPlant, got {type(nominal).__name__}")
    return _FACTORIES[kind](params, nominal=nominal, dt=check_dt(dt))
