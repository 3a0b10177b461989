"""The paper's "traditional PID" on the gear angle, with anti-windup (docs/controllers.md)."""
from __future__ import annotations

from typing import Any, Mapping

from .base import Measurement, NominalPlant, Param, check_dt, nonnegative, parse_params


class PID:
    """τ_m = kp·(x_d − θ) + ki·∫(x_d − θ)dt + kd·(ẋ_d − θ̇).

    Defaults are the paper's step-test gains (kp = 60, ki = 1, kd = 3); the sine test uses
    kp = 20, ki = 0.01, kd = 5. The paper gives no units: they are read as SI gains on τ_m.

    Discretization: the integral is a forward-Euler sum at the control period, I_{k+1} = I_k +
    e_k·dt, so the output at t_k uses the error samples before t_k (I_0 = 0).

    Anti-windup (conditional integration): when the output is at or beyond the torque limit
    and the error would push it further the same way, the integral is frozen. It resumes as
    soon as the error changes sign or the output leaves saturation, so it never has to unwind
    a windup. With no torque limit the integral always runs.
    """

    kind = "pid"
    # Search ranges (a-axis tune) wider than the derived 2 decades around the defaults: through
    # the self-locking gear the sine needs ~28 Nm of motor torque, so a PID that tracks it to a
    # few mrad needs kp ~ 1e4 Nm/rad (50 Nm at 5 mrad), and kd to match.
    PARAMS = (
        Param("kp", 60.0, check=nonnegative, doc="Nm/rad, proportional gain", search=(1.0, 1e5)),
        Param("ki", 1.0, check=nonnegative, doc="Nm/(rad s), integral gain",
              search=(0.01, 1e4)),
        Param("kd", 3.0, check=nonnegative, doc="Nm s/rad, derivative gain", search=(0.1, 1e4)),
    )
    signals = ("p", "i", "d", "integral")
    units = ("Nm", "Nm", "Nm", "rad s")

    def __init__(self, params: Mapping[str, Any] | None = None, *, nominal: NominalPlant,
                 dt: float):
        p = parse_params(params, self.PARAMS, kind=self.kind)
        self.params = p  # every parameter, defaults filled in (for scenario.toml)
        self.kp: float = p["kp"]
        self.ki: float = p["ki"]
        self.kd: float = p["kd"]
        self.dt = check_dt(dt)
        self.limit = nominal.torque_limit
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0  # rad s, ∫(x_d − θ)dt
        self._p = self._i = self._d = 0.0

    def __call__(self, t: float, m: Measurement) -> float:
        e = m.x_d - m.theta
        self._p = p = self.kp * e
        self._i = i = self.ki * self.integral
        self._d = d = self.kd * (m.xd_dot - m.theta_dot)
        tau = p + i + d
        lim = self.limit
        # freeze the integral while saturated and the error pushes further into the limit
        if not ((tau >= lim and e > 0.0) or (tau <= -lim and e < 0.0)):
            self.integral += e * self.dt
        return tau

    def internals(self) -> tuple[float, ...]:
        return (self._p, self._i, self._d, self.integral)
