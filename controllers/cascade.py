"""A servo drive's own cascade: position P, speed PI, feedforward (docs/controllers.md).

Not in the paper: what an industrial drive runs on an axis like this one. The position loop is
a P controller (Kv, 1/s) on the A-axis encoder; its output, with the reference velocity fed
forward, is the motor speed setpoint; the speed loop is a PI controller on the motor velocity
(the drive's own motor encoder when the Measurement carries it, else the A-axis velocity
estimate times i_b·i_wg); the torque the reference needs by eq. 1 is fed forward; the sum is
limited to the torque limit, the integral frozen while the limit holds it (anti-windup).
"""
from __future__ import annotations

from typing import Any, Mapping

from .base import (ControllerConfigError, Measurement, NominalPlant, Param, check_dt,
                   nonnegative, parse_params, positive)


def weight(x: float) -> str | None:
    """A feedforward weight: 0 (off) to 1 (the whole model), a little more allowed."""
    return None if 0.0 <= x <= 1.5 else "must be in [0, 1.5]"


def torque_feedforward(nominal: NominalPlant, x_d: float, xd_dot: float,
                       xd_ddot: float) -> float:
    """The motor torque (Nm) eq. 1 needs for the reference motion, on the nominal rigid plant.

    The mesh mode is the power-flow one for the reference: with T_g = J_g ẍ_d − τ̂_l(x_d) the
    torque the mesh must put on the gear and σ the direction of motion (sign of ẋ_d, or of ẍ_d
    when ẋ_d = 0), the worm drives (C1, g1) when T_g·σ > 0, else the gear drives (C2, g2); then
    τ_b = ẍ_d/g − C τ̂_l and τ_m = τ_b/i_b. A reference at rest (ẋ_d = ẍ_d = 0) needs none: the
    self-locking mesh holds it.
    """
    v = xd_dot if xd_dot != 0.0 else xd_ddot
    if v == 0.0:
        return 0.0
    sigma = 1.0 if v > 0.0 else -1.0
    tau_l = nominal.load_torque(x_d)
    fwd = (nominal.J_g * xd_ddot - tau_l) * sigma > 0.0
    g, c = (nominal.g1, nominal.C1) if fwd else (nominal.g2, nominal.C2)
    return float((xd_ddot / g - c * tau_l) / nominal.i_b)


class Cascade:
    """ω_ref = N·(kvff·ẋ_d + kv·(x_d − θ)),  N = i_b·i_wg (motor rad per A-axis rad)
    τ_m = kp·(e_ω + I/ti) + ktff·τ_ff,  e_ω = ω_ref − ω_m,  I = ∫e_ω dt,
    limited to ±torque_limit.

    ω_m is ``Measurement.motor_velocity`` when given (a compliant plant's motor encoder), else
    N·θ̇ (the rigid drive, θ̇ the A-axis velocity estimate). ``ti = 0`` switches the integral
    off. The integral is a forward-Euler sum at the control period, I_{k+1} = I_k + e_ω,k·dt
    (I_0 = 0), and it is frozen while the output is at the limit and e_ω pushes it further
    (conditional integration, as the PID). The torque returned is the limited one.
    """

    kind = "cascade"
    PARAMS = (
        Param("kv", 5.0, check=positive, doc="1/s, position loop gain", search=(0.3, 300.0)),
        Param("kp", 0.5, check=positive, doc="Nm s/rad, speed loop gain (motor shaft)",
              search=(0.005, 50.0)),
        Param("ti", 0.05, check=nonnegative, doc="s, speed loop integral time (0 = off)",
              search=(1e-3, 1.0)),
        Param("kvff", 1.0, check=weight, doc="-, velocity feedforward weight"),
        Param("ktff", 1.0, check=weight, doc="-, torque feedforward weight"),
    )
    signals = ("w_ref", "w_m", "integral", "tau_ff", "tau_pi")
    units = ("rad/s", "rad/s", "rad", "Nm", "Nm")

    def __init__(self, params: Mapping[str, Any] | None = None, *, nominal: NominalPlant,
                 dt: float):
        p = parse_params(params, self.PARAMS, kind=self.kind)
        self.params = p
        self.dt = check_dt(dt)
        if nominal.i_wg is None:
            raise ControllerConfigError("i_wg", "the cascade needs the worm-gear ratio: the "
                                        "nominal plant gives none")
        self.nominal = nominal
        self.ratio = nominal.i_b * nominal.i_wg
        self.limit = nominal.torque_limit
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0     # rad (motor shaft), ∫e_ω dt
        self._w_ref = self._w_m = self._ff = self._pi = 0.0

    def __call__(self, t: float, m: Measurement) -> float:
        p, n = self.params, self.ratio
        self._w_ref = w_ref = n * (p["kvff"] * m.xd_dot + p["kv"] * (m.x_d - m.theta))
        mv = m.motor_velocity
        self._w_m = w_m = n * m.theta_dot if mv is None else mv
        e = w_ref - w_m
        ti = p["ti"]
        self._pi = pi = p["kp"] * (e + (self.integral / ti if ti > 0.0 else 0.0))
        self._ff = ff = p["ktff"] * torque_feedforward(self.nominal, m.x_d, m.xd_dot,
                                                       m.xd_ddot) if p["ktff"] else 0.0
        tau = pi + ff
        lim = self.limit      # math.inf: unlimited
        if tau >= lim or tau <= -lim:
            if ti > 0.0 and not ((tau >= lim and e > 0.0) or (tau <= -lim and e < 0.0)):
                self.integral += e * self.dt
            return lim if tau > 0.0 else -lim
        if ti > 0.0:
            self.integral += e * self.dt
        return tau

    def internals(self) -> tuple[float, ...]:
        return (self._w_ref, self._w_m, self.integral, self._ff, self._pi)
