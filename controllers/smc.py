"""Traditional sliding mode control with the model known (docs/controllers.md, "TSMC")."""
from __future__ import annotations

import math
from typing import Any, Mapping

from .base import Measurement, NominalPlant, Param, check_dt, nonnegative, parse_params, positive


class TSMC:
    """u = g1⁻¹·[−c·ė − f + ẍ_d − k·sw(s)],  f = τ̂_l/J_g,  s = c·e + ė,  e = θ − x_d.

    The motor torque is τ_m = (u + (A/J_g)·τ̂_l)/i_b with τ̂_l = m g d cos θ (the paper's control
    coordinates). sw = sgn for "tsmc_sign" (sgn(0) = 0), sw(s) = sat(s/Δ) for "tsmc_sat".
    The nominal g is g1 (worm drives), as in the paper. Stateless: reset() only clears the
    logged signals.
    """

    signals = ("s", "u")
    units = ("rad/s", "Nm")

    def __init__(self, params: Mapping[str, Any] | None = None, *, nominal: NominalPlant,
                 dt: float, saturation: bool):
        self.saturation = saturation
        self.kind = "tsmc_sat" if saturation else "tsmc_sign"
        spec = [Param("c", 15.0, check=positive, doc="1/s, sliding-surface slope"),
                Param("k", 5.0, check=nonnegative, doc="rad/s², switching gain")]
        if saturation:
            spec.append(Param("delta", 0.05, check=positive, doc="rad/s, boundary layer Δ"))
        self.PARAMS = tuple(spec)  # the declarations (as PID.PARAMS; a-axis tune reads them)
        p = parse_params(params, spec, kind=self.kind)
        self.params = p  # every parameter, defaults filled in (for scenario.toml)
        self.c: float = p["c"]
        self.k: float = p["k"]
        self.delta: float | None = p.get("delta")
        self.dt = check_dt(dt)
        self.nominal = nominal
        self._mgd = nominal.mgd
        self._inv_g1 = 1.0 / nominal.g1
        self._inv_Jg = 1.0 / nominal.J_g
        self._A_over_Jg = nominal.A / nominal.J_g
        self._inv_ib = 1.0 / nominal.i_b
        self.reset()

    def reset(self) -> None:
        self._s = 0.0
        self._u = 0.0

    def __call__(self, t: float, m: Measurement) -> float:
        c = self.c
        e = m.theta - m.x_d
        e_dot = m.theta_dot - m.xd_dot
        s = c * e + e_dot
        if self.saturation:
            sw = s / self.delta
            sw = 1.0 if sw > 1.0 else (-1.0 if sw < -1.0 else sw)
        else:
            sw = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
        tau_l = self._mgd * math.cos(m.theta)
        f = tau_l * self._inv_Jg
        u = self._inv_g1 * (-c * e_dot - f + m.xd_ddot - self.k * sw)  # eq. 7 with g = g1
        self._s = s
        self._u = u
        return (u + self._A_over_Jg * tau_l) * self._inv_ib

    def internals(self) -> tuple[float, ...]:
        return (self._s, self._u)
