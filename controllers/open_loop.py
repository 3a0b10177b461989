"""A scheduled motor torque, no feedback ("open_loop"): for plant tests and identification."""
from __future__ import annotations

import bisect
import math
from typing import Any, Mapping

from .base import Measurement, NominalPlant, Param, check_dt, parse_params

# A switch time t_i counts as reached when t >= t_i − TIME_TOL, so that control instants
# computed as k·dt (0.1·3 = 0.30000000000000004, 0.29999999999999993 …) switch on the
# intended instant and not one period late.
TIME_TOL = 1e-9  # s


def _check_schedule(v: Any) -> str | None:
    if v is None:
        return "is required: [[t0, tau0], [t1, tau1], ...] (s, Nm)"
    if not isinstance(v, (list, tuple)) or not v:
        return "must be a non-empty list of [t, tau] pairs (s, Nm)"
    prev = -math.inf
    for i, row in enumerate(v):
        if not isinstance(row, (list, tuple)) or len(row) != 2:
            return f"entry {i} must be a [t, tau] pair"
        for x in row:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                return f"entry {i} must hold two finite numbers"
        t = float(row[0])
        if t < 0:
            return f"entry {i}: t must be >= 0"
        if t <= prev:
            return f"entry {i}: times must be strictly increasing"
        prev = t
    return None


class OpenLoop:
    """τ_m(t) = tau_i for t_i <= t < t_{i+1}, the last value held forever, 0 before t0."""

    kind = "open_loop"
    PARAMS = (Param("torque", None, kind="any", check=_check_schedule,
                    doc="[[t s, tau_m Nm], ...], held from each t on"),)
    signals: tuple[str, ...] = ()
    units: tuple[str, ...] = ()

    def __init__(self, params: Mapping[str, Any] | None = None, *, nominal: NominalPlant,
                 dt: float):
        p = parse_params(params, self.PARAMS, kind=self.kind)
        self.params = p  # every parameter, defaults filled in (for scenario.toml)
        self.dt = check_dt(dt)
        self.times = tuple(float(row[0]) for row in p["torque"])
        self.torques = tuple(float(row[1]) for row in p["torque"])
        self._keys = tuple(t - TIME_TOL for t in self.times)

    def reset(self) -> None:
        pass  # stateless

    def torque_at(self, t: float) -> float:
        i = bisect.bisect_right(self._keys, t) - 1
        return self.torques[i] if i >= 0 else 0.0

    def __call__(self, t: float, m: Measurement) -> float:
        return self.torque_at(t)

    def internals(self) -> tuple[float, ...]:
        return ()
